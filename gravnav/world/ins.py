r"""Error-state INS model: Schuler dynamics, body-fixed biases, random walks (ALGORITHM.md §2).

The INS indicated position is ``p_ins = p_true + dp``; this module models the error
``dp`` (and the velocity, attitude and sensor errors driving it) with the standard
linear phi-angle error model of a local-level (east, north, up) mechanization
(Titterton & Weston, *Strapdown Inertial Navigation Technology*, ch. 12; Savage).
The same :class:`InsErrorModel` class serves the simulated world (the truth, used by
:func:`simulate_ins`) and a matcher's *belief* (used by
:class:`InsCovariancePropagator`), but never the same instance: build one from the
world's :class:`InsGrade` and another from the filter's.

State vector (``N_STATES = 12``)
-------------------------------

=====  ===========  ========  ============================================================
index  name         unit      meaning
=====  ===========  ========  ============================================================
0      ``dp_E``     m         east position error
1      ``dp_N``     m         north position error
2      ``dv_E``     m/s       east velocity error
3      ``dv_N``     m/s       north velocity error
4      ``phi_E``    rad       attitude error about east (tilt)
5      ``phi_N``    rad       attitude error about north (tilt)
6      ``phi_U``    rad       attitude error about up (heading error)
7      ``b_gx``     rad/s     gyro bias, body x (forward)
8      ``b_gy``     rad/s     gyro bias, body y (starboard)
9      ``b_gz``     rad/s     gyro bias, body z (down)
10     ``b_ax``     m/s^2     accelerometer bias, body x (forward)
11     ``b_ay``     m/s^2     accelerometer bias, body y (starboard)
=====  ===========  ========  ============================================================

Body frame: forward-starboard-down (FRD, as pyins), level (roll = pitch = 0). At
heading ``psi`` (clockwise from north) the body-to-ENU rotation is

.. math::

    C_{nb}(\psi) = \begin{bmatrix} \sin\psi & \cos\psi & 0 \\
                                   \cos\psi & -\sin\psi & 0 \\
                                   0 & 0 & -1 \end{bmatrix},

so a heading-north vehicle has ``b_gx`` about north, ``b_gy`` about east and
``b_gz`` about down. ``C_a`` is its upper-left 2 x 2 block (horizontal accelerometers).

Continuous dynamics ``x' = F(psi) x + G w``
------------------------------------------
With ``g = G0``, ``R = EARTH_RADIUS``, ``Omega_N = Omega cos(lat)``,
``Omega_U = Omega sin(lat)``, ``f^n = [0, 0, g]`` (level, unaccelerated) and the
sensors reading *truth + bias + noise*:

.. math::

    \dot{dp}_E &= dv_E, \qquad \dot{dp}_N = dv_N \\
    \dot{dv}_E &= -g\,\phi_N + 2\Omega_U\,dv_N + (C_a b_a)_E + w_{aE} \\
    \dot{dv}_N &= +g\,\phi_E - 2\Omega_U\,dv_E + (C_a b_a)_N + w_{aN} \\
    \dot\phi_E &= \Omega_U\phi_N - \Omega_N\phi_U - dv_N/R - (C_{nb} b_g)_E - w_{gE} \\
    \dot\phi_N &= -\Omega_U\phi_E + dv_E/R - \Omega_U\,dp_N/R - (C_{nb} b_g)_N - w_{gN} \\
    \dot\phi_U &= \Omega_N\phi_E + dv_E\tan(lat)/R + \Omega_N\,dp_N/R - (C_{nb} b_g)_U - w_{gU} \\
    \dot b &= -b/\tau + w_b \quad (\text{random constants: } \tau = \infty,\ w_b = 0)

i.e. ``dv' = f^n x phi - 2 Omega_ie x dv + C b_a``, ``phi' = -Omega_ie x phi +
d(omega_en) + d(Omega_ie) - C b_g`` with the transport-rate error
``d(omega_en) = [-dv_N, dv_E, dv_E tan(lat)] / R`` (this closes the Schuler loop,
``dv_N'' = -(g/R) dv_N``: period ``2 pi sqrt(R/g) = 84.4 min``) and the Earth-rate
error from the latitude error ``dL = dp_N / R``. The Earth-rate cross-coupling
``-Omega_N phi_U`` carries the heading error, driven by the vertical gyro bias,
into the east tilt and from there into the north position: at 30 deg latitude
with all biases +1 sigma on a northbound track the drift is 0.99 / 1.63 / 2.50 /
3.69 km at 1 / 2 / 3 / 4 h, against 0.96 / 1.50 / 2.23 / 3.29 km with the Earth
rate switched off (the reference values of ALGORITHM.md §2 are 1.0 / 1.7 / 2.55 /
3.7 km).

Neglected (documented, small for a 2-3 m/s vehicle): vertical channel (depth is
aided), terms in the vehicle velocity ``v`` (``omega_en x phi``, ``(2 dOmega_ie +
domega_en) x v``, ``v sec^2(lat)`` terms: ``v / R ~ 4e-7 rad/s`` against ``Omega``),
specific force from vehicle accelerations in turns (``v^2/r ~ 0.01 m/s^2`` against
``g``), scale factors and misalignments.

Noise (white, two-sided PSDs): gyro angle random walk ``q_g = ARW^2`` [rad^2/s]
on each axis, accelerometer velocity random walk ``q_a = VRW^2`` [m^2/s^3] on each
horizontal axis; for Gauss-Markov biases ``q_b = 2 sigma_b^2 / tau``. All three are
isotropic, so ``C q C^T = q I`` does not depend on the heading.

Discretization
--------------
For a step ``dt`` at constant heading, Van Loan:
``expm([[-F, G Q G^T], [0, F^T]] dt) = [[., M12], [0, M22]]``,
``Phi = M22^T``, ``Qd = Phi M12``. The heading enters only through the body-to-ENU
rotation of the bias states: with ``T(psi) = blockdiag(I_7, C_nb, C_a)`` mapping
body biases to ENU biases, ``F(psi) = T^T F_nav T`` where ``F_nav`` is ``F`` with
``C = I``; hence exactly ``Phi(psi) = T^T Phi_nav T`` and ``Qd(psi) = T^T Qd_nav T``.
One matrix exponential per distinct ``dt`` serves every heading (cached).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from gravnav.conventions import (
    EARTH_RADIUS,
    G0,
    OMEGA_EARTH,
    deg_per_h_to_rad_per_s,
    deg_per_sqrt_h_to_rad_per_sqrt_s,
    ug_per_sqrt_hz_to_ms2_per_sqrt_hz,
    ug_to_ms2,
)

__all__ = [
    "N_STATES",
    "STATE_NAMES",
    "POS",
    "VEL",
    "ATT",
    "GYRO_BIAS",
    "ACCEL_BIAS",
    "InsGrade",
    "InsErrorModel",
    "InsSolution",
    "InsCovariancePropagator",
    "simulate_ins",
    "body_to_enu",
]

N_STATES = 12
STATE_NAMES = (
    "dp_E", "dp_N", "dv_E", "dv_N", "phi_E", "phi_N", "phi_U",
    "b_gx", "b_gy", "b_gz", "b_ax", "b_ay",
)  # fmt: skip
POS = slice(0, 2)
VEL = slice(2, 4)
ATT = slice(4, 7)
GYRO_BIAS = slice(7, 10)
ACCEL_BIAS = slice(10, 12)
BIAS = slice(7, 12)


@dataclass(frozen=True, kw_only=True)
class InsGrade:
    """Sensor error magnitudes of an INS (config units; ALGORITHM.md §2 defaults).

    Parameters
    ----------
    gyro_bias_deg_h : float
        Gyro bias 1-sigma, each axis [deg/h]. Default 0.005.
    accel_bias_ug : float
        Accelerometer bias 1-sigma, each horizontal axis [micro-g]. Default 10.
    gyro_arw_deg_sqrt_h : float
        Gyro angle random walk [deg/sqrt(h)]. Default 0.001.
    accel_vrw_ug_sqrt_hz : float
        Accelerometer white-noise density [micro-g/sqrt(Hz)]. Default 1.
    bias_correlation_time_s : float or None
        None (default): biases are random constants. Otherwise first-order
        Gauss-Markov biases with this correlation time [s] and the stationary
        sigmas above.
    initial_position_sigma_m : float
        Initial position error 1-sigma per horizontal axis [m]. Default 10.
    initial_velocity_sigma_ms : float
        Initial velocity error 1-sigma per axis [m/s]. Default 0.01.
    initial_tilt_sigma_deg : float
        Initial tilt (phi_E, phi_N) 1-sigma [deg]. Default 0.0006 (~2 arcsec, the
        leveling limit ``b_a / g`` of a 10 micro-g accelerometer).
    initial_heading_sigma_deg : float
        Initial heading error (phi_U) 1-sigma [deg]. Default 0.02 (the
        gyrocompassing limit ``b_g / (Omega cos lat)`` of a 0.005 deg/h gyro at
        ~30 deg latitude).

    Notes
    -----
    The initial errors are drawn independent of the biases (a simplification: a
    real alignment correlates the tilts with the accelerometer biases).
    """

    gyro_bias_deg_h: float = 0.005
    accel_bias_ug: float = 10.0
    gyro_arw_deg_sqrt_h: float = 0.001
    accel_vrw_ug_sqrt_hz: float = 1.0
    bias_correlation_time_s: float | None = None
    initial_position_sigma_m: float = 10.0
    initial_velocity_sigma_ms: float = 0.01
    initial_tilt_sigma_deg: float = 0.0006
    initial_heading_sigma_deg: float = 0.02

    def __post_init__(self):
        for name in (
            "gyro_bias_deg_h",
            "accel_bias_ug",
            "gyro_arw_deg_sqrt_h",
            "accel_vrw_ug_sqrt_hz",
            "initial_position_sigma_m",
            "initial_velocity_sigma_ms",
            "initial_tilt_sigma_deg",
            "initial_heading_sigma_deg",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        tau = self.bias_correlation_time_s
        if tau is not None and not (isinstance(tau, (int, float)) and np.isfinite(tau) and tau > 0):
            raise ValueError(f"bias_correlation_time_s must be None or a finite number > 0, got {tau!r}")

    # SI views ---------------------------------------------------------------
    @property
    def gyro_bias_rad_s(self) -> float:
        """Gyro bias sigma [rad/s]."""
        return float(deg_per_h_to_rad_per_s(self.gyro_bias_deg_h))

    @property
    def accel_bias_ms2(self) -> float:
        """Accelerometer bias sigma [m/s^2]."""
        return float(ug_to_ms2(self.accel_bias_ug))

    @property
    def gyro_arw_rad_sqrt_s(self) -> float:
        """Gyro angle random walk [rad/sqrt(s)]."""
        return float(deg_per_sqrt_h_to_rad_per_sqrt_s(self.gyro_arw_deg_sqrt_h))

    @property
    def accel_vrw_ms2_sqrt_hz(self) -> float:
        """Accelerometer noise density [m/s^2/sqrt(Hz)]."""
        return float(ug_per_sqrt_hz_to_ms2_per_sqrt_hz(self.accel_vrw_ug_sqrt_hz))

    @property
    def bias_sigmas(self) -> np.ndarray:
        """Bias 1-sigmas in state order (b_gx, b_gy, b_gz, b_ax, b_ay) [rad/s, m/s^2], shape (5,)."""
        return np.array([self.gyro_bias_rad_s] * 3 + [self.accel_bias_ms2] * 2)


def body_to_enu(heading) -> np.ndarray:
    """Rotation ``C_nb`` from the level FRD body frame to ENU at ``heading`` [rad], shape (3, 3)."""
    s, c = np.sin(heading), np.cos(heading)
    return np.array([[s, c, 0.0], [c, -s, 0.0], [0.0, 0.0, -1.0]])


def _bias_rotation(heading) -> np.ndarray:
    """``T(psi) = blockdiag(I_7, C_nb, C_a)``: body-bias state -> ENU-bias state, shape (12, 12)."""
    C = body_to_enu(heading)
    T = np.eye(N_STATES)
    T[GYRO_BIAS, GYRO_BIAS] = C
    T[ACCEL_BIAS, ACCEL_BIAS] = C[:2, :2]
    return T


class InsErrorModel:
    """The linear INS error model of one INS grade at one latitude.

    Parameters
    ----------
    grade : InsGrade
        Sensor error magnitudes.
    lat_deg : float
        Latitude [deg], |lat| < 89.
    earth_rate_rad_s : float
        Earth rotation rate [rad/s]; default WGS84. Set 0 to isolate the Schuler
        loop (tests and diagnostics only).

    Notes
    -----
    Immutable after construction (the discretization cache is internal). Build
    separate instances for the simulated world and for a filter's belief.
    """

    def __init__(self, grade: InsGrade, lat_deg: float, *, earth_rate_rad_s: float = OMEGA_EARTH):
        if not isinstance(grade, InsGrade):
            raise TypeError(f"grade must be an InsGrade, got {type(grade).__name__}")
        if not (np.isfinite(lat_deg) and abs(lat_deg) < 89.0):
            raise ValueError(f"lat_deg must be finite with |lat_deg| < 89, got {lat_deg!r}")
        if not (np.isfinite(earth_rate_rad_s) and earth_rate_rad_s >= 0):
            raise ValueError(f"earth_rate_rad_s must be finite and >= 0, got {earth_rate_rad_s!r}")
        self.grade = grade
        self.lat_deg = float(lat_deg)
        self.earth_rate_rad_s = float(earth_rate_rad_s)
        self._F_nav = self._build_F_nav()
        self._Qc = self._build_Qc()
        self._discretize_nav = lru_cache(maxsize=64)(self._discretize_nav_uncached)

    def __getstate__(self) -> dict:
        """Picklable state (checkpoints): the discretization cache is left out and rebuilt on load."""
        state = dict(self.__dict__)
        del state["_discretize_nav"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._discretize_nav = lru_cache(maxsize=64)(self._discretize_nav_uncached)

    # ------------------------------------------------------------------ model
    @property
    def schuler_period_s(self) -> float:
        """``2 pi sqrt(R / g)`` [s] (5064 s = 84.4 min)."""
        return float(2.0 * np.pi * np.sqrt(EARTH_RADIUS / G0))

    def _build_F_nav(self) -> np.ndarray:
        lat = np.deg2rad(self.lat_deg)
        om_n = self.earth_rate_rad_s * np.cos(lat)
        om_u = self.earth_rate_rad_s * np.sin(lat)
        g, R = G0, EARTH_RADIUS
        F = np.zeros((N_STATES, N_STATES))
        F[0, 2] = F[1, 3] = 1.0
        # velocity errors: f^n x phi, Coriolis, accelerometer bias (ENU-rotated)
        F[2, 5] = -g
        F[2, 3] = 2.0 * om_u
        F[3, 4] = g
        F[3, 2] = -2.0 * om_u
        F[2, 10] = F[3, 11] = 1.0
        # attitude errors: -Omega_ie x phi + d(omega_en) + d(Omega_ie) - b_g
        F[4, 5] = om_u
        F[4, 6] = -om_n
        F[4, 3] = -1.0 / R
        F[5, 4] = -om_u
        F[5, 2] = 1.0 / R
        F[5, 1] = -om_u / R
        F[6, 4] = om_n
        F[6, 2] = np.tan(lat) / R
        F[6, 1] = om_n / R
        F[4, 7] = F[5, 8] = F[6, 9] = -1.0
        tau = self.grade.bias_correlation_time_s
        if tau is not None:
            F[BIAS, BIAS] = -np.eye(5) / tau
        return F

    def _build_Qc(self) -> np.ndarray:
        gr = self.grade
        Q = np.zeros((N_STATES, N_STATES))
        Q[VEL, VEL] = np.eye(2) * gr.accel_vrw_ms2_sqrt_hz**2
        Q[ATT, ATT] = np.eye(3) * gr.gyro_arw_rad_sqrt_s**2
        tau = gr.bias_correlation_time_s
        if tau is not None:
            Q[BIAS, BIAS] = np.diag(2.0 * gr.bias_sigmas**2 / tau)
        return Q

    def F(self, heading: float) -> np.ndarray:
        """Continuous-time system matrix at ``heading`` [rad], body-fixed bias states, shape (12, 12)."""
        T = _bias_rotation(heading)
        return T.T @ self._F_nav @ T

    @property
    def Qc(self) -> np.ndarray:
        """Continuous-time process noise PSD ``G Q G^T`` (heading-independent), shape (12, 12)."""
        return self._Qc.copy()

    def _discretize_nav_uncached(self, dt: float):
        from scipy.linalg import expm  # on first use: a process that only reads INS configs never pays for scipy.linalg

        n = N_STATES
        M = np.zeros((2 * n, 2 * n))
        M[:n, :n] = -self._F_nav
        M[:n, n:] = self._Qc
        M[n:, n:] = self._F_nav.T
        E = expm(M * dt)
        Phi = E[n:, n:].T
        Qd = Phi @ E[:n, n:]
        Qd = 0.5 * (Qd + Qd.T)
        # a square root of Qd (for drawing process noise); Qd is PSD, possibly singular
        w, V = np.linalg.eigh(Qd)
        L = V * np.sqrt(np.clip(w, 0.0, None))
        for a in (Phi, Qd, L):
            a.setflags(write=False)
        return Phi, Qd, L

    def discretize(self, heading: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition matrix and process noise of one step at constant heading.

        Parameters
        ----------
        heading : float
            Heading over the step [rad, clockwise from north].
        dt : float
            Step [s], > 0.

        Returns
        -------
        Phi : ndarray, shape (12, 12)
        Qd : ndarray, shape (12, 12)
        """
        Phi, Qd, _ = self._discretize_with_sqrt(heading, dt)
        return Phi, Qd

    def _discretize_with_sqrt(self, heading: float, dt: float):
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        Phi_n, Qd_n, L_n = self._discretize_nav(float(dt))
        T = _bias_rotation(heading)
        return T.T @ Phi_n @ T, T.T @ Qd_n @ T, T.T @ L_n

    def initial_covariance(self) -> np.ndarray:
        """``P0`` from the grade's initial and bias sigmas, shape (12, 12)."""
        gr = self.grade
        sig = np.concatenate(
            [
                [gr.initial_position_sigma_m] * 2,
                [gr.initial_velocity_sigma_ms] * 2,
                np.deg2rad([gr.initial_tilt_sigma_deg] * 2 + [gr.initial_heading_sigma_deg]),
                gr.bias_sigmas,
            ]
        )
        return np.diag(sig**2)

    def __repr__(self) -> str:
        return f"InsErrorModel({self.grade!r}, lat_deg={self.lat_deg}, earth_rate_rad_s={self.earth_rate_rad_s})"


@dataclass(frozen=True, eq=False)
class InsSolution:
    """The simulated INS output along a trajectory.

    Parameters
    ----------
    t : ndarray, shape (K,)
        Time [s].
    p_ins : ndarray, shape (K, 2)
        Indicated position ``p_true + dp`` [m].
    v_ins : ndarray, shape (K, 2)
        Indicated velocity ``v_true + dv`` [m/s].
    P_ins : ndarray, shape (K, 2, 2)
        Horizontal position error covariance propagated by the same model [m^2].
    error_states : ndarray, shape (K, 12)
        True error state (see the module's state table).
    """

    t: np.ndarray
    p_ins: np.ndarray
    v_ins: np.ndarray
    P_ins: np.ndarray
    error_states: np.ndarray

    @property
    def position_error(self) -> np.ndarray:
        """``dp = p_ins - p_true``, shape (K, 2) [m]."""
        return self.error_states[:, POS]


def simulate_ins(
    trajectory,
    model: InsErrorModel,
    rng: np.random.Generator,
    *,
    biases: str = "random",
    initial: str = "random",
    process_noise: bool = True,
) -> InsSolution:
    """Simulate the INS error along a true trajectory.

    ``x_{k+1} = Phi(psi_k, dt_k) x_k + w_k``, ``w_k ~ N(0, Qd)``, with the heading
    of sample ``k`` held over the step; ``P_{k+1} = Phi P_k Phi^T + Qd``.

    Parameters
    ----------
    trajectory : Trajectory
        The truth (``t``, ``p``, ``v``, ``heading``).
    model : InsErrorModel
        The *world's* error model (truth parameters).
    rng : numpy.random.Generator
        Source of all randomness.
    biases : {"random", "positive", "zero"}
        "random": biases ~ N(0, sigma) per axis; "positive": every bias +1 sigma
        (the reference case of ALGORITHM.md §2); "zero": no bias.
    initial : {"random", "zero"}
        Initial position/velocity/attitude errors drawn from ``P0`` or zero.
    process_noise : bool
        Add the random-walk noise ``w_k`` (False: deterministic error growth).

    Returns
    -------
    InsSolution
        ``P_ins`` is the covariance of the random model (``P0`` and ``Qd``)
        whatever the ``biases`` / ``initial`` / ``process_noise`` choices.
    """
    if biases not in ("random", "positive", "zero"):
        raise ValueError(f"biases must be 'random', 'positive' or 'zero', got {biases!r}")
    if initial not in ("random", "zero"):
        raise ValueError(f"initial must be 'random' or 'zero', got {initial!r}")
    t = np.asarray(trajectory.t, dtype=float)
    heading = np.asarray(trajectory.heading, dtype=float)
    K = t.size
    P = model.initial_covariance()
    x = np.zeros(N_STATES)
    if initial == "random":
        x[:7] = rng.standard_normal(7) * np.sqrt(np.diag(P)[:7])
    sig_b = model.grade.bias_sigmas
    if biases == "random":
        x[BIAS] = rng.standard_normal(5) * sig_b
    elif biases == "positive":
        x[BIAS] = sig_b
    noise = rng.standard_normal((max(K - 1, 0), N_STATES)) if process_noise else None
    dts = np.diff(t)
    X = np.empty((K, N_STATES))
    Pp = np.empty((K, 2, 2))
    X[0] = x
    Pp[0] = P[POS, POS]
    key = None
    for k in range(K - 1):
        if (heading[k], dts[k]) != key:  # straight legs reuse the step matrices
            key = (heading[k], dts[k])
            Phi, Qd, L = model._discretize_with_sqrt(heading[k], dts[k])
        x = Phi @ x
        if noise is not None:
            x = x + L @ noise[k]
        P = Phi @ P @ Phi.T + Qd
        X[k + 1] = x
        Pp[k + 1] = P[POS, POS]
    Pp = 0.5 * (Pp + np.swapaxes(Pp, 1, 2))
    return InsSolution(
        t=t.copy(),
        p_ins=np.asarray(trajectory.p, dtype=float) + X[:, POS],
        v_ins=np.asarray(trajectory.v, dtype=float) + X[:, VEL],
        P_ins=Pp,
        error_states=X,
    )


class InsCovariancePropagator:
    r"""Streaming covariance propagation of a (belief) INS error model.

    Besides ``P`` it tracks the covariance of the position-error *increment*
    since the last :meth:`mark`: with ``C = Cov(x_now, dp_mark)`` propagated as
    ``C <- Phi C`` (process noise after the mark is independent of ``dp_mark``),

    .. math::

        Q_k = \mathrm{Cov}(dp_{now} - dp_{mark}) = P_{pp} - C_p - C_p^T + P_{mark,pp},

    the ``Q_k`` of ALGORITHM.md §5 step 2 (the one-interval change of the INS
    position error, not the growth of ``P_INS``).

    Parameters
    ----------
    model : InsErrorModel
        The *belief* model (a different instance from the simulator's).
    P0 : ndarray, shape (12, 12), optional
        Initial covariance; default ``model.initial_covariance()``.

    Notes
    -----
    The propagator is marked at construction.
    """

    def __init__(self, model: InsErrorModel, P0: np.ndarray | None = None):
        self.model = model
        P = model.initial_covariance() if P0 is None else np.array(P0, dtype=float)
        if P.shape != (N_STATES, N_STATES):
            raise ValueError(f"P0 must have shape ({N_STATES}, {N_STATES}), got {P.shape}")
        self._P = P
        self._t = 0.0
        self.mark()

    @property
    def P_full(self) -> np.ndarray:
        """Current full covariance, shape (12, 12) (a copy)."""
        return self._P.copy()

    @property
    def P_pos(self) -> np.ndarray:
        """Current horizontal position error covariance, shape (2, 2) [m^2]."""
        return self._P[POS, POS].copy()

    @property
    def elapsed_s(self) -> float:
        """Total time advanced [s]."""
        return self._t

    def advance(self, heading: float, dt: float) -> None:
        """Propagate by ``dt`` [s] at constant ``heading`` [rad]."""
        Phi, Qd = self.model.discretize(heading, dt)
        self._P = Phi @ self._P @ Phi.T + Qd
        self._P = 0.5 * (self._P + self._P.T)
        self._C = Phi @ self._C
        self._Phi_int = Phi @ self._Phi_int
        self._Q_int = Phi @ self._Q_int @ Phi.T + Qd
        self._t += float(dt)

    def mark(self) -> None:
        """Start a new increment at the current time."""
        self._P_mark_pp = self._P[POS, POS].copy()
        self._C = self._P[:, POS].copy()
        self._Phi_int = np.eye(N_STATES)
        self._Q_int = np.zeros((N_STATES, N_STATES))

    def interval_transition(self) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Q)`` of the full error state since the last :meth:`mark`, shapes (12, 12).

        ``x_now = Phi x_mark + w``, ``w ~ N(0, Q)``: the belief model's composed
        discretization over the interval (used by filters that carry the whole
        INS error state, e.g. the marginalized particle filter).
        """
        return self._Phi_int.copy(), 0.5 * (self._Q_int + self._Q_int.T)

    def increment_covariance(self) -> np.ndarray:
        """``Cov(dp_now - dp_mark)``, shape (2, 2) [m^2]."""
        Cp = self._C[POS, :]
        Q = self._P[POS, POS] - Cp - Cp.T + self._P_mark_pp
        return 0.5 * (Q + Q.T)
