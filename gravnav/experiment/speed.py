"""Per-step compute time and peak memory of the matchers (ALGORITHM.md §7), as ``gravnav benchmark matchers``.

The matcher benchmark is part of the evaluation (§7 reports every matcher's per-step
time and peak memory), so it lives in the library; the other speed benchmarks (bus,
suitability, checkpoints) are the checkout's developer tools (``benchmarks/``, run by
``make bench-perf``).

Particle filters (``pf``, ``pc-mapf-gm``, ``mpf``) on a synthetic strong field (500 m
cells, 3-scale pyramid, suitability), a 5 kn track with a drifting INS, matching
samples every 60 s, L = 60: each filter is reset, fed the first L - 1 samples
(warm-up, not timed), then timed over ``n_steps`` steps (median and 95th percentile
[ms]); peak memory is the tracemalloc peak [MB] of a separate run (construction,
warm-up and 10 steps). ``bootstrap-1`` is the yardstick: a plain single-sample
bootstrap PF written directly in numpy (:class:`SingleSamplePF`) on the same input.

Baselines (TERCOM, ICCP, SITAN) on the real Gulf of Alaska grid (``AK_gulf_grav.nc``)
and a fine synthetic field, one matching sample per 60 s, L = 60.

Figures are medians on the machine at hand: compare them as ratios, on an idle
machine (a busy host inflates every figure).
"""

from __future__ import annotations

import platform
import resource
import time
import tracemalloc

import numpy as np

from gravnav.conventions import KNOT
from gravnav.sampling import MatchingSample


def particle_filter_scenario(n_samples: int = 120, seed: int = 0):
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


#: What the benchmark's matchers are told: the scenario's 0.5 mGal readings and 0.5 mGal map error.
def _belief():
    from gravnav.belief import Belief

    return Belief(gravimeter_sigma_mgal=0.5, gravimeter_rate_hz=1.0 / 60.0, match_interval_s=60.0,
                  map_error_sigma_mgal=0.5)


class SingleSamplePF:
    """A plain single-sample bootstrap PF in numpy: the speed yardstick (not a gravnav matcher).

    Per step: ``p += Delta s + N(0, Q)``; ``log w += -(z - m(p))^2 / (2 sigma_v^2)``;
    systematic resampling when ``N_eff < N / 2`` with a fixed 10-m jitter; weighted mean.
    """

    def __init__(self, maps, n: int, rng: np.random.Generator, sigma_v: float):
        self.map, self.n, self.rng, self.s2 = maps.finest, n, rng, sigma_v**2
        self.config = type("cfg", (), {"window": 60})()

    def reset(self, sample):
        self.p = sample.p_ins + self.rng.standard_normal((self.n, 2)) @ np.linalg.cholesky(sample.P_ins).T
        self.lw = np.full(self.n, -np.log(self.n))

    def step(self, sample):
        self.p = self.p + sample.delta_s + self.rng.standard_normal((self.n, 2)) @ np.linalg.cholesky(
            sample.Q_step + 1e-9 * np.eye(2)).T
        m = self.map.interp(self.p)
        lw = self.lw - 0.5 * (sample.z - m) ** 2 / self.s2
        lw = np.where(np.isfinite(lw), lw, -np.inf)
        lw -= lw.max()
        w = np.exp(lw)
        w /= w.sum()
        if 1.0 / np.dot(w, w) < 0.5 * self.n:
            c = np.cumsum(w)
            c[-1] = 1.0
            idx = np.searchsorted(c, (self.rng.random() + np.arange(self.n)) / self.n, side="right")
            self.p = self.p[idx] + 10.0 * self.rng.standard_normal((self.n, 2))
            w = np.full(self.n, 1.0 / self.n)
        self.lw = np.log(w)
        return w @ self.p


def _make(name: str, n: int, maps):
    from gravnav.matchers import make_matcher

    belief = _belief()
    if name == "bootstrap-1":
        return SingleSamplePF(maps, n, np.random.default_rng(1), belief.measurement_sigma_mgal())
    return make_matcher(name, maps, np.random.default_rng(1), {"n_particles": n}, belief=belief)


def _run(name: str, n: int, maps, samples, n_steps: int, trace: bool) -> tuple[list[float], list[float], float]:
    """Wall and CPU time of each timed step [ms], and the traced peak [MB] (``trace``)."""
    if trace:
        tracemalloc.start()
    m = _make(name, n, maps)
    L = getattr(m.config, "window", 60)  # mpf has no window: time it after the same warm-up
    m.reset(samples[0])
    for s in samples[1 : L - 1]:
        m.step(s)
    times, cpu = [], []
    for s in samples[L - 1 : L - 1 + n_steps]:
        t0, c0 = time.perf_counter(), time.process_time()
        m.step(s)
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    peak = 0.0
    if trace:
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
    return times, cpu, peak


def time_particle_filters(ns=(200, 1000, 10000, 100000), names=("pf", "pc-mapf-gm", "mpf", "bootstrap-1"),
                          n_steps: int | None = None) -> dict:
    """Median / p95 per-step time [ms] and peak memory [MB] per filter and particle count.

    Returns
    -------
    dict
        ``{name: {str(N): {"median_ms", "p95_ms", "cpu_median_ms", "peak_traced_mb", "n_steps"}},
        "max_rss_mb": float}``. ``cpu_median_ms`` is the process's CPU time per step
        (with one BLAS thread it is the compute time, and a busy host inflates it far less
        than the wall time). The traced peak covers the filter's whole life from
        construction (state and per-step temporaries), not the maps. With ``pf`` and
        ``bootstrap-1`` both timed, ``pf_speedup_vs_bootstrap_1`` (CPU medians) and
        ``step_floor`` (:func:`step_floor`) per N are added.
    """
    maps, samples = particle_filter_scenario()
    out: dict = {}
    for name in names:
        out[name] = {}
        for n in ns:
            steps = n_steps or 60
            times, cpu, _ = _run(name, n, maps, samples, steps, trace=False)
            _, _, peak = _run(name, n, maps, samples, min(steps, 10), trace=True)
            out[name][str(n)] = {
                "median_ms": float(np.median(times)),
                "p95_ms": float(np.percentile(times, 95)),
                "cpu_median_ms": float(np.median(cpu)),
                "peak_traced_mb": float(peak),
                "n_steps": int(steps),
            }
    for n in ns:  # the window PF against the plain single-sample PF on the same input (> 1: faster)
        if "pf" in out and "bootstrap-1" in out:
            out.setdefault("pf_speedup_vs_bootstrap_1", {})[str(n)] = (
                out["bootstrap-1"][str(n)]["cpu_median_ms"] / out["pf"][str(n)]["cpu_median_ms"])
            floor = step_floor(n, maps, samples, steps=n_steps or 60)
            floor["bootstrap_1_over_floor"] = out["bootstrap-1"][str(n)]["median_ms"] / floor["floor_ms"]
            out.setdefault("step_floor", {})[str(n)] = floor
    out["max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def step_floor(n: int, maps, samples, steps: int = 60) -> dict:
    """What every bootstrap-type PF step must do on ``n`` particles, timed alone (medians [ms]).

    ``noise_ms``: drawing the process noise ``N(0, I)`` of shape (n, 2) (numpy's
    ziggurat); ``lookup_ms``: one bilinear lookup of the fine map at the n particles of
    the pf's own cloud after its warm-up (the fastest interpolator gravnav has,
    :mod:`gravnav.maps.stacked`); ``floor_ms`` their sum. No PF that propagates its
    particles with random process noise and weights them by the map at their new
    position can take less per step, so ``bootstrap_1_over_floor`` (filled by the
    caller) bounds how much faster than the single-sample yardstick any such filter,
    window or not, can be.
    """
    from gravnav.maps.stacked import stacked_interpolator

    pf = _make("pf", n, maps)
    pf.reset(samples[0])
    for s in samples[1:59]:
        pf.step(s)
    cloud = pf.particles
    lookup = stacked_interpolator([maps.finest])
    rng = np.random.default_rng(2)
    noise, look = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        rng.standard_normal((n, 2))
        t1 = time.perf_counter()
        lookup(cloud)
        t2 = time.perf_counter()
        noise.append((t1 - t0) * 1e3)
        look.append((t2 - t1) * 1e3)
    noise_ms, lookup_ms = float(np.median(noise)), float(np.median(look))
    return {"noise_ms": noise_ms, "lookup_ms": lookup_ms, "floor_ms": noise_ms + lookup_ms}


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


def _baseline_belief():
    """What the baselines are told: one reading of 1 mGal per matching sample (the scenario's noise)."""
    from gravnav.belief import Belief

    return Belief(gravimeter_sigma_mgal=1.0, gravimeter_rate_hz=1.0 / 60.0, match_interval_s=60.0,
                  map_error_sigma_mgal=0.5)


def baseline_maps():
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

    m = make_matcher(name, maps, np.random.default_rng(0), options, belief=_baseline_belief())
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
    for label, (maps, samples) in baseline_maps().items():
        cell = maps.finest.cell_size
        out[label] = {"cell_m": float(cell)}
        for case, name, options in CASES:
            out[label][case] = _time(name, options, maps, samples, n_steps)
    return out


def matcher_benchmark(ns=(200, 1000, 10000, 100000)) -> dict:
    """Every figure of ``gravnav benchmark matchers``: the particle filters at each N, and the baselines."""
    return {
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "particle_filters": time_particle_filters(ns=tuple(ns)),
        "baselines": time_baselines(),
    }
