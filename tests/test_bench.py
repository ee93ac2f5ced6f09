"""The distributed bench on the loopback: streaming equals offline, replay equals record.

One short bench run (the ``strong`` scenario cut to 1.5 h, every built-in
baseline and the paper's filter, one process each, real zenoh sessions through a
router on 127.0.0.1 with multicast scouting off) is shared by the tests of this
module; a replay of its recording runs once more through the whole bus.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gravnav.experiment.plan import load_experiment
from gravnav.experiment.runner import run_task
from gravnav.conventions import s_to_ns
from gravnav.scenario.world import build_world
from messages import keys
from messages.codec import decode
from messages.types import Fix, Sample
from services.cli import main as cli_main
from services.bench_plan import BenchError, replay_plan, simulated_plan
from services.files.mcap_reader import iter_session
from services.files.sessions import compare_with_recording
from services.launcher import Bench

PRESET = "strong"
SETS = ["trajectory.duration_h=1.5"]
MATCHERS = ["ins", "tercom", "iccp", "sitan", "pf", "pc-mapf-gm", "mpf"]
SEED = 3
#: A matcher that imports neither gravnav nor messages (zenoh, msgpack, numpy, jsonschema and the JSON Schemas).
FOREIGN = ("{python} " + str(Path(__file__).resolve().parents[1] / "examples" / "foreign_matcher" / "foreign_matcher.py")
           + " --connect {connect} --run {run} --label {label}")


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    plan = simulated_plan(PRESET, out=out, seed=SEED, matchers=MATCHERS, overrides=SETS, timeout_s=300,
                          external={"foreign": FOREIGN})
    results = Bench(plan).run()
    return out, plan, results


@pytest.fixture(scope="module")
def offline_run():
    exp = load_experiment(PRESET, matchers=MATCHERS, overrides={"trajectory": {"duration_h": 1.5}})
    run = exp.runs[0]
    return run_task(run.scenario, SEED, run.cases)


def test_bench_writes_the_run_folder(bench_run):
    out, plan, results = bench_run
    assert (out / "results.json").is_file() and (out / "report.md").is_file() and (out / "session.mcap").is_file()
    assert results["schema"] == "gravnav.results/1"
    assert results["run_id"] == plan.run_id
    assert results["seeds"] == [SEED]
    assert set(results["matchers"]) == set(MATCHERS) | {"foreign"}
    for label, row in results["matchers"].items():
        assert row["fixes"] == 91, label
        assert row["message_gaps"] == 0, label
        assert np.isfinite(row["rmse_m"]), label
    # every child stopped cleanly
    assert all(code == 0 for code in results["bench"]["exit_codes"].values()), results["bench"]["exit_codes"]


def test_bench_counts_messages_without_gaps(bench_run):
    _, _, results = bench_run
    bus = results["bus"]
    assert bus["end_of_stream"]["epochs"] == 5401
    kinds = {s["kind"]: s for s in bus["streams"]}
    assert kinds["truth_batch"]["received"] == math.ceil(5401 / 60)  # unpaced: epoch batches of 60 (WIRE.md)
    assert "truth" not in kinds
    assert sum(s["gaps"] for s in bus["streams"]) == 0
    for label, m in bus["matchers"].items():
        assert m["fixes_received"] == m["fixes_published"] == 91
        assert m["sensor_gaps_seen_by_matcher"] == 0 and m["dropped_malformed_by_matcher"] == 0
        assert 0.0 < m["latency_ms_median"] <= m["latency_ms_p99"]


def test_the_live_metrics_come_at_most_every_tenth_of_a_second_and_end_with_each_last_fix(bench_run):
    """``metrics``: per matcher the newest scored fix, at most every ``METRICS_EVERY_S``, and always the last one
    (its count is every fix)."""
    from messages.types import Metrics
    from services.evaluator import METRICS_EVERY_S

    out, _, results = bench_run
    by_matcher: dict[str, list[Metrics]] = {}
    for rec in iter_session(out / "session.mcap", kinds=["metrics"]):
        msg = decode(rec.payload)
        by_matcher.setdefault(msg.matcher, []).append(msg)
    assert set(by_matcher) == set(results["matchers"])
    for label, msgs in by_matcher.items():
        msgs.sort(key=lambda m: m.seq)
        assert [m.n for m in msgs] == sorted(m.n for m in msgs) and len({m.n for m in msgs}) == len(msgs), label
        assert msgs[-1].n == results["matchers"][label]["fixes"] == 91, label  # the last always goes out
        gaps_s = np.diff([m.stamp_ns for m in msgs[:-1]]) / 1e9  # the last one is sent at once
        assert (gaps_s >= METRICS_EVERY_S * 0.95).all(), (label, gaps_s.min())  # stamps: the wall clock
        assert len(msgs) < 91, label  # coalesced: fewer messages than fixes


def test_mcap_info_counts_the_epochs_of_the_batches(bench_run):
    out, _, results = bench_run
    from services.files.mcap_tools import info_text

    rows = [line for line in info_text(out / "session.mcap").splitlines() if "_batch " in line]
    assert len(rows) == 3 and all(line.endswith("(5401 epochs)") for line in rows), rows
    assert all(f" {math.ceil(5401 / 60)} " in line for line in rows), rows


def test_a_foreign_matcher_is_evaluated_beside_the_built_in_ones(bench_run):
    _, _, results = bench_run
    row = results["matchers"]["foreign"]
    assert row["fixes"] == 91 and row["message_gaps"] == 0
    assert np.isfinite(row["rmse_m"]) and np.isfinite(row["step_ms_median"])
    assert results["bus"]["matchers"]["foreign"]["matcher_status"] == "done"


def test_the_source_publishes_the_samples_every_matcher_forms_and_the_foreign_one_fixes_them(bench_run):
    out, plan, _ = bench_run
    exp = load_experiment(PRESET, matchers=MATCHERS, overrides={"trajectory": {"duration_h": 1.5}})
    offline = build_world(exp.runs[0].scenario, SEED).matching_samples()  # what the built-in matchers and evaluator use
    on_key = lambda key, cls: [decode(m.payload, cls) for m in iter_session(out / "session.mcap", topics={key: cls.KIND})]  # noqa: E731
    recorded = on_key(keys.sample(plan.run_id), Sample)
    assert len(recorded) == len(offline) == 91
    bits = lambda x: np.float64(x).tobytes()  # noqa: E731
    for msg, s in zip(recorded, offline):
        assert (msg.k, msg.t_ns, msg.n_readings) == (s.k, s_to_ns(s.t), s.n_z)
        for ours, theirs in ((msg.ins_position, s.p_ins), (msg.ins_covariance, s.P_ins), (msg.ins_displacement, s.delta_s),
                             (msg.ins_increment_covariance, s.Q_step)):
            assert ours.tobytes() == np.asarray(theirs, dtype=float).tobytes(), msg.k
        assert [bits(v) for v in (msg.anomaly_mgal, msg.dt_s, msg.speed_m_s)] == [bits(v) for v in (s.z, s.dt, s.speed)]
    foreign = on_key(keys.fix(plan.run_id, "foreign"), Fix)
    assert sorted((f.k, f.t_ns) for f in foreign) == [(m.k, m.t_ns) for m in recorded]  # scored on the same samples
    assert sum(f.matched for f in foreign) == 91 - 29  # its window of 30 samples, then a match each


def test_streaming_equals_offline(bench_run, offline_run):
    out, _, results = bench_run
    tracks = np.load(out / "tracks" / f"{PRESET}-seed{SEED}.npz")
    for label in MATCHERS:
        np.testing.assert_array_equal(tracks[label], offline_run["tracks"][label], err_msg=label)
        np.testing.assert_array_equal(tracks[label + ".cov"], offline_run["tracks"][label + ".cov"], err_msg=label)
        assert results["matchers"][label]["rmse_m"] == pytest.approx(offline_run["rows"][label]["rmse_m"], rel=1e-12)
    np.testing.assert_array_equal(tracks["truth"], offline_run["tracks"]["truth"])
    np.testing.assert_array_equal(tracks["pcrlb"], offline_run["tracks"]["pcrlb"])


def test_replay_reproduces_the_recorded_fixes(bench_run, tmp_path, capsys):
    out, _, _ = bench_run
    plan = replay_plan(out / "session.mcap", out=tmp_path / "unused")
    assert plan.labels == MATCHERS  # the foreign matcher is not a registered one: not replayed
    code = cli_main(["replay", str(out / "session.mcap"), "--out", str(tmp_path / "replay"), "--timeout", "300"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    results = json.loads((tmp_path / "replay" / "results.json").read_text())
    verdict = results["replay"]
    assert verdict["identical"], verdict
    assert all(v["fixes"] == 91 and v["identical"] for v in verdict["matchers"].values())
    assert set(results["matchers"]) == set(MATCHERS)
    assert "identical" in printed
    # and the comparison is not vacuous: a recording compared with itself minus one matcher's fixes differs
    again = compare_with_recording(out / "session.mcap", tmp_path / "replay" / "session.mcap", MATCHERS + ["foreign"])
    assert not again["identical"] and again["matchers"]["foreign"]["first_difference"]


def test_mcap_info_summarizes_the_recording(bench_run, capsys):
    out, plan, _ = bench_run
    assert cli_main(["mcap", "info", str(out / "session.mcap")]) == 0
    text = capsys.readouterr().out
    assert f"gravnav/{plan.run_id}/sensor/gravity" in text and "gravity_batch" in text
    assert f"{math.ceil(5401 / 60):>8}" in text  # the batches of the unpaced stream
    assert "seq gaps:    0" in text


def test_serve_dispatches_to_every_service(capsys):
    for name in ("router", "map", "simulator", "replayer", "matcher", "recorder", "evaluator"):
        with pytest.raises(SystemExit) as exc:
            cli_main(["serve", name, "--help"])
        assert exc.value.code == 0, name
        assert "--connect" in capsys.readouterr().out, name


def test_replay_of_a_missing_recording_is_a_clear_error(tmp_path):
    with pytest.raises(BenchError, match="no such recording"):
        replay_plan(tmp_path / "nope.mcap", out=tmp_path / "x")


def test_bench_rejects_an_unknown_matcher(tmp_path):
    with pytest.raises(BenchError, match="unknown matcher"):
        simulated_plan(PRESET, out=tmp_path, matchers=["ins", "no-such-matcher"])
