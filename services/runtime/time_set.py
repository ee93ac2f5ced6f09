"""A compact set of time stamps: every epoch a consumer has handled, at 8 bytes an epoch.

A Python ``set`` of the 86 400 ``t_ns`` of a 24-h run at 1 Hz holds ~7 MB and grows
with the mission (measured: 3.5 MB a 12-h half). :class:`TimeSet` keeps the newest
stamps in a small set and merges them, sorted and unique, into an ``int64`` array
whenever that set reaches :data:`MERGE_EVERY`: membership is a set lookup or a
binary search, and an epoch that comes twice (a resend after a restart) is still
found.
"""

from __future__ import annotations

import numpy as np

#: Stamps kept in the small set before they are merged into the sorted array.
MERGE_EVERY = 4096


class TimeSet:
    """``add`` (True when new) / ``in`` / ``len`` over integer time stamps [ns]."""

    def __init__(self) -> None:
        self._sorted = np.empty(0, dtype=np.int64)
        self._last_sorted = -(2**63)  # the array's largest stamp: a newer one needs no search (the usual case)
        self._recent: set[int] = set()

    def __contains__(self, t_ns: int) -> bool:
        if t_ns in self._recent:
            return True
        if t_ns > self._last_sorted:
            return False
        i = int(np.searchsorted(self._sorted, t_ns))
        return i < self._sorted.size and int(self._sorted[i]) == t_ns

    def add(self, t_ns: int) -> bool:
        """Add ``t_ns``: True if it is new; one already in the set changes nothing (False)."""
        if t_ns in self:
            return False
        self._recent.add(int(t_ns))
        if len(self._recent) >= MERGE_EVERY:
            self._sorted = np.union1d(self._sorted, np.fromiter(self._recent, dtype=np.int64, count=len(self._recent)))
            self._last_sorted = int(self._sorted[-1])
            self._recent.clear()
        return True

    def __len__(self) -> int:
        return self._sorted.size + len(self._recent)
