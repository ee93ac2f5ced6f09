"""The real-data misfit model: datum, sigma and correlation length of measured minus map (ALGORITHM.md §11).

On a real cruise the truth of the map error is unknown; its model is estimated
from the data: the residuals ``r_i = z_i - m(p_i)`` of the measured gravity
``z_i`` [mGal] against the map ``m`` at the GPS positions ``p_i`` along the track,
at along-track distances ``s_i`` [m] (increasing).

Datum and sigma (robust)
------------------------
Residuals farther than ``k`` robust standard deviations from the median,
``|r_i - med(r)| > k 1.4826 MAD(r)`` (default ``k = 5``), are outliers (a spike,
a turn's Eötvös error) and are dropped and counted. Of the rest:

.. math::

    b = \\bar r, \\qquad \\sigma^2 = \\overline{(r - b)^2},

the datum offset ``b`` and the misfit standard deviation ``sigma`` (datum removed).

Correlation length
------------------
The empirical autocorrelation of ``e_i = r_i - b`` at along-track lag ``d``,
pooled over the pairs whose lag falls in bin ``j`` (width ``w``, centre ``d_j``):

.. math::

    \\hat\\rho_j = \\frac{\\sum_{(i, i') \\in j} e_i e_{i'}}{n_j \\sigma^2}.

The model is the first-order Gauss–Markov process the PCRLB and the marginalized
filter use (ALGORITHM.md §7) plus a white part (gravimeter noise, unresolved
short-wavelength misfit), i.e. ``rho(d) = c exp(-d / ell)`` for ``d > 0`` with
``c`` the correlated share of the variance. ``ln c`` and ``ell`` come from the
count-weighted least-squares line through ``(d_j, ln rho_j)`` over the bins of the
first run with ``rho_j > rho_min`` (default 0.1) and at least ``min_pairs`` pairs;
a first pass over lags up to ``max_lag`` (default 100 km, at most a third of the
span) gives ``ell``, a second pass with the bins over ``5 ell`` refines it.
Then

.. math::

    \\sigma_{corr} = \\sigma \\sqrt{c}, \\qquad \\sigma_{white} = \\sigma \\sqrt{1 - c}.

``ell`` is the e-folding distance of the correlated part. A field with the
Gaussian correlation ``exp(-d^2 / (2 l^2))`` of the simulated map error
(:mod:`gravnav.maps.synthetic`) falls to ``1/e`` at ``d = sqrt(2) l``: the
simulated field that matches an estimated ``ell`` at its ``1/e`` point has
``l = ell / sqrt(2)`` (:func:`gaussian_correlation_for`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MisfitModel", "empirical_autocorrelation", "estimate_misfit", "gaussian_correlation_for", "robust_inlier_mask",
           "robust_inliers"]

#: Robust outlier cut [robust standard deviations].
OUTLIER_K = 5.0
#: MAD -> standard deviation for a Gaussian.
MAD_TO_STD = 1.4826
#: Longest lag examined by default [m].
MAX_LAG_M = 100e3
#: Number of lag bins.
N_BINS = 60
#: The second pass examines lags up to this many first-pass correlation lengths.
REFINE_ELLS = 5.0


@dataclass(frozen=True)
class MisfitModel:
    """An estimated misfit model (see the module docstring).

    Parameters
    ----------
    datum_mgal : float
        Mean residual ``b`` (measured - map) [mGal].
    sigma_mgal : float
        Standard deviation of the residual with the datum removed [mGal].
    correlation_m : float
        E-folding distance ``ell`` of its correlated part along track [m].
    correlated_fraction : float
        ``c`` in [0, 1]: the share of ``sigma^2`` that is correlated.
    n_used, n_outliers : int
        Residuals used, and dropped as outliers.
    spacing_m : float
        Median along-track spacing of the residuals [m].
    length_m : float
        Along-track span of the residuals [m].
    label : str
        Where it comes from: "estimated" (the scored track, for evaluation only) or
        "calibration" (a calibration leg, what a navigator may know).
    """

    datum_mgal: float
    sigma_mgal: float
    correlation_m: float
    correlated_fraction: float
    n_used: int
    n_outliers: int
    spacing_m: float
    length_m: float
    label: str = "estimated"

    @property
    def sigma_correlated_mgal(self) -> float:
        """``sigma sqrt(c)`` [mGal]."""
        return self.sigma_mgal * math.sqrt(self.correlated_fraction)

    @property
    def sigma_white_mgal(self) -> float:
        """``sigma sqrt(1 - c)`` [mGal]."""
        return self.sigma_mgal * math.sqrt(max(0.0, 1.0 - self.correlated_fraction))

    def to_dict(self) -> dict:
        """Plain data, with the derived sigmas."""
        return {**dataclasses.asdict(self), "sigma_correlated_mgal": self.sigma_correlated_mgal,
                "sigma_white_mgal": self.sigma_white_mgal}

    def describe(self) -> str:
        """One line: ``datum -13.2, sigma 3.2 mGal (88% correlated over 12.3 km), 140 residuals``."""
        return (f"datum {self.datum_mgal:+.1f} mGal, sigma {self.sigma_mgal:.1f} mGal "
                f"({self.correlated_fraction * 100:.0f}% correlated over {self.correlation_m / 1e3:.1f} km), "
                f"{self.n_used} residuals over {self.length_m / 1e3:.0f} km"
                + (f", {self.n_outliers} outlier(s) dropped" if self.n_outliers else ""))


def gaussian_correlation_for(correlation_m: float) -> float:
    """The Gaussian-correlation length ``l`` [m] of a simulated field with the same 1/e point as ``ell``."""
    return float(correlation_m) / math.sqrt(2.0)


def _checked(residual, distance) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(residual, dtype=float).ravel()
    s = np.asarray(distance, dtype=float).ravel()
    if r.shape != s.shape:
        raise ValueError(f"residual and distance must have the same length, got {r.size} and {s.size}")
    keep = np.isfinite(r) & np.isfinite(s)
    r, s = r[keep], s[keep]
    if np.any(np.diff(s) < 0):
        raise ValueError("distance must be non-decreasing along the track [m]")
    return r, s


def empirical_autocorrelation(e, s, *, bin_m: float, n_bins: int, variance: float | None = None):
    """Binned autocorrelation of a demeaned series ``e`` at non-decreasing positions ``s`` [m].

    Returns
    -------
    lag_m, rho, pairs : ndarray, shape (n_bins,)
        Bin centres ``(j + 1/2) w`` [m], the autocorrelation (NaN in an empty bin) and
        the number of pairs per bin.
    """
    e, s = np.asarray(e, float), np.asarray(s, float)
    var = float(np.mean(e * e)) if variance is None else float(variance)
    sums = np.zeros(n_bins)
    counts = np.zeros(n_bins, dtype=np.int64)
    max_lag = bin_m * n_bins
    for j in range(1, e.size):  # pair offsets, each vectorized over the series
        d = s[j:] - s[:-j]
        if d.size == 0 or d.min() >= max_lag:
            break
        k = np.floor(d / bin_m).astype(np.int64)
        ok = k < n_bins
        sums += np.bincount(k[ok], weights=e[j:][ok] * e[:-j][ok], minlength=n_bins)
        counts += np.bincount(k[ok], minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.where(counts > 0, sums / np.maximum(counts, 1) / var, np.nan) if var > 0 else np.full(n_bins, np.nan)
    return (np.arange(n_bins) + 0.5) * bin_m, rho, counts


def _fit_exponential(lag, rho, pairs, *, rho_min: float, min_pairs: int, spacing: float) -> tuple[float, float]:
    """``(ell, c)`` of ``rho = c exp(-d / ell)`` over the first run of bins above ``rho_min``."""
    good = (pairs >= min_pairs) & np.isfinite(rho) & (rho > rho_min)
    run = []
    for j in range(lag.size):
        if good[j]:
            run.append(j)
        elif pairs[j] >= min_pairs or run:  # a populated bin below rho_min (or a hole after the run) ends it
            break
    if len(run) < 2:
        first = next((j for j in range(lag.size) if pairs[j] >= min_pairs and np.isfinite(rho[j])), None)
        r1 = float(rho[first]) if first is not None else 0.0
        if r1 <= rho_min:  # no resolvable correlation: white at this spacing
            return float(spacing), 0.0
        return float(-lag[first] / math.log(min(r1, 0.999))), 1.0
    d, y, w = lag[run], np.log(rho[run]), pairs[run].astype(float)
    A = np.column_stack([np.ones_like(d), d]) * np.sqrt(w)[:, None]
    (ln_c, slope), *_ = np.linalg.lstsq(A, y * np.sqrt(w), rcond=None)
    if slope >= 0:  # flat: correlated beyond the lags examined
        return float(lag[run[-1]] * 10.0), float(min(1.0, math.exp(ln_c)))
    return float(-1.0 / slope), float(np.clip(math.exp(ln_c), 0.0, 1.0))


def robust_inliers(residual, distance, *, outlier_k: float = OUTLIER_K) -> tuple[np.ndarray, np.ndarray]:
    """The finite residuals [mGal] and their distances [m] within ``outlier_k`` robust standard deviations of the
    median (module docstring).

    Raises
    ------
    ValueError
        Fewer than 3 finite residuals, or a decreasing distance.
    """
    keep = robust_inlier_mask(residual, distance, outlier_k=outlier_k)
    return np.asarray(residual, dtype=float).ravel()[keep], np.asarray(distance, dtype=float).ravel()[keep]


def robust_inlier_mask(residual, distance, *, outlier_k: float = OUTLIER_K) -> np.ndarray:
    """Which of the residuals :func:`robust_inliers` keeps: a boolean mask over the inputs (non-finite: False).

    Raises
    ------
    ValueError
        Fewer than 3 finite residuals, or a decreasing distance.
    """
    r, s = _checked(residual, distance)
    if r.size < 3:
        raise ValueError(f"the misfit needs at least 3 residuals on the map, got {r.size}")
    med = float(np.median(r))
    mad = MAD_TO_STD * float(np.median(np.abs(r - med)))
    r_all, s_all = np.asarray(residual, dtype=float).ravel(), np.asarray(distance, dtype=float).ravel()
    finite = np.isfinite(r_all) & np.isfinite(s_all)
    with np.errstate(invalid="ignore"):
        return finite & (np.abs(r_all - med) <= outlier_k * mad) if mad > 0 else finite


def estimate_misfit(residual, distance, *, label: str = "estimated", outlier_k: float = OUTLIER_K,
                    max_lag_m: float = MAX_LAG_M, n_bins: int = N_BINS, rho_min: float = 0.1,
                    min_pairs: int = 10) -> MisfitModel:
    """The misfit model of residuals ``r`` [mGal] at along-track distances ``s`` [m] (module docstring).

    Non-finite residuals (no gravity, off the map) are ignored. ``max_lag_m`` is
    capped at a third of the span.

    Raises
    ------
    ValueError
        Fewer than 3 finite residuals, or a decreasing distance.
    """
    r, s = _checked(residual, distance)
    r_in, s_in = robust_inliers(r, s, outlier_k=outlier_k)
    datum = float(np.mean(r_in))
    e = r_in - datum
    sigma = float(np.sqrt(np.mean(e * e)))
    span = float(s_in[-1] - s_in[0])
    spacing = float(np.median(np.diff(s_in))) if s_in.size > 1 else 0.0
    ell, c = float(spacing), 0.0
    max_lag = min(float(max_lag_m), span / 3.0)
    for _ in range(2):  # a first pass over the lags examined, then bins fitted to ~5 ell
        if not (sigma > 0 and max_lag > 0):
            break
        bin_m = max(max_lag / n_bins, spacing)
        nb = max(2, int(max_lag / bin_m))
        lag, rho, pairs = empirical_autocorrelation(e, s_in, bin_m=bin_m, n_bins=nb, variance=sigma**2)
        ell, c = _fit_exponential(lag, rho, pairs, rho_min=rho_min, min_pairs=min_pairs, spacing=max(spacing, bin_m))
        if c == 0.0 or REFINE_ELLS * ell >= max_lag:
            break
        max_lag = REFINE_ELLS * ell
    return MisfitModel(datum_mgal=datum, sigma_mgal=sigma, correlation_m=max(ell, 1.0), correlated_fraction=c,
                       n_used=int(r_in.size), n_outliers=int(r.size - r_in.size), spacing_m=spacing, length_m=span,
                       label=label)
