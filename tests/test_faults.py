"""Faults on the loopback bus: killed services, what survives and what is counted.

* the recorder killed with SIGKILL mid-stream: the file written so far is
  readable (``gravnav mcap info`` says INCOMPLETE, ``gravnav mcap recover``
  rewrites it) and loses at most what one flush interval held; the clean stop on
  SIGTERM (an indexed file with its summary) is
  ``tests/test_recorder_replayer.py::test_recorder_stops_cleanly_on_sigterm``;
* the router killed and restarted on the same port: zenoh clients reconnect on
  their own, messages flow again within seconds, the loss is counted by
  sequence gaps;
* in one paced bench run (``strong`` cut to 1.5 h, matchers ins, tercom, pf,
  sitan): the map service killed right after the stream starts (the matchers
  hold the map in memory: ins and tercom give the offline fixes, all of them; the
  map service restarted with the same command line announces itself again), then
  two matchers killed mid-stream and restarted with their command line, fetching
  their map from the restarted service: pf goes on from the checkpoint it wrote
  (``gravnav.checkpoint``; the samples lost since are bridged by its feed), and
  sitan, its checkpoint removed, re-initializes around the INS solution of the
  first sample it gets (``services.runtime.sample_feed``). Both publish
  with the run's ``k``; the evaluator scores each outage as one window of missing
  fixes, and the fixes before it are the offline ones.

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
from gravnav.matchers.registry import make_matcher
from gravnav.scenario.world import build_world, matcher_rng
from messages import keys
from messages.codec import decode, encode
from messages.examples import EXAMPLES
from messages.sequence import SequenceTracker, Stamper
from messages.types import GravitySample, RunInfo, Sample
from services.cli import main as cli_main
from services.runtime.liveliness import wait_for_liveliness
from services.runtime.service import ServiceRuntime
from services.runtime.stream_source import payload_fields
from services.runtime.zenoh_config import zenoh_config
from services.bench_plan import simulated_plan
from services.launcher import Bench
from services.runtime.matching import new_run_state
from services.runtime.sample_feed import first_sample, library_sample
from services.runtime.world_source import world_messages
from services.files.mcap_reader import iter_session, summarize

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


def test_a_source_whose_link_drops_pauses_and_still_ends_the_stream(capsys):
    """The router dies under a paced source: every subscriber disappears at once, so the source pauses instead of
    publishing the rest of the run (and its end_of_stream) into the void, and resumes once it is reconnected."""
    from services.runtime.stream_source import publish_messages

    ep = f"tcp/127.0.0.1:{free_port()}"
    port = int(ep.rsplit(":", 1)[1])
    run = "fault-source"
    n_epochs = 600
    router = spawn("services.router", "--listen", ep)
    assert wait_until(lambda: _listening(port), 15.0), "router did not listen"
    tracker = SequenceTracker(start=0)
    got = {"ins": 0, "eos": None}
    lock = threading.Lock()

    def on_sample(sample) -> None:
        msg = decode(sample.payload.to_bytes())
        with lock:
            if msg.KIND == "control":
                got["eos"] = msg
            else:
                tracker.track(msg)
                got["ins"] += msg.KIND == "ins"

    stamper = Stamper(run_id=run, publisher="fault-source-info")
    info = stamper.make(RunInfo, **{**payload_fields(EXAMPLES["run_info"]), "scenario": "fault", "seed": 0,
                                    "config_json": "{}", "matchers": ()})
    messages = [(kind, {"t_ns": i * 1_000_000_000, **fields}) for i in range(n_epochs) for kind, fields in (
        ("ins", {"position": [0.0, 0.0], "velocity": [1.0, 0.0], "covariance": [[1.0, 0.0], [0.0, 1.0]]}),
        ("gravity", {"anomaly_mgal": 0.0}))]
    result: dict = {}
    try:
        with zenoh.open(zenoh_config("client", connect=[ep])) as sub_s, \
                ServiceRuntime("simulator", config=zenoh_config("client", connect=[ep]), run_id=run) as rt:
            sub_s.declare_subscriber(keys.sensor_all(run), on_sample)
            sub_s.declare_subscriber(keys.control(run), on_sample)
            th = threading.Thread(target=lambda: result.update(publish_messages(rt, run, info, messages, realtime=150.0)),
                                  daemon=True)
            th.start()
            assert wait_until(lambda: got["ins"] > 100, 15.0), "no message before the fault"
            router.kill()
            router.wait(10)
            t_kill = time.monotonic()
            time.sleep(1.0)
            router = spawn("services.router", "--listen", ep)
            th.join(90)
            assert not th.is_alive(), "the source never finished"
            assert wait_until(lambda: got["eos"] is not None, 10.0), "end_of_stream never arrived"
            t_end = time.monotonic()
    finally:
        reap(router)
    with lock:
        tracker.end_of_stream("ins", rt.instance, int(got["eos"].detail["ins"]))
        tracker.end_of_stream("gravity", rt.instance, int(got["eos"].detail["gravity"]))
        lost, ins_lost = tracker.gaps, tracker.stats("ins", rt.instance).gaps
    with capsys.disabled():
        print(f"\nsource under a router SIGKILL + restart (down 1.0 s): paused {result.get('pauses')} time(s), "
              f"end_of_stream {t_end - t_kill:.1f} s after the kill; {got['ins']} of {n_epochs} ins received, "
              f"{lost} messages counted lost of {2 * n_epochs}")
    assert result["epochs"] == n_epochs and result.get("pauses", 0) >= 1
    assert got["eos"].detail["epochs"] == n_epochs
    assert got["ins"] + ins_lost == n_epochs  # every epoch received or counted lost
    assert 0 < ins_lost < n_epochs // 3  # what was in flight at the kill, not the rest of the run


# ------------------------------------------------------------------ services killed mid-run in one bench
PRESET = "strong"
SEED = 3
MATCHERS = ["ins", "tercom", "pf", "sitan"]
REALTIME = 300.0  # 1.5 h of run clock in 18 s: room to kill and restart services mid-stream
#: Matcher killed -> (fixes it has published when it is killed, restarted with its checkpoint).
KILLS = {"pf": (30, True), "sitan": (42, False)}


def _liveliness_ids(session: zenoh.Session, service: str) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(f"gravnav/alive/{service}/**", timeout=1.0) if r.ok]


def _kill_and_restart_matcher(bench: Bench, label: str, at_fixes: int, keep_checkpoint: bool, seen: list,
                              events: dict) -> None:
    """SIGKILL matcher ``label`` once it has published ``at_fixes`` fixes and start it again with the same argv."""
    assert wait_until(lambda: bench.progress.get(label, 0) >= at_fixes, 60.0), f"{label} made no progress"
    child = next(c for c in bench.children if c.name == f"matcher-{label}")
    bench.children.remove(child)  # its -9 is the fault we inject, not a bench failure
    mine = [x for x in seen if x[1] == label]
    first = mine[0][2]
    os.killpg(child.proc.pid, signal.SIGKILL)
    ev = events[label] = {"killed_rc": child.proc.wait(10)}
    t_kill = time.monotonic()
    ev["last_k_before"] = max(k for _, lab, p, k in seen if lab == label and p == first)
    ckpt = bench.plan.out / "checkpoints" / f"{bench.plan.run_id}-{label}.ckpt"
    ev["checkpoint_existed"] = ckpt.exists()
    if not keep_checkpoint:
        ckpt.unlink(missing_ok=True)
    bench.spawn(f"matcher-{label}-restarted", "matcher", child.argv)
    ev["back"] = wait_until(lambda: any(lab == label and p != first for _, lab, p, _ in seen), 40.0, step_s=0.05)
    t_back, _, _, k_back = next(x for x in seen if x[1] == label and x[2] != first)
    ev.update(rejoin_s=t_back - t_kill, first_k_after=k_back)


def _inject_faults(events: dict):
    """The bench hook: SIGKILL the map service and restart it, then the same for matchers ``pf`` and ``sitan``."""

    def hook(bench: Bench) -> None:
        run = bench.plan.run_id
        seen: list[tuple[float, str, str, int]] = []  # (arrival, label, publisher, k) of every fix
        bench.plan.fork_services = False  # the restarts below are fresh interpreters, as the supervisor's are

        def on_fix(smp) -> None:
            m = decode(smp.payload.to_bytes())
            seen.append((time.monotonic(), m.matcher, m.publisher, m.k))

        with zenoh.open(zenoh_config("client", connect=[bench.endpoint])) as s:
            sub = s.declare_subscriber(keys.fix_all(run), on_fix)
            try:
                # the map service: the matchers hold their map; a restarted one announces itself again
                child = next(c for c in bench.children if c.name == "map")
                bench.children.remove(child)
                os.killpg(child.proc.pid, signal.SIGKILL)
                events["map_killed_rc"] = child.proc.wait(10)
                t0 = time.monotonic()
                again = bench.spawn("map-restarted", "map", child.argv)
                events["map_back"] = wait_until(
                    lambda: any(f"-{again.proc.pid}-" in i for i in _liveliness_ids(s, "map")), 30.0, step_s=0.1)
                events["map_restart_s"] = time.monotonic() - t0
                # the matchers, mid-stream (fetching their map from the restarted service): pf goes on from its
                # checkpoint, sitan (checkpoint removed) re-initializes around the INS with the run's k
                for label, (at_fixes, keep) in KILLS.items():
                    _kill_and_restart_matcher(bench, label, at_fixes, keep, seen, events)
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
    events["out"] = out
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


def _outage_checks(label: str, events: dict, results: dict, tracks, offline) -> tuple[int, int]:
    """The outage of a killed matcher is one window of missing fixes, reported by the evaluator; returns it."""
    ev = events[label]
    assert ev["killed_rc"] == -signal.SIGKILL and ev["back"], ev
    assert results["bench"]["exit_codes"].get(f"matcher-{label}-restarted") == 0, results["bench"]["exit_codes"]
    missing = np.flatnonzero(~np.isfinite(tracks[label]).all(axis=1))
    assert missing.size > 0
    lo, hi = int(missing.min()), int(missing.max())
    assert np.array_equal(missing, np.arange(lo, hi + 1))
    assert lo == ev["last_k_before"] + 1 and hi == ev["first_k_after"] - 1
    np.testing.assert_array_equal(tracks[label][:lo], offline["tracks"][label][:lo])  # before: the offline fixes
    assert hi + 1 < len(tracks[label]) and np.isfinite(tracks[label][hi + 1:]).all()  # after: publishing to the end
    assert results["matchers"][label]["fixes"] == len(tracks[label]) - missing.size
    reported = results["bus"]["matchers"][label]["outages"]
    assert [(o["k_first"], o["k_last"]) for o in reported] == [(lo, hi)], reported
    # the evaluator saw the process go and come back by its liveliness token
    absent = results["bus"]["matchers"][label]["presence_lost"]
    assert len(absent) == 1 and absent[0]["down_s"] is not None and 0.0 < absent[0]["down_s"] < ev["rejoin_s"] + 1.0, absent
    return lo, hi


def _log_field(line: str, name: str) -> str:
    """The value of ``name=value`` in a key=value log line."""
    return next(part.split("=", 1)[1] for part in line.split() if part.startswith(name + "="))


def _killed(label: str, faulty_bench) -> tuple:
    """``(results, tracks, ev, row, (lo, hi), errors after the rejoin, restarted log text)`` of a killed matcher."""
    events, results, tracks, offline = faulty_bench
    lo, hi = _outage_checks(label, events, results, tracks, offline)
    rest = np.hypot(*(tracks[label][hi + 1:] - tracks["truth"][hi + 1:]).T)
    log = (events["out"] / "logs" / f"matcher-{label}-restarted.log").read_text()
    return results, tracks, events[label], results["matchers"][label], (lo, hi), rest, log


@pytest.mark.slow
def test_a_killed_matcher_goes_on_from_its_checkpoint(faulty_bench, capsys):
    results, tracks, ev, row, (lo, hi), rest, log = _killed("pf", faulty_bench)
    events, offline = faulty_bench[0], faulty_bench[3]
    restored = [line for line in log.splitlines() if "event=restored" in line]
    with capsys.disabled():
        print(f"\nmatcher pf SIGKILL after fix k={ev['last_k_before']} (exit {ev['killed_rc']}), restarted from its "
              f"checkpoint ({restored[0].split('event=restored ')[1] if restored else 'none'}): first fix k="
              f"{ev['first_k_after']}, {ev['rejoin_s']:.2f} s after the kill (token away "
              f"{results['bus']['matchers']['pf']['presence_lost'][0]['down_s']:.2f} s); outage k={lo}..{hi} ({hi - lo + 1} "
              f"missing of 91); rmse {row['rmse_m']:.1f} m (offline, no outage: {offline['rows']['pf']['rmse_m']:.1f} m, "
              f"ins {results['matchers']['ins']['rmse_m']:.1f} m); after the rejoin {rest.size} fixes, rms "
              f"{np.sqrt(np.mean(rest ** 2)):.0f} m")
    assert ev["checkpoint_existed"] and restored, "the restarted pf did not go on from its checkpoint"
    assert "event=joined_mid_run" not in log
    # It went on from the checkpoint's state, exactly: offline, a pf fed the samples the checkpoint had seen, then
    # (the gap, bridged) the samples from the one that ended the gap on, gives the restarted process's fixes bit for bit.
    samples_at_checkpoint = int(_log_field(restored[0], "samples"))
    gap = [line for line in log.splitlines() if "event=stream_gap" in line]
    assert len(gap) == 1, gap
    k_resume = int(_log_field(gap[0], "k"))
    exp = load_experiment(PRESET, matchers=MATCHERS, overrides={"trajectory": {"duration_h": 1.5}})
    world = build_world(exp.runs[0].scenario, SEED)
    case = next(c for c in exp.runs[0].cases if c.label == "pf")
    state = new_run_state(world.config, world.maps, SEED, "pf", case.name, case.options)
    stamper = Stamper(run_id="r", publisher="simulator-1")
    fixes = {}
    for kind, payload in world_messages(world):
        if kind != "sample" or samples_at_checkpoint <= payload["k"] < k_resume:
            continue  # handled by the killed process after its checkpoint, or lost while it was down
        sample = state.feed.push(stamper.make(Sample, **payload))
        fixes[payload["k"]] = (state.matcher.reset(sample) if sample.k == 0 else state.matcher.step(sample)).position
    assert min(k for k in fixes if k > ev["last_k_before"]) == hi + 1
    np.testing.assert_array_equal(tracks["pf"][hi + 1:], np.array([fixes[k] for k in range(hi + 1, len(tracks["pf"]))]))
    assert not (events["out"] / "checkpoints" / f"{results['run_id']}-pf.ckpt").exists()  # removed when done


@pytest.mark.slow
def test_a_killed_matcher_without_checkpoint_rejoins_around_the_ins(faulty_bench, capsys):
    results, tracks, ev, row, (lo, hi), rest, log = _killed("sitan", faulty_bench)
    offline = faulty_bench[3]
    with capsys.disabled():
        print(f"\nmatcher sitan SIGKILL after fix k={ev['last_k_before']} (exit {ev['killed_rc']}), restarted without "
              f"a checkpoint: first fix k={ev['first_k_after']}, {ev['rejoin_s']:.2f} s after the kill; outage "
              f"k={lo}..{hi} ({hi - lo + 1} missing of 91); rmse {row['rmse_m']:.1f} m (offline "
              f"{offline['rows']['sitan']['rmse_m']:.1f} m); after the rejoin {rest.size} fixes, error first "
              f"{rest[0]:.0f} m, rms {np.sqrt(np.mean(rest ** 2)):.0f} m")
    assert "event=joined_mid_run" in log and "event=restored" not in log
    # re-initialized around the INS solution of the first sample it got: exactly the fix of a fresh sitan reset on
    # that sample (as a first sample: no displacement, no increment), offline
    exp = load_experiment(PRESET, matchers=MATCHERS, overrides={"trajectory": {"duration_h": 1.5}})
    world = build_world(exp.runs[0].scenario, SEED)
    k = hi + 1
    payload = next(p for kind, p in world_messages(world) if kind == "sample" and p["k"] == k)
    msg = Stamper(run_id="r", publisher="simulator-1").make(Sample, **payload)
    case = next(c for c in exp.runs[0].cases if c.label == "sitan")
    fresh = make_matcher(case.name, world.maps, matcher_rng(SEED, "sitan"), case.options,
                         belief=world.config.navigator_belief())
    sample = first_sample(library_sample(msg, 0), world.config.sampling.match_interval_s)
    np.testing.assert_array_equal(tracks["sitan"][k], fresh.reset(sample).position)


