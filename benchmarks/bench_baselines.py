"""Per-epoch time of the classical baselines TERCOM, ICCP and SITAN (ALGORITHM.md §6, §7).

Run: ``python -m benchmarks.bench_baselines [--json OUT]``.

Maps: the real Gulf of Alaska grid (``AK_gulf_grav.nc``, 2 arc-min, projected to
~3.7 km cells) and a fine synthetic strong field (500 m cells). Track: 5 kn,
weaving, one matching sample per 60 s, INS drifting ~300 m/h plus a Schuler-like
term, sigma_g 0.5 mGal, L = 60. Each matcher is reset, fed the first L - 1
samples (not timed: the window fills), then timed over ``n_steps`` matching
epochs: median and 95th percentile [ms]. TERCOM is timed with a fixed +-5 km
search (``search_radius_m = 5000``) and with the default P_INS-based radius.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from gravnav.conventions import KNOT
from gravnav.sampling import MatchingSample


def _samples(gmap, *, n_samples: int, start, seed: int = 0):
    rng = np.random.default_rng(seed)
    dt, v = 60.0, 5.0 * KNOT
    t = dt * np.arange(n_samples)
    psi = 0.9 + 0.5 * np.sin(2 * np.pi * t / (n_samples * dt))
    steps = v * dt * np.stack([np.sin(psi), np.cos(psi)], axis=-1)
    steps[0] = 0.0
    p_true = np.asarray(start, dtype=float) + np.cumsum(steps, axis=0)
    e = np.stack([300.0 * t / 3600.0 + 150.0 * np.sin(t / 806.0), 150.0 * (1 - np.cos(t / 806.0))], axis=-1)
    p_ins = p_true + e + np.array([600.0, -400.0])
    z = gmap.interp(p_true) + rng.normal(0.0, 1.0, n_samples)
    out = []
    for k in range(n_samples):
        ds = p_ins[k] - p_ins[k - 1] if k else np.zeros(2)
        sig = 700.0 + 400.0 * t[k] / 3600.0
        out.append(MatchingSample(k=k, t=float(t[k]), p_ins=p_ins[k], delta_s=ds, P_ins=sig**2 * np.eye(2),
                                  Q_step=15.0**2 * np.eye(2), z=float(z[k]),
                                  speed=float(np.hypot(*ds) / dt) if k else v, dt=dt))
    return out


class _Pyramid:
    """The two attributes of a MultiScaleMap the baselines use (no suitability needed)."""

    def __init__(self, m):
        from scipy import ndimage

        self.finest = m
        self.scales = (m.with_values(ndimage.gaussian_filter(m.values, 4.0, mode="nearest")), m)


def make_maps():
    """``{label: (maps, samples)}``: the Alaska grid and a fine synthetic field."""
    from gravnav.maps.readers import read_map
    from gravnav.maps.synthetic import strong_field

    ak = read_map("AK_gulf_grav.nc")
    fine = strong_field(np.random.default_rng(0), nx=160, ny=160, spacing_m=500.0)
    return {
        "alaska_2arcmin": (_Pyramid(ak), _samples(ak, n_samples=120, start=(-40000.0, -30000.0))),
        "synthetic_500m": (_Pyramid(fine), _samples(fine, n_samples=120, start=(-15000.0, -12000.0))),
    }


def _time(name: str, options: dict, maps, samples, n_steps: int) -> dict:
    from gravnav.matchers import make_matcher

    m = make_matcher(name, maps, np.random.default_rng(0), options)
    L = 60
    fix = m.reset(samples[0])
    for s in samples[1 : L - 1]:
        m.step(s)
    times = []
    for s in samples[L - 1 : L - 1 + n_steps]:
        t0 = time.perf_counter()
        fix = m.step(s)
        times.append((time.perf_counter() - t0) * 1e3)
    row = {"median_ms": float(np.median(times)), "p95_ms": float(np.percentile(times, 95)), "n_steps": len(times)}
    for key in ("n_offsets", "iterations", "search_radius_m"):
        if key in fix.diagnostics:
            row[key] = fix.diagnostics[key]
    return row


#: (label, matcher, options) timed on every map.
CASES = (
    ("tercom_5km", "tercom", {"search_radius_m": 5000.0}),
    ("tercom_default", "tercom", {}),
    ("iccp", "iccp", {}),
    ("sitan", "sitan", {}),
    ("sitan_bank3", "sitan", {"bank_size": 3}),
)


def time_baselines(n_steps: int = 60) -> dict:
    """Per-epoch median / p95 time [ms] of each baseline on each map.

    Returns
    -------
    dict
        ``{map_label: {case_label: {"median_ms", "p95_ms", "n_steps", ...}}}``; TERCOM
        rows add ``n_offsets`` (offsets evaluated in the last epoch), ICCP rows
        ``iterations``.
    """
    out: dict = {}
    for label, (maps, samples) in make_maps().items():
        cell = maps.finest.cell_size
        out[label] = {"cell_m": float(cell)}
        for case, name, options in CASES:
            out[label][case] = _time(name, options, maps, samples, n_steps)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--steps", type=int, default=60, help="timed epochs per case")
    args = ap.parse_args(argv)
    text = json.dumps(time_baselines(n_steps=args.steps), indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
