"""What a source published lately, kept to publish again for a held consumer that restarted.

The recorder (the run's record) reports as its progress only what it has flushed to
disk (``services/recorder.py``), and the source never runs more than the credit
window ahead of it (:mod:`services.runtime.flow_control`). A SIGKILLed recorder
therefore loses at most the epochs published after its last flush. The source keeps
its last :data:`KEEP_WINDOWS` credit windows of messages (:class:`RecentMessages`);
when a new instance of a held service has joined and its predecessor is gone, the
source publishes again, before its next message, every kept message after the
predecessor's last reported epoch (:meth:`Credits.take_resend
<services.runtime.flow_control.Credits.take_resend>`). The messages go out as they
were, header and sequence number included: the new recorder records them in its
segment, and every other consumer drops them as duplicates (it has their epochs by
``t_ns`` and their numbers), so nothing else changes. Readers of a session in
segments count a message recorded in two segments once
(``services.files.segments.iter_recorded``).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

#: Credit windows of epochs a source keeps: the recorder's flushed progress is at most one window (plus one epoch
#: batch) behind the source.
KEEP_WINDOWS = 2


@dataclass(frozen=True)
class Kept:
    """One published message: the time of its last epoch [ns], its publisher, the message as published."""

    t_ns: int
    publisher: object
    message: object


class RecentMessages:
    """The messages of a source's last ``keep_epochs`` INS epochs, in publication order.

    Parameters
    ----------
    keep_epochs : int
        INS epochs to keep (> 0); a message is dropped once its last epoch is older
        than the oldest of them.
    """

    def __init__(self, keep_epochs: int):
        if keep_epochs < 1:
            raise ValueError(f"keep_epochs must be >= 1, got {keep_epochs}")
        self.keep_epochs = int(keep_epochs)
        self._epochs: collections.deque[int] = collections.deque(maxlen=self.keep_epochs)  # t_ns of the INS epochs
        self._kept: collections.deque[Kept] = collections.deque()
        self._dropped_t_ns: int | None = None  # last epoch of the newest message dropped [ns]

    def add(self, t_ns: int, publisher, message, *, ins_times=()) -> None:
        """Keep ``message`` (last epoch ``t_ns`` [ns]) put by ``publisher``; ``ins_times``: the INS epochs it holds."""
        self._epochs.extend(int(t) for t in ins_times)
        self._kept.append(Kept(int(t_ns), publisher, message))
        if len(self._epochs) == self.keep_epochs:
            floor = self._epochs[0]
            while self._kept and self._kept[0].t_ns < floor:
                dropped = self._kept.popleft().t_ns
                self._dropped_t_ns = dropped if self._dropped_t_ns is None else max(self._dropped_t_ns, dropped)

    def after(self, t_ns: int) -> tuple[list[Kept], bool]:
        """The kept messages whose last epoch is after ``t_ns`` [ns], in publication order, and whether they cover
        everything after it (False when older messages had already been dropped)."""
        out = [k for k in self._kept if k.t_ns > t_ns]
        return out, self._dropped_t_ns is None or self._dropped_t_ns <= t_ns

    def __len__(self) -> int:
        return len(self._kept)
