"""The shape of a real misfit's covariance, fitted by maximum likelihood (ALGORITHM.md §7, §11).

:func:`gravnav.misfit.estimate_misfit` finds sigma, the correlated share and the
e-folding length of measured minus map with a straight line through the log of the
binned autocorrelation: the first-order (exponential) shape. That shape is rough at
zero lag, so it explains the fall of the correlation over the first lag by the
process itself and finds almost no white part; put into a shape that is smooth at
zero lag (a Gaussian correlation) the same numbers describe a misfit known to
0.1-0.2 mGal from one record to the next, which the data never said. Here each
candidate shape gets its own parameters, fitted to the same residuals.

The model
---------
The residuals ``r`` [mGal] at along-track distances ``s`` [m] (the estimator's
robust inliers) are a Gaussian process

.. math::

    r = b \\mathbf{1} + e, \\qquad
    \\operatorname{cov}(e)_{ij} = \\sigma_c^2 \\rho_K(|s_i - s_j|; L) + \\sigma_w^2 \\delta_{ij},

with a datum ``b``, a correlated part of standard deviation ``sigma_c`` whose
correlation ``rho_K`` (of the along-track lag for the Markov shapes, of the distance
between the 2-D positions for the Gaussian one: each as its bound takes it) has the shape ``K`` (``"gm1"``, ``"gm2"``, ``"gm3"``,
``"gaussian"``: :func:`gravnav.pcrlb_correlated.correlation`, each falling to 1/e at
``L``) and a white part ``sigma_w`` (gravimeter noise, misfit shorter than the
record spacing). For ``C = cov(e)`` and the generalized-least-squares datum
``b = 1' C^-1 r / 1' C^-1 1`` (profiled out), the log-likelihood is

.. math::

    \\ell_K(\\sigma_c, L, \\sigma_w) = -\\tfrac12 (r - b \\mathbf{1})' C^{-1} (r - b \\mathbf{1})
        - \\tfrac12 \\log \\det C - \\tfrac{n}{2} \\log 2\\pi,

maximized over ``log sigma_c``, ``log L`` and ``log sigma_w`` (L-BFGS-B, from
the moment estimate's length with 90% of the variance correlated; ``sigma_w >= MIN_SIGMA_WHITE_MGAL``, ``L`` between a
quarter of the spacing and three spans). Every shape has the same three
parameters, so the one with the highest likelihood is the one the data prefers;
with a few dozen residuals the difference between shapes is a fraction of a unit
of log-likelihood and the data cannot tell them apart (:attr:`ShapeFits.decisive`:
a lead of at least :data:`DECISIVE_LOG_LIKELIHOOD`, a likelihood ratio of 20).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.spatial.distance

from gravnav.misfit import MisfitModel, estimate_misfit, robust_inlier_mask
from gravnav.pcrlb_correlated import KERNELS, correlation

__all__ = ["DECISIVE_LOG_LIKELIHOOD", "SHAPES", "ShapeFit", "ShapeFits", "fit_misfit_shape", "fit_misfit_shapes"]

#: The shapes fitted for a cruise's bound: first-, second- and third-order Gauss-Markov, Gaussian.
SHAPES = ("gm1", "gm2", "gm3", "gaussian")
#: Smallest white part fitted [mGal] (keeps the covariance positive definite).
MIN_SIGMA_WHITE_MGAL = 0.01
#: A lead in log-likelihood that counts as the data deciding (a likelihood ratio of e^3 = 20).
DECISIVE_LOG_LIKELIHOOD = 3.0


@dataclass(frozen=True)
class ShapeFit:
    """The maximum-likelihood misfit model of one shape (module docstring).

    Parameters
    ----------
    kernel : str
        Shape of the correlated part (:func:`gravnav.pcrlb_correlated.correlation`).
    datum_mgal : float
        GLS datum ``b`` [mGal].
    sigma_correlated_mgal : float
        ``sigma_c`` [mGal].
    correlation_m : float
        ``L``, the correlated part's 1/e distance along track [m].
    sigma_white_mgal : float
        ``sigma_w`` [mGal].
    log_likelihood : float
        ``ell_K`` at the maximum.
    n_used : int
        Residuals fitted.
    """

    kernel: str
    datum_mgal: float
    sigma_correlated_mgal: float
    correlation_m: float
    sigma_white_mgal: float
    log_likelihood: float
    n_used: int

    def to_dict(self) -> dict:
        """Plain data."""
        return asdict(self)


@dataclass(frozen=True)
class ShapeFits:
    """Every shape fitted to one series, and which the data prefers."""

    fits: dict[str, ShapeFit]

    @property
    def preferred(self) -> str:
        """The shape of the highest log-likelihood."""
        return max(self.fits, key=lambda k: self.fits[k].log_likelihood)

    @property
    def lead(self) -> float:
        """Log-likelihood of the preferred shape over the next best (inf with one shape)."""
        ll = sorted((f.log_likelihood for f in self.fits.values()), reverse=True)
        return ll[0] - ll[1] if len(ll) > 1 else math.inf

    @property
    def decisive(self) -> bool:
        """Whether the preferred shape leads by at least :data:`DECISIVE_LOG_LIKELIHOOD`."""
        return self.lead >= DECISIVE_LOG_LIKELIHOOD

    def to_dict(self) -> dict:
        """``{preferred, lead, decisive, fits: {kernel: ShapeFit dict}}``."""
        return {"preferred": self.preferred, "lead": float(self.lead), "decisive": bool(self.decisive),
                "fits": {k: f.to_dict() for k, f in self.fits.items()}}


class _Lags:
    """The pairwise lags of a series, kept as its upper triangle (the correlation is evaluated once per pair).

    ``x``: distances along track [m], shape (n,), or positions [m], shape (n, 2)."""

    def __init__(self, x: np.ndarray):
        x = np.asarray(x, dtype=float)
        self.n = x.shape[0]
        self.lag = scipy.spatial.distance.pdist(x.reshape(self.n, -1))  # condensed: pairs (i < j) in row order

    def covariance(self, kernel: str, sigma_c: float, length: float, sigma_w: float) -> np.ndarray:
        """``sigma_c^2 rho_K(lag; L) + sigma_w^2 I`` [mGal^2], shape (n, n)."""
        C = scipy.spatial.distance.squareform(sigma_c**2 * correlation(kernel, self.lag, length), checks=False)
        C[np.diag_indices(self.n)] = sigma_c**2 + sigma_w**2
        return C


def _negative_log_likelihood(theta, r: np.ndarray, lags: _Lags, kernel: str) -> tuple[float, float]:
    """``(-ell_K, b)`` at ``theta = log([sigma_c, L, sigma_w])``."""
    sigma_c, length, sigma_w = np.exp(theta)
    C = lags.covariance(kernel, sigma_c, length, sigma_w)
    try:
        factor = scipy.linalg.cho_factor(C, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        return 1e30, float("nan")
    one = np.ones_like(r)
    ci_r, ci_1 = scipy.linalg.cho_solve(factor, r, check_finite=False), scipy.linalg.cho_solve(factor, one,
                                                                                                check_finite=False)
    b = float(one @ ci_r / (one @ ci_1))
    quad = float(r @ ci_r - b * (one @ ci_r))  # (r - b1)' C^-1 (r - b1) with the GLS b
    logdet = 2.0 * float(np.sum(np.log(np.diag(factor[0]))))
    return 0.5 * (quad + logdet + r.size * math.log(2.0 * math.pi)), b


def fit_misfit_shape(residual, distance, kernel: str, *, start: MisfitModel | None = None,
                     positions=None) -> ShapeFit:
    """The maximum-likelihood model of shape ``kernel`` for residuals [mGal] at along-track distances [m].

    Fits the robust inliers of :func:`gravnav.misfit.estimate_misfit` (``start``, its result, is computed when
    not given and seeds the search). ``positions`` [m], shape (n, 2): the lags of the Gaussian shape are the
    distances between them, as its bound takes them (a track that comes back beside itself meets the same
    misfit there); the Markov shapes, whose bounds run along the track, keep the along-track lags.

    Raises
    ------
    ValueError
        An unknown kernel, fewer than 3 finite residuals, or a decreasing distance.
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    r_all, s_all = np.asarray(residual, dtype=float).ravel(), np.asarray(distance, dtype=float).ravel()
    keep = robust_inlier_mask(r_all, s_all)
    r, s = r_all[keep], s_all[keep]
    start = start if start is not None else estimate_misfit(r_all, s_all)
    sd = max(float(np.std(r)), 1e-3)
    spacing = max(float(np.median(np.diff(s))) if s.size > 1 else 1.0, 1.0)
    span = max(float(s[-1] - s[0]), spacing)
    if positions is not None and kernel == "gaussian":
        xy = np.asarray(positions, dtype=float).reshape(-1, 2)
        if xy.shape[0] != r_all.size:
            raise ValueError(f"positions must be one per residual, got {xy.shape[0]} for {r_all.size}")
        lags = _Lags(xy[keep])
    else:
        lags = _Lags(s)
    bounds = [(math.log(1e-3), math.log(10.0 * sd)), (math.log(spacing / 4.0), math.log(3.0 * span)),
              (math.log(MIN_SIGMA_WHITE_MGAL), math.log(10.0 * sd))]
    ell0 = float(np.clip(start.correlation_m, spacing, span))
    # one start: starts at (ell, 90%), (ell, 50%) and (3 ell, 90%) of the variance correlated end at the same
    # maximum (to 0.01 in log-likelihood) for every shape on the three cruises, and with (ell / 3, 50%) too for
    # the Gaussian over the 2-D positions on the cruises and seed 0 of both realistic presets
    x0 = np.clip(np.log([sd * math.sqrt(0.9), ell0, sd * math.sqrt(0.1)]),
                 [lo for lo, _ in bounds], [hi for _, hi in bounds])
    best = scipy.optimize.minimize(lambda th: _negative_log_likelihood(th, r, lags, kernel)[0], x0,
                                   method="L-BFGS-B", bounds=bounds, options={"ftol": 1e-9})
    nll, b = _negative_log_likelihood(best.x, r, lags, kernel)
    sigma_c, length, sigma_w = (float(v) for v in np.exp(best.x))
    return ShapeFit(kernel=kernel, datum_mgal=b, sigma_correlated_mgal=sigma_c, correlation_m=length,
                    sigma_white_mgal=sigma_w, log_likelihood=-float(nll), n_used=int(r.size))


def fit_misfit_shapes(residual, distance, kernels: tuple[str, ...] = SHAPES,
                      start: MisfitModel | None = None, positions=None) -> ShapeFits:
    """:func:`fit_misfit_shape` for every shape in ``kernels`` (``positions``: as there).

    The same series fitted again in this process (a cruise's residuals are the same in every seed) is answered
    from a small cache.
    """
    r, s = np.asarray(residual, dtype=float), np.asarray(distance, dtype=float)
    xy = None if positions is None else np.asarray(positions, dtype=float)
    key = (r.tobytes(), s.tobytes(), None if xy is None else xy.tobytes(), tuple(kernels))
    if key not in _FITTED:
        start = start if start is not None else estimate_misfit(r, s)
        if len(_FITTED) >= _CACHE_SIZE:
            _FITTED.pop(next(iter(_FITTED)))
        _FITTED[key] = ShapeFits({k: fit_misfit_shape(r, s, k, start=start, positions=xy) for k in kernels})
    return _FITTED[key]


_CACHE_SIZE = 8
_FITTED: dict[tuple, ShapeFits] = {}
