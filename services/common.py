"""What every gravnav service shares: zenoh arguments and config, the session runtime, logs.

A service is ``main(argv)``: parse the arguments (:func:`add_zenoh_args` adds the
zenoh block of the zenoh-python examples), build the config (:func:`zenoh_config`),
then run inside a :class:`ServiceRuntime`::

    with ServiceRuntime("matcher", config=zenoh_config_from_args(args), run_id=run) as rt:
        pub = rt.publisher(keys.fix(run, "pf"))
        rt.subscribe(keys.sensor_gravity(run), on_gravity, expected=GravitySample)
        rt.stop_requested.wait()

The runtime opens the session, declares the liveliness token
``gravnav/alive/<service>/<id>``, turns SIGTERM / SIGINT into ``stop_requested``,
decodes what it receives strictly (``messages.codec``), drops and counts malformed
payloads instead of raising, counts sequence gaps (``messages.sequence``), and on
exit undeclares everything and closes the session (a callback subscriber left
declared keeps a process alive at exit).

Network defaults stay on the loopback: multicast scouting is off unless asked for,
and a peer or router given no ``--listen`` (and no config file) listens on
``tcp/127.0.0.1:0`` / ``tcp/127.0.0.1:7447`` instead of zenoh's all-interfaces default.

Logs are one line per event on stderr, ``key=value`` pairs (:func:`log_event`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
import uuid
from typing import Callable, Iterable

import zenoh

from messages import keys
from messages.codec import DecodeError, decode, encode
from messages.sequence import SequenceTracker, Stamper
from messages.types import Message, ServiceStatus

MODES = ("peer", "client", "router")
#: Listen endpoint used when none is given, by mode (loopback only).
DEFAULT_LISTEN = {"peer": "tcp/127.0.0.1:0", "router": "tcp/127.0.0.1:7447"}

_log = logging.getLogger("gravnav.services")


# ------------------------------------------------------------------ logging
def _fmt_value(v) -> str:
    s = str(v)
    if s == "" or any(c.isspace() or c in '"=' for c in s):
        return json.dumps(s)
    return s


def format_fields(**fields) -> str:
    """``k1=v1 k2=v2 ...`` with values containing spaces, quotes or ``=`` JSON-quoted."""
    return " ".join(f"{k}={_fmt_value(v)}" for k, v in fields.items())


def log_event(logger: logging.Logger, event: str, level: int = logging.INFO, **fields) -> None:
    """Log one event as a single ``event=NAME k=v ...`` line."""
    if logger.isEnabledFor(level):
        logger.log(level, "%s", format_fields(event=event, **fields))


def setup_logging(level: int | str = logging.INFO) -> None:
    """Log to stderr, one line per record: ``ts=... level=... logger=... event=... k=v``.

    Idempotent: a second call only changes the level.
    """
    root = logging.getLogger("gravnav")
    root.setLevel(level)
    if not any(getattr(h, "_gravnav", False) for h in root.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("ts=%(asctime)s level=%(levelname)s logger=%(name)s %(message)s"))
        handler._gravnav = True  # type: ignore[attr-defined]
        root.addHandler(handler)
        root.propagate = False
        # zenoh's own (Rust) log goes to stderr too, at the level RUST_LOG asks for (errors only by default)
        zenoh.init_log_from_env_or("error")


# ------------------------------------------------------------------ arguments and config
def add_zenoh_args(parser: argparse.ArgumentParser, *, default_mode: str = "peer") -> argparse.ArgumentParser:
    """Add the zenoh block (as in the zenoh-python examples) to ``parser``.

    ``--mode {peer,client,router}``, ``--connect ENDPOINT`` (repeatable), ``--listen
    ENDPOINT`` (repeatable), ``--config FILE`` (json5 zenoh config), and
    ``--multicast-scouting`` / ``--no-multicast-scouting`` (off by default).
    """
    group = parser.add_argument_group("zenoh")
    group.add_argument("--mode", "-m", choices=MODES, default=default_mode, help=f"zenoh session mode (default {default_mode})")
    group.add_argument(
        "--connect", "-e", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)"
    )
    group.add_argument(
        "--listen", "-l", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable)"
    )
    group.add_argument("--config", "--zenoh-config", "-c", dest="zenoh_config", metavar="FILE", default=None, help="zenoh json5 config file")
    group.add_argument(
        "--no-multicast-scouting",
        dest="multicast_scouting",
        action="store_false",
        default=False,
        help="disable multicast scouting (the default)",
    )
    group.add_argument(
        "--multicast-scouting", dest="multicast_scouting", action="store_true", help="enable zenoh multicast scouting"
    )
    return parser


def zenoh_config(
    mode: str = "peer",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    config_file: str | os.PathLike | None = None,
    multicast: bool = False,
) -> zenoh.Config:
    """A zenoh config: ``config_file`` (if any) overridden by the explicit arguments.

    Parameters
    ----------
    mode : str
        "peer", "client" or "router".
    connect, listen : iterable of str
        Endpoints (``tcp/HOST:PORT`` ...). With no ``listen`` and no config file, a
        peer listens on ``tcp/127.0.0.1:0`` and a router on ``tcp/127.0.0.1:7447``.
    config_file : path, optional
        json5 zenoh configuration file.
    multicast : bool
        Enable multicast scouting (off by default).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")
    connect, listen = list(connect), list(listen)
    for name, eps in (("connect", connect), ("listen", listen)):
        for ep in eps:
            if not isinstance(ep, str) or "/" not in ep:
                raise ValueError(f"{name} endpoint must look like proto/address, got {ep!r}")
    conf = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif config_file is None and mode in DEFAULT_LISTEN:
        conf.insert_json5("listen/endpoints", json.dumps([DEFAULT_LISTEN[mode]]))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    return conf


def zenoh_config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """:func:`zenoh_config` from the attributes set by :func:`add_zenoh_args`."""
    return zenoh_config(args.mode, args.connect, args.listen, args.zenoh_config, args.multicast_scouting)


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
        self._counts = {"received": 0, "published": 0, "dropped_malformed": 0, "handler_errors": 0}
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
    ) -> BusPublisher:
        """Declare a publisher on ``key``: reliable with congestion control BLOCK by default."""
        session = self._require_open()
        pub = session.declare_publisher(key, congestion_control=congestion_control, reliability=reliability, express=express)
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
    ) -> zenoh.Subscriber:
        """Declare a callback subscriber on ``key``.

        With ``raw=False`` (default) each payload is decoded strictly
        (``messages.codec.decode(payload, expected)``), its sequence number tracked,
        and ``handler(message)`` called. With ``raw=True`` ``handler(payload: bytes,
        key: str)`` gets the raw bytes and may itself raise ``DecodeError``.

        A payload that fails to decode (``DecodeError``, from the runtime or the raw
        handler) is counted in ``dropped_malformed`` and logged, never raised; any
        other exception of the handler is counted in ``handler_errors`` and logged.
        Handlers run on zenoh threads: keep them short and thread-safe.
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
                with self._lock:
                    self.tracker.track(msg)
                handler(msg)
            except DecodeError as exc:
                self._count("dropped_malformed")
                log_event(self.log, "dropped_malformed", logging.WARNING, key=str(sample.key_expr), bytes=len(data), error=str(exc)[:200])
            except Exception as exc:
                self._count("handler_errors")
                log_event(self.log, "handler_error", logging.ERROR, key=str(sample.key_expr), error=repr(exc)[:200])

        sub = session.declare_subscriber(key, on_sample)
        with self._lock:
            self._entities.append(sub)
        log_event(self.log, "subscriber_declared", key=key, raw=raw)
        return sub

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
            detail={"instance": self.instance, "handler_errors": c["handler_errors"], **(detail or {})},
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


# ------------------------------------------------------------------ liveliness
def alive_services(session: zenoh.Session, timeout_s: float = 1.0) -> dict[str, set[str]]:
    """Instances with a liveliness token now, by service name (one liveliness query)."""
    found: dict[str, set[str]] = {}
    for reply in session.liveliness().get(keys.alive_all(), timeout=max(timeout_s, 0.01)):
        if reply.ok is None:
            continue
        try:
            service, instance = keys.parse_alive(str(reply.ok.key_expr))
        except ValueError:
            continue
        found.setdefault(service, set()).add(instance)
    return found


def wait_for_liveliness(
    session: zenoh.Session | ServiceRuntime, services: list[str], timeout_s: float, *, poll_s: float = 0.1
) -> bool:
    """Wait until every named service has at least one liveliness token.

    Parameters
    ----------
    session : zenoh.Session or ServiceRuntime
        Session to query from.
    services : list of str
        Service names (the ``<service>`` chunk of ``gravnav/alive/<service>/<id>``).
    timeout_s : float
        Give up after this long [s].
    poll_s : float
        Pause between liveliness queries [s].

    Returns
    -------
    bool
        True when all were seen before the timeout.
    """
    if isinstance(session, ServiceRuntime):
        session = session._require_open()
    wanted = set(services)
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        seen = alive_services(session, timeout_s=min(1.0, max(left, 0.05)))
        if wanted <= set(seen):
            return True
        left = deadline - time.monotonic()
        if left <= 0:
            _log.debug("%s", format_fields(event="liveliness_timeout", missing=",".join(sorted(wanted - set(seen)))))
            return False
        time.sleep(min(poll_s, left))
