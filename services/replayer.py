"""The replayer service: a recorded session fed back to the bus under a new run id.

Reads an MCAP session file (``services/files/mcap_reader.py``) before touching the bus: its
``RunInfo`` (the first ``run_info`` message) and every ``truth``, ``ins``,
``gravity`` and ``sample`` message recorded on that run's keys, in recorded
(log-time) order. A
missing, truncated or corrupt file, or one without a ``run_info``, stops it with a
one-line error and exit code 2 (a zenoh session that cannot open, e.g. no router
at ``--connect`` in client mode: one line and exit code 1).

Then it acts as the run's source (``services/runtime/stream_source.py``): it serves the
RunInfo, re-stamped with the new run id and its own publisher id, on the run_info
queryable, declares its publishers, announces, waits for ``start`` on
``gravnav/<run>/control`` (or starts at once with ``--autostart``), and publishes
the RunInfo and every recorded message with a fresh header (new run id, its own
publisher id, fresh per-kind seq, new stamp) and the recorded payload fields
bit for bit, paced at ``--realtime X`` times the run clock (0, the default: as
fast as the subscribers take it). It ends with ``end_of_stream`` and a
``ServiceStatus`` "done", and exits 0 on SIGTERM / SIGINT or a ``shutdown`` control.

A recorded payload that fails strict decoding is counted (``dropped_malformed``),
logged and skipped; so are (``ignored_foreign``, ``rejected_time``) the messages on
the sensor keys of any publisher but the recorded run's source, and those whose time
of validity lies off the run's clock: a replay feeds its matchers what the recorded
matchers took.

Command line::

    python -m services.replayer --run replay-1 --mcap session.mcap --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import sys
import time
from pathlib import Path
from typing import Iterator

import zenoh

from messages import keys
from messages.codec import DecodeError, decode
from messages.types import RunInfo
from services.files.mcap_format import McapSessionError
from services.files.segments import iter_recorded
from services.files.sessions import recorded_run_info
from services.runtime.epoch_batches import RAW_KIND, add_epoch_batch_arg, check_epoch_batch_arg, unbatched
from services.runtime.flow_control import Credits
from services.runtime.logs import log_event, setup_logging
from services.runtime.run_context import serve_run_info
from services.runtime.scenario_args import cruise_config
from services.runtime.service import ServiceRuntime, exit_process
from services.runtime.world_source import serve_world
from services.runtime.zenoh_config import add_zenoh_args, zenoh_config_from_args
from services.runtime.stream_source import (
    STREAM_TYPES,
    ControlListener,
    declare_stream_publishers,
    payload_fields,
    publish_messages,
)
from services.runtime.resume import end_again_for_latecomers, message_t, skip_published, start_or_resume

SERVICE = "replayer"


class Recording:
    """The parts of a session file a replay needs, read (and checked) up front.

    Attributes
    ----------
    path : Path
        The session file.
    info : RunInfo
        Its first ``run_info`` message, as recorded.
    items : list of (str, bytes)
        ``(kind, payload)`` of every truth / ins / gravity / sample message recorded on
        the keys of ``info.run_id``, in log-time order.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.info = recorded_run_info(self.path)
        run = self.info.run_id
        topics = {keys.truth(run): "truth", keys.sensor_ins(run): "ins", keys.sensor_gravity(run): "gravity",
                  keys.sample(run): "sample"}
        # a raw kind's key also carries its epoch batches (an unpaced recording): both are replayed
        self.items: list[tuple[str, bytes]] = [
            (m.kind, m.payload) for m in iter_recorded(self.path, topics=topics)
            if m.kind == topics[m.topic] or RAW_KIND.get(m.kind) == topics[m.topic]
        ]

    def counts(self) -> dict[str, int]:
        """Messages to replay per kind."""
        out = {k: 0 for k in STREAM_TYPES}
        for kind, _ in self.items:
            out[kind] += 1
        return out


#: Order of the kinds within one epoch of a source's stream (a sample, 3, follows the epoch that completes it).
_EPOCH_ORDER = {"truth": 0, "ins": 1, "gravity": 2}


def _stream_order(item: tuple[str, dict]) -> tuple[int, int]:
    kind, payload = item
    return message_t(kind, payload), _EPOCH_ORDER.get(kind, 3)


def _decoded(rt: ServiceRuntime, recording: Recording) -> Iterator[tuple[str, dict]]:
    """:func:`_accepted`, in the source's epoch order when the recording holds epoch batches (their epochs,
    one by one, interleaved again: truth, ins, gravity per epoch, each sample after the epoch that completed it)."""
    items = _accepted(rt, recording)
    if any(kind in RAW_KIND for kind, _ in recording.items):
        return iter(sorted(items, key=_stream_order))  # stable: equal keys keep their recorded order
    return items


def _accepted(rt: ServiceRuntime, recording: Recording) -> Iterator[tuple[str, dict]]:
    """``(kind, payload fields)`` of each recorded item of the recorded run's source, inside its run clock.

    Undecodable items, items of any other publisher (a foreign client on the sensor
    keys while the session was recorded) and items off the run clock are counted
    (``dropped_malformed``, ``ignored_foreign``, ``rejected_time``: the runtime's
    counters, so the status reports them) and skipped.
    """
    from services.runtime.run_context import run_clock_of

    source = recording.info.publisher
    clock = run_clock_of(recording.info)
    for kind, data in recording.items:
        try:
            msg = decode(data, STREAM_TYPES[kind])
        except DecodeError as exc:
            rt.count("dropped_malformed")
            log_event(rt.log, "dropped_malformed", logging.WARNING, kind=kind, bytes=len(data), error=str(exc)[:200])
            continue
        if msg.publisher != source:
            rt.count("ignored_foreign")
        elif not clock.admits(msg):
            rt.count("rejected_time")
        elif kind in RAW_KIND:  # a recorded batch: its epochs, one by one (batched again when unpaced)
            yield from unbatched(kind, payload_fields(msg))
        else:
            yield kind, payload_fields(msg)


def _replay_cruise(args, zconfig, log) -> int:
    """``--track``: be the source of a real cruise (the simulator's loop on the cruise world)."""
    try:
        scenario = cruise_config(args.preset, args.track, args.grid, args.set)
    except (ValueError, OSError) as exc:
        print(f"gravnav serve replayer: error: {exc}", file=sys.stderr)
        return 2
    matchers = [m for m in args.matchers.split(",") if m]
    with ServiceRuntime(SERVICE, config=zconfig, instance=args.instance, run_id=args.run, logger=log, announce=False) as rt:
        return serve_world(rt, args.run, scenario, args.seed, matchers, realtime=args.realtime,
                           autostart=args.autostart, log=log, epoch_batch=args.epoch_batch)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m services.replayer", description="Replay a recorded gravnav session (MCAP) under a new run id.",
        epilog="example:\n  gravnav serve replayer --run replay1 --mcap runs/bench/session.mcap --mode client --connect tcp/127.0.0.1:7447",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--run", required=True, help="run id of the replay (its keys gravnav/<run>/...)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--mcap", type=Path, help="session file written by the recorder")
    source.add_argument("--track", help="a real cruise instead: track file (MGD77T, MGD77, lon lat [time] value); "
                                        "its GPS is the truth, its measured free-air anomaly the gravimeter")
    parser.add_argument("--map", dest="grid", help="with --track: the reference grid (any supported grid file)")
    parser.add_argument("--preset", default="cruise", help="with --track: the base scenario (default cruise)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="with --track: scenario overrides")
    parser.add_argument("--seed", type=int, default=0, help="with --track: seed of the simulated INS (default 0)")
    parser.add_argument("--matchers", default="", help="with --track: matcher labels taking part (run description)")
    parser.add_argument(
        "--realtime", type=float, default=0.0, help="pace at X times the recorded run clock; 0 = as fast as the subscribers take it (default)"
    )
    parser.add_argument("--autostart", action="store_true", help="start at once instead of waiting for the start control")
    add_epoch_batch_arg(parser)
    parser.add_argument("--subscriber-timeout", type=float, default=10.0, help="bound on the wait for sensor subscribers [s] (default 10)")
    parser.add_argument("--id", dest="instance", default=None, help="instance id (default replayer-<pid>-<hex>)")
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    add_zenoh_args(parser)
    return parser


def serve_recording(rt: ServiceRuntime, recording: Recording, args, log: logging.Logger) -> int:
    """Be the source of ``args.run``: the recorded stream, re-stamped, after ``start``; returns the exit code."""
    run, rec = args.run, recording.info
    info = rt.stamper.make(RunInfo, **payload_fields(rec))
    # unpaced: on credit; paced: the consumers' progress tells a resume point (listening before the run
    # description is served: no consumer's first report is missed)
    credits = Credits(rt, run, log=log)
    serve_run_info(rt, run, info)
    pubs = declare_stream_publishers(rt, run)
    status_pub = rt.publisher(keys.status(run, SERVICE))
    listener = ControlListener(rt, run)
    resume = start_or_resume(rt, listener, credits, autostart=args.autostart, gate=args.realtime == 0, log=log)
    if resume is False:
        log_event(log, "stopping", reason="stopped before start")
        return 0
    skipped, messages = skip_published(_decoded(rt, recording), resume, rt.stamper)
    detail = publish_messages(rt, run, info, messages, realtime=args.realtime, log=log, publishers=pubs,
                              subscriber_timeout_s=args.subscriber_timeout, credits=credits, counts_before=skipped,
                              epoch_batch=args.epoch_batch)
    status_pub.put(rt.status_message("done", {"mcap": str(args.mcap), "recorded_run": rec.run_id, **detail}))
    log_event(log, "replayed", run=run, mcap=str(args.mcap), recorded_run=rec.run_id, **detail)
    end_again_for_latecomers(rt, credits, pubs.control, detail, listener, log)
    log_event(log, "stopping", reason="shutdown" if listener.shutdown.is_set() else "signal")
    return 0


def checked_args(argv: list[str] | None) -> tuple[argparse.Namespace, object]:
    """The parsed arguments and the zenoh config; bad ones end the process (rc 2, one line)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        keys.everything(args.run)
    except ValueError as exc:
        parser.error(f"--run: {exc}")
    if not (math.isfinite(args.realtime) and args.realtime >= 0):
        parser.error(f"--realtime must be a finite factor >= 0, got {args.realtime}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0 (numpy SeedSequence entropy), got {args.seed}")
    if not args.subscriber_timeout >= 0:
        parser.error(f"--subscriber-timeout must be >= 0, got {args.subscriber_timeout}")
    check_epoch_batch_arg(parser, args)
    try:
        return args, zenoh_config_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))


def main(argv: list[str] | None = None) -> int:
    """Replay until done, then wait for SIGTERM / SIGINT or ``shutdown``; return the exit code."""
    args, config = checked_args(argv)
    prog = build_parser().prog
    setup_logging(args.log_level.upper())
    log = logging.getLogger(f"gravnav.services.{SERVICE}")
    if args.track is not None:
        return _replay_cruise(args, config, log)
    t0 = time.perf_counter()
    try:
        recording = Recording(args.mcap)
    except McapSessionError as exc:
        print(f"{prog}: error: --mcap: {exc}", file=sys.stderr)
        return 2
    log_event(log, "recording_loaded", mcap=str(args.mcap), recorded_run=recording.info.run_id,
              load_ms=f"{(time.perf_counter() - t0) * 1e3:.0f}", **recording.counts())
    rt = ServiceRuntime(SERVICE, config=config, instance=args.instance, run_id=args.run, logger=log, announce=False)
    try:
        rt.open()
    except zenoh.ZError as exc:  # e.g. client mode and no router at --connect
        print(f"{prog}: error: cannot open the zenoh session: {str(exc).split('  at ')[0].strip()}", file=sys.stderr)
        return 1
    with contextlib.closing(rt):
        return serve_recording(rt, recording, args, log)


if __name__ == "__main__":
    exit_process(main())
