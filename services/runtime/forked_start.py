"""Start the bench's Python services from a warmed-up fork server instead of fresh interpreters.

Every service of a bench is ``python -m services.NAME ...``; each fresh interpreter
then imports numpy, scipy, zenoh, msgpack and the project again: 0.25-0.3 s of CPU
per process (measured: ``python -c "import services.matcher"`` 0.24 s of user
time), a dozen times over at the start of every run, on the cores where the source
builds its world. :class:`ServiceForker` starts them instead from
``multiprocessing``'s fork server (one process that imports :data:`PRELOAD` once, with
one BLAS thread, before any thread or zenoh session exists; each service is a fork
of it): the service then runs its module's ``main(args)`` in its own session (its
own process group, like ``start_new_session``), its standard streams to its log
file, its environment the one the launcher gives it, and ends with its exit code.

:class:`ForkedProcess` gives the launcher and the supervisor the part of
:class:`subprocess.Popen` they use (``pid``, ``poll``, ``wait``, ``returncode``,
``send_signal``); a signal's death reads as ``-signum``, as with ``Popen``.

What is not forked: a command line that is not this interpreter's ``-m services.X``
(an external matcher, a ``wrap``-ped child in a network namespace) and, when the
fork server cannot be had, anything (the launcher falls back to ``Popen``). A forked
service that dies is restarted as a fork again (the supervisor's tests: back in
0.25 s instead of 0.50 s as a fresh interpreter).
"""

from __future__ import annotations

import contextlib
import importlib
import multiprocessing
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

#: What the fork server imports once (each service's module, hence numpy, scipy, zenoh, msgpack, gravnav).
PRELOAD = ("services.router", "services.map", "services.simulator", "services.replayer", "services.evaluator",
           "services.recorder", "services.matcher", "gravnav.scenario.world", "gravnav.matchers")
#: The environment the fork server starts with unless set already (its imports then hold one BLAS/OpenMP thread,
#: as the services' do).
SERVER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
#: How often a wait looks again at a service whose end it waits for [s].
WAIT_STEP_S = 0.05


def service_module(argv: list[str]) -> str | None:
    """The module of a command line ``[sys.executable, "-m", "services.X", ...]``; None for any other."""
    if len(argv) >= 3 and argv[0] == sys.executable and argv[1] == "-m" and argv[2].startswith("services."):
        return argv[2]
    return None


def run_service(module: str, args: list[str], env: dict, log_path: str, log_mode: str) -> None:
    """The forked child: its own session, its log as standard streams, ``module.main(args)``, its exit code.

    The fork server's child; never returns (``os._exit``: nothing of the fork server's
    interpreter is torn down, as ``services.runtime.service.exit_process`` does).
    """
    rc = 1
    try:
        os.setsid()
        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | (os.O_APPEND if "a" in log_mode else os.O_TRUNC), 0o644)
        for std in (1, 2):
            os.dup2(fd, std)
        os.close(fd)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        os.environ.clear()
        os.environ.update(env)
        sys.argv = [module, *args]
        rc = importlib.import_module(module).main(args)
        rc = rc if isinstance(rc, int) else 0
    except SystemExit as exc:  # argparse's errors and --help
        rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - a child's crash is its traceback in its log and exit code 1
        import traceback

        traceback.print_exc()
        rc = 1
    finally:
        import logging

        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):
                stream.flush()
        os._exit(rc)


def known_exit_code(proc) -> int | None:
    """``proc``'s exit code (a ``Popen`` or a :class:`ForkedProcess`); None while it runs, or when it cannot be
    known (a forked service whose fork server went before it)."""
    if proc is None or proc.poll() is None:
        return None
    return proc.returncode if not isinstance(proc, ForkedProcess) or proc.exit_code_known else None


class ForkedProcess:
    """The :class:`subprocess.Popen` face of a forked service (what the launcher and the supervisor use).

    The exit code comes from the fork server (which reaps the service). The service's
    own liveness comes from a pidfd opened at its start (Linux): were the fork server
    itself to die (its pipe closes, which ``multiprocessing`` reads as exit code 255 of
    every service it forked), a service still running reads as running, so the
    supervisor does not start a second copy beside it; once it ends, its exit code is
    unknowable (it is no longer the fork server's child) and reads as 255.
    """

    def __init__(self, process: multiprocessing.process.BaseProcess, argv: list[str]):
        self._process = process
        self.args = argv
        self.pid: int = process.pid
        self.returncode: int | None = None
        self.exit_code_known = True  # False once the fork server went before the service (its code is then 255)
        self._pidfd: int | None = None
        with contextlib.suppress(AttributeError, OSError):  # no pidfd (not Linux), or already gone and reaped
            self._pidfd = os.pidfd_open(self.pid)

    def _running(self) -> bool:
        """True while the service's pidfd says it has not exited (False without a pidfd)."""
        if self._pidfd is None:
            return False
        return not select.select([self._pidfd], [], [], 0)[0]

    def poll(self) -> int | None:
        """The exit code once the service has ended (``-signum`` for a signal's death), else None."""
        if self.returncode is None:
            rc = self._process.exitcode
            if rc is not None and self._running():
                self.exit_code_known = False  # the server's pipe closed with the service still running
            elif rc is not None:
                self.returncode = rc
                self._close()
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Wait up to ``timeout`` [s] (None: for ever); raises :class:`subprocess.TimeoutExpired` like ``Popen``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout)
            step = WAIT_STEP_S if left is None else min(WAIT_STEP_S, left)
            if self._process.exitcode is None:
                self._process.join(step)  # the fork server's report of its exit code
            elif self._pidfd is not None:
                select.select([self._pidfd], [], [], step)  # the fork server is gone: the service's own end
        return self.returncode

    def send_signal(self, sig: int) -> None:
        """Send ``sig`` unless the service has ended (and been reaped)."""
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                if self._pidfd is not None:
                    signal.pidfd_send_signal(self._pidfd, sig)
                else:
                    os.kill(self.pid, sig)

    def _close(self) -> None:
        if self._pidfd is not None:
            os.close(self._pidfd)
            self._pidfd = None

    def __del__(self):
        with contextlib.suppress(Exception):
            self._close()


class ServiceForker:
    """Forks services from one warmed-up fork server (started on the first :meth:`start`)."""

    def __init__(self):
        self._context = multiprocessing.get_context("forkserver")
        self._context.set_forkserver_preload(list(PRELOAD))
        self.first_start_s: float | None = None  # the first start's wait [s]: the server's start and imports

    def _ensure_server(self) -> None:
        """The fork server, started (or started again, were it gone) in :data:`SERVER_ENV`."""
        from multiprocessing import forkserver

        added = [k for k in SERVER_ENV if k not in os.environ]  # what the user set stays (as for Popen's children)
        os.environ.update({k: SERVER_ENV[k] for k in added})  # the server's environment is this process's at its start
        try:
            forkserver.ensure_running()  # alive: one waitpid
        finally:
            for k in added:
                os.environ.pop(k, None)

    def start(self, argv: list[str], env: dict, log_path: Path, log_mode: str) -> ForkedProcess:
        """Fork the service of ``argv`` (see :func:`service_module`) with ``env``, its streams to ``log_path``."""
        module = service_module(argv)
        if module is None:
            raise ValueError(f"not a service command line: {argv[:3]}")
        t0 = time.perf_counter()
        self._ensure_server()
        process = self._context.Process(target=run_service, name=module,
                                        args=(module, list(argv[3:]), dict(env), str(log_path), log_mode))
        process.start()  # the first waits for the server's imports (its pid comes once they are done)
        if self.first_start_s is None:
            self.first_start_s = time.perf_counter() - t0
        return ForkedProcess(process, argv)
