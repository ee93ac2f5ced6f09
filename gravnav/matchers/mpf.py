r"""``mpf``: a marginalized (Rao-Blackwellized) particle filter over the whole INS error state.

State (ALGORITHM.md §2 error model, the filter's *own* belief copy, carried by the
matching samples as ``Phi_ins, Q_ins``; plus the map-error and datum states)::

    x^n = dp                       horizontal INS position error [m] (particles)
    x^l = [dv, phi, b_g, b_a,      the other 10 INS error states,
           e_map,                  the map error at the vehicle, first-order Gauss-Markov along track
                                   (``map_error_model = "gm2"``: second-order, with its rate de/ds;
                                   ``"gm3"``: third-order, Matern 5/2, with its rate and curvature;
                                   ``"field"``: the weights w of a 2-D Gaussian-correlated field of
                                   position, e_map = phi(p)^T w, below),
           b]                      the datum offset (random walk; fixed at 0 with bias = "none")

The true position is ``p = p_INS - dp``, the matching-sample measurement

.. math::

    z_k = m(p_{INS,k} - dp_k) + e_{map,k} + b_k + v_k,  \qquad v_k \sim N(0, \sigma_v^2),
    \quad \sigma_v = \sigma_g / \sqrt{\max(1, n_k)},

(``n_k`` the number of raw readings averaged into ``z_k``, else ``Delta t_k f_s``)
is nonlinear in ``x^n`` only and linear in ``x^l`` (``C = [0 ... 0, 1, 1]``), so every
particle carries a Kalman filter of ``x^l`` whose covariance ``P`` is the same for all
particles (Schön, Gustafsson & Nordlund 2005, *Marginalized particle filters for mixed
linear/nonlinear state-space models*, Algorithm 1). Per matching sample k:

1. *Time update* over the interval with the full linear-Gaussian transition
   ``x_{k} = A x_{k-1} + w``, ``A = [[A_nn, A_nl], [A_ln, A_ll]]`` (blocks of ``Phi_ins``,
   ``a = exp(-d_k / l_map)`` for the map error, 1 for the bias) and ``Q`` (``Q_ins``,
   ``sigma_map^2 (1 - a^2)``, ``q_b^2``):

   * particles: ``dp_i ~ N(A_nn dp_i + A_nl xl_i, A_nl P A_nl^T + Q_n)``;
   * their Kalman filters, with ``eta_i = dp_i,new - A_nn dp_i`` as a measurement of
     ``x^l`` (decorrelated: ``A_bar = A_ll - Q_ln Q_n^-1 A_nl``,
     ``Q_bar = Q_l - Q_ln Q_n^-1 Q_nl``, ``N = A_nl P A_nl^T + Q_n``,
     ``L = A_bar P A_nl^T N^-1``):
     ``xl_i <- A_bar xl_i + A_ln dp_i + Q_ln Q_n^-1 eta_i + L (eta_i - A_nl xl_i)``,
     ``P <- A_bar P A_bar^T + Q_bar - L N L^T``.

2. *Measurement update*: ``S = C P C^T + sigma_v^2`` (shared),
   ``nu_i = z - m(p_INS - dp_i) - C xl_i``, ``log w_i += -nu_i^2 / (2 S)``;
   ``K = P C^T / S``, ``xl_i += K nu_i``, ``P -= K S K^T``.
3. *Resample* (systematic) when ``N_eff < threshold N``, with a small roughening of
   ``dp`` (``roughening_cells`` map cells, default 0: the particles' own spread
   comes from ``P`` through step 1, so this only guards against impoverishment).
4. *Estimate*: ``p = p_INS - sum_i w_i dp_i`` and the weighted covariance of ``dp``.

Position random walk (``position_random_walk_m_sqrt_h = r``, default 0): the filter adds
``r^2 Delta t_k / 3600`` [m^2] to ``Q_n``, the position block of its INS process noise, over
each interval. The INS error model drives ``dp`` only through the velocity and attitude
errors, so over one interval ``Q_n`` is tiny and each particle's Kalman filter learns the
INS's constant biases from its own sampled increments ``eta``; resampling then thins the
ancestries those estimates rest on (path degeneracy: with the exact model on a plane map,
where one Kalman filter is exact, the cloud collapses to a quarter of the exact spread while
N_eff stays above half). A small walk keeps the increments from pinning the biases and the
ancestries diverse (``benchmarks/posterior_agreement.py``; measured in the README).

The map error as a field of position (``map_error_model = "field"``): the misfit is a
function of where the vehicle is, not of how far it has sailed. :mod:`gravnav.map_error_field`
writes the belief's Gaussian-correlated misfit (sigma, 1/e length L) as bumps on a lattice,
``e(p) = phi(p)^T w``, ``w ~ N(0, tau^2 I)``; the weights are linear states (constant in time:
``A = I``, ``Q = 0``), joined lazily as the particles reach their bumps and forgotten three
bump radii behind. The measurement row is then position-dependent: the shared ``P`` takes
``C = [0, phi(p_bar)^T, 1]`` at the cloud's weighted mean ``p_bar`` (the cloud, ~1 km, is
small against the bumps' width ``L / sqrt 2``), each particle's innovation its own
``nu_i = z - m(p_i) - phi(p_i)^T w_i - b_i``. With the positions known this is exactly
Gaussian-process regression of the misfit (``tests/test_map_error_field.py``). The
residual-based scale below widens the prior of the bumps that join after it has grown (a
field has no process noise to scale). Where a
track turns back within a correlation length of where it has been, the misfit met there
is already known; and the Gaussian correlation itself is the limit of the Markov orders,
which the along-track models only approach.

Physics gate (ALGORITHM.md §5 step 3): a particle whose position moved more than
``jump_factor v_max dt`` from its previous one is pulled back (``physics``, default on),
with ``v_max`` the larger of ``max_speed_kn`` and the INS speed over the interval (a
ship's 14 kn must not be gated by an AUV's 6).
Suitability (``suitability`` on, default off): ``log w_i += eta log(eps + A(p_i))``.
Coverage: where the map has no value at the INS position or under most particles the
filter coasts (steps 1 and 4 only) and says ``on_map = False``.

Divergence monitor: the normalized innovation squared of the weighted innovation,
``NIS_k = nu_bar^2 / (S + Var_w(nu))``, averaged over the last ``nis_window`` samples;
above ``nis_threshold`` (or when the estimated INS error leaves ``ins_gate_sigma``
standard deviations of ``P_INS``, where the truth cannot be) the filter is
re-initialized around the INS (``P_INS``) and reports ``reinitialized = True``.

Heavy-tailed likelihood (``likelihood = "student"``, default ``"gaussian"``): the
particle weights use a Student-t density of the innovation with ``nu_t =
student_dof`` degrees of freedom and the same scale ``S``,

.. math::

    \log w_i \mathrel{+}= -\frac{\nu_t + 1}{2} \log\Big(1 + \frac{\nu_i^2}{\nu_t S}\Big),

and the Kalman update of each particle's linear states is that of the Gaussian scale
mixture at its expected precision ``omega_i = min(1, (nu_t + 1) / (nu_t + nu_i^2 / S))``
(``xl_i += omega_i K nu_i``; the shared ``P`` with the posterior mean of ``omega``):
an outlier — a misfit spike, a record the grid does not resolve — moves neither the
weights nor the datum as far as a Gaussian would (Roth, Özkan & Gustafsson 2013,
*A Student's t filter for heavy tailed process and measurement noise*).

Lost by the innovations (``lost_fit_ratio``, default None = off): over the last
``lost_fit_window`` samples the residuals ``z - m`` along the filter's own estimated
track and along the INS track, window means removed, are compared
(:class:`gravnav.matchers.guard.FitTest`); a track that fits the gravity worse than
the INS by the factor, ``SS_INS / SS_fix < lost_fit_ratio``, is lost and re-initializes
the filter (the NIS monitor above rarely fires: every particle's map-error state
absorbs its own innovation).

Re-initialization (``reinit_region``): ``"ins"`` (default) redraws the particles from
``P_INS``; ``"suitability"`` from ``s^2 P_INS`` with ``s = 1 + mu_R (1 - A_bar)``,
``A_bar`` the mean suitability over the disc ``|p - p_INS| <= kappa sqrt(lambda_max(P_INS))``
(the suitability-aware search region of ALGORITHM.md §5 step 1: widest where the map
is least informative). Either way the fix of that sample is the INS with ``P_INS``.

Datum reporting: ``bias_mgal`` is NaN ("no estimate") at a fix off the map.

Residual-based tuning (covariance matching, bounded): the measurement-error model —
the gravimeter's white variance and the map error's Gauss-Markov variance (its process
noise, hence its stationary variance) — is scaled by

.. math::

    s = \mathrm{clip}\Big(\overline{\rho},\ 1,\ r_{scale,max}\Big), \qquad
    \rho_k = \frac{\sum_i w_i (z_k - m(p_i) - b_i)^2}{\sigma_{map}^2 + \sigma_v^2},

the mean over the last ``scale_window`` samples of the posterior-weighted squared
residual with the map-error state left out (the datum state in), over the
*declared* variance: its expectation is about 1 when the belief is right, more when
the map, the gravimeter or the position is worse than declared. A map worse than
the belief says (the ``mismatch`` scenario: 2 mGal over 10 km against a declared 1
mGal over 5 km) widens the likelihood instead of letting the filter become
overconfident; the declared model is the floor. The scale survives a
re-initialization (it describes the data, not the position). Neither the divergence
monitor's NIS nor the mixture likelihood of the innovations can do this: every
particle's own map-error estimate absorbs its residual, so both stay near their
declared-model values (measured: NIS means of 0.1-0.3 in both worlds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from gravnav.conventions import KNOT
from gravnav.map_error_field import GaussianFieldBasis
from gravnav.map_error_process import MAP_ERROR_MODELS, map_error_blocks, n_states
from gravnav.matchers.base import Fix, Matcher, MatcherConfig
from gravnav.matchers.bias import BIAS_BELIEF_FIELDS, bias_belief_values
from gravnav.matchers.guard import FitTest
from gravnav.matchers.particle_filter import _UNIT_DISC
from gravnav.matchers.registry import register
from gravnav.matchers.resampling import RESAMPLERS, log_sum_exp
from gravnav.sampling import MatchingSample

_N_INS = 12
_NL = _N_INS - 2 + 2  # linear states: 10 INS + map error + bias (gm2: + the map error's rate, before the bias)
FIELD = "field"  # the map error as a 2-D field of position (gravnav.map_error_field)
MPF_MAP_ERROR_MODELS = (*MAP_ERROR_MODELS, FIELD)
_FIELD_FORGET_RADII = 3.0  # the field's bumps farther than this many bump radii from the cloud are forgotten


def _sym(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + M.T)


@dataclass(frozen=True, kw_only=True)
class MpfConfig(MatcherConfig):
    """Settings of the marginalized particle filter (see the module docstring).

    Parameters
    ----------
    n_particles : int
        N [-]. Default 5000 (decision, measured on paper-sim over 30 seeds: mean NEES
        2.04 with N = 1000, 1.75 with N = 5000 at the same RMSE; fewer particles
        under-sample the posterior's tails and the reported covariance is too small).
    map_error_sigma_mgal, map_error_correlation_m : float or None
        Gauss-Markov map error: standard deviation [mGal] and correlation length along track [m].
    gravimeter_sigma_mgal : float or None
        Raw gravimeter noise per reading [mGal] (averaged over the interval).
    gravimeter_rate_hz : float or None
        Raw reading rate f_s [Hz].
    bias_sigma0_mgal, bias_prior_mgal : float or None
        Datum prior: standard deviation and mean [mGal].

    Fields marked "or None" default to the navigator's belief (ALGORITHM.md §11):
    nothing here stands in for the simulated truth.
    bias : {"none", "state"}
        Datum offset: fixed at 0, or estimated (prior ``bias_sigma0_mgal``, random walk
        ``bias_process_sigma_mgal`` per sample).
    position_random_walk_m_sqrt_h : float
        Position random walk the filter adds to its INS model [m / sqrt(h)] (module docstring). Default 0.
    resample_threshold : float
        Resample when N_eff < threshold N [-].
    roughening_cells : float
        Roughening of dp at resampling [map cells].
    physics, jump_factor, max_speed_kn :
        The jump gate of ALGORITHM.md §5 step 3.
    suitability, eta, eps_A :
        The suitability term of the weights (off by default).
    nis_window, nis_threshold : int, float
        Divergence monitor: mean NIS over the window above the threshold re-initializes.
    r_scale_max : float
        Bound of the residual-based scaling of the measurement-error model
        (gravimeter and map-error variances) [-].
    scale_window : int
        Samples of the residual ratio averaged into the scale [-]. Default 240 (4 h at
        60 s, ~37 km at 5 kn: several map-error correlation lengths; the mean of a
        correlated error's square over one correlation length is too noisy to act on.
        Measured on ``mismatch``, 10 seeds: mean NEES 3.1 with 60 samples, 2.9 with 240).
    ins_gate_sigma : float
        Re-initialize when the estimated INS error leaves this many sigma of ``P_INS`` [-].
    likelihood : {"gaussian", "student"}
        Innovation density of the weights (module docstring, heavy-tailed likelihood).
    student_dof : float
        Its degrees of freedom nu_t [-] (> 0; the larger, the closer to Gaussian).
    reinit_region : {"ins", "suitability"}
        Where a re-initialization redraws the particles: ``P_INS``, or the
        suitability-widened region ``s^2 P_INS`` (needs the maps' suitability).
    kappa, mu_R : float
        Disc radius of ``A_bar`` [sigma of P_INS] and the widening gain of ``s`` [-].
    lost_fit_ratio : float or None
        Re-initialize when ``SS_INS / SS_fix`` falls below it (module docstring); None = off.
    lost_fit_window : int
        Samples of that test [-].
    map_error_model : {"gm1", ..., "gm6", "field"}
        The map error along track: first-order Gauss-Markov (default; what the PCRLB
        assumes) or of order 2 to 6, smooth at zero lag (:func:`map_error_blocks`),
        all with the belief's sigma and 1/e length; or ``"field"``, a Gaussian-correlated
        field of 2-D position with the same sigma and 1/e length (module docstring). A band-limited misfit (a satellite
        model's omitted short wavelengths, a Gaussian-correlated simulated error)
        barely changes over one interval; the first-order model lets it wander
        ``sigma sqrt(2 d / L)`` per interval, and each particle's map-error state then
        absorbs part of what its position should explain (:mod:`gravnav.map_error_process`).
    """

    n_particles: int = 5000
    map_error_sigma_mgal: float | None = None
    map_error_correlation_m: float | None = None
    gravimeter_sigma_mgal: float | None = None
    gravimeter_rate_hz: float | None = None
    bias: str = "none"
    bias_sigma0_mgal: float | None = None
    bias_prior_mgal: float | None = None
    bias_process_sigma_mgal: float = 0.05
    position_random_walk_m_sqrt_h: float = 0.0
    resample_threshold: float = 0.5
    roughening_cells: float = 0.0
    physics: bool = True
    jump_factor: float = 1.2
    max_speed_kn: float = 6.0
    suitability: bool = False
    eta: float = 0.45
    eps_A: float = 0.02
    nis_window: int = 20
    nis_threshold: float = 9.0
    r_scale_max: float = 25.0
    scale_window: int = 240
    ins_gate_sigma: float = 5.0
    likelihood: str = "gaussian"
    student_dof: float = 4.0
    reinit_region: str = "ins"
    kappa: float = 3.0
    mu_R: float = 1.0
    lost_fit_ratio: float | None = None
    lost_fit_window: int = 24
    map_error_model: str = "gm1"

    belief_fields: ClassVar[tuple[str, ...]] = (
        "map_error_sigma_mgal", "map_error_correlation_m", "gravimeter_sigma_mgal", "gravimeter_rate_hz",
        *BIAS_BELIEF_FIELDS,
    )

    @classmethod
    def belief_values(cls, belief) -> dict:
        return {
            "map_error_sigma_mgal": belief.map_error_sigma_mgal,
            "map_error_correlation_m": belief.map_error_correlation_m,
            "gravimeter_sigma_mgal": belief.gravimeter_sigma_mgal,
            "gravimeter_rate_hz": belief.gravimeter_rate_hz,
            **bias_belief_values(belief),
        }

    def __post_init__(self):
        def need(ok, field, what):
            if not ok:
                raise ValueError(f"{field} must be {what}, got {getattr(self, field)!r}")

        need(isinstance(self.n_particles, int) and self.n_particles >= 2, "n_particles", "an integer >= 2")
        for f in ("map_error_sigma_mgal", "map_error_correlation_m", "gravimeter_sigma_mgal", "gravimeter_rate_hz",
                  "bias_sigma0_mgal", "jump_factor", "max_speed_kn", "nis_threshold", "eps_A", "student_dof",
                  "kappa"):
            v = getattr(self, f)
            need(v is None and f in self.belief_fields or v is not None and math.isfinite(v) and v > 0, f, "> 0")
        need(self.bias_prior_mgal is None or math.isfinite(self.bias_prior_mgal), "bias_prior_mgal", "finite")
        for f in ("bias_process_sigma_mgal", "position_random_walk_m_sqrt_h", "roughening_cells", "eta", "mu_R"):
            need(math.isfinite(getattr(self, f)) and getattr(self, f) >= 0, f, ">= 0")
        need(self.bias in ("none", "state"), "bias", "'none' or 'state'")
        need(self.likelihood in ("gaussian", "student"), "likelihood", "'gaussian' or 'student'")
        need(self.lost_fit_ratio is None or math.isfinite(self.lost_fit_ratio) and self.lost_fit_ratio > 0,
             "lost_fit_ratio", "> 0 or None")
        need(isinstance(self.lost_fit_window, int) and self.lost_fit_window >= 2, "lost_fit_window", "an integer >= 2")
        need(self.reinit_region in ("ins", "suitability"), "reinit_region", "'ins' or 'suitability'")
        need(self.map_error_model in MPF_MAP_ERROR_MODELS, "map_error_model", f"one of {MPF_MAP_ERROR_MODELS}")
        need(0 <= self.resample_threshold <= 1, "resample_threshold", "in [0, 1]")
        need(isinstance(self.nis_window, int) and self.nis_window >= 2, "nis_window", "an integer >= 2")
        need(self.r_scale_max >= 1, "r_scale_max", ">= 1")
        need(isinstance(self.scale_window, int) and self.scale_window >= 1, "scale_window", "an integer >= 1")


@register
class MarginalizedParticleFilter(Matcher):
    """Marginalized particle filter over the whole INS error state, the map error and the datum (gravnav's own)."""

    name = "mpf"
    config_type = MpfConfig

    def __init__(self, config: MpfConfig, maps, rng: np.random.Generator):
        super().__init__(config, maps, rng)
        self._map = maps.finest if hasattr(maps, "finest") else maps
        suit = maps.suitability[-1] if hasattr(maps, "suitability") else None
        self._suit = suit if config.suitability else None
        self._region_suit = suit if config.reinit_region == "suitability" else None
        if config.reinit_region == "suitability" and suit is None:
            raise ValueError("reinit_region = 'suitability' needs maps with a suitability layer (a MultiScaleMap)")
        self._resample = RESAMPLERS["systematic"]
        self._is_field = config.map_error_model == FIELD
        self._ie = _N_INS - 2  # index of e_map among them (the datum is the last)
        self._set_map_error_states(0 if self._is_field else n_states(config.map_error_model))

    def _set_map_error_states(self, n_e: int) -> None:
        """The number of map-error states (the field's grows as bumps join) and the along-track row ``C``."""
        self._ne = n_e
        self._nl = _NL - 1 + n_e  # linear states
        self._C = np.zeros(self._nl)
        if not self._is_field:
            self._C[self._ie] = 1.0
        self._C[-1] = 1.0

    # ------------------------------------------------------------------ init
    def _initialize(self, sample: MatchingSample, P0_ins: np.ndarray | None, spread: float = 1.0) -> None:
        """Particles from the INS error prior (``spread^2`` times it: the re-initialization region)."""
        cfg = self.config
        N = cfg.n_particles
        P_ins = np.asarray(sample.P_ins, dtype=float)
        if P0_ins is None:  # no full prior: the position block from P_INS, the rest uncorrelated and small
            P0_ins = np.zeros((_N_INS, _N_INS))
            P0_ins[:2, :2] = P_ins
            P0_ins[2:, 2:] = np.diag(np.full(_N_INS - 2, 1e-12))
        if spread != 1.0:
            P0_ins = np.asarray(P0_ins, dtype=float) * spread**2
        Pnn, Pnl, Pll = P0_ins[:2, :2], P0_ins[:2, 2:], P0_ins[2:, 2:]
        if self._is_field:  # a fresh field: its bumps join as the particles reach them
            self._field = GaussianFieldBasis(cfg.map_error_sigma_mgal, cfg.map_error_correlation_m)
            self._set_map_error_states(0)
        Lc = np.linalg.cholesky(_sym(Pnn) + 1e-9 * np.eye(2))
        dp = self.rng.standard_normal((N, 2)) @ Lc.T
        G = np.linalg.solve(Pnn + 1e-9 * np.eye(2), Pnl).T  # (10, 2): E[x_ins_rest | dp] = G dp
        self._xl = np.zeros((N, self._nl))
        self._xl[:, : _N_INS - 2] = dp @ G.T
        P = np.zeros((self._nl, self._nl))
        P[: _N_INS - 2, : _N_INS - 2] = _sym(Pll - G @ Pnl)
        e = slice(self._ie, self._ie + self._ne)
        if not self._is_field:
            P[e, e] = map_error_blocks(cfg.map_error_model, cfg.map_error_sigma_mgal**2 * self._r_scale,
                                       cfg.map_error_correlation_m, 0.0)[2]
        P[-1, -1] = cfg.bias_sigma0_mgal**2 if cfg.bias == "state" else 1e-12
        if cfg.bias == "state":
            self._xl[:, -1] = cfg.bias_prior_mgal
        self._P = P
        self._dp = dp
        self._log_w = np.full(N, -math.log(N))
        self._nis: list[float] = []

    def reset(self, sample: MatchingSample) -> Fix:
        self._r_scale = 1.0
        self._ratio: list[float] = []  # the residual ratios of the recent samples
        self._initialize(sample, sample.P_ins_full)
        self._reinits = 0
        self._fit = FitTest(self.config.lost_fit_window)
        return self._update_and_fix(sample)

    # ------------------------------------------------------------------ steps
    def _blocks(self, sample: MatchingSample):
        cfg = self.config
        Phi = sample.Phi_ins if sample.Phi_ins is not None else np.eye(_N_INS)
        Qi = sample.Q_ins if sample.Q_ins is not None else np.zeros((_N_INS, _N_INS))
        d = float(np.hypot(*np.asarray(sample.delta_s, dtype=float)))
        if self._is_field:  # a field of position: constant in time
            Phi_e, Q_e = np.eye(self._ne), np.zeros((self._ne, self._ne))
        else:
            Phi_e, Q_e, _ = map_error_blocks(cfg.map_error_model, cfg.map_error_sigma_mgal**2 * self._r_scale,
                                             cfg.map_error_correlation_m, d)
        e = slice(2 + self._ie, 2 + self._ie + self._ne)
        A = np.zeros((2 + self._nl, 2 + self._nl))
        A[:_N_INS, :_N_INS] = Phi
        A[e, e] = Phi_e
        A[-1, -1] = 1.0
        Q = np.zeros_like(A)
        Q[:_N_INS, :_N_INS] = Qi
        Q[e, e] = Q_e
        Q[-1, -1] = cfg.bias_process_sigma_mgal**2 if cfg.bias == "state" else 0.0
        if cfg.position_random_walk_m_sqrt_h > 0:  # the position random walk (module docstring)
            Q[:2, :2] += np.eye(2) * cfg.position_random_walk_m_sqrt_h**2 * max(float(sample.dt), 0.0) / 3600.0
        return A, _sym(Q)

    def _time_update(self, sample: MatchingSample) -> int:
        cfg = self.config
        A, Q = self._blocks(sample)
        Ann, Anl, Aln, All = A[:2, :2], A[:2, 2:], A[2:, :2], A[2:, 2:]
        Qn, Qnl, Qln, Ql = Q[:2, :2], Q[:2, 2:], Q[2:, :2], Q[2:, 2:]
        Qn = Qn + 1e-6 * np.eye(2)  # [m^2] keeps Q_n invertible over zero-length intervals
        P = self._P
        N_cov = _sym(Anl @ P @ Anl.T + Qn)
        mean = self._dp @ Ann.T + self._xl @ Anl.T
        L_chol = np.linalg.cholesky(N_cov)
        new_dp = mean + self.rng.standard_normal(self._dp.shape) @ L_chol.T
        n_clip = 0
        if cfg.physics:
            # the true position moves by delta_s - (dp_new - dp); pull back jumps beyond the gate
            # v_max: the configured limit, or the INS's own speed over the interval if faster (a ship at 14 kn)
            ds = np.asarray(sample.delta_s, dtype=float)
            v_max = max(cfg.max_speed_kn * KNOT, float(np.hypot(*ds)) / max(float(sample.dt), 1e-9))
            r_max = cfg.jump_factor * v_max * float(sample.dt)
            move = ds[None, :] - (new_dp - self._dp)
            dist = np.hypot(move[:, 0], move[:, 1])
            over = dist > r_max
            if over.any():
                move[over] *= (r_max / dist[over])[:, None]
                new_dp[over] = self._dp[over] + ds[None, :] - move[over]
                n_clip = int(over.sum())
        eta = new_dp - self._dp @ Ann.T
        Qn_inv = np.linalg.inv(Qn)
        D = Qln @ Qn_inv  # (12, 2)
        A_bar = All - D @ Anl
        Q_bar = _sym(Ql - D @ Qnl)
        Lg = A_bar @ P @ Anl.T @ np.linalg.inv(N_cov)
        if self._is_field:  # the field's block of A_bar is the identity and uncoupled: O(N n) instead of O(N n^2)
            r = np.r_[: self._ie, self._nl - 1]
            xr = self._xl[:, r]
            inn = eta - xr @ Anl[:, r].T
            xl = self._xl + inn @ Lg.T
            xl[:, r] += xr @ (A_bar[np.ix_(r, r)] - np.eye(r.size)).T + self._dp @ Aln[r].T + eta @ D[r].T
            self._xl = xl
        else:
            self._xl = (self._xl @ A_bar.T + self._dp @ Aln.T + eta @ D.T + (eta - self._xl @ Anl.T) @ Lg.T)
        self._P = _sym(A_bar @ P @ A_bar.T + Q_bar - Lg @ N_cov @ Lg.T)
        self._dp = new_dp
        return n_clip

    def _update_and_fix(self, sample: MatchingSample, n_clip: int = 0) -> Fix:
        cfg = self.config
        p_ins = np.asarray(sample.p_ins, dtype=float)
        pos = p_ins[None, :] - self._dp
        m = self._map.interp(pos)
        finite = np.isfinite(m)
        on_map = bool(np.isfinite(self._map.interp(p_ins))) and finite.mean() >= 0.5
        diag: dict = {"on_map": on_map, "reinitialized": False, "resampled": False, "physics_clipped": n_clip,
                      "diverged": False}
        updated = False
        field_row = None
        if math.isfinite(float(sample.z)) and on_map:
            if self._is_field:
                field_row = self._field_rows(pos, finite)
            updated = self._measurement_update(sample, pos, m, finite, diag, field_row)
        w = np.exp(self._log_w)
        n_eff = float(1.0 / np.dot(w, w))
        if updated and n_eff < cfg.resample_threshold * cfg.n_particles:
            w = self._resample_particles(w)
            diag["resampled"] = True
        mean_dp = w @ self._dp
        d = self._dp - mean_dp
        cov = _sym((d * w[:, None]).T @ d)
        nis_mean = float(np.mean(self._nis)) if self._nis else float("nan")
        if self._lost(sample, mean_dp, nis_mean):
            self._initialize(sample, sample.P_ins_full, self._reinit_spread(sample))  # re-initialize around the INS
            self._fit.reset()
            self._reinits += 1
            mean_dp, cov = np.zeros(2), np.asarray(sample.P_ins, dtype=float).copy()
            diag["reinitialized"] = True
        xl_mean = w @ self._xl if not diag["reinitialized"] else np.zeros(self._nl)
        if not self._is_field:
            map_error = float(xl_mean[self._ie])
        elif field_row is not None and not diag["reinitialized"]:
            map_error = float(field_row[1] @ xl_mean[self._ie + field_row[0]])
        else:
            map_error = float("nan")
        diag.update(n_eff=n_eff, nis_mean=nis_mean, r_scale=self._r_scale, map_error_mgal=map_error,
                    reinitializations=self._reinits)
        if cfg.bias == "state":  # an estimate only on the map (module docstring, datum reporting)
            diag["bias_mgal"] = float(xl_mean[-1]) if on_map else float("nan")
            diag["bias_sigma_mgal"] = float(math.sqrt(max(self._P[-1, -1], 0.0)))
        return Fix(k=sample.k, t=sample.t, position=p_ins - mean_dp, covariance=cov, matched=True, diagnostics=diag)

    def _field_rows(self, pos: np.ndarray, finite: np.ndarray):
        """The field's bumps near the cloud, joined to the state if new: (their indices, the row at the cloud's
        mean, the rows of every particle).

        The shared covariance ``P`` takes one row, ``phi`` at the cloud's weighted mean; each particle's
        innovation its own ``phi(p_i)`` (the cloud is small against the bumps' width: 1-2 km against ~29 km).
        """
        field = self._field
        inside = pos[finite]
        added = field.activate(inside)
        if added:  # new bumps: prior tau^2 * r_scale, independent of everything, inserted before the datum
            at = self._ie + self._ne
            self._xl = np.insert(self._xl, [at] * added, 0.0, axis=1)
            P = np.insert(np.insert(self._P, [at] * added, 0.0, axis=0), [at] * added, 0.0, axis=1)
            new = np.arange(at, at + added)
            P[new, new] = field.weight_variance * self._r_scale
            self._P = P
            self._set_map_error_states(self._ne + added)
        w = np.exp(self._log_w - log_sum_exp(self._log_w))
        centre = w @ pos if finite.all() else inside.mean(0)
        keep = field.forget(centre, _FIELD_FORGET_RADII * field.radius_m)
        if keep.size < self._ne:  # bumps left far behind: marginalized out of the state
            cols = np.r_[: self._ie, self._ie + keep, self._nl - 1]
            self._xl = self._xl[:, cols]
            self._P = self._P[np.ix_(cols, cols)]
            self._set_map_error_states(keep.size)
        reach = float(np.sqrt(((inside - centre) ** 2).sum(1).max()))
        index = field.local(centre, reach)
        return index, field.rows(centre, index)[0], field.rows(pos, index)

    def _measurement_update(self, sample: MatchingSample, pos, m, finite, diag: dict, field_row=None) -> bool:
        """Step 2 (weights, the particles' Kalman filters, the NIS monitor, the scale); False if degenerate."""
        cfg = self.config
        z = float(sample.z)
        n_avg = sample.n_z if sample.n_z else float(sample.dt) * cfg.gravimeter_rate_hz  # readings in the mean
        sigma_v2 = cfg.gravimeter_sigma_mgal**2 / max(1.0, float(n_avg))
        if field_row is None:
            C = self._C
            predicted = self._xl @ C
        else:  # the field's row at the cloud for P, each particle's own for its innovation
            index, row, rows = field_row
            C = self._C.copy()
            C[self._ie + index] = row
            predicted = np.einsum("nj,nj->n", rows, self._xl[:, self._ie + index]) + self._xl[:, -1]
        S = float(C @ self._P @ C) + sigma_v2 * self._r_scale
        nu = np.where(finite, z - np.where(finite, m, 0.0) - predicted, 0.0)
        if cfg.likelihood == "student":
            q = nu * nu / S
            loglik = -0.5 * (cfg.student_dof + 1.0) * np.log1p(q / cfg.student_dof)
            omega = np.minimum(1.0, (cfg.student_dof + 1.0) / (cfg.student_dof + q))
        else:
            loglik, omega = -0.5 * nu * nu / S, None
        loglik = np.where(finite, loglik, -np.inf)
        if self._suit is not None and cfg.eta > 0:
            A_p = np.nan_to_num(np.clip(self._suit.interp(pos), 0.0, 1.0), nan=0.0)
            loglik = loglik + cfg.eta * np.log(cfg.eps_A + A_p)
        log_w = self._log_w + loglik
        lse = log_sum_exp(log_w)
        if not np.isfinite(lse):
            diag["diverged"] = True
            return False
        w_prior = np.exp(self._log_w - log_sum_exp(self._log_w))
        nu_bar = float(w_prior @ nu)
        var_nu = float(w_prior @ (nu - nu_bar) ** 2)
        nis = nu_bar * nu_bar / (S + var_nu)  # under the model in force (the monitor)
        self._nis = [*self._nis, nis][-cfg.nis_window :]
        self._log_w = log_w - lse
        self._adapt_scale(z, m, finite, sigma_v2)
        K = self._P @ C / S
        gain = nu if omega is None else omega * nu
        self._xl = self._xl + gain[:, None] * K[None, :]
        shrink = 1.0 if omega is None else float(np.exp(self._log_w) @ omega)
        self._P = _sym(self._P - shrink * np.outer(K, K) * S)
        diag["nis"] = nis
        return True

    def _resample_particles(self, w: np.ndarray) -> np.ndarray:
        """Step 3: systematic resampling (and the optional roughening); returns the uniform weights."""
        cfg = self.config
        N = cfg.n_particles
        idx = self._resample(w, self.rng)
        self._dp = self._dp[idx]
        self._xl = self._xl[idx]
        if cfg.roughening_cells > 0:
            self._dp = self._dp + cfg.roughening_cells * self._map.cell_size * self.rng.standard_normal(self._dp.shape)
        self._log_w = np.full(N, -math.log(N))
        return np.full(N, 1.0 / N)

    def _lost(self, sample: MatchingSample, mean_dp: np.ndarray, nis_mean: float) -> bool:
        """The divergence monitors: the estimate left ``ins_gate_sigma`` of ``P_INS``, the mean NIS is too high,
        or (``lost_fit_ratio``) the estimated track fits the gravity worse than the INS track."""
        cfg = self.config
        P_ins = np.asarray(sample.P_ins, dtype=float)
        if cfg.lost_fit_ratio is not None:
            p_ins = np.asarray(sample.p_ins, dtype=float)
            m = self._map.interp(np.stack([p_ins - mean_dp, p_ins]))
            self._fit.push(float(sample.z), float(m[0]), float(m[1]))
            n, gain = self._fit.gain()
            if n >= math.ceil(cfg.lost_fit_window / 2) and gain < cfg.lost_fit_ratio:
                return True
        try:  # the INS bounds the truth: an estimate far outside P_INS has left the plausible region
            outside = float(mean_dp @ np.linalg.solve(P_ins, mean_dp)) > cfg.ins_gate_sigma**2
        except np.linalg.LinAlgError:
            outside = False
        return outside or (len(self._nis) >= cfg.nis_window and nis_mean > cfg.nis_threshold)

    def _reinit_spread(self, sample: MatchingSample) -> float:
        """``s = 1 + mu_R (1 - A_bar)`` over the disc of ``kappa`` sigma of ``P_INS`` (1 with ``reinit_region = "ins"``)."""
        if self._region_suit is None:
            return 1.0
        P = np.asarray(sample.P_ins, dtype=float)
        lam = float(np.linalg.eigvalsh(_sym(P))[-1])
        disc = np.asarray(sample.p_ins, dtype=float) + self.config.kappa * math.sqrt(max(lam, 0.0)) * _UNIT_DISC
        a = self._region_suit.interp(disc)
        a = a[np.isfinite(a)]
        A_bar = float(np.clip(a, 0.0, 1.0).mean()) if a.size else 0.0
        return 1.0 + self.config.mu_R * (1.0 - A_bar)

    def _adapt_scale(self, z: float, m: np.ndarray, finite: np.ndarray, sigma_v2: float) -> None:
        """Covariance matching of the measurement-error scale over the recent samples (module docstring)."""
        cfg = self.config
        w_post = np.exp(self._log_w)
        r = np.where(finite, z - np.where(finite, m, 0.0) - self._xl[:, -1], 0.0)
        self._ratio.append(float(w_post @ (r * r)) / (cfg.map_error_sigma_mgal**2 + sigma_v2))
        self._ratio = self._ratio[-cfg.scale_window :]
        self._r_scale = float(np.clip(np.mean(self._ratio), 1.0, cfg.r_scale_max))

    def step(self, sample: MatchingSample) -> Fix:
        n_clip = self._time_update(sample)
        return self._update_and_fix(sample, n_clip)
