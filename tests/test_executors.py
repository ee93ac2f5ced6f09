"""Monte Carlo beyond one machine: the cases on a Dask cluster give the local run's results to the bit.

The cluster is a ``dask.distributed.LocalCluster`` on loopback TCP (127.0.0.1, one
worker of two threads in this process), reached through its ``tcp://`` address as a
remote one would be.
"""

import json

import distributed  # the dask extra, also in the test extra
import numpy as np
import pytest

from gravnav.experiment.executors import open_executor
from services.cli import main, run_experiment

SHORT = ["--set", "trajectory.duration_h=1.25"]
MATCHERS = "ins,sitan,pf"  # pf draws random numbers: its fixes show that the seeding travels with the task
TIMING = ("step_ms_median", "step_ms_p95")


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                                  host="127.0.0.1", scheduler_port=0, dashboard_address=None,
                                  silence_logs=40) as c:
        assert c.scheduler_address.startswith("tcp://127.0.0.1:")
        yield c


def _without_timing(x):
    if isinstance(x, dict):
        return {k: _without_timing(v) for k, v in x.items() if k not in TIMING}
    if isinstance(x, list):
        return [_without_timing(v) for v in x]
    return x


def test_dask_run_is_bit_identical_to_the_local_pool(cluster, tmp_path):
    local = tmp_path / "local"
    remote = tmp_path / "dask"
    common = ["experiment", "--preset", "paper-sim", "--seeds", "2", "--matchers", MATCHERS, *SHORT]
    assert main([*common, "--out", str(local), "--workers", "2"]) == 0
    assert main([*common, "--out", str(remote), "--executor", "dask", "--scheduler", cluster.scheduler_address]) == 0
    a, b = (json.loads((d / "results.json").read_text()) for d in (local, remote))
    assert _without_timing(a["scenarios"]) == _without_timing(b["scenarios"])
    assert a["seeds"] == b["seeds"] == [0, 1]
    files = sorted(p.name for p in (local / "tracks").glob("*.npz"))
    assert files == sorted(p.name for p in (remote / "tracks").glob("*.npz")) and len(files) == 2
    for name in files:
        with np.load(local / "tracks" / name) as x, np.load(remote / "tracks" / name) as y:
            assert sorted(x.files) == sorted(y.files)
            for key in x.files:
                assert x[key].tobytes() == y[key].tobytes(), (name, key)
    # the seeds differ from each other: the comparison is not between two copies of one world
    with np.load(local / "tracks" / files[0]) as s0, np.load(local / "tracks" / files[1]) as s1:
        assert not np.array_equal(s0["pf"], s1["pf"])


def test_dask_runs_the_tasks_on_the_cluster(cluster, tmp_path):
    before = _task_count(cluster)
    run_experiment("paper-sim", seeds=1, seed0=3, out=tmp_path, matchers=["ins"],
                   overrides={"trajectory": {"duration_h": 1.25}}, quiet=True,
                   executor="dask", scheduler=cluster.scheduler_address)
    assert _task_count(cluster) == before + 1


def _task_count(cluster) -> int:
    """How many run_task calls the cluster's scheduler has seen finish."""
    prefix = cluster.scheduler.task_prefixes.get("run_task")
    return prefix.state_counts["memory"] if prefix is not None else 0


def test_options_that_do_not_fit_the_executor_are_errors():
    with pytest.raises(ValueError, match="scheduler: the dask executor needs"):
        with open_executor("dask"):
            pass
    with pytest.raises(ValueError, match="scheduler: only for the dask executor"):
        with open_executor("process", scheduler="tcp://127.0.0.1:8786"):
            pass
    with pytest.raises(ValueError, match="workers: the dask executor"):
        with open_executor("dask", workers=2, scheduler="tcp://127.0.0.1:8786"):
            pass
    with pytest.raises(ValueError, match="executor: must be one of process, dask"):
        with open_executor("threads"):
            pass
    with pytest.raises(ValueError, match="workers: must be >= 1"):
        with open_executor("process", workers=0):
            pass


def test_unreachable_scheduler_names_its_address():
    import socket

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    with pytest.raises(OSError, match=f"cannot reach the Dask scheduler at {address}"):
        with open_executor("dask", scheduler=address, timeout_s=2.0):
            pass


def _blas_threads() -> int:
    from threadpoolctl import threadpool_info

    return max((p["num_threads"] for p in threadpool_info() if p.get("user_api") == "blas"), default=1)


def test_local_workers_use_one_blas_thread_each():
    """The pool's parallelism is its processes: each worker's BLAS is limited to one thread."""
    from threadpoolctl import threadpool_limits

    from gravnav.experiment.executors import open_executor

    with threadpool_limits(limits=2):  # a threaded BLAS in the parent (forked workers inherit it)...
        assert _blas_threads() == 2
        with open_executor("process", workers=2) as pool:
            assert pool is not None
            assert pool.submit(_blas_threads).result(timeout=60) == 1  # ...is cut to one in every worker


def test_a_run_in_this_process_uses_one_blas_thread_and_gives_the_callers_back():
    """``workers = 1`` runs here, under the workers' configuration, and restores the caller's on exit."""
    from threadpoolctl import threadpool_limits

    from gravnav.experiment.executors import open_executor

    with threadpool_limits(limits=2):
        with open_executor("process", workers=1) as pool:
            assert pool is None
            assert _blas_threads() == 1
        assert _blas_threads() == 2


def test_scipys_own_blas_is_limited_too_when_a_worker_loads_it_later():
    """SciPy's LAPACK is an OpenBLAS of its own: a worker of a parent that never imported ``scipy.linalg`` still
    runs it with one thread after importing it (it ran with the machine's cores before)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from gravnav.experiment.executors import open_executor\n"
        "assert 'scipy.linalg' not in sys.modules\n"
        "def threads():\n"
        "    import scipy.linalg\n"
        "    from threadpoolctl import threadpool_info\n"
        "    return sorted((p['filepath'].rsplit('/', 1)[-1], p['num_threads']) for p in threadpool_info())\n"
        "with open_executor('process', workers=2) as pool:\n"
        "    print(pool.submit(threads).result(timeout=60))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, "OPENBLAS_NUM_THREADS": "2"})
    assert out.returncode == 0, out.stderr
    pools = eval(out.stdout)  # [(library, threads), ...]
    assert len(pools) >= 2 and all(n == 1 for _, n in pools), pools
