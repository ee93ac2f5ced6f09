"""Faults on the loopback bus: killed services, what survives and what is counted.

* the recorder killed with SIGKILL mid-stream: the file written so far is
  readable (``gravnav mcap info`` says INCOMPLETE, ``gravnav mcap recover``
  rewrites it) and loses at most what one flush interval held; the clean stop on
  SIGTERM (an indexed file with its summary) is
  ``tests/test_recorder_replayer.py::test_recorder_stops_cleanly_on_sigterm``;
* the router killed and restarted on the same port: zenoh clients reconnect on
  their own, messages flow again within seconds, the loss is counted by
  sequence gaps;
* in one paced bench run (``strong`` cut to 1.5 h, matchers ins, tercom, pf):
  the map service killed right after the stream starts (the matchers hold the
  map in memory: ins and tercom give the offline fixes, all of them; the map
  service restarted with the same command line announces itself again), then
  matcher pf killed mid-stream and restarted: it fetches its map from the
  restarted service, re-initializes around the INS solution at the next sample
  of the run's grid and publishes with the run's ``k``
  (``services.matcher.join_offset``); the evaluator scores the outage as one
  window of missing fixes, the fixes before it are the offline ones.

Each test prints the figure it measured. Every wait is bounded.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from gravnav.experiment.plan import load_experiment
from gravnav.experiment.runner import run_task
from messages import keys
from messages.codec import decode, encode
from messages.sequence import SequenceTracker, Stamper
from messages.types import GravitySample, InsSolution
from services.cli import main as cli_main
from services.common import ServiceRuntime, wait_for_liveliness, zenoh_config
from services.launcher import Bench, simulated_plan
from services.matcher import join_offset
from services.mcap_io import iter_session, summarize

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred, timeout_s: float, step_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


def spawn(module: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def reap(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=10)


# ------------------------------------------------------------------ recorder killed
RATE_HZ = 1000.0
N_MESSAGES = 3000
KILL_AFTER = 1500
FLUSH_INTERVAL_S = 0.25


def test_recorder_killed_leaves_a_recoverable_prefix(tmp_path, capsys):
    run = "fault-rec"
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "killed.mcap"
    sent: list[bytes] = []
    with ServiceRuntime("router", config=zenoh_config("router", listen=[ep]), handle_signals=False):
        proc = spawn("services.recorder", "--run", run, "--out", str(out), "--flush-interval", str(FLUSH_INTERVAL_S),
                     "--mode", "client", "--connect", ep)
        try:
            with ServiceRuntime("fault-tester", config=zenoh_config("client", connect=[ep]), run_id=run,
                                handle_signals=False) as rt:
                assert wait_for_liveliness(rt, ["recorder"], 15.0), "recorder never announced"
                pub = rt.publisher(keys.sensor_gravity(run))
                assert pub.wait_for_subscribers(5.0)
                sim = Stamper(run_id=run, publisher="sim-fault")
                t0 = time.monotonic()
                for i in range(N_MESSAGES):
                    pause = t0 + i / RATE_HZ - time.monotonic()
                    if pause > 0:
                        time.sleep(pause)
                    if i == KILL_AFTER:
                        proc.send_signal(signal.SIGKILL)
                    msg = sim.make(GravitySample, t_ns=1_000_000 * i, anomaly_mgal=0.5 * i)
                    sent.append(encode(msg))
                    pub.put(msg)
                stream_s = time.monotonic() - t0
            assert proc.wait(10) == -signal.SIGKILL
        finally:
            reap(proc)

    # the truncated original: a clear summary, no traceback
    s = summarize(out)
    assert not s["complete"] and not s["has_summary"]
    capsys.readouterr()
    assert cli_main(["mcap", "info", str(out)]) == 0
    info = capsys.readouterr()
    assert "INCOMPLETE" in info.out and "Traceback" not in info.out + info.err

    fixed = tmp_path / "recovered.mcap"
    assert cli_main(["mcap", "recover", str(out), "--out", str(fixed)]) == 0
    r = summarize(fixed)
    assert r["complete"] and r["has_summary"] and r["indexed"]
    kept = [m.payload for m in iter_session(fixed)]
    assert kept == sent[: len(kept)], "the recovered file is not a prefix of what was published"
    assert [decode(p).seq for p in kept] == list(range(len(kept)))
    lost = KILL_AFTER - len(kept)
    # what the last flush interval held, plus the time a message takes to reach the writer
    bound = int(RATE_HZ * (FLUSH_INTERVAL_S + 0.5))
    with capsys.disabled():
        print(f"\nrecorder SIGKILL after {KILL_AFTER} of {N_MESSAGES} messages ({stream_s:.2f} s stream at "
              f"{RATE_HZ:.0f} Hz, flush every {FLUSH_INTERVAL_S} s): kept {len(kept)}, lost {lost} "
              f"(bound {bound}); file {out.stat().st_size} bytes -> recovered {fixed.stat().st_size} bytes")
    assert len(kept) > 0 and lost <= bound


# ------------------------------------------------------------------ router killed and restarted
def test_clients_reconnect_to_a_restarted_router_and_the_loss_is_counted(capsys):
    ep = f"tcp/127.0.0.1:{free_port()}"
    port = int(ep.rsplit(":", 1)[1])

    def start_router() -> subprocess.Popen:
        proc = spawn("services.router", "--listen", ep)
        assert wait_until(lambda: _listening(port), 15.0), "router did not listen"
        return proc

    router = start_router()
    tracker = SequenceTracker(start=0)
    arrivals: list[tuple[float, int]] = []
    lock = threading.Lock()

    def on_sample(sample) -> None:
        msg = decode(sample.payload.to_bytes())
        with lock:
            tracker.track(msg)
            arrivals.append((time.monotonic(), msg.seq))

    stop = threading.Event()
    stamper = Stamper(run_id="fault-router", publisher="pub-fault")
    published = [0]
    try:
        with zenoh.open(zenoh_config("client", connect=[ep])) as sub_s, zenoh.open(zenoh_config("client", connect=[ep])) as pub_s:
            sub = sub_s.declare_subscriber("gravnav/test/fault/router", on_sample)
            pub = pub_s.declare_publisher("gravnav/test/fault/router")

            def publish() -> None:
                while not stop.is_set():
                    pub.put(encode(stamper.make(GravitySample, t_ns=published[0], anomaly_mgal=0.0)))
                    published[0] += 1
                    time.sleep(0.005)

            th = threading.Thread(target=publish, daemon=True)
            th.start()
            try:
                assert wait_until(lambda: len(arrivals) > 50, 10.0), "no message before the fault"
                router.kill()
                router.wait(10)
                t_kill = time.monotonic()
                with lock:
                    before = len(arrivals)
                router = start_router()
                t_restart = time.monotonic()
                assert wait_until(lambda: any(t > t_restart for t, _ in list(arrivals)), 15.0), \
                    "messages never flowed again after the router restart"
                t_back = min(t for t, _ in list(arrivals) if t > t_restart)
                time.sleep(0.3)
            finally:
                stop.set()
                th.join(5)
            time.sleep(0.2)
            sub.undeclare()
            pub.undeclare()
    finally:
        reap(router)
    with lock:
        tracker.end_of_stream(GravitySample.KIND, "pub-fault", published[0] - 1)  # a lost tail counts too
        gaps, received = tracker.gaps, len(arrivals)
    with capsys.disabled():
        print(f"\nrouter SIGKILL + restart: down {t_restart - t_kill:.2f} s, messages flowing again "
              f"{t_back - t_kill:.2f} s after the kill ({t_back - t_restart:.2f} s after the restart); "
              f"published {published[0]}, received {received} ({before} before the fault), counted lost {gaps}")
    assert gaps > 0, "the outage lost nothing? the gap count hides the loss"
    assert received + gaps == published[0]  # every published message is received or counted missing
    assert t_back - t_restart < 10.0


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


# ------------------------------------------------------------------ services killed mid-run in one bench
PRESET = "strong"
SEED = 3
MATCHERS = ["ins", "tercom", "pf"]
REALTIME = 300.0  # 1.5 h of run clock in 18 s: room to kill and restart services mid-stream
KILL_PF_AT_FIXES = 30


def _liveliness_ids(session: zenoh.Session, service: str) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(f"gravnav/alive/{service}/**", timeout=1.0) if r.ok]


def _inject_faults(events: dict):
    """The bench hook: SIGKILL the map service and restart it, then the same for matcher ``pf``."""

    def hook(bench: Bench) -> None:
        run = bench.plan.run_id
        seen: list[tuple[float, str, int]] = []  # (arrival, publisher, k) of every pf fix
        with zenoh.open(zenoh_config("client", connect=[bench.endpoint])) as s:
            sub = s.declare_subscriber(keys.fix(run, "pf"), lambda smp: seen.append(
                (time.monotonic(), (m := decode(smp.payload.to_bytes())).publisher, m.k)))
            try:
                # the map service: the matchers hold their map; a restarted one announces itself again
                child = next(c for c in bench.children if c.name == "map")
                bench.children.remove(child)  # its -9 is the fault we inject, not a bench failure
                os.killpg(child.proc.pid, signal.SIGKILL)
                events["map_killed_rc"] = child.proc.wait(10)
                t0 = time.monotonic()
                again = bench.spawn("map-restarted", "map", child.argv)
                events["map_back"] = wait_until(
                    lambda: any(f"-{again.proc.pid}-" in i for i in _liveliness_ids(s, "map")), 30.0, step_s=0.1)
                events["map_restart_s"] = time.monotonic() - t0
                # matcher pf, mid-stream: it rejoins with the run's k (and fetches its map from the restarted service)
                assert wait_until(lambda: bench.progress.get("pf", 0) >= KILL_PF_AT_FIXES, 60.0), "pf made no progress"
                child = next(c for c in bench.children if c.name == "matcher-pf")
                bench.children.remove(child)
                first = seen[0][1]
                os.killpg(child.proc.pid, signal.SIGKILL)
                events["pf_killed_rc"] = child.proc.wait(10)
                t_kill = time.monotonic()
                events["last_k_before"] = max(k for _, p, k in seen if p == first)
                bench.spawn("matcher-pf-restarted", "matcher", child.argv)
                events["pf_back"] = wait_until(lambda: any(p != first for _, p, _ in seen), 40.0, step_s=0.05)
                t_back, _, k_back = next(x for x in seen if x[1] != first)
                events.update(rejoin_s=t_back - t_kill, first_k_after=k_back)
            finally:
                sub.undeclare()

    return hook


@pytest.fixture(scope="module")
def faulty_bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults")
    events: dict = {}
    plan = simulated_plan(PRESET, out=out, seed=SEED, matchers=MATCHERS, overrides=["trajectory.duration_h=1.5"],
                          timeout_s=300, realtime=REALTIME)
    plan.on_started = _inject_faults(events)
    t0 = time.monotonic()
    results = Bench(plan).run()
    events["bench_s"] = time.monotonic() - t0
    tracks = np.load(out / "tracks" / f"{PRESET}-seed{SEED}.npz")
    exp = load_experiment(PRESET, matchers=MATCHERS, overrides={"trajectory": {"duration_h": 1.5}})
    offline = run_task(exp.runs[0].scenario, SEED, exp.runs[0].cases)
    return events, results, tracks, offline


@pytest.mark.slow  # shares a whole paced bench run (~30-40 s) with the next test
def test_matchers_keep_their_map_when_the_map_service_dies(faulty_bench, capsys):
    events, results, tracks, offline = faulty_bench
    with capsys.disabled():
        print(f"\nmap SIGKILL right after start (exit {events.get('map_killed_rc')}): restarted map announced in "
              f"{events.get('map_restart_s', float('nan')):.2f} s; bench {events.get('bench_s', float('nan')):.1f} s")
    assert events["map_killed_rc"] == -signal.SIGKILL
    assert events["map_back"], "the restarted map service never announced itself"
    assert results["bench"]["exit_codes"].get("map-restarted") == 0, results["bench"]["exit_codes"]
    for label in ("ins", "tercom"):  # held their map through the outage: the offline fixes, all of them
        assert results["matchers"][label]["fixes"] == 91, label
        np.testing.assert_array_equal(tracks[label], offline["tracks"][label], err_msg=label)


@pytest.mark.slow
def test_a_killed_matcher_rejoins_and_the_outage_is_scored_as_missing(faulty_bench, capsys):
    events, results, tracks, offline = faulty_bench
    missing = np.flatnonzero(~np.isfinite(tracks["pf"]).all(axis=1))
    row = results["matchers"]["pf"]
    err = np.hypot(*(tracks["pf"] - tracks["truth"]).T)
    rest = err[int(missing.max()) + 1:] if missing.size else err
    with capsys.disabled():
        print(f"\nmatcher pf SIGKILL after fix k={events.get('last_k_before')} (exit {events.get('pf_killed_rc')}): "
              f"first fix of the restarted one k={events.get('first_k_after')}, "
              f"{events.get('rejoin_s', float('nan')):.2f} s after the kill; evaluator: outage "
              f"k={missing.min() if missing.size else None}..{missing.max() if missing.size else None} "
              f"({missing.size} missing of {len(tracks['pf'])}), pf fixes {row['fixes']}, rmse {row['rmse_m']:.1f} m "
              f"(offline, no outage: {offline['rows']['pf']['rmse_m']:.1f} m); after the rejoin {rest.size} fixes, "
              f"error first {rest[0]:.0f} m, last {rest[-1]:.0f} m, rms {np.sqrt(np.mean(rest ** 2)):.0f} m")
    assert events["pf_killed_rc"] == -signal.SIGKILL and events["pf_back"], events
    assert results["bench"]["exit_codes"].get("matcher-pf-restarted") == 0, results["bench"]["exit_codes"]
    # the outage is one window of missing fixes between the last fix before the kill and the rejoin
    assert missing.size > 0
    lo, hi = int(missing.min()), int(missing.max())
    assert np.array_equal(missing, np.arange(lo, hi + 1))
    assert lo == events["last_k_before"] + 1 and hi == events["first_k_after"] - 1
    np.testing.assert_array_equal(tracks["pf"][:lo], offline["tracks"]["pf"][:lo])  # before: the offline fixes
    assert hi + 1 < len(tracks["pf"]) and np.isfinite(tracks["pf"][hi + 1:]).all()  # after: publishing to the end
    assert row["fixes"] == len(tracks["pf"]) - missing.size
    # and the evaluator reports that window itself
    reported = results["bus"]["matchers"]["pf"]["outages"]
    assert [(o["k_first"], o["k_last"]) for o in reported] == [(lo, hi)], reported


def test_join_offset_puts_a_late_matcher_on_the_runs_sample_grid():
    stamper = Stamper(run_id="fault-join", publisher="sim-join")

    def ins(t_s: float) -> InsSolution:
        return stamper.make(InsSolution, t_ns=int(round(t_s * 1e9)), position=[0.0, 0.0], velocity=[1.0, 0.0],
                            covariance=[[1.0, 0.0], [0.0, 1.0]])

    assert join_offset(ins(12.5), 60.0) == 0  # the run's first INS message (seq 0): k counts from here
    assert join_offset(ins(1799.0), 60.0) is None  # joined mid-run, off the grid: wait
    assert join_offset(ins(1800.0), 60.0) == 30  # on the grid: the run's k
