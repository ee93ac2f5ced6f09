"""Figures and reports of a run folder, and the command line's help and errors.

One short offline experiment (``strong`` cut to 1.2 h, ins / tercom / pf, two
seeds) is shared by the tests; the other cases (ablation, one seed, a short track
with NaN, a map that cannot be rebuilt) are variations of its results dict.
"""

from __future__ import annotations

import base64
import contextlib
import copy
import html.parser
import importlib
import io
import json
import re
import shutil
import struct

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from gravnav.experiment.report import write_report  # noqa: E402
from gravnav.plots import figure_path, plot_ablation, plot_monte_carlo, plot_run  # noqa: E402
from services.cli import EXAMPLES, SERVICES, build_parser, main, run_experiment  # noqa: E402

SCENARIO = "strong"
MATCHERS = ["ins", "tercom", "pf"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    """Width and height [px] of a PNG file, after checking its signature."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert data[12:16] == b"IHDR", path
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    err = io.StringIO()  # not a TTY: the progress bar must stay quiet
    with contextlib.redirect_stderr(err):
        results = run_experiment(SCENARIO, seeds=2, seed0=0, out=out, matchers=MATCHERS,
                                 overrides={"trajectory": {"duration_h": 1.2}}, workers=1, quiet=True)
    return out, results, err.getvalue()


def test_every_figure_of_a_multi_seed_run_is_a_sensible_png(run_folder):
    out, _, _ = run_folder
    for kind in ("tracks", "error", "suitability", "montecarlo"):
        path = figure_path(out, kind, SCENARIO)
        assert path.is_file(), kind
        w, h = png_size(path)
        assert 600 <= w <= 2500 and 400 <= h <= 2000, (kind, w, h)
        assert path.stat().st_size > 20_000, kind  # a drawn figure, not an empty canvas
    assert not figure_path(out, "ablation", SCENARIO).exists()  # not an ablation run


def test_tracks_keep_the_search_radius_each_matcher_used(run_folder):
    out, _, _ = run_folder
    with np.load(out / "tracks" / f"{SCENARIO}-seed0.npz") as d:
        for label in ("tercom", "pf"):
            r = d[f"{label}.search_radius_m"]
            assert r.shape == d["t"].shape and np.isfinite(r).any() and np.nanmin(r) > 0
        assert "ins.search_radius_m" not in d.files


def test_progress_stays_quiet_off_a_tty(run_folder):
    _, _, err = run_folder
    assert err == ""


def test_report_md_has_the_table_the_images_and_the_run_facts(run_folder):
    out, results, _ = run_folder
    md = (out / "report.md").read_text()
    for kind in ("tracks", "error", "suitability", "montecarlo"):
        assert f"]({kind}-{SCENARIO}.png)" in md, kind
    assert results["git_revision"] in md and results["run_id"] in md
    assert "seeds: 0, 1" in md
    assert "| matcher | RMSE [m] | ±std | 95% CI |" in md
    for label in MATCHERS:
        assert re.search(rf"^\| {re.escape(label)} \| \d+ \|", md, re.M), label
    assert "full-state PCRLB" in md and "358.63" in md  # the paper's Table 5 TERCOM figure beside ours
    assert "<details>" in md and '"duration_h": 1.2' in md  # the resolved config, collapsed


class _Tags(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.stack, self.images, self.external = [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a.get("src", ""))
        for key in ("src", "href"):
            if a.get(key, "").startswith(("http:", "https:", "//")) or (tag == "link"):
                self.external.append((tag, a))
        if tag not in ("img", "meta", "br", "link"):
            self.stack.append(tag)

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, (tag, self.stack[-5:])
        self.stack.pop()


def test_report_html_is_self_contained_and_readable(run_folder):
    out, results, _ = run_folder
    text = (out / "report.html").read_text()
    assert text.startswith("<!DOCTYPE html>") and "<style>" in text
    assert 'src="http' not in text and "<script" not in text
    tags = _Tags()
    tags.feed(text)
    assert tags.stack == [] and tags.external == []
    assert len(tags.images) == 4
    embedded = {base64.b64decode(src.split(",", 1)[1]) for src in tags.images}
    assert all(src.startswith("data:image/png;base64,") for src in tags.images)
    files = {figure_path(out, k, SCENARIO).read_bytes() for k in ("tracks", "error", "suitability", "montecarlo")}
    assert embedded == files  # the very PNGs of the folder
    assert "<table>" in text and "<td>tercom</td>" in text
    assert results["git_revision"] in text and results["run_id"] in text
    assert "<details><summary>" in text


def test_ablation_results_get_the_ablation_figure(run_folder, tmp_path):
    out, results, _ = run_folder
    res = copy.deepcopy(results)
    res["reference"] = "ablation"
    sc = res["scenarios"][SCENARIO]
    base = sc["matchers"]["pf"]
    sc["matchers"] = {"ins": sc["matchers"]["ins"]}
    for i, label in enumerate(("pf", "pf+suit", "pf+suit+ms", "pc-mapf-gm")):
        row = copy.deepcopy(base)
        row["rmse_m"] *= 1.0 - 0.1 * i
        sc["matchers"][label] = row
    path = plot_ablation(tmp_path, res, SCENARIO)
    assert path == figure_path(tmp_path, "ablation", SCENARIO)
    w, h = png_size(path)
    assert w > 800 and h > 300
    md = write_report(tmp_path, res, [path]).read_text()
    assert f"(ablation-{SCENARIO}.png)" in md and "Table 4" in md and "412.74" in md


def test_one_seed_run_skips_the_monte_carlo_spread(run_folder, tmp_path):
    out, results, _ = run_folder
    shutil.copytree(out / "tracks", tmp_path / "tracks")
    res = copy.deepcopy(results)
    res["seeds"] = [0]
    for row in res["scenarios"][SCENARIO]["matchers"].values():
        row["per_seed"] = row["per_seed"][:1]
    assert plot_monte_carlo(tmp_path, res, SCENARIO) is None
    written = plot_run(tmp_path, res)
    assert [p.name for p in written] == [f"{k}-{SCENARIO}.png" for k in ("tracks", "error", "suitability")]
    md = write_report(tmp_path, res, written).read_text()
    assert "montecarlo" not in md and "seed: 0" in md and "±std" not in md


def test_short_tracks_with_nan_and_a_missing_map_still_give_every_figure(run_folder, tmp_path):
    out, results, _ = run_folder
    (tmp_path / "tracks").mkdir()
    for seed in (0, 1):
        with np.load(out / "tracks" / f"{SCENARIO}-seed{seed}.npz") as d:
            tracks = {k: d[k] for k in d.files}
        n = len(tracks["t"])
        tracks["pf"] = tracks["pf"][: n // 2].copy()  # a matcher that stopped half-way
        tracks["tercom"] = tracks["tercom"].copy()
        tracks["tercom"][5:20] = np.nan  # fixes lost on the bus
        tracks["tercom.search_radius_m"] = tracks["tercom.search_radius_m"].copy()
        tracks["tercom.search_radius_m"][5:20] = np.nan
        np.savez(tmp_path / "tracks" / f"{SCENARIO}-seed{seed}.npz", **tracks)
    res = copy.deepcopy(results)
    res["scenarios"][SCENARIO]["config"]["map"].update(source="no-such-grid.nc", synthetic=None)
    written = plot_run(tmp_path, res)
    assert [p.name for p in written] == [f"{k}-{SCENARIO}.png" for k in ("tracks", "error", "suitability", "montecarlo")]
    for p in written:
        png_size(p)


def test_report_shows_the_bus_section_of_a_bench_run(run_folder, tmp_path):
    _, results, _ = run_folder
    res = copy.deepcopy(results)
    res["source"] = "bench"
    res["bus"] = {"wall_s": 3.2, "end_of_stream": {"epochs": 4320},
                  "streams": [{"kind": "gravity", "publisher": "simulator-1", "received": 4320, "gaps": 0, "late": 0,
                               "duplicates": 0, "last_seq": 4319}],
                  "matchers": {"tercom": {"fixes_received": 72, "message_gaps": 1, "fixes_published": 73,
                                          "matcher_status": "done", "latency_ms_median": 2.5, "latency_ms_p99": 7.25}},
                  "evaluator": {"received": 9000, "dropped_malformed": 0}}
    res["bench"] = {"wall_s": 24.2, "ready_s": 4.5, "stream_s": 19.0, "realtime": 0.0,
                    "recorder": {"written": 92186, "gaps_gravity": 0}, "exit_codes": {"matcher-tercom": 0}}
    for label, row in res["scenarios"][SCENARIO]["matchers"].items():
        row["message_gaps"] = 1 if label == "tercom" else 0
    md = write_report(tmp_path, res, []).read_text()
    assert "## Bus" in md and "distributed bench" in md
    assert "24.2 s" in md and "92186 messages" in md and "| tercom | done | 72 | 73 | 1 |" in md
    assert "2.5, 7.2" in md and "message gaps" in md
    assert "| gravity | `simulator-1` | 4320 | 0 | 0 | 0 |" in md


def test_the_report_can_be_redrawn_from_the_folder(run_folder, tmp_path):
    out, _, _ = run_folder
    from gravnav.experiment.report import main as report_main

    shutil.copytree(out, tmp_path / "run")
    for png in (tmp_path / "run").glob("*.png"):
        png.unlink()
    (tmp_path / "run" / "report.html").unlink()
    with contextlib.redirect_stdout(io.StringIO()):
        assert report_main([str(tmp_path / "run")]) == 0
    assert (tmp_path / "run" / "report.html").is_file()
    assert figure_path(tmp_path / "run", "error", SCENARIO).is_file()
    json.loads((tmp_path / "run" / "results.json").read_text())


# ------------------------------------------------------------------ command line
def _subcommands():
    parser = build_parser()
    action = next(a for a in parser._subparsers._group_actions if a.choices)
    return action.choices


def test_every_subcommand_help_has_an_example():
    subs = _subcommands()
    assert set(subs) == set(EXAMPLES)
    for name, sub in subs.items():
        text = sub.format_help()
        assert "example:" in text and EXAMPLES[name] in text, name
        assert EXAMPLES[name].startswith(f"gravnav {name}"), name


#: Services whose own ``--help`` has no example yet (owned by the lead; strict xfail flags a fix).
NO_EXAMPLE_YET: set[str] = set()


@pytest.mark.parametrize("service", [
    pytest.param(s, marks=pytest.mark.xfail(strict=True, reason="no example in --help yet")) if s in NO_EXAMPLE_YET else s
    for s in SERVICES
])
def test_every_service_help_has_an_example(service):
    text = importlib.import_module(f"services.{service}").build_parser().format_help()
    assert "example" in text.lower() and f"gravnav serve {service}" in text


def test_errors_are_one_line_and_debug_shows_the_traceback(capsys):
    assert main(["experiment", "--preset", "no-such-preset"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gravnav: error:") and "no-such-preset" in err[0]
    with pytest.raises(ValueError, match="no-such-preset"):
        main(["--debug", "experiment", "--preset", "no-such-preset"])


def test_the_suitability_figure_takes_many_matchers_with_a_search_radius(run_folder, tmp_path):
    """Six labels with a search radius (a sweep): every line style cycles, nothing raises (it did at the 4th)."""
    from gravnav.plots import load_tracks, plot_suitability

    out, results, _ = run_folder
    res = copy.deepcopy(results)
    sc = res["scenarios"][SCENARIO]
    tracks = load_tracks(out, SCENARIO, res["seeds"])
    for seed, d in tracks.items():
        d = dict(d)
        for i in range(6):
            d[f"pf[v={i}]"] = d["pf"]
            d[f"pf[v={i}].search_radius_m"] = np.asarray(d["pf.search_radius_m"]) * (1.0 + 0.1 * i)
        tracks[seed] = d
    for i in range(6):
        sc["matchers"][f"pf[v={i}]"] = copy.deepcopy(sc["matchers"]["pf"])
    path = plot_suitability(tmp_path, res, SCENARIO, tracks=tracks)
    assert path is not None and path.stat().st_size > 20_000


def _copy_run(run_folder, dest):
    out, results, _ = run_folder
    shutil.copytree(out / "tracks", dest / "tracks")
    return copy.deepcopy(results)


def test_figures_drawn_by_a_figure_process_equal_those_drawn_here(run_folder, tmp_path):
    import concurrent.futures
    import multiprocessing

    from gravnav.configio import from_dict
    from gravnav.plots import EXECUTOR_KINDS, warm_up
    from gravnav.scenario.config import ScenarioConfig

    here, there = tmp_path / "here", tmp_path / "there"
    res = _copy_run(run_folder, here)
    _copy_run(run_folder, there)
    local = plot_run(here, res)
    map_config = from_dict(ScenarioConfig, res["scenarios"][SCENARIO]["config"]).map
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        pool.submit(warm_up, map_config).result(timeout=120)
        shared = plot_run(there, res, executor=pool)
    assert [p.name for p in shared] == [p.name for p in local]  # the same figures, in report order
    assert EXECUTOR_KINDS and all(figure_path(there, k, SCENARIO) in shared for k in EXECUTOR_KINDS)
    for a, b in zip(local, shared):
        assert a.read_bytes() == b.read_bytes(), a.name  # Agg draws the same pixels in either process


class _BrokenPool:
    """An executor whose every figure fails as a dead worker's would (or that refuses work: shut down)."""

    def __init__(self, refuse: bool = False):
        self.refuse, self.submitted = refuse, []

    def submit(self, fn, *args, **kw):
        import concurrent.futures
        from concurrent.futures.process import BrokenProcessPool

        if self.refuse:
            raise RuntimeError("cannot schedule new futures after shutdown")
        self.submitted.append(args[3])
        future = concurrent.futures.Future()
        future.set_exception(BrokenProcessPool("the worker died"))
        return future


@pytest.mark.parametrize("refuse", [False, True])
def test_a_figure_process_that_dies_or_refuses_costs_no_figure(run_folder, tmp_path, refuse, caplog):
    from gravnav.plots import EXECUTOR_KINDS

    res = _copy_run(run_folder, tmp_path)
    pool = _BrokenPool(refuse)
    with caplog.at_level("WARNING", logger="gravnav.plots"):
        written = plot_run(tmp_path, res, executor=pool)
    assert [p.name for p in written] == [f"{k}-{SCENARIO}.png" for k in ("tracks", "error", "suitability", "montecarlo")]
    assert pool.submitted == ([] if refuse else list(EXECUTOR_KINDS))
    assert ("drawing here" in caplog.text)


def test_the_figure_process_warms_up_and_goes_when_closed():
    import multiprocessing.connection

    from services.runtime.figure_process import FigureProcess

    figures = FigureProcess(None).start()
    assert figures.executor is not None
    figures.warm.result(timeout=120)  # matplotlib imported there
    workers = list(figures.executor._processes.values())
    assert len(workers) == 1 and workers[0].is_alive()
    figures.close()
    assert figures.executor is None
    assert multiprocessing.connection.wait([workers[0].sentinel], timeout=10)  # it has gone
    figures.close()  # twice is harmless


def test_a_busy_figure_process_is_terminated_when_closed():
    import multiprocessing.connection
    import time

    from services.runtime.figure_process import FigureProcess

    with FigureProcess(None) as figures:
        figures.warm.result(timeout=120)
        workers = list(figures.executor._processes.values())
        figures.executor.submit(time.sleep, 60)  # a figure that hangs
        time.sleep(0.3)
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 10.0  # told to go, then terminated after its grace
    assert multiprocessing.connection.wait([workers[0].sentinel], timeout=10)  # it has gone
