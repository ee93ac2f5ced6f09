"""A seeded world as the source of a run: what the simulator does, and the replayer with a real cruise.

:func:`serve_world` builds ``gravnav.scenario.world.build_world(config, seed)``
(truth field, INS, gravimeter: ALGORITHM.md §2), answers ``gravnav/<run>/run_info``
with the run description (the resolved config travels in it, so the other
services need only the run id), declares its liveliness token once ready, waits
for ``start`` on the control key (or starts at once), and publishes per raw epoch
``truth``, ``ins`` and ``gravity`` with the same ``t_ns`` (:func:`world_epochs`),
and after each epoch that completes a matching sample that ``sample``
(:func:`world_messages`), then ``end_of_stream`` (``services.runtime.stream_source``);
unpaced, on credit from the consumers the ``start`` control names
(``services.runtime.flow_control``).

The samples are formed by the very sampler the built-in matchers and the evaluator
use (``World.sampler()``: ``gravnav.sampling.MatchingSampler`` with the run's belief
INS model and interval) from the raw epochs as published, so a matcher in any
language consumes the run's matching samples instead of re-implementing the rule
(ALGORITHM.md §1), and its fixes are scored on the same samples as the built-in ones.

Paced, the source forms its whole stream before it announces itself ready
(:meth:`Ahead.wait_formed`), so none of that work falls on the matchers' first
samples; unpaced, it forms the stream while the run starts and streams.

Restarted mid-run (the bench restarts a source that died), it resumes the stream
after the epoch its slowest consumer reported (``services.runtime.resume``).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Iterable, Iterator

import numpy as np

from gravnav.conventions import s_to_ns
from messages import keys
from services.runtime.logs import log_event
from services.runtime.service import ServiceRuntime


#: Messages handed over at once by :class:`Ahead` [messages].
AHEAD_CHUNK = 1000


def _frozen(a) -> np.ndarray:
    """A read-only C-order float64 copy of ``a``: its rows go into messages as they are (no copy per message)."""
    out = np.array(a, dtype=np.float64, order="C")
    out.flags.writeable = False
    return out


def world_epochs(world) -> Iterator[tuple[dict, dict, dict]]:
    """``(truth, ins, gravity)`` payload fields of every raw epoch of ``world``, in time order."""
    ins, z = world.ins, world.z
    p, v = _frozen(world.trajectory.p), _frozen(world.trajectory.v)
    p_ins, v_ins, P_ins = _frozen(ins.p_ins), _frozen(ins.v_ins), _frozen(ins.P_ins)
    for i in range(len(ins.t)):
        t_ns = s_to_ns(ins.t[i])
        yield (
            {"t_ns": t_ns, "position": p[i], "velocity": v[i]},
            {"t_ns": t_ns, "position": p_ins[i], "velocity": v_ins[i], "covariance": P_ins[i]},
            {"t_ns": t_ns, "anomaly_mgal": float(z[i])},
        )


class Ahead:
    """``items`` in order, produced by a thread of their own from now on, ahead of the consumer.

    The source forms its stream (payloads, the sampler's samples) while it waits for
    ``start``, so the stream itself only stamps, encodes and puts. An exception in
    the producer is raised to the consumer, after what came before it.
    :meth:`wait_formed` waits until the producer has formed them all: a paced
    source waits for it before it announces itself ready, so the forming (0.4-0.5 s
    of CPU for an 8-h run, measured) does not compete with the matchers' first
    samples (their latency is the paced run's figure).
    """

    def __init__(self, items: Iterable, chunk: int = AHEAD_CHUNK):
        self._chunks: queue.Queue = queue.Queue()
        self._end = object()
        self.formed = threading.Event()
        self._it = self._consume()
        threading.Thread(target=self._produce, args=(items, chunk), name="stream-ahead", daemon=True).start()

    def _produce(self, items: Iterable, chunk: int) -> None:
        batch = []
        try:
            for item in items:
                batch.append(item)
                if len(batch) >= chunk:
                    self._chunks.put(batch)
                    batch = []
            self._chunks.put(batch)
            self._chunks.put(self._end)
        except BaseException as exc:  # handed to the consumer, after what came before it
            self._chunks.put(batch)
            self._chunks.put(exc)
        finally:
            self.formed.set()

    def _consume(self) -> Iterator:
        while True:
            batch = self._chunks.get()
            if batch is self._end:
                return
            if isinstance(batch, BaseException):
                raise batch
            yield from batch

    def __iter__(self) -> "Ahead":
        return self

    def __next__(self):
        return next(self._it)

    def wait_formed(self, stop: threading.Event, poll_s: float = 0.1) -> bool:
        """Block until every item is formed (or the producer failed); False when ``stop`` was set first."""
        while not self.formed.wait(poll_s):
            if stop.is_set():
                return False
        return True


def sample_fields(sample, end_t_ns: int) -> dict:
    """The payload fields of the bus ``Sample`` of a library ``MatchingSample`` completed at ``end_t_ns`` [ns]."""
    return {"k": sample.k, "t_ns": s_to_ns(sample.t), "end_t_ns": int(end_t_ns), "ins_position": sample.p_ins,
            "ins_covariance": sample.P_ins, "ins_displacement": sample.delta_s, "ins_increment_covariance": sample.Q_step,
            "anomaly_mgal": sample.z, "n_readings": sample.n_z, "dt_s": sample.dt, "speed_m_s": sample.speed,
            "ins_transition": sample.Phi_ins, "ins_process_noise": sample.Q_ins, "ins_error_covariance": sample.P_ins_full}


def world_messages(world) -> Iterator[tuple[str, dict]]:
    """``(kind, payload fields)`` of the whole stream of ``world``: per raw epoch truth, ins, gravity, and the
    ``sample`` each epoch completes, formed from the published epochs by ``world.sampler()``."""
    sampler = world.sampler()
    for (truth, ins, gravity), epoch in zip(world_epochs(world), world.raw_epochs(), strict=True):
        yield "truth", truth
        yield "ins", ins
        yield "gravity", gravity
        sample = sampler.push(epoch)
        if sample is not None:
            yield "sample", sample_fields(sample, ins["t_ns"])


def serve_world(rt: ServiceRuntime, run: str, config, seed: int, matchers: list[str], *, realtime: float = 0.0,
                autostart: bool = False, log: logging.Logger, epoch_batch: int = 1) -> int:
    """Be the source of ``run``: the world of ``(config, seed)`` on the bus (the module docstring's steps).

    ``config`` is resolved first (``resolve_cruise``: a cruise's interval, duration and
    map region come from its track), so every service of the run sees the same
    resolved scenario in the run description; unpaced, the raw epochs go out in batches of
    ``epoch_batch`` (``services.runtime.epoch_batches``). Returns the exit code.
    """
    from gravnav.scenario.world import build_world, resolve_cruise
    from services.runtime.flow_control import Credits
    from services.runtime.run_context import make_run_info, serve_run_info
    from services.runtime.resume import end_again_for_latecomers, skip_published, start_or_resume
    from services.runtime.stream_source import ControlListener, declare_stream_publishers, publish_messages

    config = resolve_cruise(config)
    pubs = declare_stream_publishers(rt, run)
    info = make_run_info(rt.stamper, config, seed, matchers)
    # unpaced: on credit; paced: the consumers' progress tells a resume point. Listening before the run
    # description is served (and the world built): the consumers' first reports, sent once they are ready, are
    # not missed, so the stream does not wait a heartbeat (0.5 s: measured 0.40-0.46 s) for their next ones
    credits = Credits(rt, run, log=log)
    serve_run_info(rt, run, info)  # answered at once: map, matchers and evaluator start in parallel
    world = build_world(config, seed)
    log_event(log, "world_built", scenario=config.name, seed=seed, epochs=len(world.ins.t))
    status_pub = rt.publisher(keys.status(run, rt.service))
    listener = ControlListener(rt, run)
    stream = Ahead(world_messages(world))  # formed while the run gets ready
    if realtime > 0:  # paced: formed before it is ready, not beside the matchers' first samples
        t0 = time.perf_counter()
        if not stream.wait_formed(rt.stop_requested):
            return 0
        log_event(log, "stream_formed", ms=round((time.perf_counter() - t0) * 1e3, 1))
    resume = start_or_resume(rt, listener, credits, autostart=autostart, gate=realtime == 0, log=log)
    if resume is False:
        return 0
    skipped, messages = skip_published(stream, resume, rt.stamper)
    eos = publish_messages(rt, run, info, messages, realtime=realtime, log=log, publishers=pubs,
                           credits=credits, counts_before=skipped, epoch_batch=epoch_batch)
    status_pub.put(rt.status_message("done", {"scenario": config.name, "seed": seed, **eos}))
    log_event(log, "stream_done", **eos)
    end_again_for_latecomers(rt, credits, pubs.control, eos, listener, log)
    return 0
