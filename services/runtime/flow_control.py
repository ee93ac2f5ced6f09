"""End-to-end flow control: consumers report their progress, the source runs on credit.

Transport back-pressure alone is not flow control: zenoh closes a link whose BLOCK
publisher waited ``wait_before_close`` (5 s), and a stalled consumer then loses
thousands of epochs. So every consumer the run waits for (matchers, recorder,
evaluator) publishes a :class:`~messages.types.Progress` on
``gravnav/<run>/progress/<service>/<id>`` (:class:`ProgressReporter`): every
:data:`PROGRESS_EVERY_EPOCHS` epochs, as a heartbeat every :data:`HEARTBEAT_S`
seconds, and once done. Unpaced, the source (:class:`Credits`) never publishes an
epoch more than ``window`` epochs ahead of the slowest *gating* consumer:

* a consumer gates from the start of the stream when its service is one the run
  waits for (the ``consumers`` of the ``start`` control, waited for up to
  ``join_timeout_s`` before the first epoch);
* a consumer that shows up later (a restarted matcher, a session that reconnected)
  gates once its progress has reached the source's window, so it can never hold
  the stream back for epochs it will not get;
* a consumer whose liveliness token goes away leaves at once (a dead matcher never
  stalls the run) and, back, rejoins by the rule above;
* a consumer that holds the stream back longer than ``stall_s`` leaves too
  (``consumer_stalled`` in the log) and rejoins like a newcomer;
* except a consumer of a *held* service (:attr:`Credits.hold`: the recorder, the
  run's record, named in the ``start`` control): gone, the stream waits for a new
  instance of its service (the bench restarts it), at most ``hold_s``, so its
  restart loses nothing: once the new instance reports, the source publishes again
  what it published after the dead one's last report (:meth:`Credits.take_resend`,
  :mod:`services.runtime.resend`; ``consumer_awaited`` / ``consumer_back`` /
  ``resent`` in the log);
* a consumer of the run's matching samples (a built-in matcher) reports the
  ``end_t_ns`` of the last sample it handled: one that has handled the last
  sample published never holds the stream back (:meth:`Credits.sample_published`),
  so a window shorter than a matching interval cannot stall the run. A consumer of
  raw epochs is then held at most one interval past the window.

Paced runs (``--realtime X``, :attr:`Credits.paced`) are not gated: the pace bounds
the stream already; they only wait for a held consumer's restart.
"""

from __future__ import annotations

import collections
import logging
import threading
import time

from messages import keys
from messages.types import Progress
from services.runtime.logs import log_event
from services.runtime.presence import Presence, follow
from services.runtime.service import ServiceRuntime

#: Epochs between two progress reports of a consumer.
PROGRESS_EVERY_EPOCHS = 20
#: Longest time between two progress reports of a consumer [s] (a heartbeat when nothing moves).
HEARTBEAT_S = 0.5
#: Epochs the source may run ahead of the slowest gating consumer (unpaced); W epochs of the stream
#: (~3 messages each) fit comfortably in zenoh's queues and the consumers' inboxes.
CREDIT_WINDOW_EPOCHS = 200
#: A consumer that holds the stream back longer than this leaves the credit set [s].
CREDIT_STALL_S = 60.0
#: Before the first epoch, wait at most this long for the progress of the consumers the run waits for [s].
JOIN_TIMEOUT_S = 10.0
#: The stream waits at most this long for a held consumer that went away to be back [s].
HOLD_S = 30.0


class ProgressReporter:
    """The progress reports of one consumer: call :meth:`handled` as epochs are handled, :meth:`tick` when idle.

    Parameters
    ----------
    rt : ServiceRuntime
        The consumer's open runtime (its service name and instance id make the key).
    run : str
        Run id.
    every_epochs : int
        Report every this many epochs.
    heartbeat_s : float
        Report at least this often [s].
    """

    def __init__(self, rt: ServiceRuntime, run: str, *, every_epochs: int = PROGRESS_EVERY_EPOCHS,
                 heartbeat_s: float = HEARTBEAT_S):
        self.rt = rt
        # reliable and sent at once (express); never put it from a zenoh callback (a BLOCK put there can wait on the
        # very link whose reading it holds up)
        self.pub = rt.publisher(keys.progress(run, rt.service, rt.instance), express=True, remote_only=True)
        self.every_epochs, self.heartbeat_s = int(every_epochs), float(heartbeat_s)
        self.epochs, self.t_ns, self.done = 0, -1, False
        self._sent_epochs, self._sent_at = -1, 0.0
        self._lock = threading.Lock()

    def handled(self, epochs: int, t_ns: int) -> None:
        """``epochs`` epochs fully handled so far, the last of time ``t_ns`` [ns]; reports when due."""
        with self._lock:
            self.epochs, self.t_ns = int(epochs), int(t_ns)
            due = self.epochs - self._sent_epochs >= self.every_epochs
        if due:
            self.send()

    def tick(self) -> None:
        """Report again if nothing was sent for a heartbeat."""
        if time.monotonic() - self._sent_at >= self.heartbeat_s:
            self.send()

    def finish(self) -> None:
        """The whole stream is handled: the last report."""
        self.done = True
        self.send()

    def send(self) -> None:
        """Report now."""
        with self._lock:
            msg = self.rt.stamper.make(Progress, service=self.rt.service, epochs=self.epochs, t_ns=self.t_ns,
                                       done=self.done)
            self._sent_epochs, self._sent_at = self.epochs, time.monotonic()
        self.pub.put(msg)


class Credits:
    """The source's side: the consumers' progress and presence, and the wait that keeps it within the window.

    Parameters
    ----------
    rt : ServiceRuntime
        The source's open runtime.
    run : str
        Run id.
    window : int
        Epochs the source may run ahead of the slowest gating consumer (> 0).
    stall_s : float
        A consumer holding the stream back longer than this leaves the credit set [s].
    log : logging.Logger, optional
    """

    def __init__(self, rt: ServiceRuntime, run: str, *, window: int = CREDIT_WINDOW_EPOCHS,
                 stall_s: float = CREDIT_STALL_S, log: logging.Logger | None = None, hold_s: float = HOLD_S):
        if window < 1:
            raise ValueError(f"window must be >= 1 epoch, got {window}")
        self.rt, self.window, self.stall_s, self.log = rt, int(window), float(stall_s), log or rt.log
        self.hold: set[str] = set()  # services the stream waits for while they restart
        self.hold_s = float(hold_s)
        self.paced = False  # a paced stream: no window, only the wait for a held consumer's restart
        self._gone: dict[tuple[str, str], float] = {}  # held consumers gone, since when (monotonic) [s]
        self._resent_for: set[tuple[str, str]] = set()  # gone held consumers whose successor had the resend
        self._successor_seen = False  # a second instance of a held service has reported: a resend may be due
        self.cv = threading.Condition()
        self.progress: dict[tuple[str, str], Progress] = {}
        self.gating: set[tuple[str, str]] = set()
        self.published: collections.deque[int] = collections.deque(maxlen=self.window)  # t_ns of the last W epochs
        self.last_sample_end: int | None = None  # end_t_ns of the last sample published
        self.stats = {"credit_waits": 0, "credit_wait_s": 0.0, "credit_stalls": 0, "credit_joins": 0,
                      "credit_leaves": 0, "credit_holds": 0, "credit_hold_s": 0.0, "resends": 0, "resent_messages": 0,
                      "resend_incomplete": 0}
        self.held_by: collections.Counter[str] = collections.Counter()  # service -> time it held the source [s]
        self.presence = Presence()
        rt.subscribe(keys.progress_all(run), self._on_progress, expected=Progress)
        rt.adopt(follow(rt.session, self.presence))

    # -- zenoh callbacks
    def _on_progress(self, msg: Progress) -> None:
        member = (msg.service, msg.publisher)
        with self.cv:
            if member not in self.progress and msg.service in self.hold and any(
                    s == msg.service for s, _ in self.progress):
                self._successor_seen = True
            self.progress[member] = msg
            if member not in self.gating and self.published and not msg.done and self._caught_up(msg.t_ns,
                                                                                                  self.published[0]):
                self.gating.add(member)  # a newcomer that reached the window
                self.stats["credit_joins"] += 1
            self.cv.notify_all()

    def _caught_up(self, t_ns: int, floor_ns: int) -> bool:
        """A consumer that has handled up to ``t_ns`` is not behind the epoch of ``floor_ns``, or has every sample."""
        return t_ns >= floor_ns or (self.last_sample_end is not None and t_ns >= self.last_sample_end)

    # -- the source
    def sample_published(self, end_t_ns: int) -> None:
        """The source published the sample completed at ``end_t_ns`` [ns]."""
        with self.cv:
            self.last_sample_end = int(end_t_ns)

    def join(self, services, timeout_s: float = JOIN_TIMEOUT_S) -> list[str]:
        """Before the first epoch: wait until each of ``services`` has an instance reporting progress; they gate.

        Returns the services that never reported within ``timeout_s`` [s] (they join later like newcomers).
        """
        wanted = set(services)
        deadline = time.monotonic() + timeout_s
        with self.cv:
            while True:
                seen = {svc for svc, _ in self.progress}
                if wanted <= seen or self.rt.stop_requested.is_set() or time.monotonic() >= deadline:
                    break
                self.cv.wait(0.05)
            self.gating |= {m for m in self.progress if m[0] in wanted}
            missing = sorted(wanted - {svc for svc, _ in self.progress})
        log_event(self.log, "credit_join", consumers=",".join(sorted(f"{s}/{i}" for s, i in self.gating)) or "-",
                  missing=",".join(missing) or "-", window=self.window)
        return missing

    def _holding(self, floor_ns: int | None) -> list[tuple[str, str]]:
        """Gating consumers, live, that have not yet handled the epoch of ``floor_ns`` (None: only held ones gone)."""
        out = []
        for member in list(self.gating):
            service, instance = member
            if self.presence.is_known(service, instance) and instance not in self.presence.live_instances(service):
                if self._awaited(member):
                    out.append(member)
                    continue
                self.gating.discard(member)  # its session is gone: it leaves at once
                self.stats["credit_leaves"] += 1
                log_event(self.log, "consumer_left", service=service, instance=instance)
                continue
            p = self.progress.get(member)
            if floor_ns is not None and p is not None and not p.done and not self._caught_up(p.t_ns, floor_ns):
                out.append(member)
        return out

    def _awaited(self, member: tuple[str, str]) -> bool:
        """A gone consumer of a held service: True while the stream waits for a new instance (at most ``hold_s``)."""
        service = member[0]
        if service not in self.hold:
            return False
        now = time.monotonic()
        if member not in self._gone:
            self._gone[member] = now
            self.stats["credit_holds"] += 1
            log_event(self.log, "consumer_awaited", logging.WARNING, service=service, instance=member[1],
                      hold_s=self.hold_s)
        waited = now - self._gone[member]
        # back = a live instance that has reported (it is subscribed: the resend reaches it)
        back = any((service, other) in self.progress for other in self.presence.live_instances(service))
        if back or waited > self.hold_s:
            self.stats["credit_hold_s"] += waited
            log_event(self.log, "consumer_back" if back else "consumer_not_back", service=service,
                      waited_s=round(waited, 3))
            return False  # a new instance joins like a newcomer
        return True

    def take_resend(self) -> list[tuple[str, str, int]]:
        """Gone instances of a held service that a live successor has replaced, each once: ``(service, instance,
        t_ns)`` with the last epoch it reported handled (-1: none) [ns]; the source publishes again what came after."""
        if not self._successor_seen:  # the source's hot path: one test per message in a run without a restart
            return []
        out = []
        with self.cv:
            for member, p in self.progress.items():
                service, instance = member
                if service not in self.hold or member in self._resent_for:
                    continue
                live = self.presence.live_instances(service)
                if (self.presence.is_known(service, instance) and instance not in live
                        and any((service, other) in self.progress for other in live)):
                    self._resent_for.add(member)
                    out.append((service, instance, int(p.t_ns)))
        return out

    def resent(self, service: str, instance: str, after_t_ns: int, messages: int, complete: bool) -> None:
        """The source published ``messages`` again for the successor of ``service``/``instance``."""
        with self.cv:
            self.stats["resends"] += 1
            self.stats["resent_messages"] += int(messages)
            self.stats["resend_incomplete"] += 0 if complete else 1
        log_event(self.log, "resent" if complete else "resent_incomplete", logging.INFO if complete else logging.WARNING,
                  service=service, instance=instance, after_t_ns=after_t_ns, messages=messages)

    def before_epoch(self, t_ns: int) -> None:
        """Block until publishing the epoch of ``t_ns`` keeps every gating consumer within the window."""
        self.before_epochs((t_ns,))

    def before_epochs(self, times) -> None:
        """:meth:`before_epoch` for consecutive epochs published at once (an epoch batch; at most a window of them).

        One wait, for the last epoch's floor: the floors of the earlier ones are older.
        """
        times = [int(t) for t in times]
        if len(times) > self.window:
            raise ValueError(f"an epoch batch must not exceed the credit window ({self.window}), got {len(times)}")
        with self.cv:
            self.published.extend(times[:-1])
            if self.paced:
                self._wait(None)
            elif len(self.published) == self.window:
                self._wait(self.published[0])
            self.published.append(times[-1])

    def _wait(self, floor_ns: int | None) -> None:
        holding = self._holding(floor_ns)
        if not holding:
            return
        t0 = time.monotonic()
        self.stats["credit_waits"] += 1
        while holding and not self.rt.stop_requested.is_set():
            if time.monotonic() - t0 > self.stall_s:
                for member in holding:
                    self.gating.discard(member)
                    self.stats["credit_stalls"] += 1
                    log_event(self.log, "consumer_stalled", logging.WARNING, service=member[0], instance=member[1],
                              waited_s=round(time.monotonic() - t0, 3))
                break
            t_wait = time.monotonic()
            self.cv.wait(0.05)
            for service in {m[0] for m in holding}:
                self.held_by[service] += time.monotonic() - t_wait
            holding = self._holding(floor_ns)
        self.stats["credit_wait_s"] += time.monotonic() - t0

    def summary(self) -> dict:
        """What the credits did, for the ``end_of_stream`` detail ({} when no consumer ever reported).

        Who held the source how long is logged (``credit_held_by``: service -> seconds)."""
        with self.cv:
            if not self.progress:
                return {}
            if self.held_by:
                log_event(self.log, "credit_held_by", **{svc: round(s, 3) for svc, s in self.held_by.most_common()})
            return {**self.stats, "credit_wait_s": round(self.stats["credit_wait_s"], 3),
                    "credit_hold_s": round(self.stats["credit_hold_s"], 3), "credit_window": self.window,
                    "credit_consumers": len(self.progress)}
