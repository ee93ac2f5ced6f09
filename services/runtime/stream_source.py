"""The source side of the stream protocol, shared by the simulator and the replayer.

A *source* owns a run's sensor stream (``services/runtime/run_context.py`` describes the
protocol). Both sources do the same thing once their data is ready:

1. declare the stream publishers (:func:`declare_stream_publishers`: ins, gravity,
   truth, sample, run_info, control; reliable, congestion control BLOCK) and the run_info
   queryable (``run_context.serve_run_info``);
2. wait for ``start`` on ``gravnav/<run>/control`` (:func:`wait_for_start`, which
   declares its control subscriber *before* announcing the liveliness token, so a
   launcher that sends ``start`` on seeing the token is never missed), or start
   at once;
3. publish the stream (:func:`publish_stream` for per-epoch triples, or
   :func:`publish_messages` for any sequence of truth / ins / gravity / sample payloads):
   wait (bounded) for subscribers on the sensor keys, publish the ``RunInfo``
   once, then every message with this instance's header (run id, publisher id,
   fresh per-kind seq, stamp), paced at ``realtime`` x the run clock (``t_ns``)
   when ``realtime > 0`` or, when 0, as fast as the slowest consumer takes it: on
   credit (``services.runtime.flow_control.Credits``: never more than a window of
   epochs ahead of the slowest consumer that reports its progress), with BLOCK
   back-pressure beneath, and finally the ``end_of_stream`` control with ``detail = {"epochs": N, "ins":
   last seq, "gravity": last seq, "truth": last seq, "sample": last seq}`` (-1 for a kind never sent).

A payload is the dict of a message's payload fields, without the header:
``truth``: ``t_ns, position, velocity``; ``ins``: ``t_ns, position, velocity,
covariance``; ``gravity``: ``t_ns, anomaly_mgal``; ``sample``: the fields of
``messages.types.Sample`` (:func:`payload_fields` extracts it from a decoded
message). A source of per-epoch triples calls::

    pubs = declare_stream_publishers(rt, run)
    serve_run_info(rt, run, info)
    if wait_for_start(rt, run):
        publish_stream(rt, run, info, epochs, realtime=args.realtime, log=log, publishers=pubs)

with ``epochs`` an iterable of ``(truth_payload, ins_payload, gravity_payload)``.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass
from typing import Iterable, Iterator

from gravnav.conventions import ns_to_s
from messages import keys
from messages.types import (Control, GravityBatch, GravitySample, InsBatch, InsSolution, Message, RunInfo, Sample,
                            Truth, TruthBatch)
from services.runtime.epoch_batches import RAW_KIND, batched
from services.runtime.flow_control import CREDIT_WINDOW_EPOCHS
from services.runtime.logs import log_event
from services.runtime.resend import KEEP_WINDOWS, RecentMessages
from services.runtime.service import BusPublisher, ServiceRuntime

#: Message type of each stream kind a source publishes.
STREAM_TYPES: dict[str, type[Message]] = {"truth": Truth, "ins": InsSolution, "gravity": GravitySample, "sample": Sample,
                                          "truth_batch": TruthBatch, "ins_batch": InsBatch, "gravity_batch": GravityBatch}
#: Header fields of every message (not part of a payload).
HEADER_FIELDS = frozenset(f.name for f in dataclasses.fields(Message))
#: Default bound on the wait for sensor subscribers [s].
SUBSCRIBER_TIMEOUT_S = 10.0
#: Longest pause of the stream while this source's link to its subscribers is down [s].
RESUME_TIMEOUT_S = 60.0
#: Epochs between two progress log lines.
PROGRESS_EVERY = 10_000
#: ``start`` detail key: comma-separated service names of the consumers the run waits for (flow control).
START_CONSUMERS = "consumers"


def payload_fields(msg: Message) -> dict:
    """The payload fields of a message (every field but the header), by name."""
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg) if f.name not in HEADER_FIELDS}


@dataclass
class StreamPublishers:
    """The publishers of a source, one per key of the run."""

    truth: BusPublisher
    ins: BusPublisher
    gravity: BusPublisher
    sample: BusPublisher
    run_info: BusPublisher
    control: BusPublisher

    def sensors(self) -> tuple[BusPublisher, BusPublisher]:
        """The publishers the matchers subscribe to (ins, gravity)."""
        return self.ins, self.gravity


def declare_stream_publishers(rt: ServiceRuntime, run: str) -> StreamPublishers:
    """Declare the truth, ins, gravity, sample, run_info and control publishers of ``run`` (reliable, BLOCK)."""
    return StreamPublishers(
        truth=rt.publisher(keys.truth(run)),
        ins=rt.publisher(keys.sensor_ins(run)),
        gravity=rt.publisher(keys.sensor_gravity(run)),
        sample=rt.publisher(keys.sample(run)),
        run_info=rt.publisher(keys.run_info(run)),
        control=rt.publisher(keys.control(run)),
    )


class ControlListener:
    """Subscriber on ``gravnav/<run>/control`` remembering ``start`` and ``shutdown``.

    Attributes
    ----------
    started, shutdown : threading.Event
        Set when the command arrives (once set, they stay set).
    start_detail : dict
        The ``detail`` of the first ``start`` (``consumers``: the services the run waits for).
    """

    def __init__(self, rt: ServiceRuntime, run: str):
        self.rt = rt
        self.started = threading.Event()
        self.shutdown = threading.Event()
        self.start_detail: dict = {}
        self._sub = rt.subscribe(keys.control(run), self._on_control, expected=Control)

    def consumers(self) -> list[str]:
        """The service names the ``start`` control says the run waits for (its ``consumers`` detail)."""
        return [c for c in str(self.start_detail.get(START_CONSUMERS, "")).split(",") if c]

    def _on_control(self, msg: Control) -> None:
        if msg.command == "start":
            if not self.started.is_set():
                self.start_detail = dict(msg.detail)
            self.started.set()
        elif msg.command == "shutdown":
            self.shutdown.set()

    def wait(self, event: threading.Event, timeout_s: float | None = None) -> bool:
        """Wait for ``event`` (True); False on stop request, ``shutdown`` or timeout [s].

        Waits in short slices so the main thread keeps running signal handlers.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not event.is_set():
            if self.rt.stop_requested.is_set() or (event is not self.shutdown and self.shutdown.is_set()):
                return False
            left = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
            if left <= 0:
                return False
            event.wait(left)
        return True

    def wait_shutdown_or_stop(self) -> None:
        """Block until ``shutdown`` arrives or the runtime is asked to stop."""
        while not (self.shutdown.is_set() or self.rt.stop_requested.is_set()):
            self.shutdown.wait(0.1)

    def close(self) -> None:
        """Undeclare the subscriber."""
        self.rt.unsubscribe(self._sub)


def wait_for_start(
    rt: ServiceRuntime, run: str, timeout_s: float | None = None, *, listener: ControlListener | None = None
) -> bool:
    """Subscribe to ``gravnav/<run>/control``, announce, and wait for ``start``.

    Parameters
    ----------
    rt : ServiceRuntime
        The source's runtime, preferably opened with ``announce=False``: the
        liveliness token is declared here, after the control subscriber (a no-op
        when already announced).
    run : str
        Run id.
    timeout_s : float, optional
        Give up after this long [s]; default wait forever.
    listener : ControlListener, optional
        An existing listener to reuse (it is then left declared).

    Returns
    -------
    bool
        True when ``start`` arrived; False on stop request (signal), ``shutdown``
        or timeout.
    """
    own = listener is None
    listener = listener or ControlListener(rt, run)
    try:
        rt.announce()
        ok = listener.wait(listener.started, timeout_s)
        log_event(rt.log, "start_received" if ok else "start_not_received", run=run)
        return ok
    finally:
        if own:
            listener.close()


def _wait_for_sensor_subscribers(rt: ServiceRuntime, pubs: StreamPublishers, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not all(p.has_subscribers() for p in pubs.sensors()):
        if rt.stop_requested.is_set() or time.monotonic() >= deadline:
            return False
        time.sleep(0.02)
    return True


class _Pacing:
    """Pacing at ``realtime`` x the run clock (``t_ns`` from the first message); 0 = unpaced."""

    def __init__(self, realtime: float):
        self.realtime = realtime
        self.t_first: int | None = None
        self.wall0 = 0.0

    def delay_s(self, t_ns: int) -> float:
        """How long to wait before publishing a message of time ``t_ns`` [s] (<= 0: now)."""
        if self.realtime <= 0:
            return 0.0
        if self.t_first is None:
            self.t_first, self.wall0 = t_ns, time.monotonic()
        return self.wall0 + ns_to_s(t_ns - self.t_first) / self.realtime - time.monotonic()

    def paused(self, pause_s: float) -> None:
        """The stream was paused this long [s]: pace on from here, do not rush to catch up."""
        if self.t_first is not None:
            self.wall0 += pause_s


class _Stream:
    """One publication of a run's stream: counts, pacing, and the pause when the source's link drops."""

    def __init__(self, rt: ServiceRuntime, run: str, pubs: StreamPublishers, realtime: float, log, resume_timeout_s: float,
                 credits=None, counts_before: dict | None = None):
        self.rt, self.run, self.pubs, self.log = rt, run, pubs, log
        self.credits = credits  # paced (Credits.paced), it only waits for a held consumer's restart
        raw = {"truth": pubs.truth, "ins": pubs.ins, "gravity": pubs.gravity, "sample": pubs.sample}
        self.by_kind = {**raw, **{batch: raw[kind] for batch, kind in RAW_KIND.items()}}  # a batch: its kind's key
        self.pacing = _Pacing(realtime)
        self.resume_timeout_s = resume_timeout_s
        self.n = {kind: int((counts_before or {}).get(kind, 0)) for kind in STREAM_TYPES}  # a resumed stream's too
        self.pauses = 0
        self.t0 = time.perf_counter()
        self.had_subscribers = all(p.has_subscribers() for p in pubs.sensors())
        # what a restarted recorder gets again (services.runtime.resend)
        self.recent = RecentMessages(KEEP_WINDOWS * (credits.window if credits is not None else CREDIT_WINDOW_EPOCHS))

    def _resend(self) -> None:
        """Publish again, as they were, the kept messages a held consumer's new instance lacks."""
        if self.credits is None:
            return
        for service, instance, after_t_ns in self.credits.take_resend():
            kept, complete = self.recent.after(after_t_ns)
            for k in kept:
                k.publisher.put(k.message)
            self.credits.resent(service, instance, after_t_ns, len(kept), complete)

    def _wait_for_link(self) -> None:
        # every subscriber is gone at once: this source's own link dropped (zenoh closes a link whose BLOCK
        # put waited too long). Publishing on would throw the rest of the run into the void, end_of_stream
        # included: wait for the session to reconnect and the subscribers to be known again.
        self.pauses += 1
        t_lost = time.monotonic()
        log_event(self.log, "subscribers_lost", logging.WARNING, run=self.run, epochs=self.n["ins"])
        back = _wait_for_sensor_subscribers(self.rt, self.pubs, self.resume_timeout_s)
        log_event(self.log, "subscribers_back" if back else "subscribers_not_back", logging.INFO if back else logging.WARNING,
                  run=self.run, epochs=self.n["ins"], waited_s=round(time.monotonic() - t_lost, 3))
        if not back:
            self.had_subscribers = False  # they are really gone: publish the rest without waiting again
        self.pacing.paused(time.monotonic() - t_lost)

    def publish(self, kind: str, payload: dict) -> bool:
        """Publish one message (after its pacing delay); False when a stop request cut the stream."""
        if self.rt.stop_requested.is_set():
            return False
        ins = kind in ("ins", "ins_batch")
        if ins and self.had_subscribers and not self.pubs.ins.has_subscribers():
            self._wait_for_link()
        cls = STREAM_TYPES.get(kind)
        if cls is None:
            raise ValueError(f"kind must be one of {sorted(STREAM_TYPES)}, got {kind!r}")
        batch = kind in RAW_KIND
        times = payload["t_ns"] if batch else (payload["t_ns"],)
        delay = self.pacing.delay_s(int(times[-1]))
        if delay > 0 and self.rt.wait_stop(delay):
            return False
        if ins and self.credits is not None:
            self.credits.before_epochs(times)  # never more than the window ahead of the slowest consumer
            if self.rt.stop_requested.is_set():
                return False
        if batch:
            fields = dict(payload)
            msg = self.rt.stamper.make_numbered(cls, fields.pop("seq"), **fields)
        else:
            msg = self.rt.stamper.make(cls, **payload)
        self._resend()  # after the waits: a held consumer that came back during them gets its resend first
        self.by_kind[kind].put(msg)
        self.recent.add(times[-1], self.by_kind[kind], msg, ins_times=times if ins else ())
        if kind == "sample" and self.credits is not None:
            self.credits.sample_published(int(payload["end_t_ns"]))  # its consumers are then up to date
        before = self.n["ins"]
        self.n[kind] += 1
        if batch:
            self.n[RAW_KIND[kind]] += len(times)  # the raw kinds count epochs, batched or not
        if ins and self.n["ins"] // PROGRESS_EVERY > before // PROGRESS_EVERY:
            log_event(self.log, "stream_progress", run=self.run, epochs=self.n["ins"],
                      elapsed_s=f"{time.perf_counter() - self.t0:.1f}")
        return True

    def end(self, stopped: bool) -> dict:
        """Publish ``end_of_stream`` (after waiting for its subscribers) and return its detail."""
        self._resend()
        last = self.rt.stamper.last_seq()
        detail = {"epochs": self.n["ins"], **{k: last.get(k, -1) for k in ("ins", "gravity", "truth", "sample", *RAW_KIND)}}
        if stopped:
            detail["stopped"] = True
        if self.pauses:
            detail["pauses"] = self.pauses
        if self.credits is not None:
            detail.update(self.credits.summary())
        if not stopped and self.had_subscribers and not self.pubs.control.wait_for_subscribers(self.resume_timeout_s):
            log_event(self.log, "no_control_subscribers", logging.WARNING, run=self.run, waited_s=self.resume_timeout_s)
        self.pubs.control.put(self.rt.stamper.make(Control, command="end_of_stream", detail=detail))
        elapsed = time.perf_counter() - self.t0
        log_event(self.log, "stream_end", run=self.run, epochs=self.n["ins"], truth=self.n["truth"],
                  gravity=self.n["gravity"], stopped=stopped, elapsed_s=f"{elapsed:.3f}",
                  rate_hz=f"{sum(self.n.values()) / elapsed:.0f}" if elapsed > 0 else "-")
        return detail


def publish_messages(
    rt: ServiceRuntime,
    run: str,
    info: RunInfo,
    messages: Iterable[tuple[str, dict]],
    *,
    realtime: float = 0.0,
    log: logging.Logger | None = None,
    publishers: StreamPublishers | None = None,
    subscriber_timeout_s: float = SUBSCRIBER_TIMEOUT_S,
    resume_timeout_s: float = RESUME_TIMEOUT_S,
    credits=None,
    counts_before: dict | None = None,
    epoch_batch: int = 1,
) -> dict:
    """Publish a run's stream: RunInfo, every ``(kind, payload)`` in order, end_of_stream.

    Parameters
    ----------
    rt : ServiceRuntime
        The source's open runtime; its stamper fills the headers.
    run : str
        Run id (the keys); ``rt`` must have been made with ``run_id=run``.
    info : RunInfo
        Published once before the stream (the message served on the queryable).
    messages : iterable of (str, dict)
        ``kind`` in ``truth``, ``ins``, ``gravity``, ``sample`` and its payload fields.
    realtime : float
        Pace at this multiple of the run clock (``t_ns`` of each message, from the
        first one); 0 publishes as fast as the subscribers take it.
    log : logging.Logger, optional
        Default ``rt.log``.
    publishers : StreamPublishers, optional
        Default: declared here.
    subscriber_timeout_s : float
        Bound on the wait for subscribers on the sensor keys [s]; on timeout the
        stream is published anyway (and a warning logged).
    resume_timeout_s : float
        When every subscriber of the ``ins`` key disappears mid-stream (this
        source's own link dropped), the stream pauses until they are back, at most
        this long [s] (``subscribers_lost`` / ``subscribers_back`` in the log;
        ``pauses`` in the ``end_of_stream`` detail). ``end_of_stream`` likewise waits
        for its subscribers.
    credits : services.runtime.flow_control.Credits, optional
        Unpaced, every INS message waits until it keeps the slowest gating consumer
        within the credit window (``credit_*`` counts in the ``end_of_stream`` detail).
    counts_before : dict, optional
        Messages per kind a source restarted mid-run published before it died
        (``services.runtime.resume``): the counts go on from there.
    epoch_batch : int
        Unpaced, publish the raw epochs in batches of this many
        (:mod:`services.runtime.epoch_batches`; 1 = one message per epoch). Paced
        streams are never batched.

    Returns
    -------
    dict
        The ``end_of_stream`` detail: ``epochs`` (ins messages published), ``ins``,
        ``gravity``, ``truth``, ``sample`` (last seq, -1 if none), plus ``stopped`` = True when
        a stop request cut the stream short.
    """
    if not realtime >= 0:
        raise ValueError(f"realtime must be >= 0, got {realtime!r}")
    log = log or rt.log
    pubs = publishers or declare_stream_publishers(rt, run)
    if not _wait_for_sensor_subscribers(rt, pubs, subscriber_timeout_s) and not rt.stop_requested.is_set():
        log_event(log, "no_sensor_subscribers", logging.WARNING, run=run, waited_s=subscriber_timeout_s)
    pubs.run_info.put(info)
    log_event(log, "stream_start", run=run, realtime=realtime)
    stream = _Stream(rt, run, pubs, realtime, log, resume_timeout_s, credits, counts_before)
    if realtime == 0 and epoch_batch > 1:
        size = min(int(epoch_batch), credits.window) if credits is not None else int(epoch_batch)
        messages = batched(messages, size, counts_before)
    stopped = not all(stream.publish(kind, payload) for kind, payload in messages)
    return stream.end(stopped)


def _flatten(epochs: Iterable[tuple[dict, dict, dict]]) -> Iterator[tuple[str, dict]]:
    for truth, ins, gravity in epochs:
        yield "truth", truth
        yield "ins", ins
        yield "gravity", gravity


def publish_stream(
    rt: ServiceRuntime,
    run: str,
    info: RunInfo,
    epochs: Iterable[tuple[dict, dict, dict]],
    *,
    realtime: float = 0.0,
    log: logging.Logger | None = None,
    publishers: StreamPublishers | None = None,
    subscriber_timeout_s: float = SUBSCRIBER_TIMEOUT_S,
    credits=None,
) -> dict:
    """:func:`publish_messages` for epochs of ``(truth, ins, gravity)`` payload dicts, in that order.

    Returns the ``end_of_stream`` detail (``epochs`` = epochs published).
    """
    return publish_messages(rt, run, info, _flatten(epochs), realtime=realtime, log=log, publishers=publishers,
                            subscriber_timeout_s=subscriber_timeout_s, credits=credits)
