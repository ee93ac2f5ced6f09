"""Epoch batches of an unpaced stream (messages/WIRE.md "Epoch batches"): exact cases."""

import numpy as np
import pytest

from messages.codec import decode, encode
from messages.types import GravityBatch, InsBatch, TruthBatch
from services.runtime.epoch_batches import BATCH_KIND, batch_payload, batched, unbatched


def epoch_stream(n: int, interval: int = 4):
    """Per epoch truth, ins, gravity (t = i s), and a sample completed every ``interval`` epochs."""
    out = []
    for i in range(n):
        t = i * 1_000_000_000
        out.append(("truth", {"t_ns": t, "position": np.array([i, -i], float), "velocity": np.array([1.0, 0.0])}))
        out.append(("ins", {"t_ns": t, "position": np.array([i + 0.5, -i], float), "velocity": np.array([1.0, 0.0]),
                            "covariance": (10.0 + i) * np.eye(2)}))
        out.append(("gravity", {"t_ns": t, "anomaly_mgal": float("nan") if i == 3 else 0.25 * i}))
        if i % interval == 0:
            out.append(("sample", {"k": i // interval, "end_t_ns": t}))
    return out


def test_batches_hold_each_kinds_epochs_in_order_and_number_them():
    stream = epoch_stream(10)
    out = list(batched(stream, 4))
    kinds = [k for k, _ in out]
    assert kinds.count("ins_batch") == kinds.count("truth_batch") == kinds.count("gravity_batch") == 3  # 4 + 4 + 2
    for kind in BATCH_KIND.values():
        got = [p for k, p in out if k == kind]
        assert [p["seq"] for p in got] == [0, 1, 2]
        assert [len(p["t_ns"]) for p in got] == [4, 4, 2]
        assert sum((p["t_ns"] for p in got), []) == [i * 1_000_000_000 for i in range(10)]
    ins = [p for k, p in out if k == "ins_batch"]
    np.testing.assert_array_equal(ins[1]["covariance"][0], 14.0 * np.eye(2))
    grav = [p for k, p in out if k == "gravity_batch"][0]
    assert np.isnan(grav["anomaly_mgal"][3]) and grav["anomaly_mgal"][2] == 0.5


def test_a_sample_follows_the_epochs_it_was_formed_from():
    out = list(batched(epoch_stream(10), 4))
    sent = {"ins": -1, "gravity": -1}
    for kind, p in out:
        if kind in ("ins_batch", "gravity_batch"):
            sent[kind[:-6]] = p["t_ns"][-1]
        if kind == "sample":
            assert p["end_t_ns"] <= min(sent.values())
    assert [p["k"] for k, p in out if k == "sample"] == [0, 1, 2]


def test_unbatching_gives_back_the_epochs_exactly():
    stream = epoch_stream(7)
    out = list(batched(stream, 3))
    raw = [(k, p) for kind, b in out if kind in BATCH_KIND.values()
           for k, p in unbatched(kind, {n: v for n, v in b.items() if n != "seq"})]
    for kind in BATCH_KIND:
        want = [p for k, p in stream if k == kind]
        got = [p for k, p in raw if k == kind]
        assert len(got) == len(want)
        for a, b in zip(want, got):
            assert a.keys() == b.keys()
            for name in a:
                np.testing.assert_array_equal(a[name], b[name])


def test_a_resumed_stream_finishes_the_batch_it_resumes_in_under_its_number():
    stream = epoch_stream(10)
    rest = [(k, p) for k, p in stream if p.get("t_ns", p.get("end_t_ns")) >= 6_000_000_000]  # epochs 6..
    out = list(batched(rest, 4, counts_before={"truth": 6, "ins": 6, "gravity": 6}))
    ins = [p for k, p in out if k == "ins_batch"]
    assert [p["seq"] for p in ins] == [1, 2]  # epochs 6, 7 end batch 1; 8, 9 are batch 2
    assert [len(p["t_ns"]) for p in ins] == [2, 2]


def test_batch_messages_round_trip_and_refuse_mismatched_rows():
    header = {"run_id": "r", "publisher": "p", "seq": 0, "stamp_ns": 1}
    stream = epoch_stream(5)
    for kind, cls in (("truth", TruthBatch), ("ins", InsBatch), ("gravity", GravityBatch)):
        msg = cls(**header, **batch_payload(kind, [p for k, p in stream if k == kind]))
        assert decode(encode(msg)) == msg and len(msg.t_ns) == 5
    with pytest.raises(ValueError, match="position must have one row per epoch"):
        TruthBatch(**header, t_ns=[0, 1], position=np.zeros((3, 2)), velocity=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="strictly increasing"):
        GravityBatch(**header, t_ns=[2, 1], anomaly_mgal=[0.0, 0.0])
    with pytest.raises(ValueError, match="at least one epoch"):
        GravityBatch(**header, t_ns=[], anomaly_mgal=np.zeros(0))
    with pytest.raises(ValueError, match="size"):
        list(batched(stream, 0))


def test_a_version_3_message_still_reads():
    """v4 only added the batches: a session recorded under v3 replays (its messages decode as they are)."""
    from messages.examples import EXAMPLES

    data = encode(EXAMPLES["gravity"])
    old = data.replace(b"\xa1v\x04", b"\xa1v\x03", 1)
    assert old != data
    msg = decode(old)
    assert msg.schema_version == 3 and msg.anomaly_mgal == EXAMPLES["gravity"].anomaly_mgal
