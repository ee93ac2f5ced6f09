"""The one-host launcher behind ``gravnav bench`` and ``gravnav replay``.

It starts every service of a run as a child process (``python -m services.NAME``),
each a zenoh client of one router on the loopback, waits until each has declared
its liveliness token (a service announces only once ready: map loaded, world
built, subscribers declared), sends ``start``, shows the matchers' progress, waits
for the evaluator's ``done``, sends ``shutdown`` (the recorder closes its MCAP),
then stops every child with SIGTERM (SIGKILL after a grace period) and returns
the results. Children's logs go to ``OUT/logs/<name>.log``.

While the run goes on it supervises its children
(``services.runtime.supervision.Supervisor``): a child that dies is restarted with
its own command line (its log goes on in the same file), with a bounded restart
rate; results.json's ``bench`` section lists every fault (``faults``: child, exit
code or signal, time, downtime), the ``restarts`` per child and the children
``failed``. Only the launcher ends a run: without an evaluator's results (it
failed for good, or the source did, or the run timed out) it still writes a results.json, marked
``incomplete``, with those facts.

The flow and key expressions are those of ARCHITECTURE.md ("Flow of one bench
run") and ``services/runtime/run_context.py``; the plan of a run is
``services.bench_plan``.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time

from messages import keys
from messages.types import Control, Metrics, ServiceStatus
from services.bench_plan import CORE_SERVICES, BenchError, BenchPlan
from services.files.segments import session_segments
from services.runtime.forked_start import ForkedProcess, ServiceForker, known_exit_code, service_module
from services.runtime.logs import log_event
from services.runtime.presence import Presence, follow
from services.runtime.resume import HOLD_SERVICES, RESENT
from services.runtime.service import ServiceRuntime
from services.runtime.stream_source import START_CONSUMERS
from services.runtime.supervision import Child, RestartPolicy, RssMonitor, Supervisor, free_loopback_port, wait_tcp
from services.runtime.zenoh_config import zenoh_config

_log = logging.getLogger("gravnav.services.launcher")
#: Refused (forged) statuses kept for results.json; beyond, they are only logged.
MAX_REFUSED_KEPT = 100


#: How long a child waits for the router to listen when its session opens [s]: the children start beside
#: the router (measured: the router listens 0.3-0.5 s after its start, a child opens its session 0.5-1 s
#: after its own).
CONNECT_WAIT_S = 30.0


class Bench:
    """Runs a :class:`BenchPlan`: start, supervise and stop the children."""

    def __init__(self, plan: BenchPlan, *, live=None):
        self.plan = plan
        self.children: list[Child] = []
        self.live = live
        self.endpoint = plan.router
        self.progress: dict[str, int] = {label: 0 for label in self.all_labels}
        self.rmse: dict[str, float] = {}
        self.evaluator_done = threading.Event()
        self.recorder_done = threading.Event()
        self.statuses: dict[str, ServiceStatus] = {}
        self.refused_statuses: list[dict] = []
        self.presence = Presence(())
        self.rss = RssMonitor()
        self.supervisor = Supervisor(self.restart, self.presence.live_instances, plan.restart_policy)
        self.incomplete: str | None = None  # why the run has no evaluator's results, when it has none
        self.forker: ServiceForker | None = None  # the fork server of the services, once one is started

    @property
    def all_labels(self) -> list[str]:
        return list(self.plan.labels) + list(self.plan.external) + list(self.plan.remote)

    # -- children
    def spawn(self, name: str, service: str, argv: list[str]) -> Child:
        logs = self.plan.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        conf = self.plan.zenoh_config_file(name, service)
        if conf is not None and argv[:2] == [sys.executable, "-m"] and "--config" not in argv:
            argv = [*argv, "--config", str(conf)]
        argv = [*self.plan.wrap.get(name, []), *argv]
        child = Child(name, service, argv, logs / f"{name}.log")
        self._popen(child, "wb", fork=self.plan.fork_services and name not in self.plan.wrap)
        self.children.append(child)
        log_event(_log, "spawned", name=name, pid=child.proc.pid, forked=child.forked)
        return child

    def _popen(self, child: Child, log_mode: str, *, fork: bool = False) -> None:
        """Start ``child`` (its ``proc``): forked from the fork server when ``fork`` and it is a service's
        command line (``services.runtime.forked_start``; measured: see that module), else ``Popen``."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # one BLAS/OpenMP thread per child unless the user chose otherwise: the bench's parallelism
        # is its processes, and a threaded BLAS in each matcher oversubscribes the cores (its
        # spinning threads made PC-MAPF-GM's small matrix products 4x slower on a busy host)
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")
        if fork and service_module(child.argv) is not None:
            try:
                if self.forker is None:
                    self.forker = ServiceForker()
                child.proc = self.forker.start(child.argv, env, child.log_path, log_mode)
                child.forked = True
                return
            except (OSError, RuntimeError, ValueError) as exc:  # no fork server: a fresh interpreter
                log_event(_log, "fork_unavailable", logging.WARNING, name=child.name, error=repr(exc))
                self.plan.fork_services = False
        with open(child.log_path, log_mode) as fh:
            child.proc = subprocess.Popen(child.argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                          env=env, start_new_session=True)

    def restart(self, child: Child) -> None:
        """Start ``child`` again with its own command line; its log goes on in the same file."""
        old = child.proc
        with open(child.log_path, "ab") as fh:
            fh.write(f"--- gravnav bench: {child.name} (pid {old.pid}) exited with {old.returncode}; restarted ---\n"
                     .encode())
        self._popen(child, "ab", fork=child.forked and self.plan.fork_services)  # the same argv, the same way
        log_event(_log, "restarted", logging.WARNING, name=child.name, pid=child.proc.pid, old_pid=old.pid,
                  exit_code=old.returncode, forked=isinstance(child.proc, ForkedProcess))

    def _module(self, module: str, args: list[str]) -> list[str]:
        return [sys.executable, "-m", module, *args, "--log-level", self.plan.log_level]

    def zenoh_args(self) -> list[str]:
        """The zenoh block of a child's command line: a client of the router, waiting for it to listen."""
        lease = ["--lease", str(self.plan.lease_s)] if self.plan.lease_s is not None else []
        return ["--mode", "client", "--connect", self.endpoint, "--connect-wait", str(CONNECT_WAIT_S), *lease]

    def check_children(self, *, during: str) -> None:
        """Raise :class:`BenchError` if a child exited with an error."""
        for c in self.children:
            rc = c.proc.poll() if c.proc else None
            if rc is not None and rc != 0:
                raise BenchError(f"{c.name} exited with code {rc} while {during}; last log lines "
                                 f"({c.log_path}):\n{c.tail()}")

    def start(self) -> None:
        """Start the router and, beside it, every service (each waits for the router to listen:
        ``--connect-wait``); the external matchers, whose command lines are the user's, once it listens."""
        p = self.plan
        router_port = None
        if self.endpoint is None:
            self.endpoint = p.router_listen or f"tcp/127.0.0.1:{free_loopback_port()}"
            host, _, port = self.endpoint.split("/", 1)[1].rpartition(":")
            router_port = (host, int(port))
            lease = ["--lease", str(p.lease_s)] if p.lease_s is not None else []
            self.spawn("router", "router", self._module("services.router", ["--listen", self.endpoint, *lease]))
        z = self.zenoh_args()
        run = ["--run", p.run_id]
        self.spawn("map", "map", self._module("services.map", [*p.map_args, *z]))
        source = p.source[0].rsplit(".", 1)[-1]
        # a fixed instance id: restarted, the source is still the run's declared one (services.runtime.resume)
        self.spawn(source, source, self._module(p.source[0], [*run, *p.source[1:], "--id", f"{source}-{p.run_id}", *z]))
        session = ["--session", str(p.out / "session.mcap")]  # restarted, the evaluator rebuilds from the recording
        warm = ["--warm-up-first"] if p.realtime > 0 else []  # paced: nothing of it beside the first samples
        self.spawn("evaluator", "evaluator", self._module("services.evaluator", [*run, "--out", str(p.out), *session,
                                                                               "--matchers", ",".join(self.all_labels), *warm, *z]))
        foxglove = ["--foxglove"] if p.foxglove else []
        self.spawn("recorder", "recorder", self._module("services.recorder", [*run, "--out", str(p.out / "session.mcap"), *foxglove, *z]))
        ckpt = ["--checkpoint-dir", str(p.out / "checkpoints")] if p.checkpoints else []
        for label in p.labels:
            self.spawn(f"matcher-{label}", "matcher", self._module("services.matcher", [*run, "--matcher", label, *ckpt, *z]))
        if router_port is not None and not wait_tcp(*router_port, 15.0):
            self.check_children(during="starting the router")
            raise BenchError(f"the router did not listen on {self.endpoint} within 15 s")
        for label, template in p.external.items():
            cmd = template.format(connect=self.endpoint, run=p.run_id, label=label, python=sys.executable)
            self.spawn(f"matcher-{label}", "matcher", ["/bin/sh", "-c", cmd])

    def wait_ready(self, rt: ServiceRuntime, timeout_s: float) -> float:
        """Wait for a liveliness token of every service of the roster; return the time it took [s].

        The tokens come to :attr:`presence` (the launcher's liveliness subscriber), so the
        last service is seen within a few milliseconds of its announcement (a liveliness
        query per poll took up to its 1-s timeout each: measured 1.0 s between the last
        announcement and ``start``).
        """
        t0 = time.monotonic()
        while True:
            self.check_children(during="starting")
            missing = [service for service in self.roster if not self.presence.live_instances(service)]
            if not missing:
                return time.monotonic() - t0
            if time.monotonic() - t0 > timeout_s:
                raise BenchError(f"not ready after {timeout_s:.0f} s: {', '.join(missing)} (logs in {self.plan.out / 'logs'})")
            time.sleep(0.01)

    def stop(self, grace_s: float = 10.0, *, voluntary_s: float = 0.0) -> dict[str, int | None]:
        """Stop the children; return their exit codes.

        Waits up to ``voluntary_s`` [s] for the matchers, the evaluator and the recorder
        to exit on their own (after ``shutdown``: the recorder drains the bus, the
        others have delivered everything), sending SIGTERM meanwhile to the map service
        (which serves on after a run; nothing of it is left to record), then sends SIGTERM
        to every child still running (the router last) and SIGKILL after ``grace_s`` [s].
        """
        others = [c for c in self.children if c.service != "router"]
        routers = [c for c in self.children if c.service == "router"]
        voluntary = [c for c in others if c.service in ("matcher", "evaluator", "recorder")]
        if voluntary_s > 0:  # the map service serves on after a run's shutdown: stopped beside the voluntary ends
            for c in others:
                if c.service == "map" and c.proc and c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + voluntary_s
        for c in voluntary:
            if c.proc:
                try:
                    c.proc.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        for group in (others, routers):
            for c in group:
                if c.proc and c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + grace_s
            for c in group:
                if not c.proc:
                    continue
                try:
                    c.proc.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log_event(_log, "kill", logging.WARNING, name=c.name)
                    os.killpg(c.proc.pid, signal.SIGKILL)
                    c.proc.wait(5)
        return {c.name: known_exit_code(c.proc) for c in self.children}  # None: not started, or not knowable

    def fork_summary(self) -> dict:
        """results.json's ``fork_server``: the children started as its forks, the first fork's wait (the server's
        start and imports) [s], and whether the server went before one of them (``lost``: their exit codes are
        then unknown, null in ``exit_codes``)."""
        forked = [c.name for c in self.children if c.forked]
        return {"children": forked,
                "first_start_s": round(self.forker.first_start_s, 3) if self.forker and self.forker.first_start_s else None,
                "lost": any(isinstance(c.proc, ForkedProcess) and not c.proc.exit_code_known for c in self.children)}

    # -- the run
    @property
    def roster(self) -> list[str]:
        """The service names of the run: the core services, the source and one ``matcher-<label>`` per label."""
        source = self.plan.source[0].rsplit(".", 1)[-1]
        return [*CORE_SERVICES, source, *(keys.matcher_service(label) for label in self.all_labels)]

    @property
    def consumers(self) -> list[str]:
        """The services the source waits for (flow control): recorder, evaluator and every matcher but the external ones
        (a command of unknown make may not report its progress)."""
        labels = [*self.plan.labels, *self.plan.remote]
        return ["recorder", "evaluator", *(keys.matcher_service(label) for label in labels)]

    def run(self) -> dict:
        """Start, run and stop the bench; return the results dict (results.json plus launcher facts)."""
        p = self.plan
        p.out.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        times = {"ready_s": float("nan"), "stream_s": float("nan"), "shutdown_sent": False}
        try:
            self.start()
            conf = zenoh_config("client", connect=[self.endpoint], config_file=p.zenoh_config_file("launcher"),
                                lease_s=p.lease_s)
            with ServiceRuntime("launcher", config=conf, run_id=p.run_id, logger=_log) as rt:
                self._stream(rt, times)
        finally:
            exit_codes = self.stop(voluntary_s=5.0 if times["shutdown_sent"] else 0.0)
        return self._results(time.monotonic() - t0, times, exit_codes)

    def _stream(self, rt: ServiceRuntime, times: dict) -> None:
        """Wait until every child is ready, send ``start``, follow the run until the evaluator is done, ``shutdown``."""
        p = self.plan
        rt.adopt(follow(rt.session, self.presence))  # the roster: who holds a token of which service
        times["ready_s"] = self.wait_ready(rt, timeout_s=120.0)
        rt.subscribe(keys.metrics(p.run_id), self._on_metrics, expected=Metrics)
        for service in self.roster:
            rt.subscribe(keys.status(p.run_id, service), functools.partial(self._on_status, service), expected=ServiceStatus)
        control = rt.publisher(keys.control(p.run_id))
        if not control.wait_for_subscribers(10.0):
            raise BenchError("no service subscribed to the control key")
        t_stream = time.monotonic()
        self.rss.sample(self.children)  # memory of every service at the start of the stream
        start = {START_CONSUMERS: ",".join(self.consumers), "hold": ",".join(HOLD_SERVICES)}
        control.put(rt.stamper.make(Control, command="start", detail=start))
        log_event(_log, "started", run=p.run_id, ready_s=f"{times['ready_s']:.2f}")
        restarted_sources: list[dict] = []
        if p.on_started is not None:
            p.on_started(self)
        while not self.evaluator_done.wait(0.25):
            self.rss.sample(self.children, every_s=1.0)
            if rt.stop_requested.is_set():
                raise KeyboardInterrupt
            for fault in self.supervisor.poll(self.children):
                log_event(_log, "child_died", logging.WARNING, **fault)
                if fault["service"] == p.source[0].rsplit(".", 1)[-1] and fault["restarted"]:
                    restarted_sources.append(fault)
            self._start_again(rt, control, start, restarted_sources)
            if self.live:
                self.live(self)
            if self._gives_up(t_stream):
                break
        self.supervisor.active = False  # from here on a child that ends is the run ending
        times["stream_s"] = time.monotonic() - t_stream
        self.rss.sample(self.children)  # and at its end
        if self.live:
            self.live(self, final=True)
        control.put(rt.stamper.make(Control, command="shutdown", detail={}))
        times["shutdown_sent"] = True
        self.recorder_done.wait(20.0)

    @staticmethod
    def _start_again(rt: ServiceRuntime, control, start: dict, restarted: list[dict]) -> None:
        """A restarted source that is back gets ``start`` again (``resent``): one killed before any consumer had
        handled an epoch starts afresh, any other resumes (``services.runtime.resume``)."""
        for fault in [f for f in restarted if f["downtime_s"] is not None]:
            restarted.remove(fault)
            control.put(rt.stamper.make(Control, command="start", detail={**start, RESENT: True}))

    def _gives_up(self, t_stream: float) -> bool:
        """True when the run cannot get the evaluator's results: it or the source failed for good, or time is up."""
        source = self.plan.source[0].rsplit(".", 1)[-1]
        failed = next((c for c in self.children if c.service in ("evaluator", source) and c.failed), None)
        if failed is not None:
            self.incomplete = f"the {failed.service} failed (restarted too often)"
        elif time.monotonic() - t_stream > self.plan.timeout_s:
            self.incomplete = f"the run did not finish within {self.plan.timeout_s:.0f} s"
        if self.incomplete:
            log_event(_log, "run_incomplete", logging.ERROR, reason=self.incomplete, logs=str(self.plan.out / "logs"))
        return self.incomplete is not None

    def _results(self, wall_s: float, times: dict, exit_codes: dict) -> dict:
        """results.json with the launcher's ``bench`` section added, and the report written again."""
        p = self.plan
        path = p.out / "results.json"
        if self.incomplete is not None or not path.exists():
            results = {"run_id": p.run_id, "incomplete": self.incomplete or f"the evaluator wrote no {path}",
                       "matchers": {}}
        else:
            results = json.loads(path.read_text())
        rec = self.statuses.get("recorder")
        results["bench"] = {
            "wall_s": round(wall_s, 2),
            "ready_s": round(times["ready_s"], 2),
            "stream_s": round(times["stream_s"], 2),
            "router": self.endpoint,
            "realtime": p.realtime,
            "session_mcap": str(p.out / "session.mcap"),
            "session_segments": [str(s) for s in session_segments(p.out / "session.mcap")]
            if (p.out / "session.mcap").is_file() else [],
            "recorder": dict(rec.detail) if rec else None,
            "exit_codes": exit_codes,
            "rss_mb": self.rss.summary(),
            "refused_statuses": list(self.refused_statuses),
            "fork_server": self.fork_summary(),
            **self.supervisor.summary(),
        }
        path.write_text(json.dumps(results, indent=2) + "\n")
        if "incomplete" in results:
            return results
        from gravnav.experiment.report import write_report

        write_report(p.out, results)  # again, now with the launcher's figures (the plots are already there)
        return results

    def _on_metrics(self, msg: Metrics) -> None:
        self.progress[msg.matcher] = max(self.progress.get(msg.matcher, 0), msg.k + 1)
        self.rmse[msg.matcher] = msg.rmse_m

    def _on_status(self, service: str, msg: ServiceStatus) -> None:
        """A status on ``status/<service>``: taken only when it names that service and comes from one of its
        instances (a publisher id that held the service's liveliness token); anything else is refused and recorded."""
        if msg.service != service or msg.run_id != self.plan.run_id or not self.presence.is_known(service, msg.publisher):
            if len(self.refused_statuses) < MAX_REFUSED_KEPT:
                self.refused_statuses.append({"key_service": service, "service": msg.service, "publisher": msg.publisher,
                                              "state": msg.state})
            log_event(_log, "forged_status", logging.WARNING, key_service=service, service=msg.service,
                      publisher=msg.publisher, state=msg.state)
            return
        self.statuses[service] = msg
        if service in ("simulator", "replayer") and msg.state == "done":
            self.rss.sample(self.children, end_of_stream=True)
        if service == "evaluator" and msg.state in ("done", "error"):
            self.evaluator_done.set()
        if service == "recorder" and msg.state in ("done", "error"):
            self.recorder_done.set()


class LiveTable:
    """Progress of every matcher, redrawn in place on a TTY (silent otherwise)."""

    def __init__(self, expected: int, stream=None):
        self.expected = max(1, expected)
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty()
        self._lines = 0

    def __call__(self, bench: Bench, final: bool = False) -> None:
        if not self.enabled:
            return
        rows = []
        for label in bench.all_labels:
            n = bench.progress.get(label, 0)
            bar = "#" * int(20 * min(n, self.expected) / self.expected)
            rmse = bench.rmse.get(label)
            rows.append(f"  {label:24s} [{bar:20s}] {n:5d}/{self.expected}" + (f"  rmse {rmse:7.0f} m" if rmse else ""))
        if self._lines:
            self.stream.write(f"\x1b[{self._lines}F")
        self.stream.write("\n".join(r + "\x1b[K" for r in rows) + "\n")
        self.stream.flush()
        self._lines = len(rows)


