r"""The map error along track as a Markov process: first or second order (ALGORITHM.md §7, §11).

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

``"gm3"`` — third-order (critically damped) Gauss–Markov, state ``[e, de/ds, d^2e/ds^2]``,
the Matérn-5/2 correlation ``rho(d) = (1 + \lambda d + (\lambda d)^2 / 3) e^{-\lambda d}``,
``\lambda = x_3 / L`` (:data:`GM3_LAMBDA_L`, 1/e at ``L`` again; Hartikainen & Särkkä 2010,
*Kalman filtering and smoothing solutions to temporal Gaussian process regression models*):
``F = [[0, 1, 0], [0, 0, 1], [-\lambda^3, -3 \lambda^2, -3 \lambda]]``, ``\Phi(d) = e^{F d}``,

.. math::

    P_\infty = \sigma^2 \begin{bmatrix} 1 & 0 & -\lambda^2/3 \\ 0 & \lambda^2/3 & 0 \\
    -\lambda^2/3 & 0 & \lambda^4 \end{bmatrix}, \quad Q = P_\infty - \Phi P_\infty \Phi^T

(``rho = 1 - (\lambda d)^2/6 + (\lambda d)^4/24 + ...``): twice differentiable, closer again
to a Gaussian correlation, which is the limit of the series.

Why several: the first-order process is rough at zero lag (it changes by about
``sigma sqrt(2 d / L)`` per step, a random walk's roughness), while a band-limited
misfit — a satellite model's omitted short wavelengths, the Gaussian-correlated
error of the simulated worlds (:mod:`gravnav.maps.synthetic`) — is smooth: its
correlation is flat at the origin. Measured on shared/data (ship_03 minus sat_03,
robust, pooled in 3.3-km lag bins): 0.91 at 1.6 km, 0.88 at 5 km, 0.75 at 8 km, 0.60
at 12 km: the flat start the second-order model has and the first-order one lacks.
"""

from __future__ import annotations

import math

import numpy as np

#: ``x`` solving ``(1 + x) exp(-x) = exp(-1)``: the second-order model's ``beta L`` at its 1/e point ``L``.
GM2_BETA_L = 2.146193220620583
#: ``x`` solving ``(1 + x + x^2 / 3) exp(-x) = exp(-1)``: the third-order model's ``lambda L``.
GM3_LAMBDA_L = 2.9046299750299145
#: The process models, by name.
MAP_ERROR_MODELS = ("gm1", "gm2", "gm3")
_N_STATES = {"gm1": 1, "gm2": 2, "gm3": 3}


def n_states(model: str) -> int:
    """Number of map-error states of ``model`` (1, 2 or 3)."""
    check_model(model)
    return _N_STATES[model]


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
    if model == "gm3":
        return _gm3_blocks(sigma2, correlation_m, d)
    beta = GM2_BETA_L / correlation_m
    bd = beta * d
    Phi = math.exp(-bd) * np.array([[1.0 + bd, d], [-beta * beta * d, 1.0 - bd]])
    P_inf = np.diag([sigma2, beta * beta * sigma2])
    Q = P_inf - Phi @ P_inf @ Phi.T
    return Phi, 0.5 * (Q + Q.T), P_inf


def _gm3_blocks(sigma2: float, correlation_m: float, d: float):
    """The third-order blocks (module docstring): ``Phi = e^{-lambda d} (I + N d + N^2 d^2 / 2)``, ``N = F + lambda I``."""
    lam = GM3_LAMBDA_L / correlation_m
    F = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-(lam**3), -3.0 * lam**2, -3.0 * lam]])
    N = F + lam * np.eye(3)  # nilpotent: (F + lambda I)^3 = 0 for the critically damped triple pole
    Phi = math.exp(-lam * d) * (np.eye(3) + N * d + (N @ N) * (0.5 * d * d))
    l2 = lam * lam
    P_inf = sigma2 * np.array([[1.0, 0.0, -l2 / 3.0], [0.0, l2 / 3.0, 0.0], [-l2 / 3.0, 0.0, l2 * l2]])
    Q = P_inf - Phi @ P_inf @ Phi.T
    return Phi, 0.5 * (Q + Q.T), P_inf
