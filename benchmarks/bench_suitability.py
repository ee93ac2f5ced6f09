"""Time the suitability index (ALGORITHM.md §4) on a 1000 x 1000 strong synthetic field.

Usage: ``python -m benchmarks.bench_suitability [--size N] [--repeats R] [--json OUT]``.
The cache is disabled, so every repeat computes from scratch; the median wall time
[s] is printed and returned.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from benchmarks.figures import write_figures
from gravnav.maps.suitability import SuitabilityConfig, suitability
from gravnav.maps.synthetic import strong_field


def run(size: int = 1000, repeats: int = 5, seed: int = 0) -> dict:
    """Time ``suitability(..., cache=False)`` ``repeats`` times on a ``size x size`` grid.

    Returns
    -------
    dict
        ``{"grid": [ny, nx], "repeats": R, "times_s": [...], "median_s": float, ...}``.
    """
    m = strong_field(np.random.default_rng(seed), nx=size, ny=size, spacing_m=500.0)
    config = SuitabilityConfig()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        suitability(m, config, cache=False)
        times.append(time.perf_counter() - t0)
    return {
        "benchmark": "suitability",
        "grid": list(m.shape),
        "repeats": repeats,
        "times_s": times,
        "median_s": statistics.median(times),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def main(argv: list[str] | None = None) -> float:
    """Command-line entry point; returns the median time [s]."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1000, help="grid side [nodes] (default 1000)")
    ap.add_argument("--repeats", type=int, default=5, help="number of timed runs (default 5)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic field (default 0)")
    ap.add_argument("--json", type=Path, default=None, metavar="OUT", help="also write the result as JSON to OUT")
    args = ap.parse_args(argv)
    if args.size < 2 or args.repeats < 1:
        ap.error("--size must be >= 2 and --repeats >= 1")
    result = run(args.size, args.repeats, args.seed)
    print(
        f"suitability {result['grid'][0]}x{result['grid'][1]}: median {result['median_s']:.3f} s "
        f"over {args.repeats} runs (min {min(result['times_s']):.3f}, max {max(result['times_s']):.3f})"
    )
    write_figures(args.json, result)
    return result["median_s"]


if __name__ == "__main__":
    main()
