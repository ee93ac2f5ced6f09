"""Per-step time and peak memory of the particle filters (``pf``, ``pc-mapf-gm``, ``mpf``; ALGORITHM.md §5, §7).

Run: ``python -m benchmarks.bench_particle_filter [--ns 200,1000] [--json OUT]``.

Scenario: a synthetic strong field (500 m cells, 3-scale pyramid, suitability),
a 5 kn track with a drifting INS, matching samples every 60 s, L = 60. Each filter
is reset, fed the first L - 1 samples (warm-up, not timed) and then timed over
``n_steps`` matching steps: median and 95th percentile [ms]. Peak memory is the
tracemalloc peak [MB] over a separate run (construction, warm-up and 10 steps) (numpy allocations
are traced), plus the process's maximum resident set size [MB].
"""

from __future__ import annotations

import argparse
import json
import resource
import time
import tracemalloc

import numpy as np

from gravnav.conventions import KNOT
from gravnav.sampling import MatchingSample


def make_scenario(n_samples: int = 120, seed: int = 0):
    """``(maps, samples)``: a strong-field pyramid and matching samples on a weaving track."""
    from gravnav.maps.pyramid import build_pyramid
    from gravnav.maps.synthetic import strong_field, truth_field

    rng = np.random.default_rng(seed)
    ref = strong_field(rng, nx=160, ny=160, spacing_m=500.0)
    truth = truth_field(ref, rng, error_sigma_mgal=0.5)
    maps = build_pyramid(ref, cache=False)
    dt, v = 60.0, 5.0 * KNOT
    t = dt * np.arange(n_samples)
    psi = 0.9 + 0.5 * np.sin(2 * np.pi * t / (n_samples * dt))
    steps = v * dt * np.stack([np.sin(psi), np.cos(psi)], axis=-1)
    steps[0] = 0.0
    p_true = np.array([-15000.0, -12000.0]) + np.cumsum(steps, axis=0)
    e = np.stack([300.0 * t / 3600.0 + 150.0 * np.sin(t / 806.0), 150.0 * (1 - np.cos(t / 806.0))], axis=-1)
    p_ins = p_true + e
    z = truth.interp(p_true) + rng.normal(0.0, 0.5, n_samples)
    samples = []
    for k in range(n_samples):
        ds = p_ins[k] - p_ins[k - 1] if k else np.zeros(2)
        sig = 30.0 + 400.0 * t[k] / 3600.0
        samples.append(MatchingSample(k=k, t=float(t[k]), p_ins=p_ins[k], delta_s=ds, P_ins=sig**2 * np.eye(2),
                                      Q_step=15.0**2 * np.eye(2), z=float(z[k]),
                                      speed=float(np.hypot(*ds) / dt) if k else v, dt=dt))
    return maps, samples


def _run(name: str, n: int, maps, samples, n_steps: int, trace: bool) -> tuple[list[float], float]:
    from gravnav.matchers import make_matcher

    if trace:
        tracemalloc.start()
    m = make_matcher(name, maps, np.random.default_rng(1), {"n_particles": n})
    L = getattr(m.config, "window", 60)  # mpf has no window: time it after the same warm-up
    m.reset(samples[0])
    for s in samples[1 : L - 1]:
        m.step(s)
    times = []
    for s in samples[L - 1 : L - 1 + n_steps]:
        t0 = time.perf_counter()
        m.step(s)
        times.append((time.perf_counter() - t0) * 1e3)
    peak = 0.0
    if trace:
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
    return times, peak


def time_particle_filters(ns=(200, 1000, 10000, 100000), names=("pf", "pc-mapf-gm", "mpf"), n_steps: int | None = None) -> dict:
    """Median / p95 per-step time [ms] and peak memory [MB] per filter and particle count.

    Returns
    -------
    dict
        ``{name: {str(N): {"median_ms", "p95_ms", "peak_traced_mb", "n_steps"}}, "max_rss_mb": float}``.
        The traced peak covers the filter's whole life from construction (state and
        per-step temporaries), not the maps.
    """
    maps, samples = make_scenario()
    out: dict = {}
    for name in names:
        out[name] = {}
        for n in ns:
            steps = n_steps or (60 if n <= 10000 else 20)
            times, _ = _run(name, n, maps, samples, steps, trace=False)
            _, peak = _run(name, n, maps, samples, min(steps, 10), trace=True)
            out[name][str(n)] = {
                "median_ms": float(np.median(times)),
                "p95_ms": float(np.percentile(times, 95)),
                "peak_traced_mb": float(peak),
                "n_steps": int(steps),
            }
    out["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ns", default="200,1000,10000,100000", help="particle counts, comma-separated")
    ap.add_argument("--json", help="write the figures to this JSON file")
    args = ap.parse_args(argv)
    res = time_particle_filters(ns=tuple(int(x) for x in args.ns.split(",")))
    text = json.dumps(res, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
