"""The children of a one-host run: process records, their memory, their supervision, and loopback helpers.

:class:`Supervisor` is the bench as a supervisor (ARCHITECTURE.md "Flow control and
supervision (revision 2)"): a child that dies while the run goes on is restarted
with its own command line, at most :attr:`RestartPolicy.max_restarts` times per
child in any :attr:`RestartPolicy.window_s` seconds; past that the child is
recorded as failed and the run goes on without it. Every death is one fault
record (child, pid, exit code or signal, when (``at_s`` since the bench began,
``at_utc``), whether and when it was restarted,
and its downtime: from the death to the restarted instance's liveliness token);
the launcher puts them in results.json (``bench.faults``). Only the launcher ends
a run.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from services.files.mcap_format import utc_now_iso
from services.runtime.forked_start import ForkedProcess, known_exit_code

#: Restarts of one child allowed within :data:`RESTART_WINDOW_S`; one more and it is recorded as failed.
MAX_RESTARTS = 3
#: The window of the restart rate [s].
RESTART_WINDOW_S = 60.0


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_tcp(host: str, port: int, timeout_s: float) -> bool:
    """Wait until ``host:port`` accepts TCP connections (True) or ``timeout_s`` [s] passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def rss_mb(pid: int) -> float | None:
    """Resident set size of process ``pid`` [MB] (Linux ``/proc``), None if unreadable."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class RssMonitor:
    """Memory of every child over the stream [MB]: sampled about once a second.

    ``summary()`` gives per child the RSS at the start of the stream, half-way, at
    the end of the source's stream (before the evaluator draws its plots) and the
    largest seen.
    """

    def __init__(self):
        self.series: dict[str, list[tuple[float, float]]] = {}
        self.end_of_stream: dict[str, float] = {}
        self._t = 0.0
        self._lock = threading.Lock()

    def sample(self, children, *, every_s: float = 0.0, end_of_stream: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            if every_s and now - self._t < every_s:
                return
            self._t = now
            for c in children:
                if c.proc is None or c.proc.poll() is not None:
                    continue
                mb = rss_mb(c.proc.pid)
                if mb is None:
                    continue
                self.series.setdefault(c.name, []).append((now, mb))
                if end_of_stream:
                    self.end_of_stream[c.name] = mb

    def summary(self) -> dict:
        out = {}
        with self._lock:
            for name, pts in self.series.items():
                t = [p[0] for p in pts]
                t_end = t[-1]
                mid_t = t[0] + 0.5 * (t_end - t[0])
                mid = min(pts, key=lambda p: abs(p[0] - mid_t))[1]
                out[name] = {"start": round(pts[0][1], 1), "mid": round(mid, 1),
                             "end_of_stream": round(self.end_of_stream.get(name, pts[-1][1]), 1),
                             "end": round(pts[-1][1], 1), "max": round(max(p[1] for p in pts), 1)}
        return out


@dataclass
class Child:
    """One child process of the bench."""

    name: str
    service: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None  # or a services.runtime.forked_start.ForkedProcess
    restarts: int = 0
    failed: bool = False
    forked: bool = False  # started as a fork of the fork server (and so restarted, while one can be had)

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


@dataclass(frozen=True)
class RestartPolicy:
    """How often a child may be restarted: ``max_restarts`` within any ``window_s`` [s]; 0 restarts never."""

    max_restarts: int = MAX_RESTARTS
    window_s: float = RESTART_WINDOW_S


def exit_fields(rc: int) -> dict:
    """``exit_code`` and, for a death by signal (``rc < 0``), ``signal`` (its name) of a return code."""
    out: dict = {"exit_code": int(rc)}
    if rc < 0:
        try:
            out["signal"] = signal.Signals(-rc).name
        except ValueError:
            out["signal"] = f"SIG{-rc}"
    return out


@dataclass
class _Outage:
    """An open fault: the child is down until a new instance of its service holds a liveliness token."""

    record: dict
    service: str
    died_at: float
    before: set = field(default_factory=set)


class Supervisor:
    """Restarts the children that die (bounded rate) and keeps a record of every fault.

    Parameters
    ----------
    restart : callable
        ``restart(child)`` starts ``child`` again with its own command line (a new ``proc``).
    live_instances : callable
        ``live_instances(service) -> set`` of instance ids holding a liveliness token now
        (``services.runtime.presence.Presence.live_instances``): the end of an outage.
    policy : RestartPolicy
    clock : callable
        Monotonic clock [s].
    """

    def __init__(self, restart: Callable, live_instances: Callable[[str], set], policy: RestartPolicy = RestartPolicy(),
                 *, clock: Callable[[], float] = time.monotonic):
        self.restart, self.live_instances, self.policy, self.clock = restart, live_instances, policy, clock
        self.t0 = clock()
        self.faults: list[dict] = []
        self.active = True
        self._times: dict[str, list[float]] = {}
        self._open: list[_Outage] = []

    def _since(self, t: float) -> float:
        return round(t - self.t0, 3)

    def poll(self, children) -> list[dict]:
        """Handle every child that died since the last call; return the new fault records."""
        new = []
        for child in list(children):
            if child.proc is None or child.failed or child.proc.poll() is None or not self.active:
                continue
            new.append(self._died(child, child.proc.returncode))
        self._close_outages()
        return new

    def _died(self, child, rc: int) -> dict:
        now = self.clock()
        recent = [t for t in self._times.get(child.name, []) if now - t < self.policy.window_s]
        record = {"child": child.name, "service": child.service, "pid": child.proc.pid, **exit_fields(rc),
                  "at_s": self._since(now), "at_utc": utc_now_iso(), "restarts_before": child.restarts}
        if known_exit_code(child.proc) is None:  # forked, and its fork server went first
            record["exit_code"] = None
        before = self.live_instances(child.name)
        self.faults.append(record)
        if len(recent) >= self.policy.max_restarts:
            child.failed = True
            record.update(restarted=False, failed=True, downtime_s=None,
                          reason=f"{len(recent)} restarts within {self.policy.window_s:g} s")
            return record
        recent.append(now)
        self._times[child.name] = recent
        self.restart(child)
        child.restarts += 1
        record.update(restarted=True, failed=False, restart_pid=child.proc.pid,
                      restart_forked=isinstance(child.proc, ForkedProcess),
                      restart_s=round(self.clock() - now, 3), downtime_s=None)
        self._open.append(_Outage(record, child.name, now, before))
        return record

    def _close_outages(self) -> None:
        """An outage ends when its service has a live instance it had not at the death (or had lost since)."""
        still = []
        for o in self._open:
            live = self.live_instances(o.service)
            if live - o.before:
                o.record["downtime_s"] = round(self.clock() - o.died_at, 3)
                continue
            o.before &= live  # the dead instance's token went: the same id back (a fixed --id) ends it too
            still.append(o)
        self._open = still

    def summary(self) -> dict:
        """``faults`` (every record), ``restarts`` per child and the children ``failed``."""
        restarts: dict[str, int] = {}
        for f in self.faults:
            if f.get("restarted"):
                restarts[f["child"]] = restarts.get(f["child"], 0) + 1
        failed = sorted({f["child"] for f in self.faults if f.get("failed")})
        return {"faults": [dict(f) for f in self.faults], "restarts": restarts, "failed": failed,
                "restart_policy": {"max_restarts": self.policy.max_restarts, "window_s": self.policy.window_s}}
