"""The evaluator service: live metrics per matcher and the run's results file.

It fetches the run description, rebuilds the run's world for the accuracy bound
(the PCRLB needs the true track's gradients and the INS model; the world is
deterministic in config and seed), and then listens to ``truth``, every
``fix/<matcher>``, the services' ``status`` and ``control``. Each fix is scored at
once against the truth of the same ``t_ns`` and a ``metrics`` message goes out
(the live table). When every expected matcher has said ``done`` and delivered
its fixes (or ``--finish-timeout`` passes after ``end_of_stream``), it writes into
``--out``:

* ``results.json``: the schema of ``gravnav experiment`` (one seed) plus a ``bus``
  section: message counts and sequence gaps per stream, malformed drops, per
  matcher ``message_gaps`` and the end-to-end latency from the gravity sample to
  the fix (median, p99 [ms]);
* ``tracks/<scenario>-seed<k>.npz``, ``report.md``, ``report.html`` and the plots,

and publishes a ``done`` status naming the results file.

It also follows each matcher's liveliness token (:class:`MatcherPresence`): a
matcher whose session goes (killed, or dropped by the router after a link cut) is
logged as ``event=matcher_lost`` and, when it is back, ``event=matcher_back`` with
how long it was away; ``bus.matchers.<label>.presence_lost`` lists those windows.

Command line::

    python -m services.evaluator --run RUN --out runs/bench --mode client --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from messages import keys
from messages.types import Control, Fix, Metrics, RunInfo, ServiceStatus, Truth
from services.common import ServiceRuntime, add_zenoh_args, log_event, setup_logging, zenoh_config_from_args


class MatcherPresence:
    """Whether each expected matcher is on the bus, from its zenoh liveliness token.

    A matcher's token (``gravnav/alive/matcher/<label>-<pid>-<hex>``) goes when its
    session does: the process died, or the router dropped it (a link cut longer than
    the lease or than a blocked publisher's wait). It comes back when a restarted
    process announces itself or the session reconnects. Each absence is a window
    ``{"lost_at_s", "down_s"}`` [s, wall clock since the evaluator started; ``down_s``
    None while still absent]. Absences after the matcher's ``done`` status are the
    end of the run, not losses (call :meth:`finished`).
    """

    def __init__(self, labels, *, clock=time.monotonic):
        self.clock = clock
        self.t0 = clock()
        self.lock = threading.Lock()
        self.instances: dict[str, set[str]] = {label: set() for label in labels}
        self.windows: dict[str, list[dict]] = {label: [] for label in labels}
        self.done: set[str] = set()

    def finished(self, label: str) -> None:
        with self.lock:
            self.done.add(label)

    def on_token(self, key: str, present: bool) -> tuple[str, dict] | None:
        """Record a token put (``present``) or delete; return ``(label, window)`` when an absence opens or closes."""
        try:
            service, instance = keys.parse_alive(key)
        except ValueError:
            return None
        label = instance.rsplit("-", 2)[0]
        with self.lock:
            if service != "matcher" or label not in self.instances or label in self.done:
                return None
            now = round(self.clock() - self.t0, 3)
            alive = self.instances[label]
            windows = self.windows[label]
            if present:
                was_absent = not alive and windows and windows[-1]["down_s"] is None
                alive.add(instance)
                if was_absent:
                    windows[-1]["down_s"] = round(now - windows[-1]["lost_at_s"], 3)
                    return label, windows[-1]
            elif instance in alive:
                alive.discard(instance)
                if not alive:
                    windows.append({"lost_at_s": now, "down_s": None})
                    return label, windows[-1]
        return None


class FixBook:
    """Thread-safe store of the truth stream and every matcher's fixes of one run.

    Only the truth at the run's matching-sample times (``sample_t_ns``) is kept, so the
    store grows with the fixes, not with the 1 Hz stream.
    """

    def __init__(self, sample_t_ns: set[int] | None = None):
        self.sample_t_ns = sample_t_ns
        self.lock = threading.Lock()
        self.truth: dict[int, np.ndarray] = {}
        self.fixes: dict[str, list[Fix]] = {}
        self.received_ns: dict[str, list[int]] = {}
        self.pending: dict[str, list[Fix]] = {}
        self.sq_err: dict[str, float] = {}
        self.n_scored: dict[str, int] = {}
        self.done: dict[str, ServiceStatus] = {}
        self.eos: Control | None = None
        self.statuses: dict[str, ServiceStatus] = {}

    def add_truth(self, msg: Truth) -> list[Fix]:
        """Store a truth sample; return the pending fixes it lets us score."""
        with self.lock:
            if self.sample_t_ns is not None and msg.t_ns not in self.sample_t_ns:
                return []
            self.truth[msg.t_ns] = msg.position
            ready = []
            for label, fixes in self.pending.items():
                keep = []
                for f in fixes:
                    (ready if f.t_ns in self.truth else keep).append(f)
                self.pending[label] = keep
            return ready

    def add_fix(self, msg: Fix) -> bool:
        """Store a fix; True when its truth is already known (score it now)."""
        with self.lock:
            self.fixes.setdefault(msg.matcher, []).append(msg)
            self.received_ns.setdefault(msg.matcher, []).append(time.time_ns())
            if msg.t_ns in self.truth:
                return True
            self.pending.setdefault(msg.matcher, []).append(msg)
            return False

    def score(self, msg: Fix) -> tuple[float, float, int]:
        """Error [m] of a fix and the matcher's running RMSE [m] over its scored fixes."""
        with self.lock:
            err = float(np.hypot(*(msg.position - self.truth[msg.t_ns])))
            n = self.n_scored[msg.matcher] = self.n_scored.get(msg.matcher, 0) + 1
            self.sq_err[msg.matcher] = self.sq_err.get(msg.matcher, 0.0) + err * err
            return err, float(np.sqrt(self.sq_err[msg.matcher] / n)), n


def latency_ms(fixes: list[Fix]) -> dict:
    """Latency of the fixes [ms], median / p99 / max, from the wall-clock stamps the matcher kept.

    ``latency_ms_*``: end to end, publication of the newest gravity sample in the
    fix to publication of the fix (transport, queueing and the matcher's step);
    ``processing_ms_*``: from the matcher receiving that sample to the fix. At full
    speed the stream is throttled by back-pressure, so the end-to-end figure is
    dominated by messages waiting in the transport buffers; paced at real time x
    N it is the latency a vehicle would see.
    """
    out = {}
    for name, key in (("latency_ms", "bus.gravity_stamp_ns"), ("processing_ms", "bus.gravity_received_ns")):
        lat = [(f.stamp_ns - int(f.diagnostics[key])) / 1e6 for f in fixes if key in f.diagnostics]
        if lat:
            a = np.array(lat)
            out.update({f"{name}_median": float(np.median(a)), f"{name}_p99": float(np.percentile(a, 99)),
                        f"{name}_max": float(a.max())})
    return out


def matcher_run(label: str, fixes: list[Fix], t_samples: np.ndarray, bias_mode: str | None = None):
    """The library's ``MatcherRun`` of a matcher's bus fixes, one entry per matching sample.

    A sample whose fix never arrived gets a NaN position and no covariance (scored
    as missing); a fix with ``k`` beyond the run's samples is ignored.
    """
    from gravnav.experiment.runner import MatcherRun
    from gravnav.matchers.base import Fix as LibFix

    by_k = {f.k: f for f in fixes}
    lib, step_ms = [], []
    for k, t in enumerate(t_samples):
        f = by_k.get(k)
        if f is None:
            lib.append(LibFix(k=k, t=float(t), position=np.full(2, np.nan), covariance=None, matched=False,
                              diagnostics={"missing": True}))
            step_ms.append(np.nan)
            continue
        lib.append(LibFix(k=f.k, t=f.t_ns / 1e9, position=np.array(f.position),
                          covariance=None if f.covariance is None else np.array(f.covariance),
                          matched=f.matched, diagnostics=dict(f.diagnostics)))
        step_ms.append(f.compute_ms)
    return MatcherRun(label, lib, np.array(step_ms, dtype=float), bias_mode)


def _bias_mode(name: str, options: dict) -> str | None:
    """The bias handling of a registered matcher's config (None for a foreign one)."""
    from gravnav.matchers.registry import available, make_config

    if name not in available():
        return None
    return getattr(make_config(name, options), "bias", None)


def outages(fixes: list[Fix], t_samples) -> list[dict]:
    """Runs of matching samples without a fix: ``{k_first, k_last, t_first_s, t_last_s, samples}`` each."""
    have = {f.k for f in fixes}
    out: list[dict] = []
    for k in range(len(t_samples)):
        if k in have:
            continue
        if out and out[-1]["k_last"] == k - 1:
            out[-1].update(k_last=k, t_last_s=float(t_samples[k]), samples=out[-1]["samples"] + 1)
        else:
            out.append({"k_first": k, "k_last": k, "t_first_s": float(t_samples[k]), "t_last_s": float(t_samples[k]),
                        "samples": 1})
    return out


def bus_section(rt: ServiceRuntime, book: FixBook, labels: list[str], wall_s: float, t_samples=(),
                presence: MatcherPresence | None = None) -> dict:
    """Message counts, gaps and latency of the run as this evaluator saw them."""
    streams = []
    for (kind, publisher), st in sorted(rt.tracker.streams().items()):
        streams.append({"kind": kind, "publisher": publisher, "received": st.received, "gaps": st.gaps,
                        "late": st.late, "duplicates": st.duplicates, "last_seq": st.next_expected - 1})
    per_matcher = {}
    for label in labels:
        fixes = book.fixes.get(label, [])
        pubs = {f.publisher for f in fixes}
        gaps = sum(rt.tracker.stats("fix", p).gaps for p in pubs)
        status = book.done.get(label)
        per_matcher[label] = {"fixes_received": len(fixes), "message_gaps": int(gaps),
                              "fixes_published": int(status.detail.get("fixes", -1)) if status else None,
                              "matcher_status": status.state if status else "missing",
                              "sensor_gaps_seen_by_matcher": int(status.gaps) if status else None,
                              "dropped_malformed_by_matcher": int(status.dropped_malformed) if status else None,
                              "outages": outages(fixes, t_samples),
                              # absences of its liveliness token (process gone, session dropped) [s, wall clock]
                              "presence_lost": list(presence.windows.get(label, [])) if presence is not None else [],
                              # what the matcher itself saw: epochs lost, samples bridged, stale input by its own timeout
                              **{key: status.detail[key] for key in ("epochs_missing", "samples_skipped",
                                                                      "input_stale_events", "input_stale_s")
                                 if status is not None and key in status.detail},
                              **latency_ms(fixes)}
    eos = book.eos.detail if book.eos is not None else {}
    return {"wall_s": round(wall_s, 3), "end_of_stream": dict(eos), "streams": streams, "matchers": per_matcher,
            "evaluator": rt.counters}


def write_run(out: Path, info: RunInfo, world, samples, book: FixBook, labels: list[str], bus: dict) -> dict:
    """Score every matcher, write results.json, tracks, report and plot into ``out``; return the results."""
    from gravnav.experiment.plan import Experiment, ExperimentRun
    from gravnav.experiment.report import write_run_report
    from gravnav.experiment.results import build_results, write_results
    from gravnav.experiment.runner import Case, assemble_task

    config = world.config
    cases, runs, truths = [], [], []
    for label in labels:
        fixes = book.fixes.get(label, [])
        if not fixes:
            continue
        t_samples = np.array([s.t for s in samples])
        status = book.done.get(label)
        name = str(status.detail.get("name", label)) if status else label
        options = dict(config.experiment.matcher_options.get(label, {}))
        run = matcher_run(label, fixes, t_samples, _bias_mode(name, options))
        runs.append(run)
        nan = np.full(2, np.nan)  # a fix whose truth sample was lost is scored as missing
        truths.append(np.array([book.truth.get(int(round(f.t * 1e9)), nan) for f in run.fixes]))
        cases.append(Case(label, name, dict(config.experiment.matcher_options.get(label, {}))))
    task = assemble_task(world, samples, runs, truths)
    exp = Experiment(name=info.scenario, description=config.description,
                     reference="scenarios" if config.name in ("strong", "flat", "striped") else "simulation",
                     runs=(ExperimentRun(config, tuple(cases)),))
    results = build_results(exp, [task], seeds=[info.seed], run_id=info.run_id)
    results["source"] = "bench"
    results["bus"] = bus
    for label, row in results["matchers"].items():
        row["message_gaps"] = bus["matchers"][label]["message_gaps"]
        row["fixes"] = bus["matchers"][label]["fixes_received"]
        for seed_row in row.get("per_seed", []):
            seed_row["fixes"] = row["fixes"]
    write_results(out, results, [task])
    try:
        write_run_report(out, results)  # figures (with matplotlib), report.md, report.html
    except Exception as exc:  # a report that cannot be drawn never costs the run its results.json
        log_event(logging.getLogger("gravnav.services.evaluator"), "report_failed", logging.ERROR, error=repr(exc)[:300])
    return results


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gravnav serve evaluator", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="example:\n  gravnav serve evaluator --run demo --out runs/demo --mode client --connect tcp/127.0.0.1:7447")
    p.add_argument("--run", required=True, help="run id")
    p.add_argument("--out", required=True, help="run folder for results.json, report.md, tracks")
    p.add_argument("--matchers", default=None,
                   help="comma-separated labels to wait for (default: those of the run description)")
    p.add_argument("--finish-timeout", type=float, default=30.0,
                   help="after end_of_stream, write the results at the latest this long after the last fix [s]")
    p.add_argument("--timeout", type=float, default=60.0, help="wait this long for the run description [s]")
    p.add_argument("--id", dest="instance", default=None)
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    from gravnav.scenario.world import build_world
    from services.run_context import fetch_run_info, scenario_from_run_info

    args = build_parser().parse_args(argv)
    setup_logging(args.log_level.upper())
    log = logging.getLogger("gravnav.services.evaluator")
    out = Path(args.out)
    with ServiceRuntime("evaluator", config=zenoh_config_from_args(args), instance=args.instance, run_id=args.run,
                        logger=log, announce=False) as rt:
        info = fetch_run_info(rt.session, args.run, timeout_s=args.timeout)
        labels = [m for m in args.matchers.split(",") if m] if args.matchers else list(info.matchers)
        world = build_world(scenario_from_run_info(info), info.seed)
        samples = world.matching_samples()
        book = FixBook({int(round(s.t * 1e9)) for s in samples})
        metrics_pub = rt.publisher(keys.metrics(args.run))
        status_pub = rt.publisher(keys.status(args.run, "evaluator"))
        activity = {"t": time.monotonic(), "first_ns": None}

        # Scored fixes wait here for the main thread, which publishes their metrics. A zenoh callback never
        # publishes itself: a BLOCK put from a callback can wait on the very link whose reading it holds up.
        to_publish: queue.SimpleQueue = queue.SimpleQueue()

        def publish_metrics(fix: Fix) -> None:
            err, rmse, n = book.score(fix)
            metrics_pub.put(rt.stamper.make(Metrics, matcher=fix.matcher, k=fix.k, error_m=err, rmse_m=rmse, n=n))

        def publish_pending() -> None:
            while True:
                try:
                    fix = to_publish.get_nowait()
                except queue.Empty:
                    return
                publish_metrics(fix)

        def on_truth(msg: Truth) -> None:
            for f in book.add_truth(msg):
                to_publish.put(f)

        def on_fix(msg: Fix) -> None:
            activity["t"] = time.monotonic()
            if book.add_fix(msg):
                to_publish.put(msg)

        def on_status(msg: ServiceStatus) -> None:
            label = str(msg.detail.get("label", ""))
            if msg.service == "matcher" and msg.state in ("done", "error") and label:
                with book.lock:
                    book.done[label] = msg
                presence.finished(label)

        presence = MatcherPresence(labels)

        def on_token(sample) -> None:
            change = presence.on_token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            if change is not None:
                label, window = change
                if window["down_s"] is None:
                    log_event(log, "matcher_lost", logging.WARNING, matcher=label, at_s=window["lost_at_s"])
                else:
                    log_event(log, "matcher_back", matcher=label, down_s=window["down_s"])

        def on_control(msg: Control) -> None:
            if msg.command == "end_of_stream":
                book.eos = msg
            elif msg.command in ("shutdown", "stop"):
                rt.request_stop()

        rt.subscribe(keys.truth(args.run), on_truth, expected=Truth)
        rt.subscribe(keys.fix_all(args.run), on_fix, expected=Fix)
        rt.subscribe(keys.status(args.run, "matcher"), on_status, expected=ServiceStatus)
        rt.subscribe(keys.control(args.run), on_control, expected=Control)
        token_sub = rt.session.liveliness().declare_subscriber(keys.alive_all(), on_token, history=True)
        rt.announce()
        t_start = time.monotonic()
        log_event(log, "ready", run=args.run, matchers=",".join(labels), samples=len(samples))

        def complete() -> bool:
            with book.lock:
                for label in labels:
                    st = book.done.get(label)
                    if st is None or len(book.fixes.get(label, [])) < int(st.detail.get("fixes", 0)):
                        return False
                return book.eos is not None

        while not rt.stop_requested.is_set():
            publish_pending()
            if complete():
                break
            if book.eos is not None and time.monotonic() - activity["t"] > args.finish_timeout:
                log_event(log, "finish_timeout", logging.WARNING, waited_s=args.finish_timeout,
                          missing=",".join(l for l in labels if l not in book.done))
                break
            rt.stop_requested.wait(0.05)
        if rt.stop_requested.is_set() and not complete():
            log_event(log, "stopped_before_complete", logging.WARNING)
            return 0
        publish_pending()
        bus = bus_section(rt, book, labels, time.monotonic() - t_start, [s.t for s in samples], presence)
        token_sub.undeclare()
        results = write_run(out, info, world, samples, book, labels, bus)
        status_pub.put(rt.status_message("done", {"results": str(out / "results.json"),
                                                  "matchers": len(results["matchers"])}))
        log_event(log, "results_written", path=str(out / "results.json"))
        rt.wait_stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
