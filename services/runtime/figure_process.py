"""A process that draws some of a run's figures beside the evaluator.

The evaluator's last act is serial: score, bound, then the figures, on one core
while the other waits. :class:`FigureProcess` starts one worker process (``spawn``:
a fresh interpreter, nothing of the evaluator's zenoh session inherited) as soon
as the evaluator is ready, and warms it up while the run goes
(:func:`gravnav.plots.warm_up`: matplotlib and the run's reference maps). At the
end :func:`gravnav.plots.plot_run` hands it the suitability figure
(:data:`gravnav.plots.EXECUTOR_KINDS`) and draws the others in the evaluator meanwhile; a worker that died or hangs costs nothing but
time (its figures are drawn in the evaluator). Measured on the 2-core bench
machine: the figures at the end 0.8-1.0 s -> 0.45 s of the evaluator's wall time; the
worker's own 0.8-0.9 s of CPU fall where the source is still building its world.
"""

from __future__ import annotations

import concurrent.futures
import gc
import logging
import multiprocessing
import multiprocessing.connection

from gravnav.plots import warm_up

_log = logging.getLogger("gravnav.services.figures")
#: How long a terminated worker may take to go before it is killed [s].
CLOSE_GRACE_S = 2.0


class FigureProcess:
    """One warmed-up figure worker; a context manager (closed: the worker is terminated)."""

    def __init__(self, map_config=None):
        self.map_config = map_config
        self.executor: concurrent.futures.ProcessPoolExecutor | None = None
        self.warm: concurrent.futures.Future | None = None

    def start(self) -> "FigureProcess":
        """Start the worker and its warm-up (returns at once)."""
        try:
            self.executor = concurrent.futures.ProcessPoolExecutor(
                max_workers=1, mp_context=multiprocessing.get_context("spawn"))
            self.warm = self.executor.submit(warm_up, self.map_config)
        except (OSError, RuntimeError) as exc:  # no process to be had: the figures are drawn in the evaluator
            _log.warning("no figure process (%s): the figures are drawn in the evaluator", exc)
            self.close()
        return self

    def wait_warm(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` [s] for the worker's warm-up; False when it failed, died or is not done."""
        if self.warm is None:
            return False
        try:
            self.warm.result(timeout=timeout_s)
        except Exception as exc:  # noqa: BLE001 - a worker that failed costs only time: the figures go in-process
            _log.warning("figure worker not warmed up (%s)", type(exc).__name__)
            return False
        return True

    def close(self) -> None:
        """Stop the worker: what it drew is on disk, whatever it still does is not waited for (terminated).

        Terminating at once takes ~10 ms; letting it wind down its interpreter took 0.14-0.25 s at the end of
        every bench (the evaluator's exit, which the launcher waits for)."""
        if self.executor is None:
            return
        processes = list(getattr(self.executor, "_processes", {}).values())  # no public handle on the workers
        self.executor.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            proc.terminate()
            # the executor's own thread reaps the worker: wait on its sentinel (readable once it has exited),
            # never join it from here as well (two waits on one child race: one of them sees it alive)
            if not multiprocessing.connection.wait([proc.sentinel], timeout=CLOSE_GRACE_S):
                proc.kill()
        # its worker gone, the executor's thread ends at once; joining it and dropping the executor releases the
        # queues' semaphores now (a process that then ends without the interpreter's teardown leaks none)
        self.executor.shutdown(wait=True)
        self.executor = None
        gc.collect()

    def __enter__(self) -> "FigureProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
