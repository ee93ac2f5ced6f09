"""The recorder service: every message of a run into one MCAP file.

Subscribes (raw) to ``gravnav/<run>/**`` and writes each payload, byte for byte,
to the MCAP channel of its key (``services/files/mcap_writer.py`` describes the file). Each
payload is decoded strictly on arrival (``messages.codec.decode``) to learn its
kind and header: a malformed payload is counted in ``dropped_malformed``, logged
and not written; sequence numbers are tracked per (kind, publisher) and gaps
counted (an ``end_of_stream`` control adds the tail it announces but never came).

The zenoh callback only decodes and enqueues; a writer thread drains a bounded
queue into the file and reports how far it has got on
``gravnav/<run>/progress/recorder/<id>`` (flow control: unpaced, the source never
runs more than a window of epochs ahead of it). The consumers' ``progress``
messages are flow-control chatter, not part of the session: counted
(``progress_seen``), not recorded (a full queue blocks the callback, so nothing is dropped: with
reliable BLOCK publishers the back-pressure reaches the source). The writer
flushes finished chunks at least every ``--flush-interval`` seconds and every
:data:`FLUSH_EVERY_EPOCHS` epochs, and reports as its progress only what it has
flushed, so a killed recorder leaves a prefix that ``gravnav mcap recover`` turns
into a valid file, and (unpaced, on credit) the source is never more than a
credit window beyond that prefix.

A recorder started again for the same run (the bench restarts a recorder that
died) finds ``--out`` holding this run's session and goes on in its next segment
(``session-1.mcap``, ``session-2.mcap``, ...: ``services.files.segments``, read as
one session by ``gravnav mcap info``, ``gravnav replay`` and the evaluator); it
recovers the segments its predecessor left unfinished (a file of another run is
overwritten, as ever).

With ``--foxglove`` the file also gets the Foxglove views of the run
(``services/files/foxglove.py``): JSON LocationFix / PosesInFrame channels of truth, INS
and every matcher's fixes, and the map and its suitability as two ``foxglove.Grid``
messages. For them the recorder, once subscribed and before it announces, asks
the source for the run description and the map service for the run's map
(within ``--foxglove-timeout`` seconds); without a run description or a map it
logs why and records PosesInFrame channels only, and a map without geographic
frame (the synthetic presets) gives no LocationFix channels. The grids are queued
ahead of every message that arrives after that point; a message whose position is
not finite is counted in ``foxglove_skipped``.

The liveliness token is declared once the subscriber is. The recorder stops on
SIGTERM / SIGINT, or after a ``shutdown`` control on ``gravnav/<run>/control``
once nothing has arrived for :data:`QUIET_S` (at most ``--grace`` seconds: in-flight
messages land); it then closes the
file (indexed, with summary), publishes a final ``ServiceStatus`` (state "done")
on ``gravnav/<run>/status/recorder`` with the counts per kind and the gaps in its
detail, logs a summary line and exits 0 (1 when the file could not be written, or
the zenoh session not opened; 2 for bad arguments, with a one-line error).

Command line::

    python -m services.recorder --run RUN --out session.mcap --connect tcp/127.0.0.1:7447 [--foxglove]
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import queue
import sys
import threading
import time
from pathlib import Path
from typing import NamedTuple

import zenoh

from messages import keys
from messages.codec import decode
from messages.sequence import SequenceTracker
from messages.types import MESSAGE_BY_KIND, Control, ServiceStatus
from services.files.foxglove import FoxgloveConverter, FoxgloveRecord, schema_bytes
from services.files.mcap_reader import has_footer
from services.files.mcap_writer import DEFAULT_CHUNK_SIZE, McapSessionWriter
from services.files.segments import next_segment, segment_path
from services.runtime.flow_control import ProgressReporter
from services.runtime.foxglove_feed import prepare_foxglove
from services.runtime.logs import log_event, setup_logging
from services.runtime.service import ServiceRuntime, exit_process
from services.runtime.zenoh_config import add_zenoh_args, zenoh_config_from_args

SERVICE = "recorder"
#: Default longest drain time after a ``shutdown`` control [s].
DEFAULT_GRACE_S = 0.5
#: The drain after ``shutdown`` ends early once no payload has arrived for this long [s]: on loopback what was
#: published before the shutdown lands within milliseconds (in the bench nothing is recorded after it; the fixed
#: 0.5 s were 3-4 % of the unpaced bench's wall time).
QUIET_S = 0.1
#: Default bound of the callback-to-writer queue [messages]: about 20 s of the unpaced bench (~2 500 messages/s,
#: ~1 kB each held), so a disk that stalls for seconds (writeback after heavy IO) is absorbed here instead of
#: blocking zenoh's reader, the router and, after zenoh's 5-s BLOCK wait, closing a link.
DEFAULT_QUEUE_SIZE = 50_000
#: Default longest time between two flushes of the file [s].
DEFAULT_FLUSH_INTERVAL_S = 1.0
#: Flush at least every this many INS epochs written: the progress reported is what is flushed, so this must stay
#: well within the source's credit window (``services.runtime.flow_control.CREDIT_WINDOW_EPOCHS``).
FLUSH_EVERY_EPOCHS = 50
#: Time left to the final status to leave the session before it closes [s].
STATUS_LINGER_S = 0.2
#: Default wait for the run description and the map with ``--foxglove`` [s].
DEFAULT_FOXGLOVE_TIMEOUT_S = 60.0

_STOP = object()


class _FoxgloveStart(NamedTuple):
    """Queue item: convert every later message with ``converter``; write ``records`` first."""

    converter: FoxgloveConverter
    records: list[FoxgloveRecord]
    enqueued_ns: int


class Recorder:
    """Decodes, accounts for and queues payloads; a writer thread puts them in the file.

    Parameters
    ----------
    writer : McapSessionWriter
        The open output.
    run : str
        Run id (the control key watched for ``shutdown``).
    queue_size : int
        Bound of the queue between callbacks and the writer thread [messages].
    flush_interval_s : float
        Longest time between two flushes of written data to the file [s].
    log : logging.Logger
        Logger for the writer thread's events.
    """

    def __init__(self, writer: McapSessionWriter, run: str, *, queue_size: int, flush_interval_s: float, log: logging.Logger,
                 progress: ProgressReporter | None = None):
        self.writer = writer
        self.progress = progress  # flow control: how far the file has got (reported by the writer thread)
        self.ins_written = 0
        self._unflushed: tuple[int, int] | None = None  # (INS epochs written, t_ns of the last) not yet flushed
        self.flushed_epochs = 0
        self.progress_seen = 0  # the consumers' progress messages: seen, not recorded
        self.control_key = keys.control(run)
        self.progress_prefix = keys.progress_all(run).removesuffix("*/*")  # gravnav/<run>/progress/
        self.flush_interval_s = flush_interval_s
        self.log = log
        self.tracker = SequenceTracker()
        self.counts: dict[str, int] = {}  # written, per kind
        self.shutdown_seen = threading.Event()
        self.last_payload_at = time.monotonic()  # when the last payload arrived (the drain after shutdown)
        self.write_error: str | None = None
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._thread = threading.Thread(target=self._drain, name="recorder-writer", daemon=True)
        self._accepting = True
        self._eos: list[Control] = []
        self.queue_high_water = 0
        self.foxglove: FoxgloveConverter | None = None  # set by the writer thread at the _FoxgloveStart item
        self.foxglove_counts: dict[str, int] | None = None

    def start(self) -> None:
        self._thread.start()

    # -- zenoh callback side
    def on_payload(self, data: bytes, key: str) -> None:
        """Raw subscriber handler: decode strictly (DecodeError = malformed, counted by the runtime), enqueue."""
        recv_ns = time.time_ns()
        self.last_payload_at = time.monotonic()
        if key.startswith(self.progress_prefix):  # flow-control chatter of the consumers, not part of the session:
            with self._lock:                      # counted, never decoded (3 842 of the 8-h bench's messages)
                self.progress_seen += 1
            return
        msg = decode(data)
        with self._lock:
            if not self._accepting:
                return
            if msg.KIND == "progress":  # one on another key: not part of the session either
                self.progress_seen += 1
                return
            self.tracker.track(msg)
            if isinstance(msg, Control):
                if msg.command == "end_of_stream":
                    self._eos.append(msg)
                elif msg.command == "shutdown" and key == self.control_key:
                    self.shutdown_seen.set()
        self._queue.put((key, data, msg, recv_ns))  # blocks when full: never drops
        depth = self._queue.qsize()
        if depth > self.queue_high_water:
            self.queue_high_water = depth

    def start_foxglove(self, converter: FoxgloveConverter, records: list[FoxgloveRecord]) -> None:
        """Write ``records`` (the grids) next, and the Foxglove views of every message queued after them."""
        with self._lock:
            self.foxglove_counts = {"written": 0, "skipped": 0, "grids": len(records)}
        self._queue.put(_FoxgloveStart(converter, list(records), time.time_ns()))

    # -- writer thread
    def _write_message(self, key: str, data: bytes, msg, log_ns: int) -> None:
        self.writer.write(key, data, msg.KIND, log_ns, msg.stamp_ns, msg.seq)
        with self._lock:
            self.counts[msg.KIND] = self.counts.get(msg.KIND, 0) + 1
        if msg.KIND == "ins":
            self.ins_written += 1
            self._unflushed = (self.ins_written, msg.t_ns)
        elif msg.KIND == "ins_batch":  # an epoch batch: its epochs count
            self.ins_written += len(msg.t_ns)
            self._unflushed = (self.ins_written, msg.t_ns[-1])
        if self.foxglove is not None:
            self._write_foxglove(self._convert(msg), log_ns, msg.stamp_ns, msg.seq)

    def _write_foxglove(self, records: list[FoxgloveRecord], log_ns: int, publish_ns: int, seq: int) -> None:
        for rec in records:
            self.writer.write_json(rec.topic, rec.schema, schema_bytes(rec.schema), rec.data, log_ns, publish_ns, seq)
        with self._lock:
            self.foxglove_counts["written"] += len(records)

    def _convert(self, msg) -> list[FoxgloveRecord]:
        """The Foxglove records of ``msg``; a message that cannot be converted is counted, never fatal."""
        try:
            return self.foxglove.convert(msg)
        except Exception as exc:  # ValueError: a NaN position or a negative t_ns; anything else: a bug
            with self._lock:
                skipped = self.foxglove_counts["skipped"] = self.foxglove_counts["skipped"] + 1
            if skipped == 1 or not isinstance(exc, ValueError):
                log_event(self.log, "foxglove_skipped", logging.WARNING, kind=msg.KIND, seq=msg.seq, error=repr(exc)[:200])
            return []

    def _guarded(self, write, *args) -> bool:
        """``write(*args)`` unless the file already failed; True when it was written."""
        if self.write_error is not None:
            return False
        try:
            write(*args)
            return True
        except Exception as exc:  # disk full, ...: keep draining so callbacks never block forever
            self.write_error = repr(exc)[:200]
            log_event(self.log, "write_error", logging.ERROR, error=self.write_error)
            return False

    def _drain(self) -> None:
        last_flush = time.monotonic()
        last_log_ns = 0  # log times never go back in write order, so log-time order is arrival order
        dirty = False
        while True:
            try:
                item = self._queue.get(timeout=self.flush_interval_s / 2)
            except queue.Empty:
                item = None
                if self.progress is not None:
                    self.progress.tick()
            if item is _STOP:
                return
            if isinstance(item, _FoxgloveStart):
                self.foxglove = item.converter
                last_log_ns = max(item.enqueued_ns, last_log_ns)
                dirty |= self._guarded(self._write_foxglove, item.records, last_log_ns, last_log_ns, 0)
            elif item is not None:
                key, data, msg, recv_ns = item
                last_log_ns = max(recv_ns, last_log_ns)
                dirty |= self._guarded(self._write_message, key, data, msg, last_log_ns)
            if dirty and self._flush_due(last_flush):
                self._guarded(self.writer.flush)
                last_flush, dirty = time.monotonic(), False
                self._flushed()

    def _flush_due(self, last_flush: float) -> bool:
        epochs = self.ins_written - self.flushed_epochs
        return time.monotonic() - last_flush >= self.flush_interval_s or epochs >= FLUSH_EVERY_EPOCHS

    def _flushed(self) -> None:
        """What is flushed is safe from a SIGKILL: report it as this recorder's progress."""
        if self._unflushed is not None and self.progress is not None:
            self.progress.handled(*self._unflushed)
        self._unflushed, self.flushed_epochs = None, self.ins_written

    def stop(self, timeout_s: float = 30.0) -> None:
        """Stop accepting, let the writer thread write what is queued, and join it."""
        with self._lock:
            self._accepting = False
        self._queue.put(_STOP)
        self._thread.join(timeout_s)

    def gaps_with_announced_tails(self) -> SequenceTracker:
        """The tracker after counting the tails announced by ``end_of_stream`` controls."""
        with self._lock:
            for msg in self._eos:
                for kind, last in msg.detail.items():
                    if kind in MESSAGE_BY_KIND and type(last) is int and last >= 0:
                        self.tracker.end_of_stream(kind, msg.publisher, last)
            self._eos.clear()
            return self.tracker

    def detail(self) -> dict:
        """Flat status detail: ``count_<kind>``, ``gaps_<kind>``, late, duplicates, queue high water."""
        tracker = self.gaps_with_announced_tails()
        with self._lock:
            out: dict = {f"count_{k}": n for k, n in sorted(self.counts.items())}
            gaps: dict[str, int] = {}
            for (kind, _pub), st in tracker.streams().items():
                gaps[kind] = gaps.get(kind, 0) + st.gaps
            out.update({f"gaps_{k}": n for k, n in sorted(gaps.items())})
            out["written"] = sum(self.counts.values())
            out["streams"] = len(tracker.streams())
            out["late"] = tracker.late
            out["duplicates"] = tracker.duplicates
            out["queue_high_water"] = self.queue_high_water
            out["progress_seen"] = self.progress_seen
            if self.foxglove_counts is not None:
                out.update({f"foxglove_{k}": n for k, n in self.foxglove_counts.items()})
        if self.write_error:
            out["write_error"] = self.write_error
        return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m services.recorder", description="Record every message of a gravnav run into an MCAP file.",
        epilog="example:\n  gravnav serve recorder --run RUN --out runs/RUN/session.mcap --mode client --connect tcp/127.0.0.1:7447",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--run", required=True, help="run id to record (gravnav/<run>/**)")
    parser.add_argument("--out", required=True, type=Path,
                        help="output MCAP file (overwritten; one holding this run's session goes on in a next segment)")
    parser.add_argument("--id", dest="instance", default=None, help="instance id (default recorder-<pid>-<hex>)")
    parser.add_argument("--grace", type=float, default=DEFAULT_GRACE_S, help=f"longest drain time after shutdown; it ends once nothing has arrived for {QUIET_S:g} s [s] "
                        f"(default {DEFAULT_GRACE_S})")
    parser.add_argument("--queue-size", type=int, default=DEFAULT_QUEUE_SIZE, help=f"writer queue bound [messages] (default {DEFAULT_QUEUE_SIZE})")
    parser.add_argument(
        "--flush-interval", type=float, default=DEFAULT_FLUSH_INTERVAL_S, help=f"longest time between file flushes [s] (default {DEFAULT_FLUSH_INTERVAL_S})"
    )
    parser.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK_SIZE, help=f"MCAP chunk size [bytes] (default {DEFAULT_CHUNK_SIZE})")
    parser.add_argument(
        "--foxglove", action="store_true", help="also write Foxglove JSON channels: LocationFix, PosesInFrame, the map as Grid"
    )
    parser.add_argument(
        "--foxglove-timeout", type=float, default=DEFAULT_FOXGLOVE_TIMEOUT_S,
        help=f"with --foxglove: wait this long for the run description and the map [s] (default {DEFAULT_FOXGLOVE_TIMEOUT_S:g})",
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    add_zenoh_args(parser)
    return parser


def _check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    try:
        keys.everything(args.run)
    except ValueError as exc:
        parser.error(f"--run: {exc}")
    for name, value, ok in (
        ("--grace", args.grace, args.grace >= 0),
        ("--queue-size", args.queue_size, args.queue_size > 0),
        ("--flush-interval", args.flush_interval, args.flush_interval > 0),
        ("--chunk-size", args.chunk_size, args.chunk_size > 0),
        ("--foxglove-timeout", args.foxglove_timeout, args.foxglove_timeout > 0),
    ):
        if not ok:
            parser.error(f"{name} must be {'>= 0' if name == '--grace' else '> 0'}, got {value}")
    if not args.out.parent.is_dir():
        parser.error(f"--out: directory {str(args.out.parent)!r} does not exist")


def drain(rt: ServiceRuntime, recorder: Recorder, grace_s: float, quiet_s: float = QUIET_S, *,
          clock=time.monotonic) -> None:
    """After ``shutdown``: go on recording until no payload has arrived for ``quiet_s`` [s], at most ``grace_s`` [s]
    (``clock``: the monotonic clock ``recorder.last_payload_at`` is read on)."""
    deadline = clock() + grace_s
    while not rt.stop_requested.is_set():
        now = clock()
        until = min(deadline, recorder.last_payload_at + quiet_s)
        if now >= until:
            return
        rt.wait_stop(until - now)


def record(rt: ServiceRuntime, recorder: Recorder, args, log: logging.Logger) -> str:
    """Subscribe, announce and record until a stop request or ``shutdown`` (+ ``--grace``); return why it ended."""
    sub = None
    try:
        sub = rt.subscribe(keys.everything(args.run), recorder.on_payload, raw=True)
        if args.foxglove:
            recorder.start_foxglove(*prepare_foxglove(rt.session, args.run, args.foxglove_timeout, log, rt.stop_requested))
        rt.announce()
        if recorder.progress is not None:
            recorder.progress.send()  # in the source's credit set from the start
        log_event(log, "recording", run=args.run, out=str(args.out), key=keys.everything(args.run))
        while not rt.stop_requested.is_set() and not recorder.shutdown_seen.is_set():
            rt.stop_requested.wait(0.1)
        reason = "signal" if rt.stop_requested.is_set() else "shutdown"
        if reason == "shutdown":
            drain(rt, recorder, args.grace)
        return reason
    finally:  # whatever happens, leave an indexed file
        if sub is not None:
            rt.unsubscribe(sub)
        recorder.stop()
        try:
            recorder.writer.close()
        except Exception as exc:
            recorder.write_error = recorder.write_error or repr(exc)[:200]
            log_event(log, "close_error", logging.ERROR, error=recorder.write_error)


def report(rt: ServiceRuntime, status_pub, recorder: Recorder, args, reason: str, t_start: float,
           log: logging.Logger) -> None:
    """Publish the final status (counts per kind, gaps) and log the summary line."""
    detail = recorder.detail()
    c = rt.counters
    status = rt.stamper.make(
        ServiceStatus, service=SERVICE, state="error" if recorder.write_error else "done", received=c["received"],
        published=c["published"], dropped_malformed=c["dropped_malformed"], gaps=recorder.tracker.gaps,
        detail={"instance": rt.instance, "handler_errors": c["handler_errors"], "path": str(args.out),
                "segment": int(recorder.writer.metadata.get("segment", 0)), **detail},
    )
    status_pub.put(status)
    size = args.out.stat().st_size if args.out.exists() else 0
    log_event(log, "recorded", run=args.run, out=str(args.out), reason=reason, messages=detail["written"], bytes=size,
              received=c["received"], dropped_malformed=c["dropped_malformed"], gaps=recorder.tracker.gaps,
              duration_s=f"{time.monotonic() - t_start:.2f}",
              **{k: v for k, v in detail.items() if k.startswith(("count_", "foxglove_"))})
    time.sleep(STATUS_LINGER_S)


def recover_segments(first: Path, upto: int, log: logging.Logger) -> None:
    """Rewrite every unfinished segment before ``upto`` (its recorder died) into a finished file, in place."""
    from services.files.mcap_tools import recover

    for n in range(upto):
        path = segment_path(first, n)
        with open(path, "rb") as f:
            if has_footer(f):
                continue
        tmp = path.with_name(path.name + ".recovering")
        try:
            report = recover(path, tmp)
            tmp.replace(path)
            log_event(log, "segment_recovered", path=str(path), messages=report["messages"], problem=report["problem"])
        except Exception as exc:  # the segment stays as it is: `gravnav mcap recover` can still be run on it
            tmp.unlink(missing_ok=True)
            log_event(log, "segment_not_recovered", logging.WARNING, path=str(path), error=repr(exc)[:200])


def main(argv: list[str] | None = None) -> int:
    """Record until SIGTERM / SIGINT or a ``shutdown`` control; return the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_args(parser, args)
    setup_logging(args.log_level.upper())
    log = logging.getLogger(f"gravnav.services.{SERVICE}")
    try:
        config = zenoh_config_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    t_start = time.monotonic()
    rt = ServiceRuntime(SERVICE, config=config, instance=args.instance, run_id=args.run, logger=log, announce=False)
    try:
        rt.open()
    except zenoh.ZError as exc:  # e.g. client mode and no router at --connect
        print(f"{parser.prog}: error: cannot open the zenoh session: {str(exc).split('  at ')[0].strip()}", file=sys.stderr)
        return 1
    with contextlib.closing(rt):
        first, segment = args.out, next_segment(args.out, args.run)
        args.out = segment_path(first, segment)
        metadata = {"run_id": args.run, "recorder": rt.instance, "key_expr": keys.everything(args.run),
                    "segment": str(segment)}
        if segment:
            threading.Thread(target=recover_segments, args=(first, segment, log), name="recover", daemon=True).start()
        try:
            writer = McapSessionWriter(args.out, metadata=metadata, chunk_size=args.chunk_size)
        except OSError as exc:
            print(f"{parser.prog}: error: --out: cannot create {str(args.out)!r}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        recorder = Recorder(writer, args.run, queue_size=args.queue_size, flush_interval_s=args.flush_interval, log=log,
                            progress=ProgressReporter(rt, args.run))
        recorder.start()
        status_pub = rt.publisher(keys.status(args.run, SERVICE))
        reason = record(rt, recorder, args, log)
        report(rt, status_pub, recorder, args, reason, t_start, log)
    return 1 if recorder.write_error else 0


if __name__ == "__main__":
    exit_process(main())
