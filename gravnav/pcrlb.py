"""Posterior Cramér–Rao lower bounds for gravity matching (ALGORITHM.md §7, §10).

The Tichavsky–Muravchik–Nehorai (1998) recursion for a linear-Gaussian state
transition ``x_{k+1} = Phi_k x_k + w_k``, ``w_k ~ N(0, Q_k)``, and a scalar
measurement ``z_k = h(x_k) + v_k``, ``v_k ~ N(0, R_k)``, with the expectation of
the measurement information approximated along the true track (the gradient of
the map at the true positions):

    J_0     = P_0^{-1} + H_0^T R_0^{-1} H_0
    J_{k+1} = (Q_k + Phi_k J_k^{-1} Phi_k^T)^{-1} + H_{k+1}^T R_{k+1}^{-1} H_{k+1}

and ``E[(x_hat_k - x_k)(x_hat_k - x_k)^T] >= J_k^{-1}`` for any estimator using
``z_0..z_k``. The bound on the horizontal position error covariance is the 2x2
position block of ``J_k^{-1}``; the per-sample RMSE bound is
``sqrt(trace(J_k^{-1})_pos)`` [m]. Where the gradient is NaN (off the map) a
sample carries no measurement information.

Numerics. With one scalar measurement per step the recursion is evaluated in the
algebraically identical covariance form (``C_k = J_k^{-1}``; Sherman–Morrison):

    C^-_{k+1} = Phi_k C_k Phi_k^T + Q_k
    C_{k+1}   = C^- - C^- H^T H C^- / (H C^- H^T + R)      (Joseph form, symmetrized)

which never inverts the n x n predicted covariance. That matrix mixes metres,
m/s, radians and m/s^2 (variances spanning ~20 orders of magnitude) and is
nearly singular along bias directions with no process noise, so inverting it
(the literal information form) loses precision; the only division here is by
the scalar innovation variance ``H C^- H^T + R >= R > 0``. ``P_0`` must be finite.

Summary figure. ``pcrlb_rmse_m = sqrt(mean_{k >= k0} trace(C_k)_pos)`` over the
matching samples after matching starts (``k0 = match_start``): since
``E[e_k^2] >= trace(C_k)_pos`` at every k, the mean square error of any
estimator over those samples is at least the mean trace, so this is the number
to set beside an RMSE ``sqrt(mean_k e_k^2)``.

The three bounds
----------------
a. :func:`pcrlb_full_state` — the bound that counts (ALGORITHM.md §7). State
   ``x = [dx_INS (n_ins), e_map, (b)]``: the full INS error state of the
   simulator's error model (``dx_INS[:2] = dp = [dp_E, dp_N] = p_ins - p_true``),
   the map error as a first-order Gauss–Markov process along track and
   optionally a constant datum bias:

       e_{k+1} = a_k e_k + u_k,  a_k = exp(-|s_{k+1} - s_k| / ell),
       u_k ~ N(0, sigma_map^2 (1 - a_k^2)),  e_0 ~ N(0, sigma_map^2)
       b_{k+1} = b_k,  b_0 ~ N(0, sigma_b^2)
       z_k = m(p_ins,k - dp_k) + e_k + b_k + v_k,  v_k ~ N(0, sigma_v^2)
       H_k = [-grad m(p_true,k)^T, 0 ... 0, 1, (1)]

   with ``s`` the distance travelled along the true track [m] (``map_error_model =
   "gm2"``: the second-order process of :mod:`gravnav.map_error_process`, smooth at
   zero lag, with ``de/ds`` as a further state). The INS part of
   ``Phi_k, Q_k`` is the error model's discretization composed over the
   interval between matching samples along the true headings
   (:func:`ins_interval_transitions`).
b. :func:`pcrlb_white` — the same INS state, no map-error state, white
   measurement variance ``R = sigma_v^2 + sigma_map^2``. Optimistic (typically
   5–40% below a) because a correlated map error cannot be averaged out.
c. :func:`pcrlb_random_walk_2d` — state ``dp`` only, ``Phi = I`` and the
   one-interval position-error change covariance ``Q_step`` of the matching
   samples as random-walk noise: the model a 2-D particle filter assumes. Not a
   bound for the simulated world; a diagnostic only.

Choosing ``sigma_v`` (the white gravimeter noise as seen by one matching
sample): the matching sample's ``z`` is the mean of the raw readings over the
interval, so its white-noise standard deviation is ``sigma_g / sqrt(n_avg)``
(``n_avg`` = raw readings averaged, e.g. 60). The default here is ``sigma_g``
itself (0.5 mGal, ALGORITHM.md §2), the value the matchers put in their
likelihoods: the bound then describes the information a matcher is *told* each
sample carries. Pass ``sigma_g / sqrt(n_avg)`` for the bound of an estimator
that exploits the averaging; with a 1 mGal correlated map error the map error
dominates and the bound drops by only ~5-25% (8-h lawnmowers on the Alaska grid).

Note: the map error is modelled along track, so a track that comes back near
an earlier point (adjacent lawnmower legs closer than ``ell``) sees it as
decorrelated although the true map-error field is the same there; the bound is
then slightly optimistic.

Usage with a true :class:`~gravnav.world.trajectory.Trajectory` ``traj`` (1 Hz),
matching-sample epochs ``idx`` and the world's ``InsErrorModel``::

    ins = ins_interval_transitions(model, interval_headings(traj.heading, idx), traj.dt)
    grad = reference_map.gradient(traj.p[idx])
    s = along_track_distance(traj.p)[idx]
    full = pcrlb_full_state(ins, grad, s, match_start=window - 1)
    white = pcrlb_white(ins, grad, match_start=window - 1)
    full.pcrlb_rmse_m, full.rmse_bound_m
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from gravnav.map_error_process import map_error_blocks
from gravnav.map_error_process import n_states as map_error_states

__all__ = [
    "InsErrorModelLike",
    "IntervalTransitions",
    "IntervalTransitionsBuilder",
    "PcrlbResult",
    "ins_interval_transitions",
    "interval_headings",
    "along_track_distance",
    "information_recursion",
    "pcrlb_full_state",
    "pcrlb_white",
    "pcrlb_random_walk_2d",
    "pcrlb_rmse",
]


@runtime_checkable
class InsErrorModelLike(Protocol):
    """What the bound needs from an INS error model (e.g. ``gravnav.world.ins.InsErrorModel``).

    ``discretize(heading, dt) -> (Phi, Qd)`` : the one-step transition (n, n) and
    process-noise covariance (n, n) over ``dt`` [s] on heading [rad].
    ``initial_covariance() -> (n, n)`` : the error covariance at the start; its
    size fixes the error-state dimension ``n``. States 0, 1 are
    ``dp = [dp_E, dp_N] = p_ins - p_true`` [m]. An ``n_states`` attribute, when
    present, must agree.
    """

    def discretize(self, heading: float, dt: float): ...

    def initial_covariance(self): ...


@dataclass(frozen=True, eq=False)
class IntervalTransitions:
    """INS error transitions between consecutive matching samples.

    Parameters
    ----------
    phi : ndarray, shape (K-1, n, n)
        ``phi[k]`` maps the INS error state at sample ``k`` to sample ``k+1`` [-].
    qd : ndarray, shape (K-1, n, n)
        Process-noise covariance accumulated over that interval (state units^2).
    p0 : ndarray, shape (n, n)
        INS error covariance at sample 0 (the model's initial covariance).
    """

    phi: np.ndarray
    qd: np.ndarray
    p0: np.ndarray

    @property
    def n_states(self) -> int:
        return int(self.p0.shape[0])

    @property
    def n_samples(self) -> int:
        return int(self.phi.shape[0]) + 1


@dataclass(frozen=True, eq=False)
class PcrlbResult:
    """A PCRLB along a track.

    Parameters
    ----------
    label : str
        ``"full-state"``, ``"white map error (optimistic)"`` or
        ``"2-D random walk (diagnostic)"``.
    covariance : ndarray, shape (K, n, n)
        Bound ``J_k^{-1}`` on the full state error covariance (state units^2;
        position states [m^2]).
    match_start : int
        First sample index counted in :attr:`pcrlb_rmse_m`.
    """

    label: str
    covariance: np.ndarray
    match_start: int = 0

    @property
    def position_covariance(self) -> np.ndarray:
        """Bound on the horizontal position error covariance, shape (K, 2, 2) [m^2]."""
        return self.covariance[:, :2, :2]

    @property
    def rmse_bound_m(self) -> np.ndarray:
        """Per-sample RMSE bound ``sqrt(trace)`` of the position block, shape (K,) [m]."""
        return np.sqrt(np.trace(self.position_covariance, axis1=1, axis2=2))

    @property
    def pcrlb_rmse_m(self) -> float:
        """``sqrt(mean_{k >= match_start} trace)`` [m] (module docstring)."""
        return pcrlb_rmse(self.position_covariance, self.match_start)


def pcrlb_rmse(position_covariance, match_start: int = 0) -> float:
    """RMS of the bound over samples ``k >= match_start``: ``sqrt(mean trace(C_k))`` [m].

    Parameters
    ----------
    position_covariance : array_like, shape (K, 2, 2)
        Position error covariance bounds [m^2].
    match_start : int
        First sample counted (the first matched sample, ``window - 1`` for a
        window matcher).
    """
    C = np.asarray(position_covariance, dtype=float)
    if not 0 <= match_start < C.shape[0]:
        raise ValueError(f"match_start must be in [0, {C.shape[0]}), got {match_start!r}")
    tr = np.trace(C[match_start:], axis1=1, axis2=2)
    return float(np.sqrt(np.mean(tr)))


# --------------------------------------------------------------------------- inputs


def interval_headings(heading, sample_index) -> list[np.ndarray]:
    """Sub-step headings of each interval between matching samples.

    Parameters
    ----------
    heading : array_like, shape (T,)
        True heading at the raw epochs (uniform step ``dt_sub``) [rad].
    sample_index : array_like of int, shape (K,)
        Raw-epoch index of each matching sample, increasing.

    Returns
    -------
    list of K-1 ndarrays
        Element ``k`` holds ``heading[i_k : i_{k+1}]``: the heading at the start
        of each sub-step from sample ``k`` to ``k+1``.
    """
    h = np.asarray(heading, dtype=float)
    idx = np.asarray(sample_index, dtype=np.int64)
    if idx.ndim != 1 or np.any(np.diff(idx) < 0) or (idx.size and (idx[0] < 0 or idx[-1] >= h.size)):
        raise ValueError("sample_index must be increasing indices into heading")
    return [h[a:b] for a, b in zip(idx[:-1], idx[1:])]


def along_track_distance(p) -> np.ndarray:
    """Cumulative distance travelled along a densely sampled track [m].

    Parameters
    ----------
    p : array_like, shape (T, 2)
        Positions [m] (e.g. the 1 Hz truth); index the result with the matching
        samples' epochs.
    """
    p = np.asarray(p, dtype=float)
    step = np.hypot(*np.diff(p, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(step)])


def _compose(a, b):
    """Transition pair ``a`` then ``b``: ``(Phi_b Phi_a, Phi_b Q_a Phi_b^T + Q_b)``."""
    pa, qa = a
    pb, qb = b
    return pb @ pa, _sym(pb @ qa @ pb.T + qb)


def _power(step, m: int, n: int):
    """``step`` applied ``m`` times (binary powering; exact for a time-invariant step)."""
    result = (np.eye(n), np.zeros((n, n)))
    base = step
    while m:
        if m & 1:
            result = _compose(result, base)
        m >>= 1
        if m:
            base = _compose(base, base)
    return result


class IntervalTransitionsBuilder:
    """:func:`ins_interval_transitions` one interval at a time (the same matrices, bit for bit).

    A streaming consumer (the bus evaluator) composes each interval as its matching
    sample arrives, instead of all of them at the end; each interval is composed on
    its own from memoized steps and runs (deterministic: a step computed again is the
    same to the bit), so the result does not depend on how the intervals were handed
    in. The memo is dropped once it holds :data:`MEMO_LIMIT` headings: a day-long run
    turning all the time has a new heading at almost every epoch (2.3 kB of matrices
    each, twice), and a builder lives as long as its run.
    """

    #: Distinct headings memoized at most before the memo is dropped [-] (~5 MB of matrices).
    MEMO_LIMIT = 1024

    def __init__(self, model: InsErrorModelLike, dt_sub: float, *, heading_quantum_rad: float = 0.0):
        if not dt_sub > 0.0:
            raise ValueError(f"dt_sub must be > 0, got {dt_sub!r}")
        if not heading_quantum_rad >= 0.0:
            raise ValueError(f"heading_quantum_rad must be >= 0, got {heading_quantum_rad!r}")
        p0 = _sym(np.asarray(model.initial_covariance(), dtype=float))
        if p0.ndim != 2 or p0.shape[0] != p0.shape[1] or p0.shape[0] < 2:
            raise ValueError(f"initial_covariance() must be a square (n, n) array with n >= 2, got {p0.shape}")
        n = int(p0.shape[0])
        if getattr(model, "n_states", n) != n:
            raise ValueError(f"model.n_states = {model.n_states} disagrees with initial_covariance() {p0.shape}")
        self.model, self.dt_sub, self.quantum, self.p0, self.n = model, float(dt_sub), heading_quantum_rad, p0, n
        self._steps: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._runs: dict[tuple[float, int], tuple[np.ndarray, np.ndarray]] = {}
        self._phis: list[np.ndarray] = []
        self._qds: list[np.ndarray] = []

    def __len__(self) -> int:
        """Intervals added so far."""
        return len(self._phis)

    def _one_step(self, psi: float):
        if psi not in self._steps:
            n = self.n
            phi, q = self.model.discretize(psi, self.dt_sub)
            phi = np.asarray(phi, dtype=float)
            q = np.asarray(q, dtype=float)
            if phi.shape != (n, n) or q.shape != (n, n):
                raise ValueError(f"discretize must return two ({n}, {n}) arrays, got {phi.shape}, {q.shape}")
            self._steps[psi] = (phi, _sym(q))
        return self._steps[psi]

    def _run(self, psi: float, m: int):
        key = (psi, m)
        if key not in self._runs:
            self._runs[key] = _power(self._one_step(psi), m, self.n)
        return self._runs[key]

    def add(self, headings) -> None:
        """Compose one interval from its sub-step headings [rad] (empty: a zero-length interval)."""
        n = self.n
        h = np.atleast_1d(np.asarray(headings, dtype=float)).reshape(-1)
        if not np.all(np.isfinite(h)):
            raise ValueError("headings must be finite")
        if self.quantum > 0.0:
            h = np.round(h / self.quantum) * self.quantum
        acc = (np.eye(n), np.zeros((n, n)))
        if h.size:
            cuts = np.flatnonzero(np.diff(h) != 0.0) + 1
            starts = np.concatenate([[0], cuts])
            ends = np.concatenate([cuts, [h.size]])
            for a, b in zip(starts, ends):
                acc = _compose(acc, self._run(float(h[a]), int(b - a)))
        self._phis.append(acc[0])
        self._qds.append(acc[1])
        if len(self._steps) > self.MEMO_LIMIT:
            self._steps.clear()
            self._runs.clear()

    def result(self) -> IntervalTransitions:
        """The intervals added so far."""
        n = self.n
        return IntervalTransitions(phi=np.array(self._phis).reshape(-1, n, n), qd=np.array(self._qds).reshape(-1, n, n),
                                   p0=self.p0)


def ins_interval_transitions(
    model: InsErrorModelLike, headings, dt_sub: float, *, heading_quantum_rad: float = 0.0
) -> IntervalTransitions:
    """Compose the INS error model's discretization over each interval.

    For interval ``k`` with sub-step headings ``psi_1..psi_m``:
    ``Phi = Phi(psi_m) ... Phi(psi_1)``, ``Q = sum_j Phi(psi_m)..Phi(psi_{j+1}) Q(psi_j) (..)^T``.
    Runs of equal heading (straight legs) are powered by repeated squaring, and
    ``model.discretize`` is called once per distinct heading
    (:class:`IntervalTransitionsBuilder`, one interval at a time).

    Parameters
    ----------
    model : InsErrorModelLike
        The INS error model (the simulator's model for the full-state bound).
    headings : sequence of K-1 array_like
        True headings [rad] at the start of each sub-step of each interval (see
        :func:`interval_headings`); an empty element is a zero-length interval.
    dt_sub : float
        Sub-step length [s] (1 s for the 1 Hz truth).
    heading_quantum_rad : float
        Headings are rounded to this resolution [rad] before discretizing, so
        that nearly-equal headings share one discretization (fewer model calls
        on noisy real tracks; the bound changes by ~2 x quantum, relative).
        Default 0: exact headings, as the simulator uses them.

    Returns
    -------
    IntervalTransitions
    """
    builder = IntervalTransitionsBuilder(model, dt_sub, heading_quantum_rad=heading_quantum_rad)
    for hs in headings:
        builder.add(hs)
    return builder.result()


# --------------------------------------------------------------------------- recursion


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def information_recursion(phi, qd, h, r, p0) -> np.ndarray:
    """The Tichavsky PCRLB recursion for scalar measurements (module docstring).

    Parameters
    ----------
    phi, qd : array_like, shape (K-1, n, n)
        Transition and process-noise covariance from sample ``k`` to ``k+1``.
    h : array_like, shape (K, n)
        Measurement Jacobian rows; a row containing NaN means no measurement.
    r : float or array_like, shape (K,)
        Measurement noise variance (> 0; NaN means no measurement).
    p0 : array_like, shape (n, n)
        Prior covariance at sample 0 (finite, symmetric positive semi-definite).

    Returns
    -------
    ndarray, shape (K, n, n)
        ``J_k^{-1}``, the bound on the state error covariance after the
        measurement at ``k``.
    """
    h = np.asarray(h, dtype=float)
    if h.ndim != 2:
        raise ValueError(f"h must have shape (K, n), got {h.shape}")
    K, n = h.shape
    phi = np.asarray(phi, dtype=float).reshape(-1, n, n)
    qd = np.asarray(qd, dtype=float).reshape(-1, n, n)
    if phi.shape[0] != K - 1 or qd.shape[0] != K - 1:
        raise ValueError(f"phi and qd must hold K-1 = {K - 1} transitions, got {phi.shape[0]}, {qd.shape[0]}")
    r = np.broadcast_to(np.asarray(r, dtype=float), (K,))
    if np.any(r[np.isfinite(r)] <= 0.0):
        raise ValueError("r must be > 0")
    C = np.asarray(p0, dtype=float)
    if C.shape != (n, n):
        raise ValueError(f"p0 must have shape ({n}, {n}), got {C.shape}")
    if not np.all(np.isfinite(C)):
        raise ValueError("p0 must be finite (an infinite prior has no covariance-form bound)")
    C = _sym(C)
    has_z = np.all(np.isfinite(h), axis=1) & np.isfinite(r)
    out = np.empty((K, n, n))
    eye = np.eye(n)
    for k in range(K):
        if k:
            C = _sym(phi[k - 1] @ C @ phi[k - 1].T + qd[k - 1])
        if has_z[k]:
            hk = h[k]
            ch = C @ hk
            s = float(hk @ ch) + r[k]
            gain = ch / s
            A = eye - np.outer(gain, hk)
            C = _sym(A @ C @ A.T + r[k] * np.outer(gain, gain))
        out[k] = C
    return out


# --------------------------------------------------------------------------- bounds


def _check_grad(grad, K: int) -> np.ndarray:
    g = np.asarray(grad, dtype=float)
    if g.shape != (K, 2):
        raise ValueError(f"grad must have shape ({K}, 2), got {g.shape}")
    return g


def _check_sigma(name: str, value, *, allow_none: bool = False):
    if value is None and allow_none:
        return None
    if value is None or not (np.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def _ins_prior(ins: IntervalTransitions, P0) -> np.ndarray:
    n = ins.n_states
    P = ins.p0 if P0 is None else np.asarray(P0, dtype=float)
    if P.shape != (n, n):
        raise ValueError(f"P0 must have shape ({n}, {n}) (the INS error state), got {P.shape}")
    return P


def _position_rows(grad: np.ndarray, n: int) -> np.ndarray:
    """Jacobian rows ``[-g_E, -g_N, 0, ...]`` (n columns); NaN rows off the map."""
    h = np.zeros((grad.shape[0], n))
    h[:, :2] = -grad
    return h


def pcrlb_full_state(
    ins: IntervalTransitions,
    grad,
    distance,
    *,
    sigma_map_mgal: float = 1.0,
    map_corr_m: float = 5000.0,
    sigma_v_mgal: float = 0.5,
    bias_sigma_mgal: float | None = None,
    P0=None,
    match_start: int = 0,
    map_error_model: str = "gm1",
) -> PcrlbResult:
    """Full-state PCRLB: INS error state + Gauss–Markov map error (+ datum bias).

    Parameters
    ----------
    ins : IntervalTransitions
        INS error transitions between the K matching samples
        (:func:`ins_interval_transitions` with the simulator's error model).
    grad : array_like, shape (K, 2)
        Gradient of the reference map at the true positions [mGal/m]; NaN rows
        (off the map) carry no measurement.
    distance : array_like, shape (K,)
        Distance travelled along the true track at each matching sample [m]
        (:func:`along_track_distance`).
    sigma_map_mgal : float
        Standard deviation of the map error [mGal] (ALGORITHM.md §2: 1.0).
    map_corr_m : float
        Correlation distance of the map error along track [m] (> 0; 5 km).
    sigma_v_mgal : float
        White gravimeter noise of one matching sample [mGal] (> 0; default
        ``sigma_g`` = 0.5, see the module docstring for ``sigma_g/sqrt(n_avg)``).
    bias_sigma_mgal : float or None
        Prior standard deviation of a constant datum bias [mGal]; None: no bias
        state.
    P0 : array_like, shape (n_ins, n_ins), optional
        INS error covariance at sample 0; default ``ins.p0``.
    match_start : int
        First sample counted in ``pcrlb_rmse_m``.
    map_error_model : {"gm1", "gm2"}
        The map error's process along track (:mod:`gravnav.map_error_process`):
        first order (the default, the module docstring's model) or second order with
        its rate as a further state, ``map_corr_m`` its 1/e distance either way.

    Returns
    -------
    PcrlbResult
        ``covariance`` over ``[dx_INS, e_map, (de_map/ds with gm2), (b)]``.
    """
    K = ins.n_samples
    g = _check_grad(grad, K)
    s = np.asarray(distance, dtype=float)
    if s.shape != (K,) or not np.all(np.isfinite(s)):
        raise ValueError(f"distance must be finite with shape ({K},), got {s.shape}")
    sig_m = _check_sigma("sigma_map_mgal", sigma_map_mgal)
    if not (np.isfinite(map_corr_m) and map_corr_m > 0.0):
        raise ValueError(f"map_corr_m must be a finite number > 0, got {map_corr_m!r}")
    sig_v = _check_sigma("sigma_v_mgal", sigma_v_mgal)
    if sig_v == 0.0:
        raise ValueError("sigma_v_mgal must be > 0")
    sig_b = _check_sigma("bias_sigma_mgal", bias_sigma_mgal, allow_none=True)
    P_ins = _ins_prior(ins, P0)

    n_ins = ins.n_states
    i_map = n_ins
    n_e = map_error_states(map_error_model)
    n = n_ins + n_e + (sig_b is not None)
    phi = np.zeros((K - 1, n, n))
    qd = np.zeros((K - 1, n, n))
    phi[:, :n_ins, :n_ins] = ins.phi
    qd[:, :n_ins, :n_ins] = ins.qd
    e = slice(i_map, i_map + n_e)
    p0 = np.zeros((n, n))
    p0[:n_ins, :n_ins] = P_ins
    if map_error_model == "gm1":  # vectorized: the first-order blocks of every step at once
        a = np.exp(-np.abs(np.diff(s)) / map_corr_m)
        phi[:, i_map, i_map] = a
        qd[:, i_map, i_map] = sig_m**2 * (1.0 - a * a)
        p0[i_map, i_map] = sig_m**2
    else:
        for k, d in enumerate(np.abs(np.diff(s))):
            phi[k, e, e], qd[k, e, e], _ = map_error_blocks(map_error_model, sig_m**2, map_corr_m, float(d))
        p0[e, e] = map_error_blocks(map_error_model, sig_m**2, map_corr_m, 0.0)[2]
    h = _position_rows(g, n)
    h[:, i_map] = 1.0
    if sig_b is not None:
        phi[:, -1, -1] = 1.0
        p0[-1, -1] = sig_b**2
        h[:, -1] = 1.0
    cov = information_recursion(phi, qd, h, sig_v**2, p0)
    return PcrlbResult(label="full-state", covariance=cov, match_start=_start(match_start, K))


def pcrlb_white(
    ins: IntervalTransitions,
    grad,
    *,
    sigma_map_mgal: float = 1.0,
    sigma_v_mgal: float = 0.5,
    bias_sigma_mgal: float | None = None,
    P0=None,
    match_start: int = 0,
) -> PcrlbResult:
    """Optimistic PCRLB: INS error state, white measurement variance ``sigma_v^2 + sigma_map^2``.

    Parameters are those of :func:`pcrlb_full_state` (no ``distance``: the map
    error is treated as white). Labelled ``"white map error (optimistic)"``.
    """
    K = ins.n_samples
    g = _check_grad(grad, K)
    sig_m = _check_sigma("sigma_map_mgal", sigma_map_mgal)
    sig_v = _check_sigma("sigma_v_mgal", sigma_v_mgal)
    if sig_v == 0.0 and sig_m == 0.0:
        raise ValueError("sigma_v_mgal and sigma_map_mgal must not both be 0")
    sig_b = _check_sigma("bias_sigma_mgal", bias_sigma_mgal, allow_none=True)
    P_ins = _ins_prior(ins, P0)

    n_ins = ins.n_states
    n = n_ins + (sig_b is not None)
    phi = np.zeros((K - 1, n, n))
    qd = np.zeros((K - 1, n, n))
    phi[:, :n_ins, :n_ins] = ins.phi
    qd[:, :n_ins, :n_ins] = ins.qd
    p0 = np.zeros((n, n))
    p0[:n_ins, :n_ins] = P_ins
    h = _position_rows(g, n)
    if sig_b is not None:
        phi[:, -1, -1] = 1.0
        p0[-1, -1] = sig_b**2
        h[:, -1] = 1.0
    cov = information_recursion(phi, qd, h, sig_v**2 + sig_m**2, p0)
    return PcrlbResult(label="white map error (optimistic)", covariance=cov, match_start=_start(match_start, K))


def pcrlb_random_walk_2d(grad, Q_steps, P0, sigma_v: float, *, match_start: int = 0) -> PcrlbResult:
    """2-D random-walk bound (diagnostic only: not a bound for the simulated world).

    State ``dp`` (2,), ``dp_k = dp_{k-1} + w_k``, ``w_k ~ N(0, Q_steps[k])``,
    ``z_k = m(p_ins,k - dp_k) + v_k``, ``v_k ~ N(0, sigma_v^2)``.

    Parameters
    ----------
    grad : array_like, shape (K, 2)
        Map gradient at the true positions [mGal/m]; NaN rows: no measurement.
    Q_steps : array_like, shape (K, 2, 2)
        ``Q_steps[k]``: covariance of the position-error change from sample
        ``k-1`` to ``k`` [m^2] (:attr:`MatchingSample.Q_step`); ``Q_steps[0]`` is
        not used.
    P0 : array_like, shape (2, 2)
        Position error covariance at sample 0 [m^2].
    sigma_v : float
        Measurement noise standard deviation [mGal] (> 0).
    match_start : int
        First sample counted in ``pcrlb_rmse_m``.
    """
    g = np.asarray(grad, dtype=float)
    K = g.shape[0] if g.ndim == 2 else -1
    g = _check_grad(g, K)
    Q = np.asarray(Q_steps, dtype=float)
    if Q.shape != (K, 2, 2):
        raise ValueError(f"Q_steps must have shape ({K}, 2, 2), got {Q.shape}")
    sig_v = _check_sigma("sigma_v", sigma_v)
    if sig_v == 0.0:
        raise ValueError("sigma_v must be > 0")
    phi = np.broadcast_to(np.eye(2), (K - 1, 2, 2))
    cov = information_recursion(phi, Q[1:], -g, sig_v**2, np.asarray(P0, dtype=float))
    return PcrlbResult(label="2-D random walk (diagnostic)", covariance=cov, match_start=_start(match_start, K))


def _start(match_start: int, K: int) -> int:
    if not (isinstance(match_start, (int, np.integer)) and 0 <= match_start < K):
        raise ValueError(f"match_start must be an int in [0, {K}), got {match_start!r}")
    return int(match_start)
