r"""The map error along track as a Markov process of order 1 to 6 (ALGORITHM.md §7, §11).

The map error ``e(s)`` [mGal] met at along-track distance ``s`` [m] enters the
marginalized filter (:mod:`gravnav.matchers.mpf`) and the full-state PCRLB
(:mod:`gravnav.pcrlb`) as a linear-Gaussian state. Over a step of ``d`` [m]:

``"gm1"`` — first-order Gauss–Markov, correlation ``rho(d) = exp(-d / L)``:

.. math::

    e_{k+1} = a e_k + u_k, \quad a = e^{-d/L}, \quad u_k \sim N(0, \sigma^2 (1 - a^2)).

``"gm2"`` — second-order (critically damped) Gauss–Markov, state ``[e, de/ds]``,
correlation ``rho(d) = (1 + \beta d) e^{-\beta d}``, ``\beta = x_1 / L`` with
``(1 + x_1) e^{-x_1} = e^{-1}`` (:data:`GM2_BETA_L`: both models fall to 1/e at the
same ``L``); ``F = [[0, 1], [-\beta^2, -2\beta]]``,

.. math::

    \Phi(d) = e^{F d} = e^{-\beta d} \begin{bmatrix} 1 + \beta d & d \\ -\beta^2 d & 1 - \beta d \end{bmatrix},
    \quad P_\infty = \mathrm{diag}(\sigma^2, \beta^2 \sigma^2), \quad Q = P_\infty - \Phi P_\infty \Phi^T.

``"gm3"`` ... ``"gm6"`` — order-``N`` (critically damped) Gauss–Markov, the Matérn process
of smoothness ``N - 1/2`` (Hartikainen & Särkkä 2010, *Kalman filtering and smoothing
solutions to temporal Gaussian process regression models*): ``(D + \lambda)^N e`` = white
noise, in the distance unit ``L`` (``u = s / L``, state ``[e, de/du, ..., d^{N-1}e/du^{N-1}]``,
so every state is of the order of ``sigma`` whatever ``L``), ``\lambda`` = :data:`LAMBDA_L`
``[N]`` (1/e at ``u = 1``). ``F`` is the companion matrix of ``(s + \lambda)^N``,
``P_\infty`` solves ``F P + P F^T + q e_N e_N^T = 0`` with ``q`` such that ``P_{00} = \sigma^2``,
and ``\Phi(u) = e^{F u}`` and ``Q = \int_0^u \Phi q e_N e_N^T \Phi^T`` come from one matrix
exponential (Van Loan 1978; ``P_\infty - \Phi P_\infty \Phi^T`` is the same matrix but loses
every digit to cancellation at short steps for ``N >= 4``). For ``N = 3``:
``rho = (1 + \lambda u + (\lambda u)^2 / 3) e^{-\lambda u}`` (Matérn 5/2). The Gaussian
correlation of the simulated worlds is the limit ``N -> infinity``.

Why several: the first-order process is rough at zero lag (it changes by about
``sigma sqrt(2 d / L)`` per step, a random walk's roughness), while a band-limited
misfit — a satellite model's omitted short wavelengths, the Gaussian-correlated
error of the simulated worlds (:mod:`gravnav.maps.synthetic`) — is smooth: its
correlation is flat at the origin. Measured on shared/data (ship_03 minus sat_03,
robust, pooled in 3.3-km lag bins): 0.91 at 1.6 km, 0.88 at 5 km, 0.75 at 8 km, 0.60
at 12 km: the flat start the second-order model has and the first-order one lacks.
"""

from __future__ import annotations

import functools
import math

import numpy as np

#: ``x`` solving ``(1 + x) exp(-x) = exp(-1)``: the second-order model's ``beta L`` at its 1/e point ``L``.
GM2_BETA_L = 2.146193220620583
#: ``x`` solving ``(1 + x + x^2 / 3) exp(-x) = exp(-1)``: the third-order model's ``lambda L``.
GM3_LAMBDA_L = 2.904629975029918
#: ``lambda L`` of the order-N models at their 1/e point ``L`` (N = 1 ... 6; the 1/e root of ``rho_N``).
LAMBDA_L = {1: 1.0, 2: GM2_BETA_L, 3: GM3_LAMBDA_L, 4: 3.512648452729803, 5: 4.034225348329063,
            6: 4.497844966888658}
#: The process models, by name.
MAP_ERROR_MODELS = tuple(f"gm{n}" for n in LAMBDA_L)


def n_states(model: str) -> int:
    """Number of map-error states of ``model`` (1, 2 or 3)."""
    check_model(model)
    return int(model[2:])


def check_model(model: str) -> None:
    """Raise ValueError naming ``map_error_model`` unless ``model`` is one of :data:`MAP_ERROR_MODELS`."""
    if model not in MAP_ERROR_MODELS:
        raise ValueError(f"map_error_model must be one of {MAP_ERROR_MODELS}, got {model!r}")


def map_error_blocks(model: str, sigma2: float, correlation_m: float, d: float):
    """Transition, process noise and stationary covariance of the map-error states over ``d`` [m].

    Parameters
    ----------
    model : {"gm1", "gm2", "gm3"}
        The process (module docstring).
    sigma2 : float
        Variance of the map error sigma^2 [mGal^2].
    correlation_m : float
        Its 1/e distance along track L [m], > 0.
    d : float
        Distance travelled over the step [m], >= 0.

    Returns
    -------
    Phi, Q, P_inf : ndarray, shape (n, n)
        ``n = n_states(model)``; the second state is ``de/ds`` [mGal/m], gm3's third
        ``d^2e/ds^2`` [mGal/m^2].
    """
    check_model(model)
    if model == "gm1":
        a = math.exp(-d / correlation_m)
        return np.array([[a]]), np.array([[sigma2 * (1.0 - a * a)]]), np.array([[sigma2]])
    if model != "gm2":
        return _order_n_blocks(int(model[2:]), sigma2, d / correlation_m)
    beta = GM2_BETA_L / correlation_m
    bd = beta * d
    Phi = math.exp(-bd) * np.array([[1.0 + bd, d], [-beta * beta * d, 1.0 - bd]])
    P_inf = np.diag([sigma2, beta * beta * sigma2])
    Q = P_inf - Phi @ P_inf @ Phi.T
    return Phi, 0.5 * (Q + Q.T), P_inf


@functools.lru_cache(maxsize=None)
def _order_n_model(n: int):
    """``(F, P_inf / sigma^2, q / sigma^2)`` of the order-``n`` model in the distance unit ``L`` (module docstring)."""
    from scipy.linalg import solve_continuous_lyapunov

    lam = LAMBDA_L[n]
    F = np.diag(np.ones(n - 1), 1)
    F[-1, :] = [-math.comb(n, k) * lam ** (n - k) for k in range(n)]  # (s + lambda)^n
    G = np.zeros((n, n))
    G[-1, -1] = 1.0
    P = solve_continuous_lyapunov(F, -G)  # the stationary covariance for a unit white-noise density
    q = 1.0 / P[0, 0]
    P = 0.5 * (P + P.T) * q
    F.setflags(write=False)
    P.setflags(write=False)
    return F, P, q


def _order_n_blocks(n: int, sigma2: float, u: float):
    """The order-``n`` blocks over ``u = d / L`` (Van Loan: ``Q`` without the cancellation of ``P - Phi P Phi^T``)."""
    from scipy.linalg import expm

    F, P1, q = _order_n_model(n)
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -F
    M[n - 1, 2 * n - 1] = q * sigma2
    M[n:, n:] = F.T
    E = expm(M * u)
    Phi = np.ascontiguousarray(E[n:, n:].T)
    Q = Phi @ E[:n, n:]
    return Phi, 0.5 * (Q + Q.T), sigma2 * P1


def sample_along_track(model: str, sigma_mgal: float, correlation_m: float, distance, rng: np.random.Generator,
                       *, nodes_per_length: int = 200) -> np.ndarray:
    r"""One draw of the map-error process ``model`` at the distances along track ``distance`` [mGal].

    The process is simulated exactly (``x_{j+1} = \Phi x_j + w_j``, ``w_j ~ N(0, Q)``, from
    ``x_0 ~ N(0, P_\infty)``: stationary) at nodes every ``h = L / nodes_per_length`` along
    the track and read linearly between them (the nodes are 200 to the 1/e length by
    default: the interpolation's loss of variance between nodes is below 0.5% for gm1 and
    far less for the smooth orders). A world whose misfit is this process (``world.
    map_error_process``) is one whose misfit *is* the marginalized filter's model, so its
    bound is the filter's exact one.

    Parameters
    ----------
    model : {"gm1", ..., "gm6"}
    sigma_mgal : float
        Standard deviation [mGal], >= 0.
    correlation_m : float
        1/e distance ``L`` [m], > 0.
    distance : array_like, shape (T,)
        Non-decreasing distance along the track [m] (:func:`gravnav.pcrlb.along_track_distance`).
    rng : numpy.random.Generator
    nodes_per_length : int
        Nodes per 1/e length.

    Returns
    -------
    ndarray, shape (T,)
    """
    check_model(model)
    if not (sigma_mgal >= 0 and correlation_m > 0 and nodes_per_length >= 1):
        raise ValueError("sample_along_track: sigma_mgal >= 0, correlation_m > 0 and nodes_per_length >= 1")
    s = np.asarray(distance, dtype=float)
    if s.size == 0 or sigma_mgal == 0:
        return np.zeros(s.shape)
    h = correlation_m / nodes_per_length
    nodes = s[0] + h * np.arange(int(math.ceil((s[-1] - s[0]) / h)) + 2)
    Phi, Q, P_inf = map_error_blocks(model, sigma_mgal**2, correlation_m, h)
    n = Phi.shape[0]
    jitter = 1e-12 * sigma_mgal**2 * np.eye(n)
    lq, lp = np.linalg.cholesky(Q + jitter), np.linalg.cholesky(P_inf + jitter)
    w = rng.standard_normal((len(nodes) + 1, n))
    x = lp @ w[0]
    e = np.empty(len(nodes))
    for j in range(len(nodes)):  # a recursion over the nodes (a few thousand), not over particles
        e[j] = x[0]
        x = Phi @ x + lq @ w[j + 1]
    return np.interp(s, nodes, e)
