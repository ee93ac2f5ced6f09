"""Accuracy, consistency, timing and Monte Carlo metrics (ALGORITHM.md §7).

Pure functions over arrays; every summary is a dict of plain Python scalars so
it can go straight into ``results.json``.

Definitions
-----------
* Horizontal error at matching sample ``k``: ``e_k = |p_hat_k - p_true_k|`` [m].
* ``rmse_m = sqrt(mean_k e_k^2)``, ``final_m`` = the last finite ``e_k``,
  ``max_m = max_k e_k``, ``p95_m`` = the 95th percentile of ``e_k`` (linear
  interpolation between order statistics, numpy's default).
* ``success_rate`` = fraction of samples with ``e_k <= success_radius`` (default
  500 m).
* NaN errors (a missing fix) are left out of every statistic above and counted as
  ``n_missing``; ``n`` is the number of finite errors. The success-rate
  denominator is ``n`` too, so read it together with ``n_missing``.
* NEES (normalized estimation error squared) of a fix with covariance ``P``:
  ``eps_k = e_k^T P_k^{-1} e_k`` with the error *vector* ``e_k``; for a consistent
  2-D estimator ``E[eps] = 2``. ``inside_95`` = fraction of samples with
  ``eps_k <= chi2_2(0.95) = -2 ln 0.05 = 5.991``, i.e. errors inside the 95%
  ellipse of the reported covariance (0.95 when consistent). Samples whose
  covariance is missing (None / NaN), not symmetric positive definite or
  numerically singular are skipped.
* Timing: median and 95th percentile of the per-step compute time [ms].
* Monte Carlo over seeds: mean, standard deviation (``ddof = 1``) and the 95%
  Student-t interval for the mean, ``mean +- t_{0.975, n-1} std / sqrt(n)``;
  with a single seed the standard deviation and the interval are NaN.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: chi-square quantile with 2 degrees of freedom at 0.95: -2 ln(0.05) [-].
CHI2_2_95 = -2.0 * math.log(0.05)

#: A 2x2 covariance with det <= this x P_xx P_yy is treated as singular [-].
_SINGULAR_REL = 1e-12

_NAN = float("nan")


def horizontal_errors(p_hat, p_true) -> np.ndarray:
    """Horizontal error magnitudes ``|p_hat_k - p_true_k|``.

    Parameters
    ----------
    p_hat, p_true : array_like, shape (K, 2)
        Estimated and true positions, east/north [m]. NaN in ``p_hat`` (a missing
        fix) gives a NaN error.

    Returns
    -------
    ndarray, shape (K,)
        Errors [m].
    """
    d = _positions(p_hat, "p_hat") - _positions(p_true, "p_true")
    return np.hypot(d[..., 0], d[..., 1])


def summarize_errors(errors, *, success_radius_m: float = 500.0) -> dict:
    """RMSE, final, max and 95th-percentile error and the success rate.

    Parameters
    ----------
    errors : array_like, shape (K,)
        Horizontal errors at the matching samples after matching starts [m];
        NaN marks a missing fix (ignored, counted in ``n_missing``).
    success_radius_m : float
        Radius of a successful match [m] (ALGORITHM.md §7 default 500 m).

    Returns
    -------
    dict
        ``rmse_m, final_m, max_m, p95_m`` [m], ``success_rate`` [-] in [0, 1],
        ``n`` (finite samples), ``n_missing`` (NaN samples). With no finite
        sample every statistic is NaN.
    """
    if not success_radius_m > 0.0:
        raise ValueError(f"success_radius_m must be > 0, got {success_radius_m!r}")
    e = np.asarray(errors, dtype=float).reshape(-1)
    finite = np.isfinite(e)
    ef = e[finite]
    n = int(ef.size)
    out = {"n": n, "n_missing": int(e.size - n)}
    if n == 0:
        out.update(rmse_m=_NAN, final_m=_NAN, max_m=_NAN, p95_m=_NAN, success_rate=_NAN)
        return out
    out.update(
        rmse_m=float(np.sqrt(np.mean(ef * ef))),
        final_m=float(ef[-1]),
        max_m=float(np.max(ef)),
        p95_m=float(np.percentile(ef, 95.0)),
        success_rate=float(np.count_nonzero(ef <= success_radius_m) / n),
    )
    return out


def nees(p_hat, P, p_true) -> np.ndarray:
    """Normalized estimation error squared ``e^T P^{-1} e`` per sample.

    Parameters
    ----------
    p_hat, p_true : array_like, shape (K, 2)
        Estimated and true positions [m].
    P : array_like, shape (K, 2, 2), or sequence of (2, 2) arrays / None
        Reported position error covariances [m^2]. Only the symmetric part is
        used.

    Returns
    -------
    ndarray, shape (K,)
        NEES [-]; NaN where the covariance is missing, NaN, not positive definite
        or singular, or the error is NaN.
    """
    d = _positions(p_hat, "p_hat") - _positions(p_true, "p_true")
    C = _covariances(P, d.shape[0])
    a = C[:, 0, 0]
    dd = C[:, 1, 1]
    b = 0.5 * (C[:, 0, 1] + C[:, 1, 0])
    with np.errstate(invalid="ignore", over="ignore"):
        det = a * dd - b * b
        ok = np.isfinite(det) & (a > 0.0) & (dd > 0.0) & (det > _SINGULAR_REL * a * dd)
        ok &= np.all(np.isfinite(d), axis=-1)
    out = np.full(d.shape[0], np.nan)
    e0, e1 = d[ok, 0], d[ok, 1]
    out[ok] = (dd[ok] * e0 * e0 - 2.0 * b[ok] * e0 * e1 + a[ok] * e1 * e1) / det[ok]
    return out


def consistency(p_hat, P, p_true) -> dict:
    """Mean NEES and the fraction of errors inside the 95% ellipse.

    Parameters
    ----------
    p_hat, p_true : array_like, shape (K, 2)
        Estimated and true positions [m].
    P : array_like, shape (K, 2, 2), or sequence of (2, 2) arrays / None
        Reported position error covariances [m^2].

    Returns
    -------
    dict
        ``nees_mean`` [-] (2 for a consistent estimator), ``inside_95`` [-]
        (0.95 for a consistent Gaussian estimator), ``n`` (samples used). NaN
        statistics when no sample has a usable covariance.
    """
    eps = nees(p_hat, P, p_true)
    eps = eps[np.isfinite(eps)]
    n = int(eps.size)
    if n == 0:
        return {"nees_mean": _NAN, "inside_95": _NAN, "n": 0}
    return {
        "nees_mean": float(np.mean(eps)),
        "inside_95": float(np.count_nonzero(eps <= CHI2_2_95) / n),
        "n": n,
    }


def timing_summary(step_ms) -> dict:
    """Median and 95th percentile of the per-step compute time.

    Parameters
    ----------
    step_ms : array_like, shape (K,)
        Compute time of each matcher step [ms]; NaN entries are ignored.

    Returns
    -------
    dict
        ``step_ms_median``, ``step_ms_p95`` [ms] (NaN when empty).
    """
    t = np.asarray(step_ms, dtype=float).reshape(-1)
    t = t[np.isfinite(t)]
    if t.size == 0:
        return {"step_ms_median": _NAN, "step_ms_p95": _NAN}
    return {"step_ms_median": float(np.median(t)), "step_ms_p95": float(np.percentile(t, 95.0))}


def monte_carlo_summary(values) -> dict:
    """Mean, standard deviation and 95% t-interval for the mean over seeds.

    Parameters
    ----------
    values : array_like, shape (n_seeds,)
        One value per seed (e.g. the RMSE [m]); NaN entries are ignored.

    Returns
    -------
    dict
        ``mean``, ``std`` (``ddof = 1``), ``ci95_low``, ``ci95_high`` (units of
        ``values``) and ``n``. With one value ``std`` and the interval are NaN;
        with none everything is NaN.
    """
    v = np.asarray(values, dtype=float).reshape(-1)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return {"mean": _NAN, "std": _NAN, "ci95_low": _NAN, "ci95_high": _NAN, "n": 0}
    mean = float(np.mean(v))
    if n == 1:
        return {"mean": mean, "std": _NAN, "ci95_low": _NAN, "ci95_high": _NAN, "n": 1}
    std = float(np.std(v, ddof=1))
    from scipy import stats  # on first use: a one-seed run (the bench, its launcher) never pays for scipy.stats

    half = float(stats.t.ppf(0.975, n - 1)) * std / math.sqrt(n)
    return {"mean": mean, "std": std, "ci95_low": mean - half, "ci95_high": mean + half, "n": n}


def _positions(p, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    if a.ndim == 1 and a.shape == (2,):
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape (K, 2), got {a.shape}")
    return a


def _covariances(P, K: int) -> np.ndarray:
    if isinstance(P, np.ndarray) and P.dtype != object:
        C = np.asarray(P, dtype=float)
    elif isinstance(P, Sequence) or isinstance(P, np.ndarray):
        C = np.full((len(P), 2, 2), np.nan)
        for i, c in enumerate(P):
            if c is not None:
                C[i] = np.asarray(c, dtype=float).reshape(2, 2)
    else:
        raise ValueError(f"P must be an array (K, 2, 2) or a sequence of (2, 2) / None, got {type(P)!r}")
    if C.shape != (K, 2, 2):
        raise ValueError(f"P must have shape ({K}, 2, 2), got {C.shape}")
    return C
