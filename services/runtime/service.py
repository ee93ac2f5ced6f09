"""The session runtime of one service process (:class:`ServiceRuntime`) and its publishers.

A service is ``main(argv)``: parse the arguments (``services.runtime.zenoh_config``
adds the zenoh block of the zenoh-python examples), then run inside a
:class:`ServiceRuntime`::

    with ServiceRuntime("matcher-pf", config=zenoh_config_from_args(args), run_id=run) as rt:
        pub = rt.publisher(keys.fix(run, "pf"))
        rt.subscribe(keys.sensor_gravity(run), on_gravity, expected=GravitySample)
        rt.wait_stop()

The runtime opens the session, declares the liveliness token
``gravnav/alive/<service>/<id>``, turns SIGTERM / SIGINT into ``stop_requested``,
decodes what it receives strictly (``messages.codec``), drops and counts malformed
payloads instead of raising, counts sequence gaps (``messages.sequence``), and on
exit undeclares everything and closes the session (a callback subscriber left
declared keeps a process alive at exit).

What it lets in (nothing poisons a run): a payload that does not decode is
dropped and counted (``dropped_malformed``; ``dropped_nonfinite`` as well when it
carries a NaN or an infinity where a field must be finite); once the run's clock
is known (:attr:`ServiceRuntime.run_clock`) a message whose time of validity lies
outside it is dropped and counted (``rejected_time``); and a subscriber given
``publishers`` drops and counts (``ignored_foreign``) every message of another
publisher, so only the run's declared source drives a matcher's clock.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
import uuid
from typing import Callable

import zenoh

from messages import keys
from messages.codec import DecodeError, NonFiniteDecodeError, decode, encode
from messages.sequence import SequenceTracker, Stamper
from messages.types import Message, ServiceStatus
from services.runtime.logs import log_event
from services.runtime.zenoh_config import zenoh_config


def exit_process(rc: int) -> None:
    """End a service process with exit code ``rc`` without the interpreter's teardown (its ``__main__``'s last call).

    Everything a service writes is written and closed, and its session closed, when its ``main`` returns; what
    the interpreter then does (freeing every object and module, joining nothing that matters) took 0.3-0.5 s
    per process at the end of a bench (the evaluator, the matchers, the map service: measured 2026-12-24), and
    the launcher waits for their exit codes. The logs and the standard streams are flushed first.
    """
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken pipe: nothing left to say
            pass
    os._exit(rc if isinstance(rc, int) else 1)


#: Counters of the messages a runtime refuses besides the malformed ones (they appear in every status).
REJECTIONS = ("dropped_nonfinite", "rejected_time", "ignored_foreign", "refused_status")
#: Each kind of refusal is logged this many times, then once per this many.
_LOG_FIRST, _LOG_EVERY = 5, 1000


class RunClock:
    """The plausible times of validity of a run: ``lo_ns <= t_ns <= hi_ns`` [ns on the run clock]."""

    def __init__(self, lo_ns: int, hi_ns: int):
        if not lo_ns <= hi_ns:
            raise ValueError(f"run clock window must have lo_ns <= hi_ns, got {lo_ns} > {hi_ns}")
        self.lo_ns, self.hi_ns = int(lo_ns), int(hi_ns)

    def admits(self, msg) -> bool:
        """True for a message without a time of validity, or one inside the window (a batch: all its epochs)."""
        t_ns = getattr(msg, "t_ns", None)
        if type(t_ns) is tuple:  # an epoch batch: increasing times, so its ends decide
            return self.lo_ns <= t_ns[0] and t_ns[-1] <= self.hi_ns
        return t_ns is None or self.lo_ns <= t_ns <= self.hi_ns

    def __repr__(self) -> str:
        return f"RunClock({self.lo_ns}, {self.hi_ns})"


def new_instance_id(service: str) -> str:
    """A bus-unique instance id ``<service>-<pid>-<8 hex>``."""
    return f"{keys.check_chunk(service, 'service')}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


# ------------------------------------------------------------------ runtime
class BusPublisher:
    """A declared zenoh publisher that encodes messages and counts what it puts.

    Obtained from :meth:`ServiceRuntime.publisher`.
    """

    def __init__(self, runtime: "ServiceRuntime", key: str, pub: zenoh.Publisher):
        self.runtime = runtime
        self.key = key
        self._pub = pub

    def put(self, payload: Message | bytes) -> None:
        """Publish a message (encoded with ``messages.codec.encode``) or raw bytes."""
        data = encode(payload) if isinstance(payload, Message) else bytes(payload)
        self._pub.put(data)
        self.runtime._count("published")

    def has_subscribers(self) -> bool:
        """True when at least one subscriber on the bus matches this publisher's key."""
        return bool(self._pub.matching_status.matching)

    def wait_for_subscribers(self, timeout_s: float, *, poll_s: float = 0.02) -> bool:
        """Wait until a matching subscriber is known (True) or ``timeout_s`` [s] passes (False).

        A subscriber declared elsewhere reaches this session asynchronously; what is
        put before that is not delivered to it.
        """
        deadline = time.monotonic() + timeout_s
        while not self.has_subscribers():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            time.sleep(min(poll_s, left))
        return True

    def undeclare(self) -> None:
        """Undeclare this publisher (also done when the runtime closes)."""
        self.runtime._undeclare(self)


class ServiceRuntime:
    """The zenoh session of one service process, with its token, counters and stop signal.

    Parameters
    ----------
    service : str
        Service name (one key chunk), e.g. "router", "matcher".
    config : zenoh.Config, optional
        Session config; default ``zenoh_config()`` (peer on loopback, no multicast).
    instance : str, optional
        Instance id, unique on the bus; default :func:`new_instance_id`.
    run_id : str
        Run the service belongs to ("" for run-independent services).
    handle_signals : bool
        Install SIGTERM / SIGINT handlers setting :attr:`stop_requested` (only
        possible in the main thread; skipped elsewhere). Restored on exit.
    logger : logging.Logger, optional
        Default ``gravnav.services.<service>``.
    announce : bool
        Declare the liveliness token when the session opens (default). A service
        that must first load data or declare its subscribers passes False and calls
        :meth:`announce` when it is ready: the token then means "ready".

    Attributes
    ----------
    session : zenoh.Session
        The open session (inside the ``with`` block).
    stop_requested : threading.Event
        Set by SIGTERM / SIGINT or :meth:`request_stop`.
    tracker : SequenceTracker
        Sequence accounting of every decoded received message.
    stamper : Stamper
        Header filler for this instance's outgoing messages.
    """

    def __init__(
        self,
        service: str,
        *,
        config: zenoh.Config | None = None,
        instance: str | None = None,
        run_id: str = "",
        handle_signals: bool = True,
        logger: logging.Logger | None = None,
        announce: bool = True,
    ):
        self.service = keys.check_chunk(service, "service")
        self.instance = keys.check_chunk(instance, "instance id") if instance is not None else new_instance_id(service)
        self.run_id = run_id
        self._config = config
        self.handle_signals = handle_signals
        self.log = logger or logging.getLogger(f"gravnav.services.{self.service}")
        self.stop_requested = threading.Event()
        self.tracker = SequenceTracker()
        self.stamper = Stamper(run_id=run_id, publisher=self.instance)
        self.session: zenoh.Session | None = None
        self._token = None
        self._entities: list = []  # publishers and subscribers, in declaration order
        self._lock = threading.Lock()
        self._counts = {"received": 0, "published": 0, "dropped_malformed": 0, "handler_errors": 0,
                        **{name: 0 for name in REJECTIONS}}
        self.run_clock: RunClock | None = None
        self._old_handlers: dict = {}
        self.last_signal: int | None = None
        self._announce_on_open = announce

    # -- lifecycle
    def __enter__(self) -> "ServiceRuntime":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:
        """Open the session, declare the liveliness token, install the signal handlers."""
        if self.session is not None:
            raise RuntimeError("ServiceRuntime already open")
        if self.handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old_handlers[sig] = signal.signal(sig, self._on_signal)
        t0 = time.perf_counter()
        try:
            self.session = zenoh.open(self._config if self._config is not None else zenoh_config())
            if self._announce_on_open:
                self.announce()
        except BaseException:
            self.close()
            raise
        log_event(
            self.log,
            "session_open",
            service=self.service,
            instance=self.instance,
            zid=str(self.session.zid()),
            open_ms=f"{(time.perf_counter() - t0) * 1e3:.1f}",
        )

    def close(self) -> None:
        """Undeclare publishers, subscribers and the token, close the session, restore signals."""
        for ent in reversed(self._entities):
            self._safe_undeclare(ent)
        self._entities.clear()
        if self._token is not None:
            self._safe_undeclare(self._token)
            self._token = None
        if self.session is not None:
            try:
                self.session.close()
            except Exception as exc:  # pragma: no cover - zenoh internal failure
                log_event(self.log, "session_close_error", logging.WARNING, error=repr(exc))
            self.session = None
            log_event(self.log, "session_closed", service=self.service, instance=self.instance, **self.counters)
        for sig, old in self._old_handlers.items():
            signal.signal(sig, old)
        self._old_handlers.clear()

    def announce(self) -> None:
        """Declare the liveliness token ``gravnav/alive/<service>/<id>`` (once)."""
        session = self._require_open()
        if self._token is None:
            self._token = session.liveliness().declare_token(keys.alive(self.service, self.instance))
            log_event(self.log, "announced", service=self.service, instance=self.instance)

    def _safe_undeclare(self, ent) -> None:
        obj = ent._pub if isinstance(ent, BusPublisher) else ent
        try:
            obj.undeclare()
        except Exception as exc:  # already undeclared, or session gone
            log_event(self.log, "undeclare_error", logging.DEBUG, error=repr(exc))

    def _undeclare(self, ent) -> None:
        with self._lock:
            if ent in self._entities:
                self._entities.remove(ent)
            else:
                return
        self._safe_undeclare(ent)

    def _on_signal(self, signum, frame) -> None:
        # Only set the event here: logging from a signal handler can deadlock on the handler lock.
        if signum == signal.SIGINT and self.stop_requested.is_set():
            raise KeyboardInterrupt  # a second Ctrl-C while stopping: give up waiting
        self.last_signal = signum
        self.stop_requested.set()

    def request_stop(self) -> None:
        """Set :attr:`stop_requested` (as a signal would)."""
        self.stop_requested.set()

    def _require_open(self) -> zenoh.Session:
        if self.session is None:
            raise RuntimeError("ServiceRuntime is not open (use it as a context manager)")
        return self.session

    # -- counters
    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n

    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to counter ``name`` (a new name starts at 0); counters appear in the status."""
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + n

    @property
    def counters(self) -> dict[str, int]:
        """Snapshot: received, published, dropped_malformed, gaps, handler_errors."""
        with self._lock:
            out = dict(self._counts)
            out["gaps"] = self.tracker.gaps
        return out

    # -- publishing and subscribing
    def publisher(
        self,
        key: str,
        *,
        congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.BLOCK,
        reliability: zenoh.Reliability = zenoh.Reliability.RELIABLE,
        express: bool = False,
        remote_only: bool = False,
    ) -> BusPublisher:
        """Declare a publisher on ``key``: reliable with congestion control BLOCK by default.

        ``remote_only``: never delivered to this session's own subscribers.
        """
        session = self._require_open()
        pub = session.declare_publisher(key, congestion_control=congestion_control, reliability=reliability, express=express,
                                        allowed_destination=zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY)
        bp = BusPublisher(self, key, pub)
        with self._lock:
            self._entities.append(bp)
        log_event(self.log, "publisher_declared", key=key)
        return bp

    def subscribe(
        self,
        key: str,
        handler: Callable,
        *,
        expected: type | tuple[type, ...] | None = None,
        raw: bool = False,
        publishers=None,
    ) -> zenoh.Subscriber:
        """Declare a callback subscriber on ``key``.

        With ``raw=False`` (default) each payload is decoded strictly
        (``messages.codec.decode(payload, expected)``), checked against
        ``publishers`` and :attr:`run_clock`, its sequence number tracked, and
        ``handler(message)`` called. With ``raw=True`` ``handler(payload: bytes,
        key: str)`` gets the raw bytes and may itself raise ``DecodeError``.

        ``publishers``: a container of publisher ids (a set, or any object with
        ``__contains__``); a message of any other publisher is counted in
        ``ignored_foreign`` and not handled. None admits every publisher.

        A payload that fails to decode (``DecodeError``, from the runtime or the raw
        handler) is counted in ``dropped_malformed`` (a non-finite value also in
        ``dropped_nonfinite``) and logged, never raised; a message outside the run
        clock is counted in ``rejected_time``; any other exception of the handler is
        counted in ``handler_errors`` and logged. Handlers run on zenoh threads: keep
        them short and thread-safe.
        """
        session = self._require_open()

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            data = sample.payload.to_bytes()
            self._count("received")
            try:
                if raw:
                    handler(data, str(sample.key_expr))
                    return
                msg = decode(data, expected)
                if publishers is not None and msg.publisher not in publishers:
                    return self._refuse("ignored_foreign", sample, publisher=msg.publisher, kind=msg.KIND)
                clock = self.run_clock
                if clock is not None and not clock.admits(msg):
                    return self._refuse("rejected_time", sample, publisher=msg.publisher, t_ns=msg.t_ns)
                with self._lock:
                    self.tracker.track(msg)
                handler(msg)
            except DecodeError as exc:
                self._count("dropped_malformed")
                if isinstance(exc, NonFiniteDecodeError):
                    self._count("dropped_nonfinite")
                log_event(self.log, "dropped_malformed", logging.WARNING, key=str(sample.key_expr), bytes=len(data), error=str(exc)[:200])
            except Exception as exc:
                self._count("handler_errors")
                log_event(self.log, "handler_error", logging.ERROR, key=str(sample.key_expr), error=repr(exc)[:200])

        sub = session.declare_subscriber(key, on_sample)
        with self._lock:
            self._entities.append(sub)
        log_event(self.log, "subscriber_declared", key=key, raw=raw)
        return sub

    def _refuse(self, counter: str, sample: zenoh.Sample, **fields) -> None:
        """Count a message refused by the run's rules; log the first few of each kind, then one in many."""
        with self._lock:
            n = self._counts[counter] = self._counts[counter] + 1
        if n <= _LOG_FIRST or n % _LOG_EVERY == 0:
            log_event(self.log, counter, logging.WARNING, key=str(sample.key_expr), count=n, **fields)

    def queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> zenoh.Queryable:
        """Declare a callback queryable on ``key``; undeclared when the runtime closes.

        An exception of ``handler`` is counted in ``handler_errors``, logged, and
        answered with ``reply_err`` (the querier gets an error, never silence).
        """
        session = self._require_open()

        def on_query(query: zenoh.Query) -> None:
            self._count("received")
            try:
                handler(query)
            except Exception as exc:
                self._count("handler_errors")
                log_event(self.log, "handler_error", logging.ERROR, key=str(query.key_expr), error=repr(exc)[:200])
                try:
                    query.reply_err(f"internal error: {exc!r}"[:500].encode())
                except Exception:  # the query may already be answered or dropped
                    pass

        q = session.declare_queryable(key, on_query)
        with self._lock:
            self._entities.append(q)
        log_event(self.log, "queryable_declared", key=key)
        return q

    def adopt(self, entity):
        """Undeclare ``entity`` (a subscriber, queryable, ... declared on :attr:`session`) when the runtime closes."""
        with self._lock:
            self._entities.append(entity)
        return entity

    def unsubscribe(self, sub: zenoh.Subscriber) -> None:
        """Undeclare a subscriber made by :meth:`subscribe`."""
        self._undeclare(sub)

    # -- status
    def status_message(self, state: str, detail: dict | None = None) -> ServiceStatus:
        """A ``ServiceStatus`` with this runtime's counters and the next status seq."""
        c = self.counters
        return self.stamper.make(
            ServiceStatus,
            service=self.service,
            state=state,
            received=c["received"],
            published=c["published"],
            dropped_malformed=c["dropped_malformed"],
            gaps=c["gaps"],
            detail={"instance": self.instance, "handler_errors": c["handler_errors"],
                    **{name: c[name] for name in REJECTIONS}, **(detail or {})},
        )

    def wait_stop(self, timeout_s: float | None = None) -> bool:
        """Block until stop is requested (True) or ``timeout_s`` passes (False).

        Waits in short slices so the main thread keeps running Python signal handlers.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.stop_requested.is_set():
            left = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            if left <= 0:
                return False
            self.stop_requested.wait(left)
        return True
