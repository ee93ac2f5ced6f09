"""The bench as a supervisor: SIGKILL of each kind of child mid-run, and the supervisor's own rules.

One short unpaced bench per kind (``strong`` cut to 1 h, matchers ins and tercom):
the child is SIGKILLed once the source has published a third of the stream, and
the bench restarts it with its own command line. The run completes,
results.json's ``bench.faults`` records the death (SIGKILL), the restart and the
downtime, and the matchers not killed give exactly the offline fixes, all of them:

* map: the matchers hold their map;
* recorder: the stream waits for its restart (a held consumer), the new one goes
  on in ``session-1.mcap`` and gets again what the dead one had not flushed (the
  source's resend), the cut segment is recovered, and both read as one session:
  no epoch and no fix is lost, unpaced and paced at 180x (``recorder-paced``);
* evaluator: the restarted one rebuilds from the recording, results.json complete;
* simulator: the restarted one resumes after the slowest consumer's epoch (the
  faster ones drop what comes twice): nothing is lost;
* matcher (paced at 180x, so that the stream is still on when it is back):
  tercom goes on from its checkpoint (one outage window of missing fixes,
  scored; none when its restart, a fork, is back before the next sample), ins
  is untouched.

Each test prints what it measured. Every wait is bounded.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from gravnav.experiment.plan import load_experiment
from gravnav.experiment.runner import run_task
from messages import keys
from messages.codec import decode
from services.bench_plan import simulated_plan
from services.files.mcap_reader import summarize_files
from services.files.mcap_tools import info_text
from services.files.segments import iter_recorded, session_segments
from services.files.sessions import recorded_run_info
from services.launcher import Bench
from services.runtime.flow_control import CREDIT_WINDOW_EPOCHS
from services.runtime.supervision import RestartPolicy, Supervisor, exit_fields
from services.runtime.zenoh_config import zenoh_config
from tests.bus_helpers import wait_until

PRESET, SEED, MATCHERS, HOURS = "strong", 0, ["ins", "tercom"], 1.0
#: Kill the child once the source has published this INS seq (a third of the 3 600 epochs).
KILL_AT_SEQ = 1200
#: Paced runs: a killed matcher leaves the credit set, and unpaced the rest of the stream may be gone before it is
#: back (its restart takes seconds); at 180x the hour lasts 20 s.
REALTIME = {"matcher-tercom": 180.0, "recorder-paced": 180.0}


@pytest.fixture(scope="module")
def offline():
    exp = load_experiment(PRESET, matchers=MATCHERS, overrides={"trajectory": {"duration_h": HOURS}})
    return run_task(exp.runs[0].scenario, SEED, exp.runs[0].cases)


def _killer(child_name: str, seen: dict):
    """The bench hook: a thread that SIGKILLs ``child_name`` at :data:`KILL_AT_SEQ`, and notes every INS stamp."""

    def hook(bench: Bench) -> None:
        def run() -> None:
            with zenoh.open(zenoh_config("client", connect=[bench.endpoint])) as s:
                def on_ins(smp) -> None:  # by epoch (1 Hz from t = 0): one INS message or a batch of them
                    m = decode(smp.payload.to_bytes())
                    for t in (m.t_ns if isinstance(m.t_ns, tuple) else (m.t_ns,)):
                        seen["stamps"].setdefault(t // 1_000_000_000, m.stamp_ns)

                sub = s.declare_subscriber(keys.sensor_ins(bench.plan.run_id), on_ins)
                seen["reached"] = wait_until(lambda: max(seen["stamps"], default=-1) >= KILL_AT_SEQ, 60.0, step_s=0.002)
                child = next(c for c in bench.children if c.name == child_name)
                seen["pid"] = child.proc.pid
                os.killpg(child.proc.pid, signal.SIGKILL)
                seen["killed_at_seq"] = max(seen["stamps"])
                wait_until(lambda: bench.evaluator_done.is_set(), 120.0, step_s=0.1)
                sub.undeclare()

        seen["thread"] = threading.Thread(target=run, daemon=True)
        seen["thread"].start()

    return hook


def _bench(tmp_path, case: str):
    out = tmp_path / case
    seen: dict = {"stamps": {}}
    plan = simulated_plan(PRESET, out=out, seed=SEED, matchers=MATCHERS, overrides=[f"trajectory.duration_h={HOURS}"],
                          timeout_s=150, realtime=REALTIME.get(case, 0.0))
    plan.on_started = _killer(case.removesuffix("-paced"), seen)
    t0 = time.monotonic()
    results = Bench(plan).run()
    seen["bench_s"] = time.monotonic() - t0
    seen["thread"].join(10)
    tracks = np.load(out / "tracks" / f"{PRESET}-seed{SEED}.npz")
    return out, results, tracks, seen


def _recorded_epochs(out) -> list[int]:
    """The INS epochs (1 Hz from t = 0) in the session, all segments, in recorded order (single or batched)."""
    out_epochs = []
    for m in iter_recorded(out / "session.mcap", kinds=["ins", "ins_batch"]):
        t = decode(m.payload).t_ns
        out_epochs += [x // 1_000_000_000 for x in (t if isinstance(t, tuple) else (t,))]
    return out_epochs


def _recorder_loss(out, seen: dict) -> tuple[int, float, float]:
    """INS epochs missing from the session (all segments), the source's wall time over which they were published [s],
    and their stream time [s]."""
    recorded = set(_recorded_epochs(out))
    lost = sorted(set(seen["stamps"]) - recorded)
    if not lost:
        return 0, 0.0, 0.0
    stamps = [seen["stamps"][q] for q in lost]
    return len(lost), (max(stamps) - min(stamps)) / 1e9, float(lost[-1] - lost[0] + 1)


@pytest.mark.parametrize("case", ["map", "recorder", "recorder-paced", "evaluator", "simulator", "matcher-tercom"])
def test_a_child_killed_mid_run_is_restarted_and_the_run_completes(tmp_path, offline, case, capsys):
    out, results, tracks, seen = _bench(tmp_path, case)
    child = case.removesuffix("-paced")
    bench = results["bench"]
    assert seen["reached"] and "incomplete" not in results, results.get("incomplete")
    faults = bench["faults"]
    assert [f["child"] for f in faults] == [child], faults
    fault = faults[0]
    assert fault["signal"] == "SIGKILL" and fault["exit_code"] == -signal.SIGKILL and fault["pid"] == seen["pid"]
    assert fault["restarted"] and not fault["failed"] and fault["downtime_s"] is not None, fault
    assert fault["restart_forked"] is True, fault  # forked again, as it was started
    assert bench["restarts"] == {child: 1} and bench["failed"] == []
    assert bench["exit_codes"][child] == 0, bench["exit_codes"]  # the restarted one ended with the run
    untouched = [m for m in MATCHERS if f"matcher-{m}" != child]
    for label in untouched:  # the offline fixes, all of them
        assert results["matchers"][label]["fixes"] == len(offline["tracks"][label]), label
        np.testing.assert_array_equal(tracks[label], offline["tracks"][label], err_msg=label)
    lost = _recorder_loss(out, seen)
    with capsys.disabled():
        print(f"\n{case} SIGKILL at INS epoch {seen['killed_at_seq']}: restarted, down {fault['downtime_s']:.2f} s; "
              f"bench {seen['bench_s']:.1f} s; recording misses {lost[0]} INS epochs "
              f"({lost[2]:.0f} s of stream published over {lost[1]:.3f} s); "
              f"segments {[p.name for p in session_segments(out / 'session.mcap')]}")
    CHECKS[case](out, results, tracks, offline, lost)


def _map(out, results, tracks, offline, lost) -> None:
    assert lost[0] == 0


def _recorder(out, results, tracks, offline, lost, *, paced: bool = False) -> None:
    segments = session_segments(out / "session.mcap")
    assert [p.name for p in segments] == ["session.mcap", "session-1.mcap"]
    assert results["bench"]["session_segments"] == [str(p) for p in segments]
    summary = summarize_files(segments)
    assert all(row["complete"] for row in summary["files"]), summary["files"]  # the cut one was recovered
    assert "2 segments" in info_text(out / "session.mcap")
    assert recorded_run_info(out / "session.mcap").run_id == results["run_id"]
    # what `gravnav replay` would stream: both segments, in order, the lost epochs the only gap
    from services.replayer import Recording

    ins = [t // 1_000_000_000 for kind, data in Recording(out / "session.mcap").items if kind in ("ins", "ins_batch")
           for t in (decode(data).t_ns if kind == "ins_batch" else (decode(data).t_ns,))]
    assert len(set(ins)) == 3601 - lost[0] and ins == sorted(ins)
    # the stream waited for the new recorder and published again what the dead one had not flushed: nothing lost
    eos = results["bus"]["end_of_stream"]
    assert lost[0] == 0, lost
    assert eos["credit_holds"] == 1 and eos["resends"] == 1 and eos["resend_incomplete"] == 0, eos
    per_epoch = 3 if paced else 3 / 60  # one message per epoch and kind paced, batches of 60 unpaced
    assert 0 < eos["resent_messages"] <= per_epoch * 2 * (CREDIT_WINDOW_EPOCHS + 60) + 8, eos  # + samples
    # and every matcher published its last fixes again for the new recorder: the session has each fix once
    recorded: dict = {}
    for m in iter_recorded(out / "session.mcap", kinds=["fix"]):
        f = decode(m.payload)
        recorded.setdefault(f.matcher, set()).add(f.k)
    for label in MATCHERS:
        assert results["bus"]["matchers"][label]["fixes_resent"] > 0, label
        assert recorded[label] == set(range(results["matchers"][label]["fixes"])), label


def _evaluator(out, results, tracks, offline, lost) -> None:
    rebuilt = results["bus"]["evaluator_rebuilt"]
    assert rebuilt["fixes"] > 0 and rebuilt["truth_read"] + 60 * rebuilt["truth_batch_read"] > KILL_AT_SEQ, rebuilt
    assert lost[0] == 0


def _simulator(out, results, tracks, offline, lost) -> None:
    eos = results["bus"]["end_of_stream"]
    assert eos["epochs"] == 3601 and eos["ins_batch"] == 3601 // 60, eos  # unpaced: batches of 60 epochs
    assert lost[0] == 0


def _matcher(out, results, tracks, offline, lost) -> None:
    missing = np.flatnonzero(~np.isfinite(tracks["tercom"]).all(axis=1))
    outages = results["bus"]["matchers"]["tercom"]["outages"]
    if missing.size == 0:  # the forked restart (0.25 s) was back before the next sample (one per 0.33 s at 180x)
        assert outages == [] and results["matchers"]["tercom"]["fixes"] == len(tracks["tercom"]), outages
    else:  # one window of missing fixes, scored, the offline fixes before it
        assert np.array_equal(missing, np.arange(missing.min(), missing.max() + 1))
        lo, hi = int(missing.min()), int(missing.max())
        np.testing.assert_array_equal(tracks["tercom"][:lo], offline["tracks"]["tercom"][:lo])
        assert np.isfinite(tracks["tercom"][hi + 1:]).all() and hi + 1 < len(tracks["tercom"])
        assert [(o["k_first"], o["k_last"]) for o in outages] == [(lo, hi)], outages
    log = (out / "logs" / "matcher-tercom.log").read_text()
    assert "restarted ---" in log and "event=restored" in log  # from its checkpoint


CHECKS = {"map": _map, "recorder": _recorder, "recorder-paced": lambda *a: _recorder(*a, paced=True),
          "evaluator": _evaluator, "simulator": _simulator,
          "matcher-tercom": _matcher}


class _Proc:
    """A stand-in for ``subprocess.Popen``: dead with ``rc`` once ``die()`` is called."""

    _pids = iter(range(1000, 2000))

    def __init__(self):
        self.pid, self.returncode = next(self._pids), None

    def poll(self):
        return self.returncode

    def die(self, rc: int) -> None:
        self.returncode = rc


def test_the_supervisor_restarts_at_a_bounded_rate_then_records_the_child_failed():
    from services.runtime.supervision import Child

    now = [0.0]
    live: dict[str, set] = {"matcher-x": {"a"}}
    child = Child("matcher-x", "matcher", ["true"], log_path=None, proc=_Proc())
    sup = Supervisor(lambda c: setattr(c, "proc", _Proc()), lambda s: set(live.get(s, ())),
                     RestartPolicy(max_restarts=2, window_s=60.0), clock=lambda: now[0])
    assert sup.poll([child]) == []
    for i, t in enumerate((1.0, 2.0)):
        now[0] = t
        child.proc.die(-9)
        (fault,) = sup.poll([child])
        assert fault["restarted"] and fault["signal"] == "SIGKILL" and fault["restarts_before"] == i
        live["matcher-x"] = set()  # the dead one's token goes ...
        now[0] = t + 0.5
        sup.poll([child])
        live["matcher-x"] = {f"b{i}"}  # ... a new instance announces: the outage ends
        now[0] = t + 0.75
        sup.poll([child])
        assert fault["downtime_s"] == 0.75
    now[0] = 3.0
    child.proc.die(1)
    (fault,) = sup.poll([child])  # a third death within 60 s: failed, not restarted
    assert fault["failed"] and not fault["restarted"] and fault["exit_code"] == 1 and "signal" not in fault
    assert child.failed and sup.poll([child]) == []
    summary = sup.summary()
    assert summary["restarts"] == {"matcher-x": 2} and summary["failed"] == ["matcher-x"]
    # outside the window the count starts again
    child2 = Child("map", "map", ["true"], log_path=None, proc=_Proc())
    for t in (10.0, 80.0, 150.0):
        now[0] = t
        child2.proc.die(-15)
        assert sup.poll([child2])[0]["restarted"]
    assert exit_fields(-15) == {"exit_code": -15, "signal": "SIGTERM"}


def test_a_resumed_source_skips_what_it_published_and_goes_on_with_its_sequence_numbers():
    from messages.sequence import Stamper
    from messages.types import InsSolution
    from services.runtime.resume import skip_published

    stream = [(kind, {"t_ns": t, **({"end_t_ns": t + 5} if kind == "sample" else {})})
              for t in range(0, 100, 10) for kind in (("truth", "ins", "gravity", "sample") if t % 30 == 0
                                                       else ("truth", "ins", "gravity"))]
    stamper = Stamper(run_id="r", publisher="p")
    skipped, rest = skip_published(list(stream), None, stamper)
    assert skipped == {} and list(rest) == stream and stamper.last_seq() == {}
    skipped, rest = skip_published(list(stream), 40, stamper)
    rest = list(rest)
    # epochs 0..40 went before the death; the sample completed at 30 (end 35) too
    assert skipped == {"truth": 5, "ins": 5, "gravity": 5, "sample": 2}, skipped
    assert rest[0] == ("truth", {"t_ns": 50}) and len(rest) == len(stream) - 17
    assert stamper.last_seq() == {"truth": 4, "ins": 4, "gravity": 4, "sample": 1}
    assert stamper.make(InsSolution, t_ns=50, position=np.zeros(2), velocity=np.zeros(2),
                        covariance=np.eye(2)).seq == 5


def test_a_child_restarted_too_often_is_recorded_failed_and_the_run_still_ends(tmp_path):
    """No restart allowed: the evaluator SIGKILLed fails for good; the launcher ends the run with a results.json that
    says so (incomplete) and records the fault."""
    out = tmp_path / "failed"
    seen: dict = {"stamps": {}}
    plan = simulated_plan(PRESET, out=out, seed=SEED, matchers=["ins"], overrides=["trajectory.duration_h=0.5"],
                          timeout_s=120)
    plan.restart_policy = RestartPolicy(max_restarts=0)
    plan.on_started = _killer("evaluator", seen)
    t0 = time.monotonic()
    results = Bench(plan).run()
    assert time.monotonic() - t0 < 90.0
    assert results["incomplete"] == "the evaluator failed (restarted too often)"
    (fault,) = results["bench"]["faults"]
    assert fault["child"] == "evaluator" and fault["signal"] == "SIGKILL" and fault["failed"] and not fault["restarted"]
    assert results["bench"]["failed"] == ["evaluator"] and results["bench"]["restarts"] == {}
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["incomplete"] == results["incomplete"] and on_disk["bench"]["faults"] == [fault]


def test_a_fork_server_killed_mid_run_costs_nothing(tmp_path, offline, capsys):
    """The fork server the services were forked from, SIGKILLed once the stream has begun: no service is taken for
    dead or started twice, the run completes with every fix (the offline ones), and results.json says the server
    went (the forked children's exit codes are then unknown: null)."""
    from multiprocessing import forkserver

    out = tmp_path / "fork-server"
    seen: dict = {"stamps": {}}
    plan = simulated_plan(PRESET, out=out, seed=SEED, matchers=MATCHERS, overrides=[f"trajectory.duration_h={HOURS}"],
                          timeout_s=150)

    def hook(bench: Bench) -> None:
        def run() -> None:
            with zenoh.open(zenoh_config("client", connect=[bench.endpoint])) as s:
                sub = s.declare_subscriber(keys.sensor_ins(bench.plan.run_id),
                                           lambda smp: seen["stamps"].setdefault(len(seen["stamps"]), 1))
                seen["reached"] = wait_until(lambda: len(seen["stamps"]) >= 5, 60.0, step_s=0.002)
                seen["server"] = forkserver._forkserver._forkserver_pid
                os.kill(seen["server"], signal.SIGKILL)
                sub.undeclare()

        seen["thread"] = threading.Thread(target=run, daemon=True)
        seen["thread"].start()

    plan.on_started = hook
    results = Bench(plan).run()
    seen["thread"].join(10)
    bench = results["bench"]
    assert seen["reached"] and "incomplete" not in results, results.get("incomplete")
    assert bench["faults"] == [] and bench["restarts"] == {}, bench["faults"]
    forked = bench["fork_server"]["children"]
    assert set(forked) == {"router", "map", "simulator", "evaluator", "recorder", *(f"matcher-{m}" for m in MATCHERS)}
    assert bench["fork_server"]["lost"] is True
    assert all(bench["exit_codes"][name] is None for name in forked), bench["exit_codes"]
    tracks = np.load(out / "tracks" / f"{PRESET}-seed{SEED}.npz")
    for label in MATCHERS:
        assert results["matchers"][label]["fixes"] == len(offline["tracks"][label]), label
        np.testing.assert_array_equal(tracks[label], offline["tracks"][label], err_msg=label)
    with capsys.disabled():
        print(f"\nfork server (pid {seen['server']}) SIGKILLed at the stream's start: 0 faults, 0 restarts, "
              f"every fix the offline one; bench {bench['wall_s']:.1f} s")
