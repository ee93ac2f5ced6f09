"""The source's recent messages (services.runtime.resend): what a restarted recorder gets again."""

import pytest

from services.runtime.resend import RecentMessages


def _fill(recent: RecentMessages, epochs: range, batch: int) -> None:
    """Batches of ``batch`` epochs (1 Hz, t in s as ns): an ins batch and a gravity batch each, a sample per batch."""
    for first in range(epochs.start, epochs.stop, batch):
        times = [t * 10**9 for t in range(first, min(first + batch, epochs.stop))]
        recent.add(times[-1], "ins-pub", ("ins_batch", first), ins_times=times)
        recent.add(times[-1], "gravity-pub", ("gravity_batch", first))
        recent.add(times[-1], "sample-pub", ("sample", first))


def test_after_returns_the_messages_after_an_epoch_in_publication_order():
    recent = RecentMessages(keep_epochs=400)
    _fill(recent, range(0, 300), batch=60)
    kept, complete = recent.after(179 * 10**9)  # the recorder had flushed up to epoch 179 (end of batch 120..179)
    assert complete
    assert [k.message for k in kept] == [(kind, first) for first in (180, 240)
                                         for kind in ("ins_batch", "gravity_batch", "sample")]
    assert [k.publisher for k in kept[:3]] == ["ins-pub", "gravity-pub", "sample-pub"]
    # a report inside a batch: the whole batch again (consumers drop the epochs they have)
    assert [k.message for k in recent.after(200 * 10**9)[0]][0] == ("ins_batch", 180)
    assert recent.after(299 * 10**9) == ([], True)


def test_only_the_last_epochs_are_kept_and_an_older_report_is_said_incomplete():
    recent = RecentMessages(keep_epochs=120)
    _fill(recent, range(0, 600), batch=60)
    assert len(recent) == 3 * 2  # the batches of epochs 480..599
    kept, complete = recent.after(479 * 10**9)
    assert complete and [k.message[1] for k in kept] == [480, 480, 480, 540, 540, 540]
    kept, complete = recent.after(100 * 10**9)  # older than what is kept: what there is, and the gap said
    assert not complete and len(kept) == 6
    assert recent.after(-1)[1] is False


def test_unbatched_epochs_and_a_fresh_buffer():
    recent = RecentMessages(keep_epochs=5)
    assert recent.after(-1) == ([], True)
    for t in range(10):
        recent.add(t, "p", ("ins", t), ins_times=[t])
        recent.add(t, "p", ("gravity", t))
    assert [m.message for m in recent.after(7)[0]] == [("ins", 8), ("gravity", 8), ("ins", 9), ("gravity", 9)]
    assert recent.after(4)[1] and not recent.after(3)[1]
    with pytest.raises(ValueError, match="keep_epochs"):
        RecentMessages(0)


def test_a_message_recorded_in_two_segments_is_read_once_where_it_was_first_recorded():
    from services.files.mcap_format import SessionMessage
    from services.files.segments import _once

    seg0 = [SessionMessage("run/ins", "ins_batch", 10, b"batch-0"), SessionMessage("run/ins", "ins_batch", 20, b"batch-1")]
    seg1 = [SessionMessage("run/ins", "ins_batch", 30, b"batch-1"),  # the resend of what seg0 had flushed already
            SessionMessage("run/fix/pf", "fix", 31, b"batch-1"),  # same bytes on another key: another message
            SessionMessage("run/ins", "ins_batch", 40, b"batch-2")]
    assert [(m.topic, m.log_time_ns) for m in _once(iter(seg0 + seg1))] == [
        ("run/ins", 10), ("run/ins", 20), ("run/fix/pf", 31), ("run/ins", 40)]
