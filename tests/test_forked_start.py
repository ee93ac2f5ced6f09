"""The services forked from the warmed-up fork server (``services.runtime.forked_start``).

What the launcher relies on, with real forks of the server: the exit code of a
service (argparse's 2, SIGKILL's -9, a SIGTERM'd router's 0), ``wait`` raising
``TimeoutExpired`` like ``Popen``, each service its own session (``killpg``), its
log as standard streams (truncated or appended), its environment the one given,
and which command lines are forked at all. Every wait is bounded; the router
listens on the loopback only.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from services.runtime.forked_start import ForkedProcess, ServiceForker, known_exit_code, service_module
from services.runtime.supervision import free_loopback_port, wait_tcp


@pytest.fixture(scope="module")
def forker() -> ServiceForker:
    return ServiceForker()


def _env(**extra) -> dict:
    return dict(os.environ, PYTHONUNBUFFERED="1", **extra)


def _router(forker: ServiceForker, log, mode: str = "wb") -> tuple[ForkedProcess, int]:
    """A forked router on a free loopback port, listening (its process and port)."""
    port = free_loopback_port()
    proc = forker.start([sys.executable, "-m", "services.router", "--listen", f"tcp/127.0.0.1:{port}"], _env(), log,
                        mode)
    assert wait_tcp("127.0.0.1", port, 30.0), log.read_text()
    return proc, port


def test_only_this_interpreters_services_are_forked():
    assert service_module([sys.executable, "-m", "services.matcher", "--run", "r"]) == "services.matcher"
    assert service_module(["/usr/bin/python3", "-m", "services.matcher"]) is None  # another interpreter
    assert service_module([sys.executable, "-m", "pytest"]) is None
    assert service_module(["ip", "netns", "exec", "b", sys.executable, "-m", "services.matcher"]) is None
    assert service_module(["/bin/sh", "-c", "python -m services.matcher"]) is None
    with pytest.raises(ValueError, match="not a service command line"):
        ServiceForker().start(["/bin/sh", "-c", "true"], {}, "/dev/null", "wb")


@pytest.mark.parametrize("arg, code, says", [("7", 7, None), ("raise", 1, "RuntimeError: the probe's own failure")])
def test_the_child_has_the_given_environment_and_ends_with_mains_code(forker, tmp_path, arg, code, says):
    from services.runtime.forked_start import run_service

    forker._ensure_server()
    log = tmp_path / "probe.log"
    process = forker._context.Process(target=run_service, args=("tests.fork_probe", [arg], _env(GRAVNAV_FORK_PROBE="given"),
                                                                 str(log), "wb"))
    process.start()
    proc = ForkedProcess(process, ["probe"])
    assert proc.wait(30) == code
    text = log.read_text()
    assert f"probe=given getenv=given argv=['{arg}']" in text, text
    assert says is None or says in text


def test_a_bad_argument_is_exit_code_2_with_its_message_in_the_log(forker, tmp_path):
    log = tmp_path / "router.log"
    log.write_text("old\n")
    proc = forker.start([sys.executable, "-m", "services.router", "--no-such-flag"], _env(), log, "wb")
    assert isinstance(proc, ForkedProcess)
    assert proc.wait(30) == 2 and proc.poll() == 2 and proc.returncode == 2
    text = log.read_text()
    assert "old" not in text and "--no-such-flag" in text and "usage:" in text


def test_a_sigkill_is_minus_9_and_the_service_leads_its_own_session(forker, tmp_path):
    log = tmp_path / "router.log"
    log.write_text("before\n")
    proc, _ = _router(forker, log, "ab")
    try:
        assert proc.poll() is None
        with pytest.raises(subprocess.TimeoutExpired):
            proc.wait(0.05)
        assert os.getsid(proc.pid) == proc.pid and os.getpgid(proc.pid) == proc.pid  # like start_new_session
        os.killpg(proc.pid, signal.SIGKILL)
        assert known_exit_code(proc) is None  # still running
        assert proc.wait(10) == -signal.SIGKILL and known_exit_code(proc) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
    assert log.read_text().startswith("before\n")  # appended, as a restarted child's log is


def test_a_sigterm_ends_a_service_as_its_own_handler_says(forker, tmp_path):
    log = tmp_path / "router.log"
    proc, _ = _router(forker, log)
    try:
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0, log.read_text()
        assert time.monotonic() - t0 < 10
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
    assert "event=ready" in log.read_text()
    proc.send_signal(signal.SIGTERM)  # ended and reaped: nothing to signal, no error


def test_a_dead_fork_server_leaves_its_services_running_and_watched(forker, tmp_path):
    """The fork server SIGKILLed: its pipe reads as exit code 255 of everything it forked; the router it forked
    runs on and reads as running (no second copy would be started), then its end is seen (255: unknowable)."""
    from multiprocessing import forkserver

    proc, port = _router(forker, tmp_path / "router.log")
    try:
        server = forkserver._forkserver._forkserver_pid
        os.kill(server, signal.SIGKILL)  # not reaped here: multiprocessing reaps it when it starts the next one
        deadline = time.monotonic() + 10
        while proc._process.exitcode is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert proc._process.exitcode == 255  # what multiprocessing alone would say
        assert proc.poll() is None and wait_tcp("127.0.0.1", port, 1.0)
        with pytest.raises(subprocess.TimeoutExpired):
            proc.wait(0.2)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(10) == 255 and proc.poll() == 255
        assert known_exit_code(proc) is None  # not the service's own code: unknowable
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
    again = forker.start([sys.executable, "-m", "services.router", "--no-such-flag"], _env(), tmp_path / "r2.log", "wb")
    assert again.wait(30) == 2  # a new fork server for the next start
    assert forkserver._forkserver._forkserver_pid != server


def test_the_fork_server_has_one_thread_and_one_blas_thread_after_its_imports(forker, tmp_path):
    """Forking a process with threads copies none of them (a lock held by one stays held): after its imports the
    server must have only its main thread, and its BLAS one thread (the services' setting), the caller's
    environment untouched."""
    from multiprocessing import forkserver

    had = os.environ.get("OPENBLAS_NUM_THREADS")
    proc = forker.start([sys.executable, "-m", "services.router", "--no-such-flag"], _env(), tmp_path / "r.log", "wb")
    assert proc.wait(30) == 2  # the server has done its imports: it forked this one
    server = forkserver._forkserver._forkserver_pid
    assert len(os.listdir(f"/proc/{server}/task")) == 1
    with open(f"/proc/{server}/environ", "rb") as fh:
        environ = fh.read().split(b"\0")
    assert (b"OPENBLAS_NUM_THREADS=" + (had or "1").encode()) in environ
    assert os.environ.get("OPENBLAS_NUM_THREADS") == had
