"""The accuracy limit of one seeded world: PCRLBs along the true track (ALGORITHM.md §7, §11).

Simulated gravity (``gravimeter.source = "model"``): the full-state bound uses the
simulator's own INS error model (the world, not a matcher's belief), the
reference-map gradient at the true positions, the map error of ``[world]`` as a
Gauss-Markov state along track (and a datum state when ``[world]`` has a datum
offset), and the white noise of a matching sample: the raw gravimeter noise
averaged over the ``match_interval`` (``sigma_g / sqrt(n_avg)``), since that is what
a matching sample carries.

Measured gravity (a real cruise): the truth of the misfit is unknown, so its model is
*estimated* from the run's matching samples (:mod:`gravnav.misfit`): the residuals
``z_k - m(p_true,k)`` along the GPS track, datum removed, with the grid read
bicubically: the ship measured a smooth field, and a bilinear read's gradient, which
jumps at every node line, would credit the bound with marks the data cannot hold
(measured, with the moment fit: ship_03's Gaussian bound 1 389 m read bilinearly, 3 712 m bicubically;
in a simulated world with a bilinear truth that information is real, and there the
bound reads as the truth does). The bound then has a
Gauss-Markov misfit state with an estimated correlated sigma ``sigma_c`` and
e-folding length ``ell``, the white part ``sigma_w`` (at least
:data:`MIN_WHITE_MGAL`) as measurement noise, and a datum state with prior standard
deviation ``max(belief datum sigma, |b|)``, all from the fit of its shape (below); it
is labelled "estimated". The
estimate is for evaluation only, never a matcher's belief (ALGORITHM.md §11).

Each shape of a cruise's bound (first-order, second-order, Gaussian below) takes its
own parameters, fitted to the same residuals by maximum likelihood
(:mod:`gravnav.misfit_shape`: datum, correlated sigma, 1/e length and white part
together). The moment estimate's exponential fit finds almost no white part (a rough
shape explains the first lag's fall itself); put into a shape smooth at zero lag it
would credit the bound with a misfit known to 0.1-0.2 mGal from record to record
(measured, RC2308: the exponential's white part 0.23 mGal, the Gaussian fit's own
0.74 mGal; its Gaussian bound 2 220 -> 2 778 m). The Gaussian shape is fitted over the
2-D true positions, as its bound takes them; the Markov shapes along the track. The bound of the shape the data
prefers (highest likelihood, of the first-, second-, third-order and Gaussian shapes)
is the *estimated* bound (``pcrlb_estimated_rmse_m``, ``pcrlb_estimated_shape``);
``misfit_shapes`` has every fit and its log-likelihood.

Beside it, the *smooth* full-state bound (``pcrlb_smooth_rmse_m``) models the same
misfit as the second-order Gauss-Markov process of :mod:`gravnav.map_error_process`
with the same 1/e distance: the simulated Gaussian-correlated error's own 1/e point
``sqrt(2) l`` (:func:`gravnav.misfit.gaussian_correlation_for` inverted), or the
estimated ``ell``. A Gaussian-correlated field is smooth at zero lag; the
first-order stand-in is rough there and lets the error wander each interval, so a
filter that models the smoothness (``mpf`` with ``map_error_model = "gm2"``) can beat
the first-order "bound". Neither is the exact bound of a Gaussian-correlated field
(not a Markov process); the second-order one is the closer stand-in.

The *Gaussian* full-state bound (``pcrlb_gaussian_rmse_m``) needs no stand-in: it
conditions on the misfit's own covariance (:mod:`gravnav.pcrlb_correlated`). For
simulated gravity that is the simulated error exactly: Gaussian-correlated between
the reference grid's nodes, read as the truth is (``grid_field_covariance_at``; bilinear unless
``world.truth_method`` says otherwise), over the
2-D true positions, with a constant datum; it is the bound of the world as simulated,
and lower than both Markov stand-ins (measured, 10 seeds: paper-sim 445 / 349 / 253 m
first-order / smooth / Gaussian). For a cruise it takes the estimated sigma and 1/e
length in a Gaussian shape (an assumption about the real misfit's shape, labelled
estimated like the others). In a diagnostic world whose misfit is a Markov process
along the track (``world.map_error_process = "gmN"``) it is that process's covariance
(``pcrlb_gaussian_kernel`` says which): the exact bound of the matching ``mpf`` model,
which shows the filter's own efficiency apart from any model mismatch. Beyond
``MAX_SAMPLES`` matching samples it is not computed (None: its memory grows as the
square of the samples).

In both, the misfit estimated from the samples is returned (``misfit``) so a
simulated world shows how well the estimator recovers its known truth. The white
bound (map error as white noise) and the 2-D random-walk bound are reported beside
the full-state bound, labelled. Summary figures are over the scored samples.
"""

from __future__ import annotations

import numpy as np

from gravnav.misfit import MisfitModel, estimate_misfit
from gravnav.misfit_shape import ShapeFit, ShapeFits, fit_misfit_shapes
from gravnav.pcrlb import (
    IntervalTransitions,
    IntervalTransitionsBuilder,
    along_track_distance,
    ins_interval_transitions,
    interval_headings,
    pcrlb_full_state,
    pcrlb_random_walk_2d,
    pcrlb_white,
)
from gravnav.pcrlb_correlated import (
    MAX_SAMPLES,
    along_track_covariance,
    field_covariance_at,
    grid_field_covariance_at,
    pcrlb_correlated_misfit,
)
from gravnav.sampling import MatchingSample
from gravnav.world.ins import InsErrorModel

#: Smallest white measurement noise of the estimated bound [mGal] (a misfit estimated as fully correlated).
MIN_WHITE_MGAL = 0.1


def sample_residuals(world, samples: list[MatchingSample], p_true: np.ndarray) -> np.ndarray:
    """The matching samples' gravity minus the map at the true positions, read as the bound reads it [mGal]."""
    return np.array([s.z for s in samples], dtype=float) - world.reference.interp(p_true, _truth_reading(world))


def sample_misfit(world, samples: list[MatchingSample], p_true: np.ndarray, dist: np.ndarray) -> MisfitModel | None:
    """The misfit model of the matching samples' gravity against the map at the true positions, read as the
    bound reads it (None: too few)."""
    r = sample_residuals(world, samples, p_true)
    if np.count_nonzero(np.isfinite(r)) < 3:
        return None
    return estimate_misfit(r, dist, label="estimated")


def sample_shapes(world, samples: list[MatchingSample], p_true: np.ndarray, dist: np.ndarray,
                  misfit: MisfitModel | None) -> ShapeFits | None:
    """Every misfit shape fitted to the residuals (:mod:`gravnav.misfit_shape`): on a cruise, or in a simulated
    world that asks for the estimated bound (``experiment.estimated_bound``); else, or with too few residuals,
    None."""
    cfg = world.config
    if misfit is None or not (cfg.gravimeter.source == "track" or cfg.experiment.estimated_bound):
        return None
    return fit_misfit_shapes(sample_residuals(world, samples, p_true), dist, start=misfit, positions=p_true)


def noise_model(world, misfit: MisfitModel | ShapeFit | None) -> dict:
    """Map-error sigma and correlation, white sigma and datum prior of the bound (module docstring).

    On a cruise ``misfit`` is the shape fit of the bound in question (or the moment estimate); for simulated
    gravity the truth is used whatever it is."""
    cfg = world.config
    if cfg.gravimeter.source == "track" and misfit is not None:
        return fitted_noise(world, misfit)
    n_avg = max(1, int(round(cfg.sampling.match_interval_s * cfg.sampling.sample_rate_hz)))
    datum = cfg.world.datum_offset_mgal
    return {"source": "truth", "sigma_map": cfg.world.map_error_sigma_mgal, "corr_m": cfg.world.map_error_correlation_m,
            "corr_1e_m": cfg.world.map_error_one_over_e_m,  # the Gaussian correlation's 1/e point
            "sigma_v": cfg.gravimeter.noise_mgal / np.sqrt(n_avg),
            "datum_sigma": max(cfg.belief.datum_sigma_mgal, abs(datum)) if datum != 0 else None}


def fitted_noise(world, misfit: MisfitModel | ShapeFit) -> dict:
    """:func:`noise_model`'s figures from an estimated misfit model (labelled "estimated")."""
    return {"source": "estimated", "sigma_map": misfit.sigma_correlated_mgal,
            "corr_m": misfit.correlation_m, "corr_1e_m": misfit.correlation_m,
            "sigma_v": max(misfit.sigma_white_mgal, MIN_WHITE_MGAL),
            "datum_sigma": max(world.config.belief.datum_sigma_mgal, abs(misfit.datum_mgal))}


def world_misfit_kernel(world) -> str:
    """The shape of the misfit the Gaussian bound conditions on: ``"gaussian"`` or the world's ``"gmN"`` process."""
    w = world.config.world
    return "gaussian" if world.config.gravimeter.source == "track" or w.map_error_process == "field" \
        else w.map_error_process


def gaussian_misfit_covariance(world, p_true: np.ndarray, noise: dict, dist: np.ndarray | None = None) -> np.ndarray:
    """The misfit's covariance at the true positions [mGal^2]: the simulated one, or the estimate's (docstring).

    ``dist`` (distance along the true track [m]) is needed by a world whose misfit is a process along
    the track (``world.map_error_process``): its covariance is that process's, exactly."""
    length = max(float(noise["corr_1e_m"]), 1e-3)  # a white field (length 0): nodes independent
    sigma = max(float(noise["sigma_map"]), 0.0)
    kernel = world_misfit_kernel(world)
    if noise["source"] == "truth" and kernel != "gaussian":
        if dist is None:
            raise ValueError("gaussian_misfit_covariance: a misfit along the track needs the distances (dist)")
        return along_track_covariance(dist, sigma, length, kernel)
    if noise["source"] == "truth" and np.all(world.reference.contains(p_true)):
        return grid_field_covariance_at(world.reference, p_true, sigma, length, method=_truth_reading(world))
    return field_covariance_at(p_true, sigma, length)


def _scored_rmse(result, scored: np.ndarray | None, score_from: int) -> float:
    if scored is None or np.array_equal(scored, np.arange(len(scored)) >= score_from):
        return result.pcrlb_rmse_m
    if not scored.any():
        return float("nan")
    return float(np.sqrt(np.mean(result.rmse_bound_m[scored] ** 2)))


class SampleTransitions:
    """The bound's interval transitions of ``world``, composed as its matching samples arrive.

    A streaming consumer (the bus evaluator) adds each sample's time in order; at the
    end :meth:`transitions_for` hands :func:`bound_inputs` the composed intervals, the
    same to the bit as composing them all there (measured: 0.5 s of the paper-sim
    bound's 0.86 s, 0.95 of realistic-alaska's 1.85 s, moved off the run's serial end),
    or None when the samples are not those it saw (one lost, one out of order).
    """

    def __init__(self, world):
        from gravnav.scenario.world import latitude_of

        traj = world.trajectory
        self._t_raw, self._heading = traj.t, traj.heading
        self._builder = IntervalTransitionsBuilder(InsErrorModel(world.config.ins, latitude_of(world.reference)),
                                                   traj.dt)
        self._last: int | None = None  # raw-epoch index of the last sample added
        self.times: list[float] = []

    def add(self, t: float) -> bool:
        """The next matching sample's time [s]; False (ignored) unless it comes after the last one."""
        if self.times and not t > self.times[-1]:
            return False
        i = int(np.searchsorted(self._t_raw, t - 1e-9))
        if self._last is not None:
            self._builder.add(self._heading[self._last:i])
        self._last = i
        self.times.append(float(t))
        return True

    def transitions_for(self, samples: list[MatchingSample]) -> IntervalTransitions | None:
        """The composed intervals if ``samples`` are the ones added (by time, in order), else None."""
        if [float(s.t) for s in samples] != self.times:
            return None
        return self._builder.result()


def bound_inputs(world, samples: list[MatchingSample], transitions: IntervalTransitions | None = None):
    """What every bound of ``world`` is computed from, at its matching samples.

    ``transitions``: the interval transitions already composed for these samples
    (:class:`SampleTransitions`); None composes them here.

    Returns
    -------
    p_true : ndarray, shape (K, 2)
        True positions [m].
    grad : ndarray, shape (K, 2)
        Reference-map gradient there, read as the truth is (``world.truth_method``) [mGal/m].
    trans : IntervalTransitions
        The simulator's INS error model composed over each interval along the true headings.
    dist : ndarray, shape (K,)
        Distance along the true track [m].
    """
    from gravnav.scenario.world import latitude_of

    cfg = world.config
    traj = world.trajectory
    idx = np.searchsorted(traj.t, np.array([s.t for s in samples]) - 1e-9)
    p_true = traj.p[idx]
    if transitions is not None and len(transitions.phi) == max(len(samples) - 1, 0):
        trans = transitions
    else:
        model = InsErrorModel(cfg.ins, latitude_of(world.reference))
        trans = ins_interval_transitions(model, interval_headings(traj.heading, idx), traj.dt)
    return p_true, world.reference.gradient(p_true, _truth_reading(world)), trans, along_track_distance(traj.p)[idx]


def _truth_reading(world) -> str:
    """The interpolation the bound reads the grid with: the simulated truth's (``world.truth_method``), and
    bicubic on a cruise, whose measured field is smooth (a bilinear read's gradient jumps at the node lines,
    information the ship's gravity does not hold; README, "Where the bound stops being tight")."""
    from gravnav.scenario.world import truth_interpolation

    return "bicubic" if world.config.gravimeter.source == "track" else truth_interpolation(world.config)


def accuracy_bounds(world, samples: list[MatchingSample], *, score_from: int, per_sample: bool = False,
                    scored: np.ndarray | None = None, transitions: IntervalTransitions | None = None) -> dict:
    """PCRLB figures of ``world`` over the scored matching samples (``scored``; default from ``score_from`` on).

    Returns
    -------
    dict
        ``pcrlb_rmse_m`` (full state), ``pcrlb_smooth_rmse_m`` (full state, second-order
        map error), ``pcrlb_gaussian_rmse_m`` (full state, the misfit's Gaussian covariance),
        ``pcrlb_white_rmse_m``, ``pcrlb_rw_rmse_m`` [m],
        ``pcrlb_noise`` ("truth" or "estimated": where the bound's noise model comes
        from), ``gradient_rms_mgal_per_km`` along the true track, ``misfit`` (the
        estimated misfit model as a dict, or None); with ``per_sample`` also
        ``pcrlb_per_sample_m`` (sqrt of the trace at every sample) and, where computed,
        ``pcrlb_gaussian_per_sample_m``.
    """
    traj = world.trajectory
    p_true, grad, trans, dist = bound_inputs(world, samples, transitions)
    misfit = sample_misfit(world, samples, p_true, dist)
    shapes = sample_shapes(world, samples, p_true, dist, misfit)
    measured = world.config.gravimeter.source == "track"
    noise_of = {k: noise_model(world, shapes.fits[k] if shapes and measured else misfit)
                for k in ("gm1", "gm2", "gaussian")}
    noise = noise_of["gm1"]
    sigma_v, sigma_map = noise["sigma_v"], noise["sigma_map"]

    def bound_of(kernel: str, n: dict):
        """The full-state bound with the misfit of shape ``kernel`` and the figures ``n`` (None: the Gaussian
        one beyond MAX_SAMPLES, its memory O(K^2))."""
        if kernel == "gaussian":
            return None if len(samples) > MAX_SAMPLES else pcrlb_correlated_misfit(
                trans, grad, gaussian_misfit_covariance(world, p_true, n, dist), sigma_v_mgal=n["sigma_v"],
                bias_sigma_mgal=n["datum_sigma"], match_start=score_from)
        return pcrlb_full_state(  # the first-order one with the truth's Gaussian length, the others its 1/e point
            trans, grad, dist, sigma_map_mgal=max(n["sigma_map"], 1e-6),
            map_corr_m=n["corr_m" if kernel == "gm1" else "corr_1e_m"], sigma_v_mgal=n["sigma_v"],
            bias_sigma_mgal=n["datum_sigma"], match_start=score_from, map_error_model=kernel)

    full, smooth, gaussian = (bound_of(k, noise_of[k]) for k in ("gm1", "gm2", "gaussian"))
    estimated = None
    if shapes is not None:  # the bound of the shape the data prefers (simulated gravity: beside the world's own)
        preferred = shapes.preferred
        computed = {"gm1": full, "gm2": smooth, "gaussian": gaussian} if measured else {}
        chosen = computed[preferred] if preferred in computed else bound_of(
            preferred, fitted_noise(world, shapes.fits[preferred]))
        estimated = None if chosen is None else _scored_rmse(chosen, scored, score_from)
    white = pcrlb_white(trans, grad, sigma_map_mgal=sigma_map, sigma_v_mgal=sigma_v, bias_sigma_mgal=noise["datum_sigma"],
                        P0=None, match_start=score_from)
    q = np.array([s.Q_step for s in samples])
    rw = pcrlb_random_walk_2d(grad, q, samples[0].P_ins + 1e-6 * np.eye(2), float(np.hypot(sigma_v, sigma_map)),
                              match_start=score_from)
    g_track = world.reference.gradient(traj.p, _truth_reading(world))
    out = {
        "pcrlb_rmse_m": _scored_rmse(full, scored, score_from),
        "pcrlb_smooth_rmse_m": _scored_rmse(smooth, scored, score_from),
        "pcrlb_gaussian_rmse_m": None if gaussian is None else _scored_rmse(gaussian, scored, score_from),
        "pcrlb_white_rmse_m": _scored_rmse(white, scored, score_from),
        "pcrlb_rw_rmse_m": _scored_rmse(rw, scored, score_from),
        "pcrlb_estimated_rmse_m": estimated,
        "pcrlb_estimated_shape": None if shapes is None else shapes.preferred,
        "pcrlb_noise": noise["source"],
        "pcrlb_gaussian_kernel": world_misfit_kernel(world),
        "gradient_rms_mgal_per_km": float(np.sqrt(np.nanmean(np.sum(g_track**2, axis=-1))) * 1000.0),
        "misfit": None if misfit is None else misfit.to_dict(),
        "misfit_shapes": None if shapes is None else shapes.to_dict(),
    }
    if per_sample:
        out["pcrlb_per_sample_m"] = full.rmse_bound_m
        if gaussian is not None:
            out["pcrlb_gaussian_per_sample_m"] = gaussian.rmse_bound_m
    return out
