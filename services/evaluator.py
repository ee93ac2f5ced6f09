"""The evaluator service: live metrics per matcher and the run's results file.

It fetches the run description, rebuilds the run's world for the accuracy bound
(the PCRLB needs the true track's gradients and the INS model; the world is
deterministic in config and seed) without its sensors, and then listens to
``truth``, the source's matching ``sample`` messages (scored and bounded as they
were published: ``services.runtime.sample_feed.library_sample`` gives them back
bit for bit; should any be missing, it forms them itself from the whole world),
every ``fix/<matcher>``, the services' ``status`` and ``control``. Each fix is scored at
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

Restarted during its run (the bench restarts an evaluator that died), it
rebuilds what it had from the run's recording (``--session``, the recorder's
file and its segments, read while the recorder writes it): once subscribed, it
waits for the recorder's next flush and takes every truth, fix, matcher status
and ``end_of_stream`` recorded (``services.files.segments.scan_recorded``); what
arrives live as well counts once (fixes by matcher and ``k``, truth by time), so
its results.json is that of a run without the fault (``bus.evaluator_rebuilt``
says how much came from the recording).

It also follows each matcher's liveliness token (``services.runtime.presence.Presence``): a
matcher whose session goes (killed, or dropped by the router after a link cut) is
logged as ``event=matcher_lost`` and, when it is back, ``event=matcher_back`` with
how long it was away; ``bus.matchers.<label>.presence_lost`` lists those windows.

Command line::

    python -m services.evaluator --run RUN --out runs/bench --mode client --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import logging
import queue
import threading
import time
from pathlib import Path

import numpy as np

from messages import keys
from messages.codec import DecodeError, decode
from messages.types import Control, Fix, Metrics, Sample, ServiceStatus, Truth, TruthBatch
from services.runtime.figure_process import FigureProcess
from services.runtime.flow_control import PROGRESS_EVERY_EPOCHS, ProgressReporter
from services.runtime.logs import log_event, setup_logging
from services.runtime.presence import Presence, follow
from services.runtime.sample_feed import library_sample
from services.runtime.scoring import latency_ms, outages, write_run
from services.runtime.service import REJECTIONS, ServiceRuntime, exit_process
from services.runtime.time_set import TimeSet
from services.runtime.zenoh_config import add_zenoh_args, zenoh_config_from_args


#: After a restart, wait this long for the recorder to flush what came before the subscribers [s]
#: (more than the recorder's flush interval, ``services.recorder.DEFAULT_FLUSH_INTERVAL_S``).
REBUILD_FLUSH_WAIT_S = 2.0
#: Shortest time between two ``metrics`` messages of one matcher [s]: the live table's refresh. Every fix is
#: scored at once; a message carries the newest one (its error, the RMSE and count so far), and the last one
#: always goes out. One message per fix was 3 367 of the 8-h bench's 12 000 messages, each encoded here and
#: decoded by the router's two subscribers.
METRICS_EVERY_S = 0.1
#: With ``--warm-up-first``, wait at most this long for the figure worker's warm-up before announcing ready [s].
FIGURE_WARM_UP_TIMEOUT_S = 30.0
#: What a matcher's ``done`` status reports that goes into ``bus.matchers.<label>``.
MATCHER_REPORTS = ("epochs_missing", "samples_skipped", "input_stale_events", "input_stale_s", "nonfinite_fixes",
                   "fixes_resent",
                   *REJECTIONS)


def matcher_label(service: str, instance: str) -> str | None:
    """The label of a matcher's liveliness token (service ``matcher-<label>``), None for other services."""
    return keys.matcher_label(service)


def announced_truth_epochs(detail: dict) -> int:
    """The truth epochs an ``end_of_stream`` detail announces: its ``epochs`` when truth went in batches, else the
    ``truth`` messages (last seq + 1)."""
    if int(detail.get("truth_batch", -1)) >= 0:
        return int(detail.get("epochs", 0))
    return int(detail.get("truth", -1)) + 1


#: The truth of epochs older than this many matching samples behind the newest one is kept only at the
#: samples' and the fixes' times (a fix comes within the source's credit window of its sample: 200 epochs,
#: a tenth of this at one sample a minute).
TRUTH_KEPT_SAMPLES = 32


class FixBook:
    """Thread-safe store of the truth stream and every matcher's fixes of one run.

    Fixes are scored at the samples' times, so the truth is kept at those (and at every
    fix's time), plus every epoch of the last :data:`TRUTH_KEPT_SAMPLES` samples (the
    next sample's time is not known before it comes): the store grows with the
    samples, not the epochs (a 24-h run at 1 Hz: ~1 500 positions instead of 86 400).
    """

    def __init__(self):
        self.lock = threading.Lock()
        self.truth: dict[int, np.ndarray] = {}
        self.sample_times: set[int] = set()  # t_ns of every matching sample seen
        self.fix_times: set[int] = set()  # t_ns of every fix stored
        self.sample_ends: collections.deque[int] = collections.deque()  # end_t_ns of the newest samples, oldest first
        self.truth_floor_ns = -1  # epochs at or before this are kept only at sample or fix times
        self.recent: collections.deque[int] = collections.deque()  # times stored above the floor, in arrival order
        self.fixes: dict[str, list[Fix]] = {}
        self.received_ns: dict[str, list[int]] = {}
        self.pending: dict[str, list[Fix]] = {}
        self.sq_err: dict[str, float] = {}
        self.n_scored: dict[str, int] = {}
        self.done: dict[str, ServiceStatus] = {}
        self.fix_keys: set[tuple[str, int]] = set()  # (matcher, k) stored: a fix that comes twice counts once
        self.eos: Control | None = None
        self.statuses: dict[str, ServiceStatus] = {}

    def add_sample_time(self, t_ns: int, end_t_ns: int) -> None:
        """A matching sample of time ``t_ns``, completed at ``end_t_ns`` [ns]: keep its truth, forget older epochs'."""
        with self.lock:
            self.sample_times.add(int(t_ns))
            if self.sample_ends and end_t_ns <= self.sample_ends[-1]:
                return  # one seen before (or out of order): nothing moves
            self.sample_ends.append(int(end_t_ns))
            if len(self.sample_ends) <= TRUTH_KEPT_SAMPLES:
                return
            self.truth_floor_ns = self.sample_ends.popleft()
            while self.recent and self.recent[0] <= self.truth_floor_ns:  # one behind a later time goes with it
                t = self.recent.popleft()
                if t not in self.sample_times and t not in self.fix_times:
                    self.truth.pop(t, None)

    def add_truth(self, t_ns: int, position: np.ndarray) -> list[Fix]:
        """Store the true position at ``t_ns``; return the pending fixes it lets us score."""
        with self.lock:
            if t_ns > self.truth_floor_ns:
                self.truth[t_ns] = position
                self.recent.append(t_ns)
            elif t_ns in self.sample_times or t_ns in self.fix_times:
                self.truth[t_ns] = position
            if not any(self.pending.values()):
                return []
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
            if (msg.matcher, msg.k) in self.fix_keys:
                return False
            self.fix_keys.add((msg.matcher, msg.k))
            self.fix_times.add(int(msg.t_ns))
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


def bus_section(rt: ServiceRuntime, book: FixBook, labels: list[str], wall_s: float, t_samples=(),
                presence: Presence | None = None) -> dict:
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
                              # and what it refused: non-finite input, times off the run clock, foreign publishers;
                              # the fixes it could not give (non-finite: scored as failed fixes)
                              **{key: status.detail[key] for key in MATCHER_REPORTS
                                 if status is not None and key in status.detail},
                              **latency_ms(fixes)}
    eos = book.eos.detail if book.eos is not None else {}
    return {"wall_s": round(wall_s, 3), "end_of_stream": dict(eos), "streams": streams, "matchers": per_matcher,
            "evaluator": rt.counters}


class Evaluation:
    """The evaluator of one run: stores and scores what arrives, publishes metrics, writes the run folder.

    zenoh callbacks only store and score; scored fixes wait in a queue for the main
    thread, which publishes their metrics (a BLOCK put from a callback can wait on
    the very link whose reading it holds up).
    """

    def __init__(self, rt: ServiceRuntime, run: str, info, labels: list[str], world, log: logging.Logger):
        self.rt, self.run, self.info, self.labels, self.world, self.log = rt, run, info, labels, world, log
        self.bus_samples: dict[int, object] = {}  # k -> the library sample of the source's sample k
        self.samples: list = []  # the run's samples, once complete (self.run_samples)
        self.book = FixBook()
        self.presence = Presence(labels, member_of=matcher_label)
        self.metrics_pub = rt.publisher(keys.metrics(run))
        self.status_pub = rt.publisher(keys.status(run, rt.service))
        self.last_fix = self.last_truth = time.monotonic()
        self.to_publish: queue.SimpleQueue = queue.SimpleQueue()
        self.unsent_metrics: dict[str, dict] = {}  # matcher -> the metrics of its newest scored fix, not yet sent
        self.metrics_sent_at: dict[str, float] = {}  # matcher -> monotonic time of its last metrics message [s]
        self.token_sub = None
        self.progress = ProgressReporter(rt, run)  # flow control: the truth handled so far
        self.truth_seen = [0, -1]  # truth messages handled, t_ns of the newest one
        self.truth_times = TimeSet()  # every truth time handled: one that comes twice counts once
        self.rebuilt: dict | None = None
        self.wake = threading.Event()
        from gravnav.experiment.bound import SampleTransitions

        # the bound's interval transitions, composed by the main thread as the samples come (off the run's end)
        self.transitions = SampleTransitions(world)
        self.sample_times: queue.SimpleQueue = queue.SimpleQueue()  # (k, t [s]) of each new sample, from the callback
        self.pending_times: dict[int, float] = {}

    # -- zenoh callbacks
    def on_truth(self, msg: Truth | TruthBatch) -> None:
        """One truth epoch, or each of a batch's (an epoch that comes twice counts once)."""
        epochs = zip(msg.t_ns, msg.position) if isinstance(msg, TruthBatch) else ((msg.t_ns, msg.position),)
        before = self.truth_seen[0]
        for t_ns, position in epochs:
            with self.book.lock:
                if not self.truth_times.add(t_ns):
                    continue
            for f in self.book.add_truth(t_ns, position):
                self.to_publish.put(f)
            self.truth_seen[:] = (len(self.truth_times), max(t_ns, self.truth_seen[1]))
        self.last_truth = time.monotonic()
        if self.truth_seen[0] // PROGRESS_EVERY_EPOCHS > before // PROGRESS_EVERY_EPOCHS:
            self.wake.set()  # the main thread reports the progress (never a put from a callback)

    def on_sample(self, msg: Sample) -> None:
        """One of the source's matching samples (one that comes twice counts once)."""
        k = int(msg.k)
        with self.book.lock:
            new = k not in self.bus_samples
            if new:
                self.bus_samples[k] = library_sample(msg, k, full_state=False)  # what scoring and the bound use
        if new:
            self.sample_times.put((k, self.bus_samples[k].t))
        self.book.add_sample_time(int(msg.t_ns), int(msg.end_t_ns))

    def compose_transitions(self) -> None:
        """Add the samples that came since the last call, in ``k`` order, to the bound's transitions (main thread)."""
        while True:
            try:
                k, t = self.sample_times.get_nowait()
            except queue.Empty:
                break
            self.pending_times[k] = t
        while (k := len(self.transitions.times)) in self.pending_times:
            self.transitions.add(self.pending_times.pop(k))

    def run_samples(self) -> list:
        """The run's matching samples in order: the source's, all of them; else formed here from the whole world."""
        eos = self.book.eos.detail if self.book.eos is not None else {}
        n = int(eos.get("sample", -1)) + 1
        with self.book.lock:
            have = dict(self.bus_samples)
        if n > 0 and all(k in have for k in range(n)) and len(have) == n:
            return [have[k] for k in range(n)]
        from gravnav.scenario.world import build_world

        log_event(self.log, "samples_formed_here", logging.WARNING, announced=n, received=len(have))
        self.world = build_world(self.world.config, self.world.seed)
        return self.world.matching_samples()

    def last_activity(self) -> float:
        """Monotonic time of the last fix or truth handled [s]."""
        return max(self.last_fix, self.last_truth)

    def on_fix(self, msg: Fix) -> None:
        self.last_fix = time.monotonic()
        if self.book.add_fix(msg):
            self.to_publish.put(msg)

    def on_status(self, label: str, msg: ServiceStatus) -> None:
        """A status on ``status/matcher-<label>``: taken only from an instance of that matcher (the roster)."""
        service = keys.matcher_service(label)
        if msg.service != service or not self.presence.is_known(service, msg.publisher):
            self.rt.count("refused_status")
            log_event(self.log, "forged_status", logging.WARNING, key=keys.status(self.run, service),
                      service=msg.service, publisher=msg.publisher, state=msg.state)
            return
        if msg.state in ("done", "error"):
            with self.book.lock:
                self.book.done[label] = msg
            self.presence.finished(label)

    def on_presence(self, label: str, window: dict) -> None:
        if window["down_s"] is None:
            log_event(self.log, "matcher_lost", logging.WARNING, matcher=label, at_s=window["lost_at_s"])
        else:
            log_event(self.log, "matcher_back", matcher=label, down_s=window["down_s"])

    def on_control(self, msg: Control) -> None:
        if msg.command == "end_of_stream" and msg.publisher != self.info.publisher:
            self.rt.count("ignored_foreign")  # only the run's source ends its stream
        elif msg.command == "end_of_stream":
            self.book.eos = msg
        elif msg.command in ("shutdown", "stop"):
            self.rt.request_stop()

    def start(self) -> None:
        """Declare the subscribers and the liveliness follower, then announce: ready."""
        rt, run = self.rt, self.run
        rt.subscribe(keys.truth(run), self.on_truth, expected=(Truth, TruthBatch), publishers=frozenset({self.info.publisher}))
        rt.subscribe(keys.sample(run), self.on_sample, expected=Sample, publishers=frozenset({self.info.publisher}))
        rt.subscribe(keys.fix_all(run), self.on_fix, expected=Fix)
        for label in self.labels:
            rt.subscribe(keys.status(run, keys.matcher_service(label)), functools.partial(self.on_status, label),
                         expected=ServiceStatus)
        rt.subscribe(keys.control(run), self.on_control, expected=Control)
        self.token_sub = follow(rt.session, self.presence, self.on_presence)
        rt.announce()
        log_event(self.log, "ready", run=run, matchers=",".join(self.labels))

    def rebuild(self, session: Path, flush_wait_s: float) -> None:
        """After a restart: take what the run's recording holds (nothing to take on a fresh start)."""
        from services.files.segments import recorded_run_id, scan_recorded

        kinds = ("truth", "truth_batch", "sample", "fix", "status", "control")
        if recorded_run_id(session) != self.run or next(scan_recorded(session, ("truth", "truth_batch")), None) is None:
            return  # a fresh start: the stream has not begun
        self.rt.wait_stop(flush_wait_s)  # what came before our subscribers is in the file after the recorder's flush
        counts = dict.fromkeys(kinds, 0)
        before = {label: len(fixes) for label, fixes in self.book.fixes.items()}
        for topic, data in scan_recorded(session, kinds):
            try:
                msg = decode(data)
            except DecodeError:
                continue
            if msg.run_id != self.run or not self._take_recorded(topic, msg):
                continue
            counts[msg.KIND] += 1
        fixes = sum(len(f) - before.get(label, 0) for label, f in self.book.fixes.items())
        self.rebuilt = {"session": str(session), "fixes": fixes, **{f"{k}_read": n for k, n in counts.items()}}
        log_event(self.log, "rebuilt", **self.rebuilt)

    def _take_recorded(self, topic: str, msg) -> bool:
        """Hand a recorded message to the handler a live one of its key goes to; False when it is not one of ours."""
        if isinstance(msg, (Truth, TruthBatch)) and msg.publisher == self.info.publisher:
            self.on_truth(msg)
        elif isinstance(msg, Sample) and msg.publisher == self.info.publisher:
            self.on_sample(msg)
        elif isinstance(msg, Fix) and topic.startswith(keys.fix_all(self.run)[:-1]):
            self.on_fix(msg)
        elif isinstance(msg, ServiceStatus) and keys.matcher_label(msg.service) in self.labels \
                and topic == keys.status(self.run, msg.service):
            self.on_status(keys.matcher_label(msg.service), msg)
        elif isinstance(msg, Control) and msg.command == "end_of_stream" and topic == keys.control(self.run):
            self.on_control(msg)
        else:
            return False
        return True

    # -- the main thread
    def publish_pending(self, final: bool = False) -> None:
        """Score every fix that arrived since the last call; publish each matcher's metrics of its newest one,
        at most every :data:`METRICS_EVERY_S` per matcher (``final``: now, whatever is left unsent)."""
        while True:
            try:
                fix = self.to_publish.get_nowait()
            except queue.Empty:
                break
            err, rmse, n = self.book.score(fix)
            self.unsent_metrics[fix.matcher] = dict(matcher=fix.matcher, k=fix.k, error_m=err, rmse_m=rmse, n=n)
        for matcher in list(self.unsent_metrics):
            now = time.monotonic()  # each matcher's own: a put before it may have waited
            if final or now - self.metrics_sent_at.get(matcher, -np.inf) >= METRICS_EVERY_S:
                msg = self.rt.stamper.make(Metrics, **self.unsent_metrics.pop(matcher))
                # taken after the stamp: a stall between the decision and the stamp cannot bring the next
                # message's stamp closer than METRICS_EVERY_S to this one's
                self.metrics_sent_at[matcher] = time.monotonic()
                self.metrics_pub.put(msg)

    def complete(self) -> bool:
        """The stream has ended, all its truth is handled, and every expected matcher is done and delivered the fixes it announced.

        ``end_of_stream`` names the last truth ``seq``; zenoh runs each subscriber's
        callbacks on a thread of its own, so the control can overtake the last truth
        messages of the same link: they are waited for, not lost.
        """
        book = self.book
        with book.lock:
            for label in self.labels:
                st = book.done.get(label)
                if st is None or len(book.fixes.get(label, [])) < int(st.detail.get("fixes", 0)):
                    return False
            if book.eos is None:
                return False
            samples_due = int(book.eos.detail.get("sample", -1)) + 1  # like the truth, samples can trail the control
            if len(self.bus_samples) < samples_due:
                return False
        return self.truth_seen[0] >= announced_truth_epochs(book.eos.detail)

    def wait_complete(self, finish_timeout_s: float) -> bool:
        """Publish metrics until complete (True), or the finish timeout after end_of_stream (True), or a stop (False)."""
        self.progress.send()
        while not self.rt.stop_requested.is_set():
            self.publish_pending()
            self.progress.handled(*self.truth_seen)
            self.progress.tick()
            self.compose_transitions()
            if self.complete():
                return True
            if self.book.eos is not None and time.monotonic() - self.last_activity() > finish_timeout_s:
                log_event(self.log, "finish_timeout", logging.WARNING, waited_s=finish_timeout_s,
                          missing=",".join(label for label in self.labels if label not in self.book.done))
                return True
            self.wake.wait(0.05)
            self.wake.clear()
        return self.complete()

    def write(self, out: Path, wall_s: float, figure_executor=None) -> None:
        """Write the run folder and publish the ``done`` status naming the results file.

        ``figure_executor`` draws the suitability figure beside this process
        (:class:`services.runtime.figure_process.FigureProcess`).
        """
        self.publish_pending(final=True)
        self.samples = self.run_samples()
        ahead = len(self.transitions.times)
        self.compose_transitions()
        transitions = self.transitions.transitions_for(self.samples)
        log_event(self.log, "bound_transitions", samples=len(self.transitions.times),
                  composed_at_end=len(self.transitions.times) - ahead, used=transitions is not None)
        book = self.book
        bus = bus_section(self.rt, book, self.labels, wall_s, [s.t for s in self.samples], self.presence)
        if self.rebuilt is not None:
            bus["evaluator_rebuilt"] = dict(self.rebuilt)
        self.token_sub.undeclare()
        names = {label: str(book.done[label].detail.get("name", label)) if label in book.done else label
                 for label in self.labels}
        fixes = {label: book.fixes.get(label, []) for label in self.labels}
        results = write_run(out, self.info, self.world, self.samples, fixes, names, book.truth, bus,
                            figure_executor=figure_executor, transitions=transitions)
        self.status_pub.put(self.rt.status_message("done", {"results": str(out / "results.json"),
                                                            "matchers": len(results["matchers"])}))
        self.progress.finish()
        log_event(self.log, "results_written", path=str(out / "results.json"))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gravnav serve evaluator", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="example:\n  gravnav serve evaluator --run demo --out runs/demo --mode client --connect tcp/127.0.0.1:7447")
    p.add_argument("--run", required=True, help="run id")
    p.add_argument("--out", required=True, help="run folder for results.json, report.md, tracks")
    p.add_argument("--matchers", default=None,
                   help="comma-separated labels to wait for (default: those of the run description)")
    p.add_argument("--session", default=None,
                   help="the run's recording (the recorder's --out): restarted, rebuild from it what was missed")
    p.add_argument("--finish-timeout", type=float, default=30.0,
                   help="after end_of_stream, write the results at the latest this long after the last fix [s]")
    p.add_argument("--timeout", type=float, default=60.0, help="wait this long for the run description [s]")
    p.add_argument("--no-figure-process", dest="figure_process", action="store_false", default=True,
                   help="draw every figure in this process (default: the suitability figure in a second "
                        "process, started and warmed up while the run goes)")
    p.add_argument("--warm-up-first", action="store_true",
                   help="import what the results need and warm the figure worker before announcing ready (paced "
                        "runs: nothing of it beside the matchers' first samples; default: while the run goes)")
    p.add_argument("--id", dest="instance", default=None)
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)
    return p


def warm_up_scoring() -> None:
    """Import what the end of the run needs (scoring, bound, results, report, matplotlib) while the run goes:
    the results then cost only their computing (measured: 0.5 s of imports off the end of the bench)."""
    import gravnav.experiment.bound  # noqa: F401
    import gravnav.experiment.report  # noqa: F401
    import gravnav.experiment.results  # noqa: F401
    import gravnav.experiment.runner  # noqa: F401

    try:
        from gravnav.plots import warm_up
    except ImportError:  # matplotlib is the optional ``plot`` extra
        return
    warm_up(None)


def warm_up_before_ready(stack: contextlib.ExitStack, map_config, figure_process: bool,
                         log: logging.Logger) -> FigureProcess | None:
    """The end's imports and the figure worker's warm-up, done before the evaluator announces itself ready.

    For a paced run (``--warm-up-first``): beside the stream, the 0.5 s of imports
    and the worker's 0.5 s of CPU (measured) fell on the stream's first second, where
    with the source's forming they kept both cores busy while the matchers' first
    samples came. Returns the figure worker (None without one).
    """
    t0 = time.perf_counter()
    figures = stack.enter_context(FigureProcess(map_config)) if figure_process else None
    warm_up_scoring()
    warm = figures.wait_warm(FIGURE_WARM_UP_TIMEOUT_S) if figures is not None else False
    log_event(log, "warmed_up", ms=round((time.perf_counter() - t0) * 1e3, 1), figure_worker=warm)
    return figures


def main(argv: list[str] | None = None) -> int:
    from gravnav.scenario.world import build_world
    from services.runtime.run_context import fetch_run_info, run_clock_of, scenario_from_run_info

    args = build_parser().parse_args(argv)
    setup_logging(args.log_level.upper())
    log = logging.getLogger("gravnav.services.evaluator")
    with ServiceRuntime("evaluator", config=zenoh_config_from_args(args), instance=args.instance, run_id=args.run,
                        logger=log, announce=False) as rt:
        info = fetch_run_info(rt.session, args.run, timeout_s=args.timeout)
        labels = [m for m in args.matchers.split(",") if m] if args.matchers else list(info.matchers)
        config = scenario_from_run_info(info)
        rt.run_clock = run_clock_of(info)
        evaluation = Evaluation(rt, args.run, info, labels, build_world(config, info.seed, sensors=False), log)
        with contextlib.ExitStack() as stack:
            if args.warm_up_first:  # paced: none of it beside the matchers' first samples
                figures = warm_up_before_ready(stack, config.map, args.figure_process, log)
                evaluation.start()
            else:
                evaluation.start()
                figures = stack.enter_context(FigureProcess(config.map)) if args.figure_process else None
                # beside the main thread, whose progress reports the source's first epochs wait for
                threading.Thread(target=warm_up_scoring, name="warm-up", daemon=True).start()
            if args.session:
                evaluation.rebuild(Path(args.session), REBUILD_FLUSH_WAIT_S)
            t_start = time.monotonic()
            if not evaluation.wait_complete(args.finish_timeout):
                log_event(log, "stopped_before_complete", logging.WARNING)
                return 0
            evaluation.write(Path(args.out), time.monotonic() - t_start,
                             figures.executor if figures is not None else None)
        rt.wait_stop()
    return 0


if __name__ == "__main__":
    exit_process(main())
