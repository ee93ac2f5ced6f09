"""`gravnav bench` checks every argument and file before it starts anything (issue 14, item 5).

Each bad argument gives exactly one line on stderr naming the option or the config
field, exit code 2, and no process, zenoh session or run folder is started: the
tests make ``subprocess.Popen`` and ``zenoh.open`` fail loudly if they are reached.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from services.cli import main as cli_main

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
TRACK = DATA / "dme28_pacific.m77t"


@pytest.fixture
def nothing_starts(monkeypatch):
    """Any child process or zenoh session started from here fails the test."""
    started = []

    def refuse(*args, **kwargs):
        started.append(args)
        raise AssertionError(f"started something before the arguments were checked: {args!r}")

    monkeypatch.setattr(subprocess, "Popen", refuse)
    monkeypatch.setattr(zenoh, "open", refuse)
    return started


def _bad_files(tmp: Path) -> dict[str, Path]:
    (tmp / "empty.nc").write_bytes(b"")
    (tmp / "garbage.m77t").write_text("this is not a track\n")
    (tmp / "a-file").write_text("x")
    return {"empty": tmp / "empty.nc", "garbage": tmp / "garbage.m77t", "file": tmp / "a-file"}


# (arguments, what the one line must name); {tmp} is the test's folder
CASES = [
    (["--seed", "-1"], "--seed"),
    (["--seed", "abc"], "--seed"),
    (["--realtime", "-1"], "--realtime"),
    (["--realtime", "nan"], "--realtime"),
    (["--realtime", "inf"], "--realtime"),
    (["--timeout", "-5"], "--timeout"),
    (["--timeout", "0"], "--timeout"),
    (["--log-level", "LOUD"], "--log-level"),
    (["--run-id", "a/b"], "--run-id"),
    (["--run-id", "alive"], "--run-id"),
    (["--router", "nonsense"], "--router"),
    (["--remote", "x*y"], "--remote"),
    (["--external", "no-equals-sign"], "--external"),
    (["--matchers", "ins,no-such-matcher"], "--matchers"),
    (["--zenoh-configs", "{tmp}/nope"], "--zenoh-configs"),
    (["--out", "{tmp}/a-file"], "--out"),
    (["--preset", "no-such-preset"], "scenario"),
    (["--set", "trajectory.duration_h=-1"], "trajectory.duration_h"),
    (["--set", "map.source={tmp}/missing.nc"], "map.source"),
    (["--set", "map.source={tmp}"], "map.source"),  # a directory
    (["--set", "map.source={tmp}/empty.nc"], "map.source"),
    (["--set", "map.source=no-such-grid.nc"], "map.source"),  # a bare name on no data path
    (["--map", "x.nc"], "--map"),  # a map without a track
    (["--track", "{tmp}/missing.m77t"], "--track"),
    (["--track", "{tmp}"], "--track"),  # a directory
    (["--track", "{tmp}/garbage.m77t"], "trajectory.track"),
    (["--track", str(TRACK), "--map", "{tmp}"], "--map"),
    (["--track", str(TRACK), "--map", "{tmp}/missing.nc"], "--map"),
    (["--track", str(TRACK), "--map", "{tmp}/empty.nc"], "--map"),
]


@pytest.mark.parametrize("argv, field", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_every_bad_argument_gives_one_line_and_starts_nothing(argv, field, tmp_path, capsys, nothing_starts):
    assert TRACK.is_file(), f"real data missing: {TRACK}"
    _bad_files(tmp_path)
    out = tmp_path / "run"
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(out)]
    try:
        rc = cli_main(["bench", "--matchers", "ins", *argv] if "--matchers" not in argv else ["bench", *argv])
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert rc == 2, (argv, rc, captured.err)
    assert len(lines) == 1, (argv, captured.err)
    assert field in lines[0] and "Traceback" not in captured.err, (argv, lines[0])
    assert captured.out == "", captured.out  # not even the banner
    assert nothing_starts == [] and not out.exists()


def test_a_bad_argument_from_the_shell_is_one_line_and_exit_code_2(tmp_path):
    """The real command: a negative seed and a directory as the map, each one line, rc 2, nothing in the run folder."""
    for extra, field in ((["--seed", "-1"], "--seed"), (["--set", f"map.source={tmp_path}"], "map.source")):
        proc = subprocess.run([sys.executable, "-m", "services.cli", "bench", *extra, "--out", str(tmp_path / "run")],
                              cwd=REPO, capture_output=True, text=True, timeout=60)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and field in lines[0], proc.stderr
        assert proc.stdout == "" and not (tmp_path / "run").exists()


@pytest.mark.parametrize("realtime, warm", [(0.0, False), (120.0, True)])
def test_a_paced_bench_has_its_evaluator_warm_up_before_it_is_ready(tmp_path, monkeypatch, realtime, warm):
    # paced, the evaluator's imports and its figure worker's warm-up (~1 s of CPU, measured) fell on the
    # matchers' first samples; unpaced they overlap the stream, where they cost the wall nothing extra
    from services.bench_plan import simulated_plan
    from services.launcher import Bench

    plan = simulated_plan("strong", out=tmp_path, matchers=["ins"], realtime=realtime, router="tcp/127.0.0.1:9")
    assert plan.realtime == realtime
    bench = Bench(plan)
    import types

    nothing = types.SimpleNamespace(pid=0)
    monkeypatch.setattr(Bench, "_popen", staticmethod(lambda child, mode, **_: setattr(child, "proc", nothing)))
    bench.start()
    argv = {c.name: c.argv for c in bench.children}
    assert ("--warm-up-first" in argv["evaluator"]) is warm
    assert "--warm-up-first" not in argv["matcher-ins"]
