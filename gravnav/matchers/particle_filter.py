"""PC-MAPF-GM, the paper's particle filter, and its ablations (ALGORITHM.md §5, §6).

One implementation, :class:`ParticleFilter`, with three ablation switches (Table 4);
four registered names differ only in the switches' defaults:

=============== ============= ============ ========= ===================================
name            suitability   multiscale   physics   what it is
=============== ============= ============ ========= ===================================
``pf``          off           off (S = 1)  off       standard single-scale bootstrap PF
``pf+suit``     on            off          off       + search region and A-term
``pf+suit+ms``  on            on (S = 3)   off       + multi-scale residual
``pc-mapf-gm``  on            on           on        + physics (jump limit, D_p term)
=============== ============= ============ ========= ===================================

State
-----
``N`` particles: positions ``p^(i)`` (N, 2) [m], normalized log-weights (N,), the
ancestry-preserving history of the last ``L`` positions (ring buffer (L, N, 2),
copied with the particle on resampling by one index gather) and, per scale, the map
values along that history (ring buffers (L, N)) with their running sums of squares,
so a step interpolates only the new positions and evaluates
``sum_j f_j (z_j - m_ij)^2 = sum_j f_j z_j^2 - 2 (f z) . m_i + sum_j f_j m_ij^2`` with
one matrix-vector product per scale (``f`` the finite-z mask; the sums of squares are
recomputed exactly every L steps).

Per matching sample k (ALGORITHM.md §5)
---------------------------------------
1. *Search region* (``suitability`` on): ``R_INS = kappa sqrt(lambda_max(P_INS,k))``,
   ``A_bar = mean of A over the disc |p - p_INS,k| <= R_INS`` (average of A at 64
   fixed sunflower-pattern points of the disc, off-map points skipped; 0 if none),
   ``R_k = R_INS (1 + mu_R (1 - A_bar))``; particles with ``|p - p_INS,k| > R_k``
   are regenerated uniformly inside that disc.
2. *Propagate*: ``p_k = p_{k-1} + Delta s_k + w_k``, ``w_k ~ N(0, Q_k)``,
   ``Q_k = sample.Q_step`` (one-interval change of the INS error, not the growth of P_INS).
3. *Physics* (``physics`` on): with ``r_max = jump_factor v_max dt``, a particle with
   ``|p_k - p_{k-1}| > r_max`` is pulled back onto that circle:
   ``p_k = p_{k-1} + r_max (p_k - p_{k-1}) / |p_k - p_{k-1}|``.
4. *Residuals* per scale s: ``z^(s)`` is the measured sequence low-passed along
   track with ``sigma_samples = sigma_s cell / spacing`` (spacing = mean
   ``speed dt`` over the window; :func:`gravnav.maps.pyramid.lowpass_sequence` over
   the last ``4 L`` samples, or all of them while fewer).
   ``D_g = mean_j (z^(s)_j - m_s(p_j))^2`` along the particle's own history, the mean over the samples with finite z (``bias="mean"``:
   the window mean of ``z^(s) - m_s`` is removed first, i.e. ``D_g`` is the residual
   variance); ``D_p = (Delta z^(s)_k - Delta m_s,k)^2`` with ``Delta`` the change
   from sample k-1 to k [mGal^2] (``physics`` on; 0 when either z is missing);
   ``D_ms = sum_s beta_s (D_g + lambda_p D_p)``, beta fixed or
   ``beta_s = A_bar(s) / sum_r A_bar(r)`` ("adaptive"; uniform if all are 0).
5. *Weights*: ``log w~ = log w_{k-1} - D_ms / (2 sigma_g^2) + eta log(eps_A + A(p_k))``
   (A-term when ``suitability`` on), normalized in the log domain.
6. *Resample* with ``resampler`` (systematic) when ``N_eff = 1 / sum w^2 < threshold N``;
   roughen the current positions with ``xi ~ N(0, sigma_r^2 I)``,
   ``sigma_r = sigma_r0 (1 + (1 - A(p_k)))`` (``sigma_r = sigma_r0`` with
   ``suitability`` off), ``sigma_r0 = roughening_sigma0_cells`` x the map cell.
7. *Estimate*: weighted mean and covariance of the particles.

As in the paper, the window likelihood is multiplied into the weights at every step,
so each measurement is used up to L times (ALGORITHM.md §5 note).

Decisions beyond the text
-------------------------
* Matching starts at the L-th sample (``window`` samples incl. the reset one). Before
  that the particles (drawn from ``N(p_INS,0, P_INS,0)`` at reset) are only
  propagated (steps 2-3); the fix is the INS position with ``P_INS``, ``matched=False``
  (the diagnostics still report the search radius and ``A_bar``).
* Step 1's region is the disc at time k, so regeneration is applied to the
  propagated (and physics-limited) particles, before the residuals. A regenerated
  particle's whole history is translated with it (a rigidly shifted track), its
  window map values are recomputed, and it starts from the average weight ``1/N``.
* Roughening moves only the current position (the history is the ancestry); the
  map values of that last slot are re-interpolated.
* A particle whose window (or current position) has any map value NaN is off the
  map: weight zero (``log w = -inf``). If every particle is off the map or the
  weights are degenerate, the cloud is redrawn from ``N(p_hat_{k-1} + Delta s_k,
  C_{k-1} + Q_k + sigma_r0^2 I)``, those outside ``R_k`` regenerated inside it,
  weights uniform; the fix is the INS-propagated estimate, ``diverged=True``.
* A window with no finite z leaves the weights unchanged, and so does a step where
  fewer than half of the particles have map values under their whole window, or the
  map has no value at the INS position (a coverage gap: weighting only the covered
  particles would drag the cloud onto the gap's edge and hold it there); the filter
  coasts on the INS increments there and reports ``on_map=False``.
* The search region, ``A_bar`` and the A-term use the finest scale's suitability;
  A is clipped to [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gravnav.conventions import KNOT
from gravnav.matchers.bias import BIAS_MODES, BiasEstimator

#: Below this fraction of particles with a finite likelihood the filter coasts (coverage gap).
_MIN_COVERED_FRACTION = 0.5
from gravnav.matchers.base import Fix, Matcher, MatcherConfig
from gravnav.matchers.registry import register
from gravnav.matchers.resampling import RESAMPLERS, get_resampler, log_sum_exp
from gravnav.sampling import MatchingSample

from gravnav.maps.pyramid import lowpass_sequence


#: Points of the unit disc used to average A over the search disc (sunflower pattern).
_N_DISC = 64
#: Interpolation chunk size [points] (bounds temporary memory at large N x L).
_CHUNK = 1 << 16
#: Length of the measured-sequence buffer the along-track low-pass runs over [windows].
_Z_BUFFER_WINDOWS = 4


def _unit_disc_points(n: int = _N_DISC) -> np.ndarray:
    k = np.arange(n) + 0.5
    r = np.sqrt(k / n)
    th = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.sin(th), r * np.cos(th)], axis=-1)


_UNIT_DISC = _unit_disc_points()


# --------------------------------------------------------------------- config
@dataclass(frozen=True, kw_only=True)
class ParticleFilterConfig(MatcherConfig):
    """Configuration of the PC-MAPF-GM particle filter (ALGORITHM.md §5); defaults = the paper's method.

    Parameters
    ----------
    n_particles : int
        Number of particles N [-].
    window : int
        Sequence length L [matching samples], >= 2.
    kappa : float
        Confidence coefficient of the INS search radius [-].
    mu_R : float
        Suitability-based expansion of the search radius [-].
    jump_factor : float
        Allowed one-step move as a multiple of ``v_max dt`` [-].
    max_speed_kn : float
        Maximum vehicle speed v_max [kn].
    lambda_p : float
        Weight of the along-track consistency residual D_p [-].
    beta : tuple of float or "adaptive"
        Scale weights, coarse .. fine, summing to 1 [-]; one per scale when
        ``multiscale`` (ignored otherwise: S = 1, beta = 1).
    sigma_g_mgal : float
        Equivalent measurement standard deviation sigma_g [mGal].
    eta : float
        Suitability regulation exponent [-].
    eps_A : float
        Suitability floor inside the log [-], > 0.
    resample_threshold : float
        Resample when ``N_eff < resample_threshold N`` [-] (0.5: N_th = N/2).
    roughening_sigma0_cells : float
        Roughening sigma_r0 [map cells].
    resampler : str
        Resampling scheme (see :data:`gravnav.matchers.resampling.RESAMPLERS`).
    suitability : bool
        Step 1 (search region) and the A-term of step 5.
    multiscale : bool
        All pyramid scales (S = 3) instead of the finest only.
    physics : bool
        Step 3 (jump limit) and the D_p term.
    bias : {"none", "mean", "state"}
        Datum offset (ALGORITHM.md §9): "mean" removes the window mean of ``z - m``
        per particle before D_g; "state" carries an estimate ``b ~ N(b_hat, P)``
        (``bias.py``) as a prior on each particle's window offset ``r_i = mean_j
        (z_j - m_ij)``: ``D_g = D_g,centered + (r_i - b_hat)^2 / (1 + n P /
        sigma_g^2)`` (mean removal while P is large, a known offset once it is
        small), with b updated after each sample with
        the weighted mean residual of the particles at the current sample,
        ``r = sum_i w_i (z_k - m(p_i))``, variance ``R = sigma_g^2 + sum_i w_i
        (z_k - m(p_i) - r)^2`` (the cloud's spread carries the position
        uncertainty).
    bias_sigma0_mgal, bias_process_sigma_mgal : float
        Prior sigma and random walk per sample of the "state" bias [mGal].
    """

    n_particles: int = 200
    window: int = 60
    kappa: float = 3.0
    mu_R: float = 1.0
    jump_factor: float = 1.2
    max_speed_kn: float = 6.0
    lambda_p: float = 1.2
    beta: tuple[float, ...] | str = (0.2, 0.3, 0.5)
    sigma_g_mgal: float = 0.5
    eta: float = 0.45
    eps_A: float = 0.02
    resample_threshold: float = 0.5
    roughening_sigma0_cells: float = 0.5
    resampler: str = "systematic"
    suitability: bool = True
    multiscale: bool = True
    physics: bool = True
    bias: str = "none"
    bias_sigma0_mgal: float = 10.0
    bias_process_sigma_mgal: float = 0.05

    def __post_init__(self):
        def need(ok, field, what):
            if not ok:
                raise ValueError(f"{field} must be {what}, got {getattr(self, field)!r}")

        for f in ("n_particles", "window"):
            v = getattr(self, f)
            need(isinstance(v, (int, np.integer)) and not isinstance(v, bool), f, "an integer")
        for f in ("kappa", "mu_R", "jump_factor", "max_speed_kn", "lambda_p", "sigma_g_mgal", "eta", "eps_A",
                  "resample_threshold", "roughening_sigma0_cells"):
            v = getattr(self, f)
            need(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v),
                 f, "a finite number")
        need(self.n_particles >= 1, "n_particles", ">= 1")
        need(self.window >= 2, "window", ">= 2 [samples]")
        need(self.kappa > 0, "kappa", "> 0")
        need(self.mu_R >= 0, "mu_R", ">= 0")
        need(self.jump_factor > 0, "jump_factor", "> 0")
        need(self.max_speed_kn > 0, "max_speed_kn", "> 0 [kn]")
        need(self.lambda_p >= 0, "lambda_p", ">= 0")
        need(self.sigma_g_mgal > 0, "sigma_g_mgal", "> 0 [mGal]")
        need(self.eta >= 0, "eta", ">= 0")
        need(self.eps_A > 0, "eps_A", "> 0")
        need(0 <= self.resample_threshold <= 1, "resample_threshold", "in [0, 1]")
        need(self.roughening_sigma0_cells >= 0, "roughening_sigma0_cells", ">= 0 [cells]")
        need(self.resampler in RESAMPLERS, "resampler", f"one of {sorted(RESAMPLERS)}")
        for f in ("suitability", "multiscale", "physics"):
            need(isinstance(getattr(self, f), (bool, np.bool_)), f, "a bool")
        need(self.bias in BIAS_MODES, "bias", f"one of {BIAS_MODES}")
        BiasEstimator(self.bias_sigma0_mgal, self.bias_process_sigma_mgal)  # validates both
        if isinstance(self.beta, str):
            need(self.beta == "adaptive", "beta", "'adaptive' or a sequence of weights")
        else:
            try:
                b = tuple(float(x) for x in self.beta)
            except TypeError:
                raise ValueError(f"beta must be 'adaptive' or a sequence of weights, got {self.beta!r}") from None
            need(len(b) >= 1 and all(x >= 0 for x in b), "beta", "non-negative weights")
            need(abs(sum(b) - 1.0) <= 1e-6, "beta", "weights summing to 1")
            object.__setattr__(self, "beta", b)


@dataclass(frozen=True, kw_only=True)
class StandardPFConfig(ParticleFilterConfig):
    """``pf``: the standard single-scale bootstrap PF (every switch off)."""

    suitability: bool = False
    multiscale: bool = False
    physics: bool = False


@dataclass(frozen=True, kw_only=True)
class SuitabilityPFConfig(ParticleFilterConfig):
    """``pf+suit``: the standard PF with the search region and the A-term."""

    suitability: bool = True
    multiscale: bool = False
    physics: bool = False


@dataclass(frozen=True, kw_only=True)
class SuitabilityMultiscalePFConfig(ParticleFilterConfig):
    """``pf+suit+ms``: ``pf+suit`` with the multi-scale residual."""

    suitability: bool = True
    multiscale: bool = True
    physics: bool = False


# ------------------------------------------------------------ pure functions
def search_radius(P_ins, kappa: float, mu_R: float, A_bar: float) -> tuple[float, float]:
    """``(R_INS, R_k)`` [m]: ``R_INS = kappa sqrt(lambda_max(P))``, ``R_k = R_INS (1 + mu_R (1 - A_bar))``."""
    P = np.asarray(P_ins, dtype=float)
    a, b, d = P[0, 0], 0.5 * (P[0, 1] + P[1, 0]), P[1, 1]
    lam = 0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b)
    r_ins = kappa * math.sqrt(max(lam, 0.0))
    return r_ins, r_ins * (1.0 + mu_R * (1.0 - A_bar))


def physics_pullback(p_prev: np.ndarray, p_new: np.ndarray, r_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Pull moves longer than ``r_max`` [m] back onto the circle of radius ``r_max`` around ``p_prev``.

    Returns
    -------
    p : ndarray, shape (N, 2)
        Limited positions [m].
    clipped : ndarray of bool, shape (N,)
        The particles that were pulled back.
    """
    d = p_new - p_prev
    dist = np.hypot(d[:, 0], d[:, 1])
    clipped = dist > r_max
    if not clipped.any():
        return p_new, clipped
    p = p_new.copy()
    p[clipped] = p_prev[clipped] + d[clipped] * (r_max / dist[clipped])[:, None]
    return p, clipped


def uniform_in_disc(center, radius: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform in the disc of ``radius`` [m] around ``center`` (2,) [m]."""
    u = rng.random((n, 2))
    r = radius * np.sqrt(u[:, 0])
    th = 2.0 * math.pi * u[:, 1]
    return np.asarray(center, dtype=float) + np.stack([r * np.sin(th), r * np.cos(th)], axis=-1)


def regenerate_outside(p: np.ndarray, center, radius: float, rng: np.random.Generator):
    """Replace the points farther than ``radius`` [m] from ``center`` by uniform draws inside the disc.

    Returns
    -------
    p : ndarray, shape (N, 2)
        Positions, all within ``radius`` of ``center`` [m].
    outside : ndarray of bool, shape (N,)
        The regenerated points.
    """
    c = np.asarray(center, dtype=float)
    d = p - c
    outside = ~(np.hypot(d[:, 0], d[:, 1]) <= radius)  # NaN positions count as outside
    n = int(outside.sum())
    if n == 0:
        return p, outside
    p = p.copy()
    p[outside] = uniform_in_disc(c, radius, n, rng)
    return p, outside


def _chol2(C) -> np.ndarray:
    """Lower Cholesky factor of a symmetric PSD 2 x 2 matrix (semi-definite allowed)."""
    C = np.asarray(C, dtype=float)
    l11 = math.sqrt(max(C[0, 0], 0.0))
    l21 = C[1, 0] / l11 if l11 > 0 else 0.0
    l22 = math.sqrt(max(C[1, 1] - l21 * l21, 0.0))
    return np.array([[l11, 0.0], [l21, l22]])


# -------------------------------------------------------------- interpolation
class _StackedBilinear:
    """Bilinear interpolation of several same-grid layers at once: ``p (..., 2) -> (..., C)``.

    The formula and the coverage rule are those of :meth:`GravityMap.interp`
    (bilinear): NaN outside the node extent or where the stencil touches a NaN node.
    """

    def __init__(self, layers):
        g = layers[0]
        self.ny, self.nx = g.shape
        self.x0, self.y0, self.dx, self.dy = g.x0, g.y0, g.dx, g.dy
        self.flat = np.ascontiguousarray(np.stack([m.values for m in layers], axis=-1).reshape(-1, len(layers)))
        self.n_layers = len(layers)

    @staticmethod
    def compatible(layers) -> bool:
        g = layers[0]
        return all(
            m.shape == g.shape and (m.x0, m.y0, m.dx, m.dy) == (g.x0, g.y0, g.dx, g.dy) and m.method == "bilinear"
            for m in layers
        )

    def _eval(self, q: np.ndarray) -> np.ndarray:
        fx = (q[:, 0] - self.x0) / self.dx
        fy = (q[:, 1] - self.y0) / self.dy
        inside = (fx >= 0) & (fx <= self.nx - 1) & (fy >= 0) & (fy <= self.ny - 1)
        fx = np.where(inside, fx, 0.0)
        fy = np.where(inside, fy, 0.0)
        j = np.minimum(fx.astype(np.intp), self.nx - 2)
        i = np.minimum(fy.astype(np.intp), self.ny - 2)
        u = (fx - j)[:, None]
        v = (fy - i)[:, None]
        k = i * self.nx + j
        g = self.flat
        out = (1 - v) * ((1 - u) * g[k] + u * g[k + 1]) + v * ((1 - u) * g[k + self.nx] + u * g[k + self.nx + 1])
        out[~inside] = np.nan
        return out

    def __call__(self, p) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64)
        q = p.reshape(-1, 2)
        if q.shape[0] <= _CHUNK:
            out = self._eval(q)
        else:
            out = np.empty((q.shape[0], self.n_layers))
            for a in range(0, q.shape[0], _CHUNK):
                out[a : a + _CHUNK] = self._eval(q[a : a + _CHUNK])
        return out.reshape(p.shape[:-1] + (self.n_layers,))


class _PerLayer:
    """Fallback: each layer's own ``interp`` (other grids or bicubic), stacked on the last axis."""

    def __init__(self, layers):
        self.layers = tuple(layers)
        self.n_layers = len(layers)

    def __call__(self, p) -> np.ndarray:
        return np.stack([m.interp(p) for m in self.layers], axis=-1)


def _interpolator(layers):
    return _StackedBilinear(layers) if _StackedBilinear.compatible(layers) else _PerLayer(layers)


# -------------------------------------------------------------------- matcher
@register
class ParticleFilter(Matcher):
    """PC-MAPF-GM with ablation switches (module docstring); registered as ``pc-mapf-gm``.

    Parameters
    ----------
    config : ParticleFilterConfig
    maps : MultiScaleMap
        Scales coarse .. fine and their suitability (a bare ``GravityMap`` is accepted
        when neither ``suitability`` nor ``multiscale`` nor an adaptive beta needs more).
    rng : numpy.random.Generator
        The only source of randomness.
    """

    name = "pc-mapf-gm"
    config_type = ParticleFilterConfig

    def __init__(self, config: ParticleFilterConfig, maps, rng: np.random.Generator):
        super().__init__(config, maps, rng)
        cfg = config
        scales = tuple(getattr(maps, "scales", None) or (maps,))
        suit = getattr(maps, "suitability", None)
        sig = tuple(getattr(maps, "sigmas_cells", None) or (0.0,) * len(scales))
        use = list(range(len(scales))) if cfg.multiscale else [len(scales) - 1]
        self._scale_index = use
        self._scales = tuple(scales[s] for s in use)
        S = len(use)
        if cfg.multiscale and not isinstance(cfg.beta, str) and len(cfg.beta) != S:
            raise ValueError(f"beta must have one weight per scale ({S}), got {cfg.beta!r}")
        self._adaptive = cfg.beta == "adaptive" and S > 1
        self._beta = None if self._adaptive else (np.array(cfg.beta, dtype=float) if cfg.multiscale else np.ones(1))
        if (cfg.suitability or self._adaptive) and suit is None:
            raise ValueError("suitability: the maps carry no suitability layer (need a MultiScaleMap)")
        self._suit = tuple(suit[s] for s in use) if suit is not None else None
        self._sigmas = tuple(float(sig[s]) for s in use)
        self._cell = float(self._scales[-1].cell_size)
        self._sigma_r0 = cfg.roughening_sigma0_cells * self._cell
        # one interpolator for every layer: channels 0..S-1 the used scales, S the finest A,
        # S+1.. the A of the coarser used scales (adaptive beta only)
        layers = list(self._scales)
        disc = []
        if self._suit is not None:
            layers.append(self._suit[-1])
            disc = [S]
            if self._adaptive:
                layers.extend(self._suit[:-1])
                disc = list(range(S + 1, 2 * S)) + [S]
        self._disc_channels = np.array(disc, dtype=np.intp)  # coarse .. fine
        self._interp = _interpolator(layers)
        self._S = S
        L = cfg.window
        #: ``zc[_ring_order[shift]]`` is ``np.roll(zc, shift)``: chronological -> ring order
        self._ring_order = (np.arange(L)[None, :] - np.arange(L)[:, None]) % L
        self._resample = get_resampler(cfg.resampler)
        self._ready = False

    # ---------------------------------------------------------------- access
    @property
    def particles(self) -> np.ndarray:
        """Current particle positions (N, 2) [m] (a copy)."""
        return self._pos.copy()

    @property
    def log_weights(self) -> np.ndarray:
        """Current normalized log-weights (N,) (a copy)."""
        return self._log_w.copy()

    @property
    def history(self) -> np.ndarray:
        """Particle histories (N, L, 2) [m] in chronological order (oldest first; a copy)."""
        L = self.config.window
        start = self._n_seen % L if self._n_seen >= L else 0
        order = (start + np.arange(L)) % L
        return self._hist[order].transpose(1, 0, 2).copy()

    # ----------------------------------------------------------------- steps
    def reset(self, sample: MatchingSample) -> Fix:
        cfg = self.config
        self._bias = BiasEstimator(cfg.bias_sigma0_mgal, cfg.bias_process_sigma_mgal) if cfg.bias == "state" else None
        self._mean_bias = math.nan
        return self._with_bias(self._reset(sample), sample)

    def step(self, sample: MatchingSample) -> Fix:
        if not self._ready:
            return self.reset(sample)
        if self._bias is not None:
            self._bias.predict()
        return self._with_bias(self._step(sample), sample)

    def _with_bias(self, fix: Fix, sample: MatchingSample) -> Fix:
        """Update the "state" bias with this sample and report the bias estimate in the diagnostics."""
        if self._bias is not None:
            z = float(sample.z)
            m = self._mv[self._S - 1][(self._n_seen - 1) % self.config.window]
            fin = np.isfinite(m)
            if math.isfinite(z) and fin.any():
                w = np.exp(self._log_w[fin])
                w = w / w.sum()
                r = z - m[fin]
                r_bar = float(w @ r)
                spread = float(w @ (r - r_bar) ** 2)
                self._bias.update(r_bar, self.config.sigma_g_mgal**2 + spread)
            fix.diagnostics.update(self._bias.diagnostics())
        elif self.config.bias == "mean" and math.isfinite(self._mean_bias):
            fix.diagnostics["bias_mgal"] = self._mean_bias
        return fix

    def _reset(self, sample: MatchingSample) -> Fix:
        cfg = self.config
        N, L = cfg.n_particles, cfg.window
        p_ins = np.asarray(sample.p_ins, dtype=float)
        P = np.asarray(sample.P_ins, dtype=float)
        pos = p_ins + self.rng.standard_normal((N, 2)) @ _chol2(P).T
        self._pos = pos
        self._hist = np.zeros((L, N, 2))
        self._hist[0] = pos
        self._mv = [np.zeros((L, N)) for _ in range(self._S)]
        self._sq = [np.zeros(N) for _ in range(self._S)]
        vals, _, A_bar, R_k = self._evaluate(pos, p_ins, P)
        self._store_slot(0, vals)
        self._log_w = np.full(N, -math.log(N))
        H = _Z_BUFFER_WINDOWS * L
        self._z = np.full(H, np.nan)
        self._spacing = np.full(H, np.nan)
        self._n_seen = 0
        self._push(sample)
        self._n_seen = 1
        self._estimate = p_ins.copy()
        self._cov = P.copy()
        self._ready = True
        return self._ins_fix(sample, R_k, A_bar, 0)

    def _step(self, sample: MatchingSample) -> Fix:
        cfg = self.config
        N, L = cfg.n_particles, cfg.window
        c = self._n_seen
        slot = c % L
        self._push(sample)
        self._n_seen = c + 1
        p_ins = np.asarray(sample.p_ins, dtype=float)
        ds = np.asarray(sample.delta_s, dtype=float)

        # 2. propagate with the one-interval INS error change Q_k
        p_prev = self._pos
        pos = p_prev + ds + self.rng.standard_normal((N, 2)) @ _chol2(sample.Q_step).T
        # 3. physics consistency: pull-back onto the jump circle
        n_clip = 0
        if cfg.physics:
            r_max = cfg.jump_factor * cfg.max_speed_kn * KNOT * float(sample.dt)
            pos, clipped = physics_pullback(p_prev, pos, r_max)
            n_clip = int(clipped.sum())
        self._hist[slot] = pos

        # 1. search region (at time k; without suitability R_k = R_INS, for the fallback only)
        vals, A_bars, A_bar, R_k = self._evaluate(pos, p_ins, sample.P_ins)

        if c + 1 < L:  # still collecting the first window: propagate only
            self._pos = pos
            self._store_slot(slot, vals)
            self._estimate = p_ins.copy()
            self._cov = np.asarray(sample.P_ins, dtype=float).copy()
            return self._ins_fix(sample, R_k, A_bar, n_clip)

        # regeneration
        n_regen = 0
        if cfg.suitability:
            pos, out = regenerate_outside(pos, p_ins, R_k, self.rng)
            n_regen = int(out.sum())
            if n_regen:
                self._relocate(out, pos[out])
                self._log_w[out] = -math.log(N)
        self._pos = pos
        self._store_slot(slot, vals)
        if n_regen:  # their whole window, the new slot included
            vals[out] = self._recompute_window(out)[slot]
        if c % L == 0:
            self._refresh_sums()
        A_p = np.clip(vals[:, self._S], 0.0, 1.0) if cfg.suitability else None
        on_map = bool(np.isfinite(vals[:, self._S - 1]).any())

        # 4.-5. residuals and weights
        loglik = self._log_likelihood(c, slot, A_bars, A_p)
        ins_on_map = bool(np.isfinite(self._scales[-1].interp(p_ins)))
        if loglik is not None and (not ins_on_map or np.isfinite(loglik).mean() < _MIN_COVERED_FRACTION):
            # most of the cloud has no map under its window (a coverage gap): coast, do not let
            # the few covered particles pull the estimate onto the gap's edge
            loglik = None
            on_map = False
        diverged = False
        if loglik is not None:
            log_w = self._log_w + loglik
            lse = log_sum_exp(log_w)
            if not np.isfinite(lse):
                return self._diverge(sample, R_k, A_bar, n_regen, n_clip, on_map)
            self._log_w = log_w - lse
        w = np.exp(self._log_w)
        n_eff = float(1.0 / np.dot(w, w))

        # 6. resample + roughen
        resampled = n_eff < cfg.resample_threshold * N
        if resampled:
            idx = self._resample(w, self.rng)
            self._hist = np.take(self._hist, idx, axis=1)
            self._mv = [np.take(m, idx, axis=1) for m in self._mv]
            self._sq = [q[idx] for q in self._sq]
            pos = self._pos[idx]
            if cfg.suitability:
                a = np.nan_to_num(A_p[idx], nan=0.0)
                sr = self._sigma_r0 * (2.0 - a)
                pos = pos + sr[:, None] * self.rng.standard_normal((N, 2))
            else:
                pos = pos + self._sigma_r0 * self.rng.standard_normal((N, 2))
            self._pos = pos
            self._hist[slot] = pos
            self._store_slot(slot, self._interp(pos))
            self._log_w = np.full(N, -math.log(N))
            w = np.full(N, 1.0 / N)

        # 7. estimate
        mean = w @ self._pos
        d = self._pos - mean
        cov = (d * w[:, None]).T @ d
        self._estimate, self._cov = mean, cov
        diag = self._diagnostics(n_eff, R_k, A_bar, resampled, n_regen, n_clip, diverged, on_map)
        return Fix(k=sample.k, t=sample.t, position=mean.copy(), covariance=cov, matched=True, diagnostics=diag)

    # --------------------------------------------------------------- helpers
    def _push(self, sample: MatchingSample) -> None:
        z = float(sample.z)
        self._z[:-1] = self._z[1:]
        self._z[-1] = z if math.isfinite(z) else math.nan
        sp = float(sample.speed) * float(sample.dt)
        self._spacing[:-1] = self._spacing[1:]
        self._spacing[-1] = sp if math.isfinite(sp) and sp > 0 else math.nan

    def _store_slot(self, slot: int, vals: np.ndarray) -> None:
        """Write the map values of ring slot ``slot``, keeping the running sums of squares."""
        for s, (m, q) in enumerate(zip(self._mv, self._sq)):
            new = vals[:, s]
            q += new * new - m[slot] * m[slot]
            m[slot] = new

    def _relocate(self, mask: np.ndarray, new_pos: np.ndarray) -> None:
        """Move particles ``mask`` to ``new_pos``, translating their whole history rigidly."""
        slot = (self._n_seen - 1) % self.config.window
        shift = new_pos - self._hist[slot, mask]
        self._hist[:, mask] += shift
        self._hist[slot, mask] = new_pos

    def _recompute_window(self, mask: np.ndarray) -> np.ndarray:
        """Re-interpolate the whole window of particles ``mask``; returns the values (L, n, C)."""
        full = self._interp(self._hist[:, mask])  # (L, n, C)
        for s, (m, q) in enumerate(zip(self._mv, self._sq)):
            m[:, mask] = full[..., s]
            q[mask] = np.einsum("ij,ij->j", full[..., s], full[..., s])
        return full

    def _refresh_sums(self) -> None:
        """Recompute the running sums of squares exactly (bounds rounding drift, heals NaN)."""
        for m, q in zip(self._mv, self._sq):
            q[:] = np.einsum("ij,ij->j", m, m)

    def _evaluate(self, pos: np.ndarray, p_ins: np.ndarray, P_ins):
        """Every layer at the particles, and step 1's search region, in one interpolation.

        Returns
        -------
        vals : ndarray, shape (N, C)
            Layer values at ``pos`` (channels: see ``__init__``).
        A_bars : ndarray, shape (n_disc,), or None
            Mean A over the disc ``|p - p_INS| <= R_INS`` per disc layer (coarse .. finest).
        A_bar : float
            The finest scale's (NaN without suitability layers).
        R_k : float
            Search radius [m] (``R_INS`` when ``suitability`` is off).
        """
        cfg = self.config
        r_ins, _ = search_radius(P_ins, cfg.kappa, 0.0, 1.0)
        if not self._disc_channels.size:
            return self._interp(pos), None, float("nan"), r_ins
        n = pos.shape[0]
        allv = self._interp(np.concatenate([pos, p_ins + r_ins * _UNIT_DISC]))
        a = allv[n:, self._disc_channels]
        f = np.isfinite(a)
        cnt = f.sum(axis=0)
        A_bars = np.where(cnt > 0, np.where(f, np.clip(a, 0.0, 1.0), 0.0).sum(axis=0) / np.maximum(cnt, 1), 0.0)
        A_bar = float(A_bars[-1])
        R_k = r_ins * (1.0 + cfg.mu_R * (1.0 - A_bar)) if cfg.suitability else r_ins
        return allv[:n], A_bars, A_bar, R_k

    def _measured(self, s: int, spacing: float) -> np.ndarray:
        """The measured sequence at used scale ``s`` (chronological, the samples seen so far in the buffer)."""
        z = self._z[max(0, self._z.size - self._n_seen) :]
        sig = self._sigmas[s]
        if sig == 0.0:
            return z
        am = getattr(self.maps, "along_track_sigma_samples", None)
        sigma = am(self._scale_index[s], spacing) if am is not None else sig * self._scales[s].cell_size / spacing
        return lowpass_sequence(z, float(sigma))  # NaN exactly where z is NaN

    def _log_likelihood(self, c: int, slot: int, A_bars, A_p) -> np.ndarray | None:
        """Steps 4-5 without the prior: ``-D_ms / (2 sigma_g^2) [+ eta log(eps_A + A)]``; None if no data."""
        cfg = self.config
        L = cfg.window
        zw = self._z[-L:]
        f = np.isfinite(zw)
        nf = int(f.sum())
        if nf == 0:
            return None
        sp = self._spacing[-L:]
        spf = sp[np.isfinite(sp)]
        spacing = max(float(spf.mean()), 1.0) if spf.size else self._cell
        if self._adaptive:
            tot = float(np.sum(A_bars))
            beta = A_bars / tot if tot > 0 else np.full(self._S, 1.0 / self._S)
        else:
            beta = self._beta
        shift = (c + 1) % L  # ring slot of the oldest window sample
        prev = (slot - 1) % L
        D = np.zeros(cfg.n_particles)
        for s in range(self._S):
            if beta[s] == 0.0:
                continue
            zc = self._measured(s, spacing)[-L:]
            zr = zc[self._ring_order[shift]]
            fr = np.isfinite(zr)
            nfs = int(fr.sum())
            m = self._mv[s]
            if nfs == 0:
                continue
            z0 = np.where(fr, zr, 0.0)
            # sum_j f_j (z_j - m_ij)^2 = sum f z^2 - 2 z0 . m_i + sum_j f_j m_ij^2 (running sum of squares)
            cross = z0 @ m
            sq = self._sq[s]
            if nfs < L:
                miss = m[~fr]
                sq = sq - np.einsum("ij,ij->j", miss, miss)
            Dg = (z0 @ z0 - 2.0 * cross + sq) / nfs
            if cfg.bias == "state":  # the carried offset as a prior on the window offset of each particle
                rbar = z0.sum() / nfs - (fr.astype(float) @ m) / nfs
                shrink = 1.0 + nfs * self._bias.P / cfg.sigma_g_mgal**2
                Dg = Dg - rbar**2 + (rbar - self._bias.b) ** 2 / shrink
            if cfg.bias == "mean":
                mbar = (fr.astype(float) @ m) / nfs
                Dg = Dg - (z0.sum() / nfs - mbar) ** 2
                if s == self._S - 1:  # reported: the window offset at the prior-weighted particles
                    self._mean_bias = float(z0.sum() / nfs - np.exp(self._log_w) @ np.nan_to_num(mbar))
            Dg = np.maximum(Dg, 0.0)  # rounding; NaN (off-map) propagates
            if cfg.physics and cfg.lambda_p > 0:
                dz = zc[-1] - zc[-2]
                if math.isfinite(dz):
                    Dg = Dg + cfg.lambda_p * (dz - (m[slot] - m[prev])) ** 2
            D += beta[s] * Dg
        ll = D * (-0.5 / cfg.sigma_g_mgal**2)
        if cfg.suitability and cfg.eta > 0:
            ll = ll + cfg.eta * np.log(cfg.eps_A + A_p)
        return np.where(np.isnan(ll), -np.inf, ll)

    def _diverge(self, sample, R_k, A_bar, n_regen, n_clip, on_map) -> Fix:
        """All weights zero: redraw the cloud around the INS-propagated estimate inside the region."""
        cfg = self.config
        N = cfg.n_particles
        p_ins = np.asarray(sample.p_ins, dtype=float)
        est = self._estimate + np.asarray(sample.delta_s, dtype=float)
        C = self._cov + np.asarray(sample.Q_step, dtype=float) + self._sigma_r0**2 * np.eye(2)
        if not np.isfinite(C).all():
            C = np.asarray(sample.P_ins, dtype=float)
        new = est + self.rng.standard_normal((N, 2)) @ _chol2(C).T
        new, _ = regenerate_outside(new, p_ins, R_k, self.rng)
        everyone = np.ones(N, dtype=bool)
        self._relocate(everyone, new)
        self._pos = new
        self._recompute_window(everyone)
        self._log_w = np.full(N, -math.log(N))
        self._estimate, self._cov = est, C
        diag = self._diagnostics(0.0, R_k, A_bar, False, n_regen, n_clip, True, on_map)
        return Fix(k=sample.k, t=sample.t, position=est.copy(), covariance=C.copy(), matched=True, diagnostics=diag)

    def _ins_fix(self, sample, R_k, A_bar, n_clip) -> Fix:
        on_map = bool(np.isfinite(self._scales[-1].interp(np.asarray(sample.p_ins, dtype=float))))
        diag = self._diagnostics(float(self.config.n_particles), R_k, A_bar, False, 0, n_clip, False, on_map)
        return Fix(k=sample.k, t=sample.t, position=np.array(sample.p_ins, dtype=float),
                   covariance=np.array(sample.P_ins, dtype=float), matched=False, diagnostics=diag)

    @staticmethod
    def _diagnostics(n_eff, R_k, A_bar, resampled, n_regen, n_clip, diverged, on_map) -> dict:
        return {
            "n_eff": float(n_eff),
            "search_radius_m": float(R_k),
            "suitability": float(A_bar),
            "resampled": bool(resampled),
            "regenerated": int(n_regen),
            "physics_clipped": int(n_clip),
            "diverged": bool(diverged),
            "on_map": bool(on_map),
        }


@register
class StandardParticleFilter(ParticleFilter):
    """The standard single-scale bootstrap PF (ALGORITHM.md §6)."""

    name = "pf"
    config_type = StandardPFConfig


@register
class SuitabilityParticleFilter(ParticleFilter):
    """Ablation: standard PF + suitability (search region, A-term)."""

    name = "pf+suit"
    config_type = SuitabilityPFConfig


@register
class SuitabilityMultiscaleParticleFilter(ParticleFilter):
    """Ablation: standard PF + suitability + multi-scale residual."""

    name = "pf+suit+ms"
    config_type = SuitabilityMultiscalePFConfig
