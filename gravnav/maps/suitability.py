"""Matching suitability index A(p) in [0, 1] of a gravity map (ALGORITHM.md §4).

Over the square window ``Omega(p)`` of ``w x w`` nodes (``w = window_cells``, odd,
half-width ``h = (w - 1) / 2``) centred on node ``p``:

* **G1** gradient magnitude ``|grad m| = sqrt((dm/dx)^2 + (dm/dy)^2)`` [mGal/m] by
  central differences (``np.gradient`` with the node spacing; one-sided at the
  border and next to NaN nodes).
* **G2** roughness ``sqrt(E_Omega[m^2] - E_Omega[m]^2)`` [mGal], the (population)
  standard deviation of the window's values.
* **G3** entropy ``-sum_b p_b ln p_b`` [nats] of the window's values over ``B``
  bins whose edges split the *whole map's* value range ``[min m, max m]`` into
  ``B`` equal bins (decision of §4: per-window edges would give a noisy flat
  region full entropy). Computed as one-hot bin maps, a box filter per bin, then
  ``p ln p``.
* **G4** uniqueness ``1 - max_j rho_j(p)``, ``rho_j`` the Pearson correlation of
  the node pairs ``(x, x + j)``, ``x in Omega(p)``, i.e. of the window pattern at
  ``p`` with the same-size pattern shifted by ``j`` (decision of §4: only shifts
  with ``h <= |j| <= 2 w``). The shift set (documented subsampling): ``D``
  directions evenly spaced on the full circle (``uniqueness_directions``, default
  16, every 22.5 deg) times ``n`` lengths geometrically spaced from ``h`` to ``2 w``
  (``uniqueness_lengths``, default 3: 4, 8.5, 18 cells for ``w = 9``), rounded to
  whole cells inside the bounds. Over the valid pairs,
  ``rho_j = (E[ab] - E[a] E[b]) / sqrt(var(a) var(b))`` with ``a = m(x)``,
  ``b = m(x + j)``; the window moments come from box filters (``uniform_filter``)
  of ``m``, ``m^2`` and the products ``m(x) m(x + j)``. A shift ``-j`` reuses the
  box sums of ``+j`` evaluated at ``p - j`` (only half of the shifts are
  filtered), and on a gap-free grid the pair moments of ``a`` and ``b`` are the
  plain window moments at ``p`` and ``p + j`` except in a frame along the border,
  which alone is re-filtered. Conventions: a flat pattern at ``p`` (window
  variance below 1e-12 of the map's mean square) correlates fully (``rho = 1``:
  it is ambiguous); a flat shifted pattern against a non-flat one gives
  ``rho = 0``; a shift counts only where at least ``min_pair_fraction`` of the
  ``w^2`` pairs are valid; a node with no admissible shift gets ``G4 = 0``
  (no evidence of uniqueness).

Off-map and NaN nodes are "invalid": every window statistic (G2, G3, G4) is taken
over the valid nodes of the window only (zero-padded box sums divided by the valid
count), so windows touching a coverage gap or the border use what data they have.

Normalization and fusion
------------------------
Each component is mapped to [0, 1] over the map's valid nodes with robust min/max:
``G~ = clip((G - q_lo) / (q_hi - q_lo), 0, 1)``, ``q_lo, q_hi`` the 1st / 99th
percentiles (``percentiles``). If ``q_hi == q_lo`` the full ``min``/``max`` range is
used instead; if that is zero too (a constant component, e.g. any component of a
constant map) the normalized component is 0 everywhere. The fused index is
``A = sum_l alpha_l G~_l`` with ``alpha = (0.25, 0.25, 0.25, 0.25)`` (non-negative,
summing to 1, so ``A in [0, 1]``); ``A`` is NaN at NaN nodes.

Cache
-----
``A`` is computed once per map and configuration and stored with ``np.save`` as
``<cache_dir>/suitability-<key>.npy``, ``key`` the SHA-256 of the map's
:meth:`~gravnav.maps.grid.GravityMap.content_hash`, the configuration and the
algorithm version. ``cache_dir=None`` means :func:`default_cache_dir`
(``$GRAVNAV_CACHE/suitability`` when ``GRAVNAV_CACHE`` is set, else
``~/.cache/gravnav/suitability``); ``cache=False`` neither reads nor writes.
Files are written atomically (temporary file + rename, :mod:`gravnav.maps.array_cache`),
so concurrent processes may share a cache directory.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gravnav.maps.array_cache import cache_root, cached_array
from gravnav.maps.grid import GravityMap

def lazy_ndimage():
    """``scipy.ndimage``, imported on first use (a process that only reads maps never pays for it)."""
    from scipy import ndimage

    return ndimage


#: Bumped whenever the computation changes, so stale cache files are not reused.
ALGORITHM_VERSION = "suitability-v1"

COMPONENTS = ("G1", "G2", "G3", "G4")


@dataclass(frozen=True, kw_only=True)
class SuitabilityConfig:
    """Parameters of the suitability index (ALGORITHM.md §4).

    Parameters
    ----------
    window_cells : int
        Side of the square window ``Omega`` [cells], odd, >= 3 (default 9).
    bins : int
        Number ``B`` of value bins for the entropy G3, >= 2 (default 32).
    alphas : tuple of 4 float
        Fusion weights of G1..G4, non-negative, summing to 1 (default 0.25 each).
    percentiles : (float, float)
        Robust normalization percentiles [%], ``0 <= lo < hi <= 100`` (default 1, 99).
    uniqueness_directions : int
        Number of shift directions for G4 on the full circle, even, >= 2 (default 16).
    uniqueness_lengths : int
        Number of shift lengths for G4 between ``h`` and ``2 w`` [cells], >= 1 (default 3).
    min_pair_fraction : float
        Minimum fraction of valid node pairs for a shift to count in G4, in (0, 1]
        (default 0.5).
    """

    window_cells: int = 9
    bins: int = 32
    alphas: tuple[float, float, float, float] = (0.25, 0.25, 0.25, 0.25)
    percentiles: tuple[float, float] = (1.0, 99.0)
    uniqueness_directions: int = 16
    uniqueness_lengths: int = 3
    min_pair_fraction: float = 0.5

    def __post_init__(self):
        w = self.window_cells
        if isinstance(w, bool) or int(w) != w or w < 3 or w % 2 == 0:
            raise ValueError(f"window_cells must be an odd integer >= 3 [cells], got {w!r}")
        if isinstance(self.bins, bool) or int(self.bins) != self.bins or self.bins < 2:
            raise ValueError(f"bins must be an integer >= 2, got {self.bins!r}")
        alphas = tuple(float(a) for a in self.alphas)
        if len(alphas) != 4 or any(not a >= 0 for a in alphas) or abs(sum(alphas) - 1.0) > 1e-9:
            raise ValueError(f"alphas must be 4 non-negative weights summing to 1, got {self.alphas!r}")
        pct = tuple(float(p) for p in self.percentiles)
        if len(pct) != 2 or not 0.0 <= pct[0] < pct[1] <= 100.0:
            raise ValueError(f"percentiles must be (lo, hi) with 0 <= lo < hi <= 100 [%], got {self.percentiles!r}")
        d = self.uniqueness_directions
        if isinstance(d, bool) or int(d) != d or d < 2 or d % 2:
            raise ValueError(f"uniqueness_directions must be an even integer >= 2, got {d!r}")
        n = self.uniqueness_lengths
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise ValueError(f"uniqueness_lengths must be an integer >= 1, got {n!r}")
        if not 0.0 < self.min_pair_fraction <= 1.0:
            raise ValueError(f"min_pair_fraction must be in (0, 1], got {self.min_pair_fraction!r}")
        object.__setattr__(self, "window_cells", int(w))
        object.__setattr__(self, "bins", int(self.bins))
        object.__setattr__(self, "alphas", alphas)
        object.__setattr__(self, "percentiles", pct)
        object.__setattr__(self, "uniqueness_directions", int(d))
        object.__setattr__(self, "uniqueness_lengths", int(n))
        object.__setattr__(self, "min_pair_fraction", float(self.min_pair_fraction))


# --------------------------------------------------------------------------- helpers
def _shift(a: np.ndarray, di: int, dj: int, fill: float) -> np.ndarray:
    """``out[i, j] = a[i + di, j + dj]``, ``fill`` where that falls off the grid."""
    ny, nx = a.shape
    out = np.full_like(a, fill)
    if abs(di) >= ny or abs(dj) >= nx:
        return out
    out[max(0, -di) : ny - max(0, di), max(0, -dj) : nx - max(0, dj)] = a[
        max(0, di) : ny - max(0, -di), max(0, dj) : nx - max(0, -dj)
    ]
    return out


def uniqueness_shifts(config: SuitabilityConfig) -> np.ndarray:
    """The G4 shifts on the half circle, ``(K, 2)`` integer ``(d_row, d_col)`` [cells].

    The opposite shifts ``-j`` are implied. Every returned shift satisfies
    ``h <= |j| <= 2 w`` (``h = (w - 1) / 2``).
    """
    w = config.window_cells
    lo, hi = (w - 1) // 2, 2 * w
    lengths = np.geomspace(lo, hi, config.uniqueness_lengths)
    angles = np.pi * np.arange(config.uniqueness_directions // 2) / (config.uniqueness_directions // 2)
    shifts: list[tuple[int, int]] = []
    for L in lengths:
        for th in angles:
            target = np.array([L * np.sin(th), L * np.cos(th)])
            cands = [
                (int(a), int(b))
                for a in {math.floor(target[0]), math.ceil(target[0])}
                for b in {math.floor(target[1]), math.ceil(target[1])}
            ]
            cands = [c for c in cands if lo <= math.hypot(*c) <= hi]
            if not cands:  # pragma: no cover - lo >= 1 always leaves an admissible rounding
                continue
            best = min(cands, key=lambda c: (c[0] - target[0]) ** 2 + (c[1] - target[1]) ** 2)
            if best not in shifts and (-best[0], -best[1]) not in shifts:
                shifts.append(best)
    return np.array(shifts, dtype=np.intp).reshape(-1, 2)


def _gradient_axis(v: np.ndarray, h: float, axis: int) -> np.ndarray:
    """Central difference along ``axis``; one-sided where a neighbour is NaN/off-map; 0 if none."""
    central = np.gradient(v, h, axis=axis)
    d = np.diff(v, axis=axis) / h
    pad_shape = list(v.shape)
    pad_shape[axis] = 1
    nan_pad = np.full(pad_shape, np.nan)
    fwd = np.concatenate([d, nan_pad], axis=axis)
    bwd = np.concatenate([nan_pad, d], axis=axis)
    g = np.where(np.isfinite(central), central, np.where(np.isfinite(fwd), fwd, bwd))
    return np.where(np.isfinite(g), g, 0.0)


def _box(a: np.ndarray, w: int) -> np.ndarray:
    """Mean over the ``w x w`` window, zero outside the grid."""
    return lazy_ndimage().uniform_filter(a, size=w, mode="constant", cval=0.0)


def _tail(k: int) -> slice:
    """The last ``k`` entries (none for ``k = 0``)."""
    return slice(-k, None) if k else slice(0, 0)


def _pair_box_sums(v0, validf, all_valid, box1, box2, di, dj, w):
    """Window means over the valid pairs ``(x, x + j)``, ``x in Omega(p)`` (each divided by ``w^2``).

    Returns ``n`` (fraction of valid pairs), ``sa = E[a 1]``, ``saa = E[a^2 1]``,
    ``sb = E[b 1]``, ``sbb = E[b^2 1]``, ``sab = E[a b]``, with ``a = m(x)``,
    ``b = m(x + j)`` and ``1`` the pair indicator. ``box1, box2`` are the plain box
    means of ``v0`` and ``v0^2``. For a grid without gaps the sums equal the plain
    window sums (at ``p`` and ``p + j``) wherever both windows lie inside the grid;
    only the frame along the border is filtered again (on strips), which saves
    four of the six full-grid box filters per shift.
    """
    vb = _shift(v0, di, dj, 0.0)  # m(x + j), 0 where invalid
    sab = _box(v0 * vb, w)
    if not all_valid:
        mb = _shift(validf, di, dj, 0.0)  # validity of x + j
        q = validf * mb
        b1 = vb * validf
        a1 = v0 * mb
        return _box(q, w), _box(a1, w), _box(a1 * v0, w), _box(b1, w), _box(b1 * vb, w), sab
    ny, nx = v0.shape
    h = (w - 1) // 2
    n = np.ones_like(v0)
    sa, saa = box1.copy(), box2.copy()
    sb, sbb = _shift(box1, di, dj, 0.0), _shift(box2, di, dj, 0.0)
    mb = _shift(np.ones_like(v0), di, dj, 0.0)
    top, bottom = min(ny, h + max(0, -di)), min(ny, h + max(0, di))
    left, right = min(nx, h + max(0, -dj)), min(nx, h + max(0, dj))
    # (input rows, input cols, output rows within the input, output cols within the input)
    strips = [
        (slice(0, min(ny, top + h)), slice(0, nx), slice(0, top), slice(None)),
        (slice(max(0, ny - bottom - h), ny), slice(0, nx), _tail(bottom), slice(None)),
        (slice(0, ny), slice(0, min(nx, left + h)), slice(None), slice(0, left)),
        (slice(0, ny), slice(max(0, nx - right - h), nx), slice(None), _tail(right)),
    ]
    for rows, cols, ro, co in strips:
        a0, m1, b0 = v0[rows, cols], mb[rows, cols], vb[rows, cols]
        a1 = a0 * m1
        i0, j0 = rows.start, cols.start
        orow = np.arange(a0.shape[0])[ro] + i0
        ocol = np.arange(a0.shape[1])[co] + j0
        if orow.size == 0 or ocol.size == 0:
            continue
        dst = (slice(orow[0], orow[-1] + 1), slice(ocol[0], ocol[-1] + 1))
        n[dst] = _box(m1, w)[ro, co]
        sa[dst] = _box(a1, w)[ro, co]
        saa[dst] = _box(a1 * a0, w)[ro, co]
        sb[dst] = _box(b0, w)[ro, co]
        sbb[dst] = _box(b0 * b0, w)[ro, co]
    return n, sa, saa, sb, sbb, sab


# ------------------------------------------------------------------------ components
def suitability_components(
    values: np.ndarray, dx: float, dy: float, config: SuitabilityConfig
) -> dict[str, np.ndarray]:
    """Raw suitability components G1..G4 (module docstring).

    Parameters
    ----------
    values : ndarray, shape (ny, nx)
        Map values [mGal], rows south to north; NaN = no coverage.
    dx, dy : float
        Node spacing east / north [m].
    config : SuitabilityConfig

    Returns
    -------
    dict
        ``"G1"`` [mGal/m], ``"G2"`` [mGal], ``"G3"`` [nats], ``"G4"`` [-, in 0..2],
        each (ny, nx) float64, NaN at NaN nodes.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"values must be a 2-D grid, got shape {v.shape}")
    w = config.window_cells
    w2 = float(w * w)
    valid = np.isfinite(v)
    validf = valid.astype(np.float64)
    out: dict[str, np.ndarray] = {}
    if not valid.any():
        nan = np.full(v.shape, np.nan)
        return {k: nan.copy() for k in COMPONENTS}

    # G1 -------------------------------------------------------------------
    gy = _gradient_axis(v, dy, axis=0)
    gx = _gradient_axis(v, dx, axis=1)
    out["G1"] = np.hypot(gx, gy)

    # centre on the median (exactly zero for a constant map) against cancellation
    centre = float(np.median(v[valid]))
    v0 = np.where(valid, v - centre, 0.0)
    mean_square = float(np.mean(v0[valid] ** 2))
    var_floor = 1e-12 * mean_square

    # G2 -------------------------------------------------------------------
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = _box(validf, w)
        count = np.rint(frac * w2)
        box1, box2 = _box(v0, w), _box(v0 * v0, w)
        mean = box1 / frac
        var = box2 / frac - mean * mean
    out["G2"] = np.sqrt(np.clip(var, 0.0, None))

    # G3 -------------------------------------------------------------------
    vmin, vmax = float(v[valid].min()), float(v[valid].max())
    B = config.bins
    if vmax > vmin:
        idx = np.floor((np.where(valid, v, vmin) - vmin) / (vmax - vmin) * B).astype(np.intp)
        np.clip(idx, 0, B - 1, out=idx)
    else:
        idx = np.zeros(v.shape, dtype=np.intp)
    idx[~valid] = -1
    entropy = np.zeros(v.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        for b in np.unique(idx[valid]):
            cnt = np.rint(_box((idx == b).astype(np.float64), w) * w2)
            p = cnt / count
            entropy -= np.where(cnt > 0, p * np.log(np.where(cnt > 0, p, 1.0)), 0.0)
    out["G3"] = entropy

    # G4 -------------------------------------------------------------------
    min_frac = config.min_pair_fraction - 0.5 / w2
    best = np.full(v.shape, np.nan)
    all_valid = bool(valid.all())
    with np.errstate(invalid="ignore", divide="ignore"):
        for di, dj in uniqueness_shifts(config):
            di, dj = int(di), int(dj)
            n, sa, saa, sb, sbb, sab = _pair_box_sums(v0, validf, all_valid, box1, box2, di, dj, w)
            # pair moments: means, variances, covariance (in place)
            inv = 1.0 / n
            sa *= inv
            sb *= inv
            saa *= inv
            saa -= sa * sa
            sbb *= inv
            sbb -= sb * sb
            sab *= inv
            sab -= sa * sb
            flat_a = saa <= var_floor
            flat_b = sbb <= var_floor
            bad = n < min_frac
            np.maximum(saa, 0.0, out=saa)
            np.maximum(sbb, 0.0, out=sbb)
            saa *= sbb
            np.sqrt(saa, out=saa)
            sab /= saa
            np.clip(sab, -1.0, 1.0, out=sab)  # Pearson; overwritten below where flat
            # shift +j at p: pattern a = Omega(p), b = Omega(p) + j
            rho = sab.copy()
            np.copyto(rho, 0.0, where=flat_b)
            np.copyto(rho, 1.0, where=flat_a)
            np.copyto(rho, np.nan, where=bad)
            np.fmax(best, rho, out=best)
            # shift -j at p: the +j sums at p - j with the roles of a and b swapped
            np.copyto(sab, 0.0, where=flat_a)
            np.copyto(sab, 1.0, where=flat_b)
            np.copyto(sab, np.nan, where=bad)
            np.fmax(best, _shift(sab, -di, -dj, np.nan), out=best)
    out["G4"] = np.where(np.isfinite(best), 1.0 - best, 0.0)

    for k in COMPONENTS:
        out[k] = np.where(valid, out[k], np.nan)
    return out


def normalize_component(g: np.ndarray, percentiles: tuple[float, float] = (1.0, 99.0)) -> np.ndarray:
    """Robust min/max normalization to [0, 1] over the finite entries (module docstring).

    Parameters
    ----------
    g : ndarray
        A raw component; NaN entries are ignored and stay NaN.
    percentiles : (float, float)
        Lower / upper percentile [%] mapped to 0 / 1.

    Returns
    -------
    ndarray
        Same shape, values in [0, 1] (0 everywhere if the component is constant).
    """
    g = np.asarray(g, dtype=np.float64)
    finite = np.isfinite(g)
    out = np.where(finite, 0.0, np.nan)
    if not finite.any():
        return out
    gv = g[finite]
    lo, hi = np.percentile(gv, percentiles)
    if not hi > lo:
        lo, hi = float(gv.min()), float(gv.max())
    if hi - lo <= 1e-12 * max(abs(hi), abs(lo)) or not hi > lo:
        return out
    out[finite] = np.clip((gv - lo) / (hi - lo), 0.0, 1.0)
    return out


def fuse_components(components: dict[str, np.ndarray], config: SuitabilityConfig) -> np.ndarray:
    """``A = sum_l alpha_l G~_l`` [0..1], NaN where any component is NaN."""
    a = None
    for alpha, key in zip(config.alphas, COMPONENTS):
        term = alpha * normalize_component(components[key], config.percentiles)
        a = term if a is None else a + term
    return np.clip(a, 0.0, 1.0)


def suitability_values(values: np.ndarray, dx: float, dy: float, config: SuitabilityConfig) -> np.ndarray:
    """The fused index ``A`` (ny, nx) [0..1] of a raw grid, without any cache."""
    return fuse_components(suitability_components(values, dx, dy, config), config)


# ---------------------------------------------------------------------------- cache
def default_cache_dir() -> Path:
    """``$GRAVNAV_CACHE/suitability`` if ``GRAVNAV_CACHE`` is set, else ``~/.cache/gravnav/suitability``."""
    return cache_root() / "suitability"


def cache_key(m: GravityMap, config: SuitabilityConfig) -> str:
    """SHA-256 (hex) of the map content, the configuration and :data:`ALGORITHM_VERSION`."""
    h = hashlib.sha256()
    h.update(ALGORITHM_VERSION.encode())
    h.update(m.content_hash().encode())
    h.update(json.dumps(dataclasses.asdict(config), sort_keys=True).encode())
    return h.hexdigest()


def cache_path(m: GravityMap, config: SuitabilityConfig, cache_dir: Path | str | None = None) -> Path:
    """Where the suitability of ``m`` under ``config`` is cached."""
    d = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    return d / f"suitability-{cache_key(m, config)}.npy"


def suitability(
    m: GravityMap,
    config: SuitabilityConfig | None = None,
    *,
    cache_dir: Path | str | None = None,
    cache: bool = True,
) -> GravityMap:
    """Suitability index ``A(p)`` [0..1] of a map, on the map's grid (ALGORITHM.md §4).

    Parameters
    ----------
    m : GravityMap
        The map [mGal].
    config : SuitabilityConfig, optional
        Defaults to ``SuitabilityConfig()``.
    cache_dir : path, optional
        Cache directory; ``None`` = :func:`default_cache_dir`.
    cache : bool
        ``False`` disables the cache (no read, no write).

    Returns
    -------
    GravityMap
        ``A`` on ``m``'s grid (same frame and method), NaN at ``m``'s NaN nodes,
        named ``"<m.name>-suitability"``.
    """
    config = SuitabilityConfig() if config is None else config
    path = cache_path(m, config, cache_dir) if cache else None
    a = cached_array(path, m.shape, lambda: suitability_values(m.values, m.dx, m.dy, config), "suitability")
    return m.with_values(a, name=f"{m.name}-suitability")
