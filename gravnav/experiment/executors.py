"""Where the tasks of an experiment run: a local process pool (default) or an existing Dask cluster.

Both are :class:`concurrent.futures.Executor` s, so :func:`gravnav.experiment.runner.run_tasks`
treats them alike. A task is deterministic (its world and matchers are seeded from
``(config, seed)``), so where it runs never changes its fixes or scores; only the
measured step times differ.

Dask (``pip install 'gravnav[dask]'``): start a scheduler and workers on any hosts
(``dask scheduler``, ``dask worker tcp://HOST:8786``, with gravnav installed beside
every worker and the data files on each worker's data path, see docs/distributed.md)
and pass its address, ``tcp://HOST:8786``. A connection that cannot be made within
``timeout_s`` is an error naming the address.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import contextmanager

#: Executor kinds understood by :func:`open_executor`.
EXECUTORS = ("process", "dask")


def single_threaded_blas() -> None:
    """Limit this process's BLAS/OpenMP thread pools to one thread (a worker initializer).

    The experiment's parallelism is its worker processes, one per core; a threaded
    BLAS in each of them oversubscribes the cores, and its spinning threads make the
    small matrix products of the filters several times slower on a busy host
    (measured: PC-MAPF-GM, N = 200, 5.0 ms/step with OpenBLAS's two threads against
    1.1 ms with one, load ~5 on two cores). Results do not change.

    SciPy's LAPACK is an OpenBLAS of its own, loaded with ``scipy.linalg``; a library
    loaded after the limit is set runs unlimited, so it is loaded first (measured: a
    worker that imported ``scipy.linalg`` later ran its Cholesky factorizations with
    two threads each, 5x slower with two workers on two cores).
    """
    import scipy.linalg  # noqa: F401  (loads SciPy's own OpenBLAS, so that the limit covers it)
    from threadpoolctl import threadpool_limits

    global _LIMITS
    _LIMITS = threadpool_limits(limits=1)


_LIMITS = None


def default_workers() -> int:
    """Worker processes: the machine's cores (at most ``$GRAVNAV_WORKERS``), at least 1."""
    return max(1, min(os.cpu_count() or 1, int(os.environ.get("GRAVNAV_WORKERS", os.cpu_count() or 1))))


@contextmanager
def open_executor(kind: str = "process", *, workers: int | None = None, scheduler: str | None = None,
                  timeout_s: float = 30.0) -> Iterator[Executor | None]:
    """An executor for :func:`~gravnav.experiment.runner.run_tasks`, closed on exit.

    Parameters
    ----------
    kind : {"process", "dask"}
        ``process``: a local :class:`~concurrent.futures.ProcessPoolExecutor` of
        ``workers`` processes (None = :func:`default_workers`; 1 yields None: run in
        this process, with its BLAS limited to one thread as in a worker until the
        context exits: measured, ``mpf`` on realistic-alaska 5.9 s with OpenBLAS's two
        threads against 1.6 s with one, on an idle two-core machine). ``dask``: the
        cluster whose scheduler listens at ``scheduler``.
    workers : int, optional
        Local worker processes (``process`` only).
    scheduler : str, optional
        Dask scheduler address, e.g. ``tcp://10.0.0.5:8786`` (``dask`` only, required).
    timeout_s : float
        How long to try to reach the Dask scheduler [s].

    Raises
    ------
    ValueError
        An unknown kind, or options that do not fit it (naming the option).
    ImportError
        ``dask`` without dask.distributed installed (says which extra brings it).
    """
    if kind not in EXECUTORS:
        raise ValueError(f"executor: must be one of {', '.join(EXECUTORS)}, got {kind!r}")
    if kind == "process":
        if scheduler is not None:
            raise ValueError("scheduler: only for the dask executor (use --executor dask)")
        n = default_workers() if workers is None else int(workers)
        if n < 1:
            raise ValueError(f"workers: must be >= 1, got {n}")
        if n == 1:  # in this process, under the workers' numerical configuration (restored on exit)
            from threadpoolctl import threadpool_limits

            with threadpool_limits(limits=1):
                yield None
            return
        with ProcessPoolExecutor(max_workers=n, initializer=single_threaded_blas) as pool:
            yield pool
        return
    if workers is not None:
        raise ValueError("workers: the dask executor uses the cluster's workers (start more with `dask worker`)")
    if not scheduler:
        raise ValueError("scheduler: the dask executor needs the scheduler's address, e.g. tcp://HOST:8786")
    with _dask_client(scheduler, timeout_s) as client:
        yield client.get_executor(pure=False)


@contextmanager
def _dask_client(scheduler: str, timeout_s: float):
    try:
        from distributed import Client
    except ImportError as exc:
        raise ImportError("the dask executor needs dask.distributed: pip install 'gravnav[dask]'") from exc
    try:
        client = Client(scheduler, timeout=timeout_s, set_as_default=False)
    except OSError as exc:
        raise OSError(f"scheduler: cannot reach the Dask scheduler at {scheduler} within {timeout_s:g} s ({exc})") from exc
    try:
        yield client
    finally:
        client.close()
