"""Time a process's reference maps with and without the map cache, and the Gaussian bound beside the Markov one.

Usage: ``python -m benchmarks.bench_maps [--preset paper-sim] [--repeats R] [--json OUT]``.

* ``map_cache``: a fresh interpreter builds ``reference_maps(preset.map)`` (the grid
  read and projected, its pyramid, the suitability from its own cache), once with
  ``GRAVNAV_MAP_CACHE=0`` and once from a warm map cache, alternately; the CPU time
  (user + system) [s] of each child is measured, medians and their ratio reported.
* ``bound``: seed 0's full-state PCRLB of the preset, first-order Markov recursion
  against the Gaussian-conditioning bound of :mod:`gravnav.pcrlb_correlated`
  (the world's own covariance), median wall [s] over the repeats and their ratio.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.figures import write_figures

_CHILD = ("from gravnav.scenario.config import load_scenario; from gravnav.scenario.reference import reference_maps; "
          "reference_maps(load_scenario({preset!r}).map)")


def _child_cpu_s(preset: str, env: dict) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-c", _CHILD.format(preset=preset)], check=True, env=env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def map_cache(preset: str, repeats: int) -> dict:
    """CPU of a process building the preset's reference maps, map cache off / warm (module docstring)."""
    with tempfile.TemporaryDirectory(prefix="gravnav-bench-maps-") as cache:
        env = {**os.environ, "GRAVNAV_CACHE": cache}
        _child_cpu_s(preset, env)  # warms the suitability and the map cache
        off, on = [], []
        for _ in range(repeats):
            off.append(_child_cpu_s(preset, {**env, "GRAVNAV_MAP_CACHE": "0"}))
            on.append(_child_cpu_s(preset, env))
    return {"off_cpu_s": off, "on_cpu_s": on, "off_median_s": statistics.median(off),
            "on_median_s": statistics.median(on), "ratio": statistics.median(off) / statistics.median(on)}


def bound(preset: str, repeats: int) -> dict:
    """Wall of the first-order full-state bound and of the Gaussian one of seed 0 (module docstring)."""
    from gravnav.experiment.bound import bound_inputs, gaussian_misfit_covariance, noise_model
    from gravnav.pcrlb import pcrlb_full_state
    from gravnav.pcrlb_correlated import pcrlb_correlated_misfit
    from gravnav.scenario.config import load_scenario
    from gravnav.scenario.world import build_world

    world = build_world(load_scenario(preset), 0)
    samples = world.matching_samples()
    p_true, grad, trans, dist = bound_inputs(world, samples)
    noise = noise_model(world, None)
    markov, gaussian = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pcrlb_full_state(trans, grad, dist, sigma_map_mgal=noise["sigma_map"], map_corr_m=noise["corr_m"],
                         sigma_v_mgal=noise["sigma_v"], bias_sigma_mgal=noise["datum_sigma"])
        t1 = time.perf_counter()
        pcrlb_correlated_misfit(trans, grad, gaussian_misfit_covariance(world, p_true, noise, dist),
                                sigma_v_mgal=noise["sigma_v"], bias_sigma_mgal=noise["datum_sigma"])
        markov.append(t1 - t0)
        gaussian.append(time.perf_counter() - t1)
    return {"samples": len(samples), "markov_s": markov, "gaussian_s": gaussian,
            "markov_median_s": statistics.median(markov), "gaussian_median_s": statistics.median(gaussian),
            "ratio": statistics.median(gaussian) / statistics.median(markov)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper-sim", help="scenario preset (default paper-sim)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each (default 5)")
    ap.add_argument("--json", type=Path, default=None, metavar="OUT", help="also write the figures as JSON to OUT")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    result = {"benchmark": "maps", "preset": args.preset, "repeats": args.repeats, "python": platform.python_version(),
              "map_cache": map_cache(args.preset, args.repeats), "bound": bound(args.preset, args.repeats)}
    mc, b = result["map_cache"], result["bound"]
    print(f"reference maps of {args.preset} in a fresh process: CPU median {mc['off_median_s']:.2f} s without the map "
          f"cache, {mc['on_median_s']:.2f} s with it (x{mc['ratio']:.1f})")
    print(f"full-state bound over {b['samples']} samples: first-order recursion {b['markov_median_s'] * 1e3:.0f} ms, "
          f"Gaussian conditioning {b['gaussian_median_s'] * 1e3:.0f} ms (x{b['ratio']:.1f})")
    write_figures(args.json, result)
    return result


if __name__ == "__main__":
    main()
