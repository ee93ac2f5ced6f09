r"""The full-state PCRLB with a misfit of any covariance: Gaussian conditioning (ALGORITHM.md §7, §11).

:func:`gravnav.pcrlb.pcrlb_full_state` needs the misfit (map error) as a Markov
state, so it can only take a Gauss–Markov stand-in for it (order 1 to 6,
:mod:`gravnav.map_error_process`).
A simulated world's map error is Gaussian-correlated (:mod:`gravnav.maps.synthetic`,
``C(r) = sigma^2 exp(-r^2 / (2 l^2))``), which no finite Markov state represents.
This module computes the same bound without that restriction.

Model (linearized along the true track, as the recursion of :mod:`gravnav.pcrlb`)::

    x_{k+1} = Phi_k x_k + w_k,  x_0 ~ N(0, P_0)      the INS error state (n states)
    z_k = H_k x_k + e_k + b + v_k,  H_k = [-grad m(p_true,k)^T, 0 ... 0]
    e ~ N(0, C_e)  (any K x K covariance),  b ~ N(0, sigma_b^2),  v_k ~ N(0, sigma_v^2)

Everything is jointly Gaussian, so the covariance of ``x_k`` given ``z_0..z_k`` is
that of the conditional Gaussian (and the Tichavsky bound of this linear model):

.. math::

    P_{k|k} = \Sigma_{kk} - B_k S_k^{-1} B_k^T, \qquad
    B_k = \mathrm{Cov}(x_k, z_{0:k}), \quad S_k = \mathrm{Cov}(z_{0:k}),

with ``Cov(x_k, z_j) = Phi(k, j) Sigma_jj H_j^T`` (``j <= k``; ``Sigma`` the prior,
no-measurement INS covariance) and
``Cov(z_i, z_j) = H_i Cov(x_i, z_j) + C_e[i, j] + sigma_b^2 + sigma_v^2 delta_ij``.
``S_k`` is the leading block of ``S_{K-1}``, so one Cholesky factor ``L`` serves
every k: ``B_k S_k^{-1} B_k^T = X^T X`` with ``X = L_k^{-1} B_k^T`` (a triangular
solve per sample, position rows only: ``O(K^3)`` in all; measured with the covariance's
construction, 0.21 s for 481 samples and 0.49 s for 715 (``benchmarks/bench_maps.py``);
memory three ``K x K`` matrices, so :func:`gravnav.experiment.bound.accuracy_bounds`
skips it beyond :data:`MAX_SAMPLES`).

When ``C_e`` is the covariance of a Gauss–Markov process (``exp(-d / L)``, the
second-order ``(1 + beta d) exp(-beta d)``, or a higher order) this is exactly
:func:`gravnav.pcrlb.pcrlb_full_state` (a test holds them together); with the
Gaussian ``C_e`` of the simulated worlds it is that world's exact bound (along the
true track, conditional on it), which the Markov stand-ins only approximate.

:func:`along_track_covariance` builds ``C_e`` from the distance along track, as the
Markov models do; :func:`field_covariance_at` builds it from the 2-D positions
(a track that comes back near an earlier point meets the same error there), and
:func:`grid_field_covariance_at` is the simulated error exactly: drawn at the grid's
nodes and read between them as the truth field is (bilinearly, or bicubically with
``world.truth_method = "bicubic"``).
"""

from __future__ import annotations

import math

import numpy as np

from gravnav.map_error_process import LAMBDA_L, MAP_ERROR_MODELS
from gravnav.pcrlb import IntervalTransitions, PcrlbResult, _check_grad, _check_sigma, _ins_prior, _start

#: The largest number of samples the bound is computed for (three K x K float64 matrices: 216 MB at 3000).
MAX_SAMPLES = 3000

#: Correlation shapes ``rho(d)`` by name; each falls to 1/e at its length ``L``.
KERNELS = ("gaussian", *MAP_ERROR_MODELS)


def correlation(kernel: str, lag_m, length_m: float) -> np.ndarray:
    r"""Correlation ``rho`` at ``lag_m`` [m] of a shape whose 1/e point is ``length_m`` [m].

    ``"gaussian"``: ``exp(-d^2 / L^2)`` (a simulated field of Gaussian length ``l = L / sqrt(2)``);
    ``"gmN"``: the order-N Gauss-Markov (Matérn ``p + 1/2``, ``p = N - 1``) correlation of
    :mod:`gravnav.map_error_process`, ``r = lambda_N d / L``:

    .. math::

        \rho(r) = e^{-r} \frac{p!}{(2p)!} \sum_{k=0}^{p} \frac{(p+k)!}{k! (p-k)!} (2r)^{p-k}

    (``N = 1``: ``e^{-r}``; 2: ``(1 + r) e^{-r}``; 3: ``(1 + r + r^2/3) e^{-r}``).
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    if not (math.isfinite(length_m) and length_m > 0):
        raise ValueError(f"length_m must be a finite number > 0 [m], got {length_m!r}")
    d = np.abs(np.asarray(lag_m, dtype=float))
    if kernel == "gaussian":
        return np.exp(-((d / length_m) ** 2))
    n = int(kernel[2:])
    p = n - 1
    r = LAMBDA_L[n] * d / length_m
    poly = sum(math.factorial(p + k) / (math.factorial(k) * math.factorial(p - k)) * (2.0 * r) ** (p - k)
               for k in range(p + 1))
    return np.exp(-r) * poly * (math.factorial(p) / math.factorial(2 * p))


def along_track_covariance(distance, sigma_mgal: float, length_m: float, kernel: str = "gaussian") -> np.ndarray:
    """``C_e[i, j] = sigma^2 rho(|s_i - s_j|)`` [mGal^2] from the distance along track ``s`` [m], shape (K, K)."""
    s = np.asarray(distance, dtype=float)
    return float(sigma_mgal) ** 2 * correlation(kernel, s[:, None] - s[None, :], length_m)


def field_covariance_at(positions, sigma_mgal: float, length_m: float, kernel: str = "gaussian") -> np.ndarray:
    """``C_e[i, j] = sigma^2 rho(|p_i - p_j|)`` [mGal^2] of an isotropic field at positions ``p`` [m], shape (K, K)."""
    p = np.asarray(positions, dtype=float)
    d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
    return float(sigma_mgal) ** 2 * correlation(kernel, d, length_m)


def pcrlb_correlated_misfit(
    ins: IntervalTransitions,
    grad,
    misfit_covariance,
    *,
    sigma_v_mgal: float,
    bias_sigma_mgal: float | None = None,
    P0=None,
    match_start: int = 0,
) -> PcrlbResult:
    """Position PCRLB of the INS error state with a misfit of covariance ``misfit_covariance`` (module docstring).

    Parameters
    ----------
    ins : IntervalTransitions
        INS error transitions between the K matching samples.
    grad : array_like, shape (K, 2)
        Reference-map gradient at the true positions [mGal/m]; NaN rows carry no measurement.
    misfit_covariance : array_like, shape (K, K)
        Covariance of the misfit at the K samples [mGal^2] (:func:`along_track_covariance`,
        :func:`field_covariance_at`).
    sigma_v_mgal : float
        White noise of one matching sample [mGal], > 0.
    bias_sigma_mgal : float or None
        Prior standard deviation of a constant datum [mGal]; None: no datum.
    P0 : array_like, shape (n, n), optional
        INS error covariance at sample 0; default ``ins.p0``.
    match_start : int
        First sample counted in ``pcrlb_rmse_m``.

    Returns
    -------
    PcrlbResult
        ``covariance`` of shape (K, 2, 2): the bound on the horizontal position error [m^2].
    """
    K = ins.n_samples
    g = _check_grad(grad, K)
    C_e = np.asarray(misfit_covariance, dtype=float)
    if C_e.shape != (K, K) or not np.all(np.isfinite(C_e)):
        raise ValueError(f"misfit_covariance must be finite with shape ({K}, {K}), got {C_e.shape}")
    sig_v = _check_sigma("sigma_v_mgal", sigma_v_mgal)
    if sig_v == 0.0:
        raise ValueError("sigma_v_mgal must be > 0")
    sig_b = _check_sigma("bias_sigma_mgal", bias_sigma_mgal, allow_none=True)
    from scipy.linalg import cholesky, solve_triangular

    P0 = _ins_prior(ins, P0).astype(float)
    valid = np.all(np.isfinite(g), axis=1)
    m = int(valid.sum())
    S = np.zeros((m, m))  # Cov(z_i, z_j); the INS part row by row (lower triangle) in the first pass
    for k, P, G, col in _prior_pass(ins, P0, g, valid):
        if valid[k]:
            S[col - 1, :col] = -g[k] @ G[:2, :col]
    S = np.tril(S) + np.tril(S, -1).T
    S += C_e[np.ix_(valid, valid)] + np.eye(m) * sig_v**2
    if sig_b is not None:
        S += sig_b**2
    L = cholesky(S, lower=True) if m else S
    cov = np.empty((K, 2, 2))
    for k, P, G, col in _prior_pass(ins, P0, g, valid):  # again, now with the factor: nothing K x K x n is kept
        cov[k] = P[:2, :2]
        if col:
            X = solve_triangular(L[:col, :col], G[:2, :col].T, lower=True, check_finite=False)
            cov[k] -= X.T @ X
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return PcrlbResult(label="full-state, misfit of given covariance", covariance=cov,
                       match_start=_start(match_start, K))


def grid_field_covariance_at(grid, positions, sigma_mgal: float, length_m: float, kernel: str = "gaussian",
                             method: str = "bilinear") -> np.ndarray:
    """``C_e`` [mGal^2] of a field drawn at the nodes of ``grid`` and read with ``method`` at ``positions`` [m].

    The simulated map error lives on the reference grid's nodes (``Cov = sigma^2 rho(|c_a - c_b|)``
    between nodes ``c``) and is read as the truth is, ``e(p) = sum_a w_a(p) e(c_a)`` over the
    read's stencil (:meth:`gravnav.maps.grid.GravityMap.stencil`: four corners bilinear, the
    4 x 4 Catmull-Rom stencil bicubic), so ``C_e = W C_nodes W^T`` with ``W`` the (K x nodes)
    weights. Between nodes a bilinear read is piecewise bilinear, rougher than the nodes'
    smooth correlation at lags below a cell; this is its covariance exactly. Shape (K, K).
    """
    k, w, inside = grid.stencil(np.asarray(positions, dtype=float), method)
    if not np.all(inside):
        raise ValueError("every position must lie on the grid")
    nodes, col = np.unique(k, return_inverse=True)
    W = np.zeros((k.shape[0], nodes.size))
    np.add.at(W, (np.repeat(np.arange(k.shape[0]), k.shape[1]), col.reshape(-1)), w.reshape(-1))
    iy, ix = np.divmod(nodes, grid.shape[1])
    x, y = grid.x0 + ix * grid.dx, grid.y0 + iy * grid.dy
    C_nodes = correlation(kernel, np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :]), length_m)
    return float(sigma_mgal) ** 2 * (W @ C_nodes @ W.T)


def _prior_pass(ins: IntervalTransitions, P0: np.ndarray, g: np.ndarray, valid: np.ndarray):
    """Yield ``(k, P_k, G_k, m_k)``: the prior INS covariance, ``Cov(x_k, z_j)`` of the INS part for the
    ``m_k`` measured samples ``j <= k`` (columns ``:m_k``; the array is reused), and ``m_k``."""
    n = ins.n_states
    G = np.zeros((n, int(valid.sum())))
    P = P0
    col = 0
    for k in range(ins.n_samples):
        if k:
            P = ins.phi[k - 1] @ P @ ins.phi[k - 1].T + ins.qd[k - 1]
            P = 0.5 * (P + P.T)
            G[:, :col] = ins.phi[k - 1] @ G[:, :col]
        if valid[k]:
            G[:, col] = P[:, :2] @ -g[k]
            col += 1
        yield k, P, G, col
