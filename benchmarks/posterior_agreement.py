r"""Do two independent posterior approximations agree? A diagnostic of mpf's gap to the bound (issue 15).

In the diagnostic world ``world.map_error_process = gm3`` the misfit *is* mpf's map-error
process, so the only things between mpf and the exact bound of that world are the
posterior approximation and the bound's own tightness. This script runs, on the same
worlds and samples, the marginalized particle filter (:mod:`gravnav.matchers.mpf`,
the exact model: constant datum) and a different approximation of the same posterior:
a *Gaussian-sum filter*, a bank of extended Kalman filters over the full state
``x = [dp, x^l]`` of mpf (Alspach & Sorenson 1972, *Nonlinear Bayesian estimation
using Gaussian sum approximations*), each component linearized at its own mean:

.. math::

    x_i \leftarrow A x_i, \quad P_i \leftarrow A P_i A^T + Q, \qquad
    H_i = [-\nabla m(p_{INS} - dp_i),\ C], \quad S_i = H_i P_i H_i^T + \sigma_v^2,

    \nu_i = z - m(p_{INS} - dp_i) - C x^l_i, \quad
    \log w_i \mathrel{+}= -\tfrac12 (\nu_i^2 / S_i + \log S_i), \quad
    x_i \mathrel{+}= P_i H_i^T \nu_i / S_i, \quad P_i \mathrel{-}= P_i H_i^T H_i P_i / S_i.

Where the map bends within a component (the second difference of ``m`` at one standard
deviation along the major axis of its position block, ``|m(+) + m(-) - 2 m(0)| / 2``,
exceeds ``tau sqrt(S_i)``), the component is split in three along that axis's regression
direction ``u = P_{:,dp} P_{dp,dp}^{-1} sigma v`` in the full state: means ``x, x +- sqrt(1.5) u``
with weights 1/2, 1/4, 1/4 and covariance ``P - (1 - 1/4) u u^T`` (mean and covariance
of the mixture kept exactly); components below ``e^-25`` of the heaviest are dropped, at
most ``n_max`` are kept. It starts from one component (the INS prior) and has no
particles, no resampling and no path to degenerate: where it agrees with mpf seed by
seed, what is left between them and the bound is the bound's (a local, Cramér-Rao
type bound in a posterior that is multimodal at times), not a Monte Carlo error.

``--update slr`` replaces the linearization at the mean by a statistical linear regression
of the map over the component's position block (five sigma points, ``kappa = 1``): ``m_bar``,
``G = Cov(dp, m) P_dp^-1`` in place of ``-grad m``, and the regression's residual variance
added to ``S_i`` (the map's bend inside the component counted as noise, not ignored).

``--ramp G`` replaces the map by a plane of ``G`` mGal/km (the truth follows): the model
is then linear-Gaussian and one component is the exact Kalman filter, so its NEES checks
the INS and misfit models alone.

``--bound`` also prints the world's exact bound (:func:`world_bounds`) and the same bound with the
misfit's covariance taken along the track and over the 2-D positions (does a track that comes back
near itself gain from the shared misfit?), and each filter's ratio to the exact one. With
``--set world.map_error_sigma_mgal=S --set belief.map_error_sigma_mgal=S`` it scans the misfit's
size (README, "Where the bound stops being tight").

Run by hand (not part of ``make bench-perf``)::

    python -m benchmarks.posterior_agreement --seeds 10
    python -m benchmarks.posterior_agreement --seeds 40 --ramp 3 --filters gsf --n-max 1
    python -m benchmarks.posterior_agreement --seeds 20 --ramp 3 --filters mpf \
        --mpf-option position_random_walk_m_sqrt_h=116
    python -m benchmarks.posterior_agreement --seeds 10 --filters mpf --bound \
        --mpf-option position_random_walk_m_sqrt_h=116 --set world.map_error_sigma_mgal=3.1 \
        --set belief.map_error_sigma_mgal=3.1
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np

from gravnav.map_error_process import MAP_ERROR_MODELS, map_error_blocks
from gravnav.matchers.base import Fix
from gravnav.matchers.mpf import _N_INS, MarginalizedParticleFilter, MpfConfig
from gravnav.metrics import monte_carlo_summary

#: Relative log-weight below which a component is dropped [-].
PRUNE_LOG_WEIGHT = -25.0
#: Split rounds per sample (each halves a split component's spread along its axis).
SPLIT_ROUNDS = 3
#: Never split a component whose position spread is below this [m].
SPLIT_MIN_M = 30.0


def split_component(x: np.ndarray, P: np.ndarray, step_dp: np.ndarray):
    """Three components replacing ``N(x, P)`` along the position offset ``step_dp`` (one sigma) [m].

    Parameters
    ----------
    x : ndarray, shape (K, n)
        Means (the first two entries the position error dp [m]).
    P : ndarray, shape (K, n, n)
        Covariances.
    step_dp : ndarray, shape (K, 2)
        ``sigma v``: the major axis of each position block times its standard deviation [m].

    Returns
    -------
    xs : ndarray, shape (3, K, n)
    Ps : ndarray, shape (K, n, n)
        The common covariance of the three.
    log_weights : ndarray, shape (3,)
        ``log [1/2, 1/4, 1/4]``: mean and covariance of the mixture are those of ``N(x, P)``.
    """
    s2 = 0.25  # the parts' variance along the axis, of 1
    d = math.sqrt(2.0 * (1.0 - s2))  # offsets: 2 (1/4) d^2 + s2 = 1
    u = np.einsum("kij,kj->ki", P[:, :, :2], np.linalg.solve(P[:, :2, :2], step_dp[..., None])[..., 0])
    Ps = P - (1.0 - s2) * np.einsum("ki,kj->kij", u, u)
    return np.stack([x, x + d * u, x - d * u]), Ps, np.log([0.5, 0.25, 0.25])


class GaussianSumBank(MarginalizedParticleFilter):
    """A bank of EKFs over mpf's full state (module docstring); mpf's config, belief and transitions."""

    name = "gaussian-sum-diagnostic"

    def __init__(self, config: MpfConfig, maps, rng: np.random.Generator, *, n_max: int = 2000, tau: float = 0.5,
                 update: str = "ekf", look_sigma: float = 1.0):
        super().__init__(config, maps, rng)
        self.n_max, self.tau, self.update, self.look_sigma = int(n_max), float(tau), update, float(look_sigma)

    def _initialize(self, sample, P0_ins, spread: float = 1.0) -> None:
        cfg = self.config
        n = 2 + self._nl
        P0 = np.zeros((n, n))
        P0[:_N_INS, :_N_INS] = np.asarray(P0_ins, dtype=float) * spread**2
        e = slice(2 + self._ie, 2 + self._ie + self._ne)
        P0[e, e] = map_error_blocks(cfg.map_error_model, cfg.map_error_sigma_mgal**2, cfg.map_error_correlation_m,
                                    0.0)[2]
        P0[-1, -1] = cfg.bias_sigma0_mgal**2 if cfg.bias == "state" else 1e-12
        x0 = np.zeros(n)
        x0[-1] = cfg.bias_prior_mgal if cfg.bias == "state" else 0.0
        self._X, self._PP, self._log_w = x0[None, :], P0[None], np.zeros(1)

    def reset(self, sample) -> Fix:
        self._r_scale = 1.0
        self._initialize(sample, sample.P_ins_full)
        return self._update(sample)

    def step(self, sample) -> Fix:
        A, Q = self._blocks(sample)
        self._X = self._X @ A.T
        PP = A @ self._PP @ A.T + Q
        self._PP = 0.5 * (PP + np.swapaxes(PP, 1, 2))
        return self._update(sample)

    def _innovation_terms(self, sample, X, PP):
        """Map value, H P^T rows and S of every component (NaN map values off the grid)."""
        cfg = self.config
        n_avg = sample.n_z if sample.n_z else float(sample.dt) * cfg.gravimeter_rate_hz
        R = cfg.gravimeter_sigma_mgal**2 / max(1.0, float(n_avg))
        p_ins = np.asarray(sample.p_ins, dtype=float)
        if self.update == "slr":  # statistical linear regression of m over each component's position block
            L = np.linalg.cholesky(PP[:, :2, :2] + 1e-6 * np.eye(2))
            offs = np.concatenate([np.zeros((X.shape[0], 1, 2)), math.sqrt(3.0) * np.swapaxes(L, 1, 2),
                                   -math.sqrt(3.0) * np.swapaxes(L, 1, 2)], axis=1)  # (K, 5, 2): kappa = 1
            wts = np.array([1 / 3, 1 / 6, 1 / 6, 1 / 6, 1 / 6])
            mj = self._map.interp(p_ins[None, None, :] - (X[:, None, :2] + offs))
            m = mj @ wts
            dm = mj - m[:, None]
            cross = np.einsum("j,kj,kjd->kd", wts, dm, offs)  # Cov(dp, m)
            dm_ddp = np.linalg.solve(PP[:, :2, :2] + 1e-6 * np.eye(2), cross[..., None])[..., 0]
            unexplained = np.nan_to_num(np.maximum(dm * dm @ wts - np.einsum("kd,kd->k", dm_ddp, cross), 0.0))
        else:  # linearized at the mean: m(p_INS - dp) has the gradient -grad m in dp
            m, g = self._map.value_and_gradient(p_ins[None, :] - X[:, :2])
            dm_ddp, unexplained = -g, 0.0
        H = np.zeros(X.shape)
        H[:, :2] = np.nan_to_num(dm_ddp)
        H[:, 2 + self._ie] = 1.0
        H[:, -1] += 1.0
        PH = np.einsum("kij,kj->ki", PP, H)
        return m, PH, np.einsum("ki,ki->k", H, PH) + R + unexplained

    def _split(self, sample) -> None:
        p_ins = np.asarray(sample.p_ins, dtype=float)
        for _ in range(SPLIT_ROUNDS):
            _, _, S = self._innovation_terms(sample, self._X, self._PP)
            m = self._map.interp(p_ins - self._X[:, :2])
            lam, vec = np.linalg.eigh(self._PP[:, :2, :2])
            sigma = np.sqrt(np.maximum(lam[:, 1], 0.0))
            step = sigma[:, None] * vec[:, :, 1]
            look = self.look_sigma * step
            bend = 0.5 * np.abs(self._map.interp(p_ins - (self._X[:, :2] + look))
                                + self._map.interp(p_ins - (self._X[:, :2] - look)) - 2.0 * m)
            bad = np.flatnonzero(np.isfinite(bend) & (bend > self.tau * np.sqrt(S)) & (sigma > SPLIT_MIN_M))
            room = (self.n_max - self._X.shape[0]) // 2
            if bad.size == 0 or room < 1:
                return
            bad = bad[np.argsort(-self._log_w[bad])][:room]  # the heaviest first
            xs, Ps, lw = split_component(self._X[bad], self._PP[bad], step[bad])
            keep = np.ones(self._X.shape[0], bool)
            keep[bad] = False
            self._X = np.concatenate([self._X[keep], *xs])
            self._PP = np.concatenate([self._PP[keep], Ps, Ps, Ps])
            self._log_w = np.concatenate([self._log_w[keep], *(self._log_w[bad] + w for w in lw)])

    def _update(self, sample) -> Fix:
        p_ins = np.asarray(sample.p_ins, dtype=float)
        on_map = bool(np.isfinite(self._map.interp(p_ins)))
        if math.isfinite(float(sample.z)) and on_map:
            self._split(sample)
            m, PH, S = self._innovation_terms(sample, self._X, self._PP)
            finite = np.isfinite(m)
            nu = np.where(finite, float(sample.z) - np.where(finite, m, 0.0) - self._X[:, 2 + self._ie]
                          - self._X[:, -1], 0.0)
            log_w = self._log_w + np.where(finite, -0.5 * (nu * nu / S + np.log(S)), -np.inf)
            if np.isfinite(log_w).any():
                K = PH / S[:, None] * finite[:, None]
                self._X = self._X + K * nu[:, None]
                PP = self._PP - np.einsum("ki,kj->kij", K, K) * S[:, None, None]
                self._PP = 0.5 * (PP + np.swapaxes(PP, 1, 2))
                log_w = log_w - log_w.max()
                keep = log_w > PRUNE_LOG_WEIGHT
                self._X, self._PP = self._X[keep], self._PP[keep]
                self._log_w = log_w[keep] - math.log(np.exp(log_w[keep]).sum())
        w = np.exp(self._log_w)
        mean = w @ self._X[:, :2]
        d = self._X[:, :2] - mean
        cov = np.einsum("k,kij->ij", w, self._PP[:, :2, :2]) + (d * w[:, None]).T @ d
        return Fix(k=sample.k, t=sample.t, position=p_ins - mean, covariance=0.5 * (cov + cov.T), matched=True,
                   diagnostics={"on_map": on_map, "n_components": int(w.size)})


def ramp_world(world, gradient_mgal_per_km: float):
    """``world`` with its map replaced by a plane (east + north / 2 at the gradient) and its readings to match."""
    ref = world.maps.finest
    X, Y = np.meshgrid(ref.x, ref.y)
    plane = ref.with_values(np.where(np.isfinite(ref.values), gradient_mgal_per_km * 1e-3 * (X + 0.5 * Y), np.nan),
                            name=f"{ref.name}-plane")
    z = world.z - ref.interp(world.trajectory.p) + plane.interp(world.trajectory.p)
    return dataclasses.replace(world, z=z), plane


def world_bounds(world, samples) -> dict:
    """The exact bound of ``world`` over its scored samples, and the same bound with the misfit's covariance
    taken along the track and over the 2-D positions (where a track comes back near itself) [m]."""
    from gravnav.experiment.bound import accuracy_bounds, bound_inputs, noise_model, sample_misfit, world_misfit_kernel
    from gravnav.experiment.runner import DEFAULT_SCORE_FROM
    from gravnav.pcrlb_correlated import along_track_covariance, field_covariance_at, pcrlb_correlated_misfit

    exact = accuracy_bounds(world, samples, score_from=DEFAULT_SCORE_FROM)["pcrlb_gaussian_rmse_m"]
    p_true, grad, trans, dist = bound_inputs(world, samples)
    noise = noise_model(world, sample_misfit(world, samples, p_true, dist))
    shape = (noise["sigma_map"], noise["corr_1e_m"], world_misfit_kernel(world))
    out = {"exact_m": exact}
    for name, C in (("along_track_m", along_track_covariance(dist, *shape)), ("field_2d_m", field_covariance_at(p_true, *shape))):
        out[name] = pcrlb_correlated_misfit(trans, grad, C, sigma_v_mgal=noise["sigma_v"],
                                            bias_sigma_mgal=noise["datum_sigma"],
                                            match_start=DEFAULT_SCORE_FROM).pcrlb_rmse_m
    return out


def run_filter(kind: str, world, maps, samples, p_true, config: MpfConfig, *, n_max: int, tau: float,
               update: str = "ekf", look_sigma: float = 1.0) -> dict:
    """One filter over one world's samples: RMSE [m] from the experiment's scoring start, NEES, seconds."""
    from gravnav.experiment.runner import DEFAULT_SCORE_FROM
    from gravnav.scenario.world import matcher_rng

    rng = matcher_rng(world.seed, "mpf")
    matcher = (GaussianSumBank(config, maps, rng, n_max=n_max, tau=tau, update=update, look_sigma=look_sigma)
               if kind == "gsf"
               else MarginalizedParticleFilter(config, maps, rng))
    t0 = time.perf_counter()
    err, nees = [], []
    for i, sample in enumerate(samples):
        fix = matcher.reset(sample) if i == 0 else matcher.step(sample)
        e = np.asarray(fix.position) - p_true[i]
        err.append(float(e @ e))
        nees.append(float(e @ np.linalg.solve(fix.covariance, e)))
    sel = slice(DEFAULT_SCORE_FROM, None)
    return {"rmse_m": math.sqrt(np.mean(err[sel])), "nees": float(np.mean(nees[sel])),
            "nees_median": float(np.median(nees[sel])), "seconds": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    from threadpoolctl import threadpool_limits

    from gravnav.configio import merge
    from gravnav.scenario.config import load_scenario, parse_override
    from gravnav.scenario.world import build_world

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="realistic-alaska")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--filters", default="mpf,gsf", help="comma-separated: mpf, gsf")
    ap.add_argument("--particles", type=int, default=5000, help="mpf's particles")
    ap.add_argument("--n-max", type=int, default=2000, help="the Gaussian sum's most components")
    ap.add_argument("--tau", type=float, default=0.5, help="the Gaussian sum's split threshold [sqrt(S)]")
    ap.add_argument("--update", choices=("ekf", "slr"), default="ekf",
                    help="the Gaussian sum's measurement update: linearized at the mean, or a statistical linear "
                         "regression of the map over the component (sigma points)")
    ap.add_argument("--look", type=float, default=1.0,
                    help="the Gaussian sum looks for the map's bend this many sigma along a component's major axis")
    ap.add_argument("--datum-walk", type=float, default=0.0,
                    help="the filters' datum random walk [mGal per sample] (0: the gm3 world's exact, constant datum)")
    ap.add_argument("--mpf-option", action="append", default=[], metavar="FIELD=VALUE",
                    help="an option of mpf's (and the Gaussian sum's) config, e.g. resample_threshold=0.1")
    ap.add_argument("--ramp", type=float, default=0.0, help="replace the map by a plane of this gradient [mGal/km]")
    ap.add_argument("--set", action="append", default=["world.map_error_process=gm3"], metavar="FIELD=VALUE")
    ap.add_argument("--bound", action="store_true",
                    help="also the world's exact bound, and the same with the misfit along track and over 2-D positions")
    args = ap.parse_args(argv)
    overrides: dict = {}
    for text in args.set:
        overrides = merge(overrides, parse_override(text))
    config = load_scenario(args.preset, overrides)
    # the exact model of the gm3 world: its misfit process, no datum walk (unless asked) and no position walk
    # (unless an --mpf-option)
    options = {**config.experiment.matcher_options.get("mpf", {}), "bias_process_sigma_mgal": args.datum_walk,
               "position_random_walk_m_sqrt_h": 0.0, "n_particles": args.particles}
    if config.world.map_error_process in MAP_ERROR_MODELS:
        options["map_error_model"] = config.world.map_error_process
    for text in args.mpf_option:
        options.update(parse_override(text))
    belief = {k: v for k, v in MpfConfig.belief_values(config.navigator_belief()).items() if k not in options}
    mpf_config = MpfConfig(**belief, **options)
    kinds = args.filters.split(",")
    rows: dict[str, list[dict]] = {k: [] for k in kinds}
    bounds: list[dict] = []
    with threadpool_limits(1):
        for seed in range(args.seed0, args.seed0 + args.seeds):
            world = build_world(config, seed)
            maps = world.maps
            if args.ramp:
                world, maps = ramp_world(world, args.ramp)
            samples = world.matching_samples()
            p_true = world.truth_at(np.array([s.t for s in samples]))
            line = [f"seed {seed}:"]
            if args.bound:
                bounds.append(world_bounds(world, samples))
                line.append("bound {exact_m:.0f} m (along track {along_track_m:.0f}, 2-D {field_2d_m:.0f})".format(**bounds[-1]))
            for kind in kinds:
                r = run_filter(kind, world, maps, samples, p_true, mpf_config, n_max=args.n_max, tau=args.tau,
                               update=args.update, look_sigma=args.look)
                rows[kind].append(r)
                line.append(f"{kind} {r['rmse_m']:.0f} m, NEES {r['nees']:.2f} ({r['seconds']:.1f} s)")
            print("  ".join(line), flush=True)
    for kind in kinds:
        rmse = monte_carlo_summary([r["rmse_m"] for r in rows[kind]])
        nees = monte_carlo_summary([r["nees"] for r in rows[kind]])
        print(f"{kind}: RMSE {rmse['mean']:.0f} [{rmse['ci95_low']:.0f}, {rmse['ci95_high']:.0f}] m, mean NEES "
              f"{nees['mean']:.2f} [{nees['ci95_low']:.2f}, {nees['ci95_high']:.2f}], median seed's NEES median "
              f"{np.median([r['nees_median'] for r in rows[kind]]):.2f} ({len(rows[kind])} seeds)")
    if bounds:
        b = {key: math.sqrt(np.mean([x[key] ** 2 for x in bounds])) for key in bounds[0]}
        ratios = "; ".join(f"{kind} / bound {monte_carlo_summary([r['rmse_m'] for r in rows[kind]])['mean'] / b['exact_m']:.2f}"
                           for kind in kinds)
        print(f"bound: {b['exact_m']:.0f} m (misfit along track {b['along_track_m']:.0f} m, over the 2-D positions "
              f"{b['field_2d_m']:.0f} m); {ratios}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
