"""Per-step time of mpf by map-error model (part of ``make bench-perf``): the along-track Markov models
against the 2-D field (``map_error_model = "field"``, :mod:`gravnav.map_error_field`).

Run: ``python -m benchmarks.bench_map_error_models [--json OUT] [--preset realistic-alaska] [--samples 300]``.
One seed of the preset's world, the preset's mpf options with only the model changed, BLAS on one thread
as in the experiment's workers; the figures are medians of the steps on this machine, compared as ratios
to the third-order model's.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from benchmarks.figures import write_figures
from gravnav.experiment.executors import single_threaded_blas
from gravnav.matchers.registry import make_matcher
from gravnav.scenario.config import load_scenario
from gravnav.scenario.world import build_world, matcher_rng

MODELS = ("gm1", "gm3", "gm6", "field")


def step_times(world, samples, options: dict) -> np.ndarray:
    """Wall time of every step after the first [ms]."""
    mpf = make_matcher("mpf", world.maps, matcher_rng(0, "mpf"), options, belief=world.config.navigator_belief())
    mpf.reset(samples[0])
    times = []
    for s in samples[1:]:
        t0 = time.perf_counter()
        mpf.step(s)
        times.append(time.perf_counter() - t0)
    return 1e3 * np.asarray(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--preset", default="realistic-alaska", help="scenario preset (default realistic-alaska)")
    ap.add_argument("--samples", type=int, default=300, help="matching samples stepped (default 300)")
    args = ap.parse_args(argv)
    single_threaded_blas()  # as in the experiment's workers
    world = build_world(load_scenario(args.preset), 0)
    samples = world.matching_samples()[: args.samples]
    base = dict(world.config.experiment.matcher_options.get("mpf", {}))
    out = {"preset": args.preset, "samples": len(samples), "step_ms_median": {}, "step_ms_p95": {}}
    for model in MODELS:
        ms = step_times(world, samples, {**base, "map_error_model": model})
        out["step_ms_median"][model] = float(np.median(ms))
        out["step_ms_p95"][model] = float(np.percentile(ms, 95))
    ref = out["step_ms_median"]["gm3"]
    out["median_over_gm3"] = {m: v / ref for m, v in out["step_ms_median"].items()}
    print(json.dumps(out, indent=2))
    write_figures(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
