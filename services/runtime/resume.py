"""A source restarted mid-run: it finds the run under way and resumes the stream where its consumers are.

The bench restarts a source that died (``services.runtime.supervision``) with its
own command line, which names a fixed instance id (``--id``), so its messages
still come from the run's declared source. Such a source never sees ``start``
again (it was sent once); instead it sees the consumers' progress reports
(``services.runtime.flow_control``) of epochs already handled (``t_ns >= 0``):
the run is under way (and the launcher sends it ``start`` again, marked
``resent``, so that one killed before any epoch was handled starts afresh). It
then resumes right after the epoch the *slowest* live
consumer reported (:func:`resume_point`): nothing a consumer lacks is skipped,
and what the faster ones already have comes again and is dropped by them (a
matcher's pairer drops an epoch not newer than its last; the evaluator keeps one
truth per time). :func:`skip_published` drops the prefix already published and
advances the stamper's sequence numbers past it, so the streams go on with the
numbers they had and ``end_of_stream`` counts the whole run.
"""

from __future__ import annotations

import itertools
from typing import Iterable, Iterator

from services.runtime.logs import log_event

#: After the first sign of a run under way, gather the consumers' reports this long [s] (> one heartbeat).
GATHER_S = 1.2
#: Services the stream waits for while they restart (the run's record), named in the ``start`` control.
HOLD_SERVICES = ("recorder",)
#: ``start`` detail key: True on the ``start`` the launcher sends again to a restarted source.
RESENT = "resent"


def run_under_way(credits) -> bool:
    """True when a consumer has reported an epoch handled (the run started before this source)."""
    with credits.cv:
        return any(p.t_ns >= 0 for p in credits.progress.values())


def resume_point(credits) -> int:
    """``t_ns`` [ns] of the last epoch every live consumer has handled (the slowest's report)."""
    with credits.cv:
        reports = list(credits.progress.values())
    going = [p.t_ns for p in reports if p.t_ns >= 0 and not p.done]
    return min(going) if going else max(p.t_ns for p in reports)


def start_or_resume(rt, listener, credits, *, autostart: bool, gate: bool, log) -> int | None | bool:
    """Announce and wait for ``start`` (None: a fresh stream) or a run under way (its :func:`resume_point` [ns]).

    ``credits`` (``services.runtime.flow_control.Credits``) follows the consumers'
    progress; with ``gate`` (unpaced) the consumers then gate the stream, without
    (paced) the stream only waits for a held consumer's restart. Returns False when
    stopped (a signal or ``shutdown``) before either.
    """
    rt.announce()
    if autostart:
        return None
    while True:
        if rt.stop_requested.is_set() or listener.shutdown.is_set():
            return False
        resent = listener.started.is_set() and bool(listener.start_detail.get(RESENT))
        if resent:  # sent again to a restarted source: the consumers' reports tell where the run is
            rt.wait_stop(GATHER_S)
        if run_under_way(credits):
            if not resent:
                rt.wait_stop(GATHER_S)
            t_ns = resume_point(credits)
            with credits.cv:
                services = sorted({svc for svc, _ in credits.progress})
            credits.hold, credits.paced = set(HOLD_SERVICES), not gate
            credits.join(services, timeout_s=0.0)
            log_event(log, "resuming", t_ns=t_ns, consumers=",".join(services))
            return t_ns
        if listener.started.is_set():
            break
        listener.started.wait(0.1)
    credits.hold = set(str(listener.start_detail.get("hold", "")).split(",")) - {""}
    credits.paced = not gate
    credits.join(listener.consumers())
    log_event(log, "start_received")
    return None


def end_again_for_latecomers(rt, credits, control, detail: dict, listener, log) -> int:
    """After the stream, until ``shutdown``: ``end_of_stream`` again whenever a consumer reports for the first time.

    A consumer restarted after the stream ended (a matcher back from its checkpoint)
    would otherwise wait for an end it missed; this one tells it (it then finishes
    on what it has). Returns how many times it was sent again.
    """
    from messages.types import Control

    with credits.cv:
        seen = set(credits.progress)
    sent = 0
    while not (listener.shutdown.is_set() or rt.stop_requested.is_set()):
        with credits.cv:
            new = set(credits.progress) - seen
        if new:
            seen |= new
            control.put(rt.stamper.make(Control, command="end_of_stream", detail=dict(detail)))
            sent += 1
            log_event(log, "end_of_stream_again", consumers=",".join(sorted(f"{s}/{i}" for s, i in new)))
        listener.shutdown.wait(0.2)
    return sent


def message_t(kind: str, payload: dict) -> int:
    """The stream time of a source message [ns]: a sample's ``end_t_ns`` (it follows that epoch), else ``t_ns``."""
    return int(payload["end_t_ns"] if kind == "sample" else payload["t_ns"])


def skip_published(messages: Iterable[tuple[str, dict]], after_t_ns: int | None, stamper
                   ) -> tuple[dict[str, int], Iterator[tuple[str, dict]]]:
    """Drop the messages of the stream up to ``after_t_ns`` (None: none); advance ``stamper`` past them.

    Returns the count dropped per kind and the rest of the stream.
    """
    it = iter(messages)
    skipped: dict[str, int] = {}
    if after_t_ns is None:
        return skipped, it
    for kind, payload in it:
        if message_t(kind, payload) > after_t_ns:
            it = itertools.chain([(kind, payload)], it)
            break
        skipped[kind] = skipped.get(kind, 0) + 1
    for kind, n in skipped.items():
        stamper.advance(kind, n)
    return skipped, it
