"""services.runtime.time_set: a compact set of time stamps, exact across its merges."""

import numpy as np

from services.runtime import time_set
from services.runtime.time_set import TimeSet


def test_membership_and_length_across_merges_duplicates_and_disorder(monkeypatch):
    monkeypatch.setattr(time_set, "MERGE_EVERY", 7)
    rng = np.random.default_rng(2)
    stamps = [int(t) for t in rng.permutation(np.arange(100) * 1_000_000_000 + 86_400_000_000_000)]
    seen, ts = set(), TimeSet()
    for t in stamps + stamps[:30]:  # then thirty again: a resend counts once
        assert (t in ts) == (t in seen)
        assert ts.add(t) == (t not in seen)
        seen.add(t)
        assert len(ts) == len(seen)
    assert all(t in ts for t in stamps)
    assert 86_400_000_000_000 - 1 not in ts and 86_400_000_000_000 + 100 * 1_000_000_000 not in ts and 5 not in ts
    assert ts._sorted.size == 98 and len(ts._recent) == 2  # merged, sorted, unique
    assert np.all(np.diff(ts._sorted) > 0)
