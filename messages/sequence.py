"""Sequence numbers: assigning them (:class:`Stamper`) and checking them (:class:`SequenceTracker`).

A stream is the messages of one kind from one publisher; its ``seq`` runs 0, 1, 2,
... without holes. A receiver keeps, per stream, the next expected number ``e``:

* ``seq == e``: in order, ``e <- e + 1``;
* ``seq > e``: a gap, the numbers ``e .. seq-1`` are missing, ``e <- seq + 1``;
* ``seq < e``: if ``seq`` is a missing number it arrived late (reordered): it stops
  being missing; otherwise it is a duplicate.

``gaps`` is the count of numbers currently missing. With ``start=None`` the first
number seen on a stream is its baseline (a late joiner counts nothing before it);
with ``start=0`` numbers before the first one seen count as missing too. At the end
of a stream, :meth:`SequenceTracker.end_of_stream` with the publisher's last number
(carried by the ``end_of_stream`` control message) counts a lost tail.
"""

from __future__ import annotations

import enum
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable

from messages.types import Message


class Arrival(enum.Enum):
    """How one observed sequence number relates to its stream."""

    FIRST = "first"
    IN_ORDER = "in_order"
    GAP = "gap"
    LATE = "late"
    DUPLICATE = "duplicate"


@dataclass
class StreamStats:
    """Counters of one stream (kind, publisher).

    Attributes
    ----------
    received : int
        Messages observed, duplicates included.
    gaps : int
        Sequence numbers currently missing.
    late : int
        Messages that arrived after a higher number (filled a hole).
    duplicates : int
        Messages whose number had already been seen.
    next_expected : int
        The number the next in-order message carries.
    """

    received: int = 0
    gaps: int = 0
    late: int = 0
    duplicates: int = 0
    next_expected: int = 0
    holes: OrderedDict[int, None] = field(default_factory=OrderedDict, repr=False)


class SequenceTracker:
    """Per-stream sequence gap, reorder and duplicate counting for a receiver.

    Parameters
    ----------
    start : int or None
        First sequence number of every stream; None (default) takes the first
        number seen on each stream as its baseline.
    max_holes : int
        Missing numbers remembered per stream to tell late arrivals from duplicates;
        beyond it the lowest are forgotten (they stay counted as missing, and a late
        arrival of one is then counted as a duplicate).
    """

    def __init__(self, *, start: int | None = None, max_holes: int = 65536):
        if start is not None and (isinstance(start, bool) or not isinstance(start, int) or start < 0):
            raise ValueError(f"start must be None or an int >= 0, got {start!r}")
        if isinstance(max_holes, bool) or not isinstance(max_holes, int) or max_holes < 0:
            raise ValueError(f"max_holes must be an int >= 0, got {max_holes!r}")
        self.start = start
        self.max_holes = max_holes
        self._streams: dict[tuple[str, str], StreamStats] = {}

    def observe(self, kind: str, publisher: str, seq: int) -> Arrival:
        """Account for one received message of ``kind`` from ``publisher`` numbered ``seq``."""
        key = (kind, publisher)
        s = self._streams.get(key)
        if s is None:
            s = self._streams[key] = StreamStats(next_expected=seq if self.start is None else self.start)
            first = True
        else:
            first = False
        s.received += 1
        if seq == s.next_expected:
            s.next_expected += 1
            return Arrival.FIRST if first else Arrival.IN_ORDER
        if seq > s.next_expected:
            self._open(s, s.next_expected, seq)
            s.next_expected = seq + 1
            return Arrival.GAP
        if seq in s.holes:
            del s.holes[seq]
            s.gaps -= 1
            s.late += 1
            return Arrival.LATE
        s.duplicates += 1
        return Arrival.DUPLICATE

    def track(self, msg: Message) -> Arrival:
        """:meth:`observe` for a decoded message (its ``KIND``, ``publisher`` and ``seq``)."""
        return self.observe(msg.KIND, msg.publisher, msg.seq)

    def end_of_stream(self, kind: str, publisher: str, last_seq: int) -> int:
        """Count the numbers after the last one received up to ``last_seq`` as missing.

        Returns
        -------
        int
            Numbers newly counted missing.
        """
        key = (kind, publisher)
        s = self._streams.get(key)
        if s is None:
            s = self._streams[key] = StreamStats(next_expected=self.start or 0)
        if last_seq < s.next_expected:
            return 0
        before = s.gaps
        self._open(s, s.next_expected, last_seq + 1)
        s.next_expected = last_seq + 1
        return s.gaps - before

    def _open(self, s: StreamStats, lo: int, hi: int) -> None:
        """Mark ``lo .. hi-1`` missing, remembering at most ``max_holes`` of the highest."""
        s.gaps += hi - lo
        for n in range(max(lo, hi - self.max_holes), hi):
            s.holes[n] = None
        while len(s.holes) > self.max_holes:
            s.holes.popitem(last=False)  # holes are inserted in increasing order

    def stats(self, kind: str, publisher: str) -> StreamStats:
        """Counters of one stream (zeros if never seen)."""
        return self._streams.get((kind, publisher), StreamStats())

    def streams(self) -> dict[tuple[str, str], StreamStats]:
        """Counters of every stream seen, by (kind, publisher)."""
        return dict(self._streams)

    @property
    def received(self) -> int:
        """Messages observed on all streams."""
        return sum(s.received for s in self._streams.values())

    @property
    def gaps(self) -> int:
        """Sequence numbers currently missing on all streams."""
        return sum(s.gaps for s in self._streams.values())

    @property
    def late(self) -> int:
        """Late (reordered) arrivals on all streams."""
        return sum(s.late for s in self._streams.values())

    @property
    def duplicates(self) -> int:
        """Duplicates on all streams."""
        return sum(s.duplicates for s in self._streams.values())


class Stamper:
    """Fills the header of outgoing messages: run id, publisher, next seq per kind, stamp.

    Parameters
    ----------
    run_id : str
        Run the messages belong to.
    publisher : str
        Identifier of this process instance.
    clock : callable, optional
        Returns the stamp [ns]; default ``time.time_ns``.
    """

    def __init__(self, *, run_id: str, publisher: str, clock: Callable[[], int] = time.time_ns):
        self.run_id = run_id
        self.publisher = publisher
        self.clock = clock
        self._next: dict[str, int] = {}

    def make(self, cls: type[Message], **payload) -> Message:
        """A new ``cls`` message with the header filled in and the kind's counter advanced."""
        seq = self._next.get(cls.KIND, 0)
        msg = cls(run_id=self.run_id, publisher=self.publisher, seq=seq, stamp_ns=self.clock(), **payload)
        self._next[cls.KIND] = seq + 1
        return msg

    def make_numbered(self, cls: type[Message], seq: int, **payload) -> Message:
        """A new ``cls`` message with sequence number ``seq`` (an epoch batch's number); the counter goes past it."""
        msg = cls(run_id=self.run_id, publisher=self.publisher, seq=int(seq), stamp_ns=self.clock(), **payload)
        self._next[cls.KIND] = max(self._next.get(cls.KIND, 0), int(seq) + 1)
        return msg

    def advance(self, kind: str, n: int) -> None:
        """Skip ``n`` sequence numbers of ``kind`` (a restarted source resuming its stream with the numbers it had)."""
        self._next[kind] = self._next.get(kind, 0) + int(n)

    def last_seq(self) -> dict[str, int]:
        """Last sequence number issued per kind (for the end_of_stream control detail)."""
        return {kind: n - 1 for kind, n in self._next.items()}
