"""The matcher service: one registered matcher (or plugin) on the live sensor stream.

The service asks the run's source for the run description
(``services.runtime.run_context.fetch_run_info``), fetches the reference map with
every scale and its suitability from the map service
(``services.runtime.map_client``), builds the matcher exactly as the offline runner
does (``services.runtime.matching.build_matcher``) and steps it with the run's
matching samples as the source publishes them on ``gravnav/<run>/sample`` (formed
by the offline runner's sampler, since wire contract v3:
``services.runtime.sample_feed``), so its fixes are bit-identical to ``gravnav
experiment`` for the same stream; it reads none of the raw ``ins`` / ``gravity``
epochs (28 800 of each in an 8-h run at 1 Hz; one sample a minute). Messages are
handed from zenoh's callback threads to the main thread through a bounded queue
that blocks when full: a slow matcher pushes back on the publisher (reliable,
congestion control BLOCK) and nothing is lost.

Each fix goes to ``gravnav/<run>/fix/<label>`` with the matcher's position,
covariance and diagnostics, the compute time of the step, and in its diagnostics
``bus.gravity_stamp_ns`` (publication stamp of the sample in it, published right
after its last gravity reading; WIRE.md) for end-to-end latency. After
``end_of_stream`` and the last sample it announces (``detail["sample"]``) the service
publishes a ``done`` status with ``detail["fixes"]``. Its service name is
``matcher-<label>``: its status (``gravnav/<run>/status/matcher-<label>``) and its
liveliness token (``gravnav/alive/matcher-<label>/<id>``) carry it, so that under
access control only the credentials of that matcher may write them.

It reports how far it has got on ``gravnav/<run>/progress/matcher-<label>/<id>``
(``services.runtime.flow_control.ProgressReporter``; ``t_ns`` the ``end_t_ns`` of the
last sample handled): unpaced, the source never runs more than a window of epochs
ahead of the slowest such consumer.

It keeps its last :data:`RESEND_FIXES` fixes and follows the recorder's liveliness:
when a recorder is back after an absence (the bench restarted it), the fixes go out
again as they were (``event=fixes_resent``; the evaluator counts a fix once, a
session read as one counts a message recorded twice once), so the recording of the
run lacks none that the dead recorder had not flushed.

Samples lost on the bus (a link cut, a router restart) are bridged by the feed
(``services.runtime.sample_feed.SampleFeed``): the filter keeps its state, is
carried across the gap by the INS, and its next fix is on the run's grid with the
run's ``k``; the skipped samples are scored as missing. The service watches its
input with its own timeout (``--stale-after``, at least three sample spacings):
sensor silence longer than that during a run is logged (``event=input_stale``) and announced as a ``running``
status with ``detail["event"] = "input_stale"``, and the resumption (with the
silence's length and the samples handled) likewise as ``input_resumed``.

With ``--checkpoint-dir`` the service writes its whole state (matcher, feed,
counters; the map left out, ``services.runtime.checkpoints``) at most every
``--checkpoint-every`` seconds after a fix, atomically, to
``<dir>/<run>-<label>.ckpt``, and removes it when the run is done. Restarted with
the same arguments after a crash, it finds the checkpoint of its run and label and
goes on from it (``event=restored``): the filter keeps what it had learned, and the
samples lost between the checkpoint and the restart are bridged like a link cut.
Without a usable checkpoint it rejoins as below.

A matcher started mid-run (restarted after a crash) knows it by the first sample
it sees (``k`` > 0): it re-initializes around the INS solution of that sample and
numbers its fixes with the run's ``k``, so the evaluator scores the outage as
missing fixes.

Command line::

    python -m services.matcher --run RUN --matcher pc-mapf-gm --mode client --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import logging
import queue
import threading
import time

import numpy as np

from gravnav.conventions import ns_to_s
from messages import keys
from messages.types import Control, Sample
from services.runtime.checkpoints import CHECKPOINT_EVERY_S, Checkpointer, checkpoint_path, restore_state
from services.runtime.flow_control import ProgressReporter
from services.runtime.input_watch import STALE_AFTER_S, InputWatch
from services.runtime.logs import log_event, setup_logging
from services.runtime.matching import RunState, fix_message, new_run_state
from services.runtime.presence import Presence, follow
from services.runtime.service import ServiceRuntime, exit_process, new_instance_id
from services.runtime.zenoh_config import add_zenoh_args, zenoh_config_from_args

#: Queue between the zenoh callbacks and the matcher loop [messages].
QUEUE_SIZE = 256
#: Before the first fix, wait this long for a subscriber (the evaluator) to be known [s].
FIRST_FIX_WAIT_S = 10.0
#: After end_of_stream, give up waiting for missing samples after this idle time [s].
EOS_IDLE_TIMEOUT_S = 5.0
#: Fixes kept to publish again for a restarted recorder (its unflushed second, unpaced, is ~60 fixes at most).
RESEND_FIXES = 256
#: The service whose restart the fixes are published again for.
RECORDER_SERVICE = "recorder"


class MatcherLoop:
    """One matcher on the live stream: steps the matcher with the source's samples, publishes fixes and statuses.

    Parameters
    ----------
    rt : ServiceRuntime
        The open runtime of this service.
    run, label, name : str
        Run id, matcher label (its fix key) and registry name.
    maps : gravnav.maps.pyramid.MultiScaleMap
        The run's map (for the coverage mark and the checkpoints).
    state : RunState
        Fresh or restored from a checkpoint.
    source : str
        Publisher id of the run's source (``RunInfo.publisher``): the only one whose sensor
        messages and ``end_of_stream`` are taken.
    checkpointer : Checkpointer or None
        Periodic checkpoints (``--checkpoint-dir``), or none.
    stale_after_s : float
        Sensor silence reported as stale input [s].
    log : logging.Logger
    """

    def __init__(self, rt: ServiceRuntime, run: str, label: str, name: str, maps, state: RunState,
                 checkpointer: Checkpointer | None, stale_after_s: float, log: logging.Logger, options: dict,
                 source: str):
        self.rt, self.run_id, self.label, self.name, self.maps, self.state = rt, run, label, name, maps, state
        self.checkpointer, self.log, self.options, self.source = checkpointer, log, options, source
        self.nonfinite_fixes = 0
        self.watch = InputWatch(stale_after_s)
        self.fix_pub = rt.publisher(keys.fix(run, label))
        self.status_pub = rt.publisher(keys.status(run, rt.service))
        self.progress = ProgressReporter(rt, run, every_epochs=1)  # flow control: every sample handled, at once
        self.inbox: queue.Queue = queue.Queue(maxsize=QUEUE_SIZE)
        self.eos_sample: int | None = None  # seq of the last sample, from end_of_stream
        self.last_seq = -1  # highest sample seq received
        self.last_activity = time.monotonic()
        self.done = False
        self.recent_fixes: collections.deque = collections.deque(maxlen=RESEND_FIXES)
        self.fixes_resent = 0
        self.recorder_back = threading.Event()  # set by the liveliness callback; the resend is the main thread's
        self.recorders = Presence([RECORDER_SERVICE], member_of=lambda service, _: service)

    def start(self) -> None:
        """Declare the sample and control subscribers (their callbacks only enqueue), then announce: ready."""
        self.rt.subscribe(keys.sample(self.run_id), self._enqueue, expected=Sample, publishers=frozenset({self.source}))
        self.rt.subscribe(keys.control(self.run_id), self._enqueue, expected=Control)
        self.rt.adopt(follow(self.rt.session, self.recorders, self._on_recorder))
        self.rt.announce()
        self.progress.handled(self.state.samples, -1)
        self.progress.send()
        log_event(self.log, "ready", matcher=self.label, name=self.name, map=self.maps.finest.name)

    def _enqueue(self, msg) -> None:  # blocks when full: back-pressure to the publisher
        self.inbox.put((time.time_ns(), msg))

    def _on_recorder(self, member: str, window: dict) -> None:
        if window["down_s"] is not None:  # a recorder is back after an absence
            self.recorder_back.set()

    def resend_fixes(self) -> None:
        """A restarted recorder is back: publish the kept fixes again, as they were."""
        self.recorder_back.clear()
        kept = list(self.recent_fixes)
        for msg in kept:
            self.fix_pub.put(msg)
        self.fixes_resent += len(kept)
        log_event(self.log, "fixes_resent", matcher=self.label, fixes=len(kept))

    # -- the stream
    def process(self, msg: Sample, recv_ns: int) -> None:
        """Step the matcher with one of the source's samples (bridged when samples were lost)."""
        state, feed = self.state, self.state.feed
        first, gaps_before = feed.k_offset is None, feed.gaps
        sample = feed.push(msg)
        state.samples += 1
        if first and feed.k_offset:
            log_event(self.log, "joined_mid_run", matcher=self.label, k=feed.k_offset, sample_seq=msg.seq)
        if feed.gaps != gaps_before:
            log_event(self.log, "stream_gap", logging.WARNING, t_s=round(ns_to_s(msg.t_ns), 3), k=msg.k,
                      sample_seq=msg.seq, epochs_missing=feed.epochs_missing, samples_skipped=feed.samples_skipped)
        if sample is not None:
            self._step(sample, (msg.stamp_ns, recv_ns))
        self.progress.handled(state.samples, msg.end_t_ns)

    def _step(self, sample, stamps: tuple[int, int]) -> None:
        from gravnav.matchers.base import mark_coverage

        state, matcher = self.state, self.state.matcher
        t0 = time.perf_counter()
        fix = matcher.reset(sample) if sample.k == 0 else matcher.step(sample)
        ms = (time.perf_counter() - t0) * 1e3
        mark_coverage(fix, self.maps)
        if not np.isfinite(fix.position).all():  # never on the bus: the evaluator scores the sample as a failed fix
            self.nonfinite_fixes += 1
            log_event(self.log, "nonfinite_fix", logging.WARNING, matcher=self.label, k=sample.k + state.k_offset,
                      count=self.nonfinite_fixes)
            return
        if fix.covariance is not None and not np.isfinite(fix.covariance).all():
            fix = dataclasses.replace(fix, covariance=None)  # a covariance it cannot give is no covariance
        if state.n_fixes == 0 and not self.fix_pub.wait_for_subscribers(FIRST_FIX_WAIT_S):
            log_event(self.log, "no_fix_subscriber", logging.WARNING, waited_s=FIRST_FIX_WAIT_S)
        msg = fix_message(self.rt.stamper, self.label, fix, ms, *stamps, k_offset=state.k_offset)
        self.fix_pub.put(msg)
        self.recent_fixes.append(msg)
        state.n_fixes += 1
        state.last_k = msg.k
        if self.checkpointer is not None and self.checkpointer.due():
            self.checkpointer.save({"run_id": self.run_id, "label": self.label, "name": self.name,
                                    "options": self.options, "state": state}, self.maps)

    def finish(self, status: str = "done") -> None:
        """Publish the final status with what this matcher saw and did."""
        feed, watch = self.state.feed, self.watch
        detail = {"fixes": self.state.n_fixes, "samples": self.state.samples, "label": self.label, "name": self.name,
                  "stream_gaps": feed.gaps, "epochs_missing": feed.epochs_missing,
                  "samples_skipped": feed.samples_skipped, "stale_samples": feed.stale, "input_stale_events": watch.events,
                  "input_stale_s": round(watch.stale_s, 3), "nonfinite_fixes": self.nonfinite_fixes,
                  "fixes_resent": self.fixes_resent}
        if self.checkpointer is not None:
            detail.update(self.checkpointer.close())  # what is pending is written, then the file goes
        self.status_pub.put(self.rt.status_message(status, detail))
        self.progress.finish()
        log_event(self.log, "stream_done", **detail, **self.rt.counters)
        self.done = True

    # -- the loop
    def _running_status(self, event: str, silent_s: float) -> None:
        self.status_pub.put(self.rt.status_message("running", {"event": event, "label": self.label,
                                                               "silent_s": round(silent_s, 3),
                                                               "samples": self.state.samples}))

    def on_idle(self) -> None:
        """No message for a while: report stale input; after end_of_stream, give up on missing samples."""
        self.progress.tick()
        silence = self.watch.check(time.monotonic())
        if silence is not None:
            log_event(self.log, "input_stale", logging.WARNING, silent_s=round(silence, 3), samples=self.state.samples)
            self._running_status("input_stale", silence)
        if self.eos_sample is not None and not self.done and time.monotonic() - self.last_activity > EOS_IDLE_TIMEOUT_S:
            self.finish()

    def on_message(self, recv_ns: int, msg) -> bool:
        """Handle one message; False when the service is told to stop."""
        self.last_activity = time.monotonic()
        if isinstance(msg, Sample):
            resumed = self.watch.seen(self.last_activity)
            if resumed is not None:
                log_event(self.log, "input_resumed", silent_s=round(resumed, 3), samples=self.state.samples,
                          **self.rt.counters)
                self._running_status("input_resumed", resumed)
            self.last_seq = max(self.last_seq, msg.seq)
            self.process(msg, recv_ns)
        elif isinstance(msg, Control):
            if msg.command == "end_of_stream" and msg.publisher != self.source:
                self.rt.count("ignored_foreign")  # only the run's source ends its stream
                log_event(self.log, "ignored_foreign", logging.WARNING, command=msg.command, publisher=msg.publisher)
            elif msg.command == "end_of_stream":
                self.eos_sample = int(msg.detail.get("sample", -1))
                self.watch.ended = True
            elif msg.command in ("shutdown", "stop"):
                return False
        if self.eos_sample is not None and not self.done and self.last_seq >= self.eos_sample:
            self.finish()
        return True

    def run(self) -> None:
        """Until stopped: take messages from the inbox and handle them."""
        while not self.rt.stop_requested.is_set():
            if self.recorder_back.is_set():
                self.resend_fixes()
            try:
                recv_ns, msg = self.inbox.get(timeout=0.2)
            except queue.Empty:
                self.on_idle()
                continue
            if not self.on_message(recv_ns, msg):
                return


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gravnav serve matcher", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="example:\n  gravnav serve matcher --run demo --matcher pc-mapf-gm --connect tcp/127.0.0.1:7447 --mode client")
    p.add_argument("--run", required=True, help="run id")
    p.add_argument("--matcher", required=True, help="label of this matcher (its fix key); also the registry name unless --name")
    p.add_argument("--name", default=None, help="registry name (default: the label)")
    p.add_argument("--options", default=None,
                   help="matcher config overrides as JSON (default: the scenario's [experiment.matcher_options] for the label)")
    p.add_argument("--timeout", type=float, default=60.0, help="wait this long for the run description and the map [s]")
    p.add_argument("--stale-after", type=float, default=STALE_AFTER_S,
                   help=f"report sensor silence during the run longer than this as stale input [s] (default {STALE_AFTER_S})")
    p.add_argument("--checkpoint-dir", default=None,
                   help="write checkpoints here and resume from this run's checkpoint after a restart (default: none)")
    p.add_argument("--checkpoint-every", type=float, default=CHECKPOINT_EVERY_S,
                   help=f"at most one checkpoint per this many seconds [s] (default {CHECKPOINT_EVERY_S})")
    p.add_argument("--id", dest="instance", default=None, help="instance id (default matcher-<label>-<pid>-<hex>)")
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)
    return p


def checked_args(argv: list[str] | None) -> argparse.Namespace:
    """The parsed arguments, with ``label``, ``options_arg`` added; bad ones end the process (rc 2, one line)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.label = keys.check_chunk(args.matcher, "--matcher")
    except ValueError as exc:
        parser.error(str(exc))
    try:
        args.options_arg = json.loads(args.options) if args.options else None
    except json.JSONDecodeError as exc:
        parser.error(f"--options is not JSON: {exc}")
    for flag, value in (("--stale-after", args.stale_after), ("--checkpoint-every", args.checkpoint_every)):
        if not value > 0:
            parser.error(f"{flag} must be > 0 s, got {value}")
    return args


def prepare(rt: ServiceRuntime, args, log: logging.Logger) -> MatcherLoop:
    """The run description, the map, and the run state (restored from a checkpoint when there is one)."""
    from services.runtime.map_client import fetch_multiscale_map
    from services.runtime.run_context import fetch_run_info, run_clock_of, scenario_from_run_info

    label, name = args.label, args.name or args.label
    info = fetch_run_info(rt.session, args.run, timeout_s=args.timeout)
    config = scenario_from_run_info(info)
    rt.run_clock = run_clock_of(info)
    options = args.options_arg if args.options_arg is not None else dict(config.experiment.matcher_options.get(label, {}))
    maps = fetch_multiscale_map(rt.session, info.map_name, timeout_s=args.timeout)
    ckpt = checkpoint_path(args.checkpoint_dir, args.run, label) if args.checkpoint_dir else None
    state = None
    if ckpt is not None:
        state = restore_state(ckpt, maps, run_id=args.run, label=label, name=name, options=options, log=log)
    state = state or new_run_state(config, maps, info.seed, label, name, options)
    checkpointer = Checkpointer(ckpt, args.checkpoint_every, log) if ckpt is not None else None
    return MatcherLoop(rt, args.run, label, name, maps, state, checkpointer, args.stale_after, log, options,
                       source=info.publisher)


def main(argv: list[str] | None = None) -> int:
    args = checked_args(argv)
    setup_logging(args.log_level.upper())
    log = logging.getLogger("gravnav.services.matcher")
    service = keys.matcher_service(args.label)  # its status, progress and liveliness keys carry it
    instance = args.instance or new_instance_id(service)
    with ServiceRuntime(service, config=zenoh_config_from_args(args), instance=instance, run_id=args.run, logger=log,
                        announce=False) as rt:
        loop = prepare(rt, args, log)
        loop.start()
        loop.run()
    return 0


if __name__ == "__main__":
    exit_process(main())
