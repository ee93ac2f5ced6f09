"""Multi-scale map pyramid M(1..S) and the matching along-track low-pass (ALGORITHM.md §3, §4).

Scales
------
``M(S)`` is the map itself; a coarser scale ``s < S`` is the map low-passed by a
Gaussian of standard deviation ``sigma_s`` [cells] (default ``sigma = (4, 2)``
for ``s = 1, 2`` of ``S = 3``; in general, when not given, ``sigma_s = 2^(S - s)``):

    ``M(s) = (G_sigma * (v m)) / (G_sigma * v)``  at valid nodes, NaN elsewhere,

with ``v`` the validity mask (1 at finite nodes, 0 at NaN) and ``G_sigma *`` the
``scipy.ndimage.gaussian_filter`` (``mode="nearest"``). This normalized convolution
is the plain Gaussian low-pass where the map has no gaps, leaves every NaN node NaN
and every valid node finite (NaN never spreads), and near a gap averages only the
valid neighbours. Each scale carries its suitability ``A_s`` (§4), computed on that
scale's grid with the same :class:`~gravnav.maps.suitability.SuitabilityConfig`.

Both are kept on disk beside each other (:mod:`gravnav.maps.array_cache`, the
suitability cache directory): ``lowpass-<key>.npy``, ``key`` the SHA-256 of the
map's content hash, ``sigma_s`` and :data:`LOWPASS_VERSION`. A process that finds
them (the bench's map service, evaluator and figure worker; every run after the
first) never imports ``scipy.ndimage`` for the pyramid.

Along-track low-pass
--------------------
The measured sequence at scale ``s`` is low-passed along track with the same
spatial width: ``sigma_samples = sigma_s * cell_size / spacing``, ``spacing`` the
along-track distance between consecutive samples [m] (INS speed x match
interval). :func:`lowpass_sequence` is the 1-D normalized Gaussian convolution
(``gaussian_filter1d``, ``mode="nearest"``) with the same NaN rule. The particle
filters compare it with the *same* low-pass of their fine-map predictions along
their own histories (ALGORITHM.md §3 revision 2,
:mod:`gravnav.matchers.window_likelihood`); the 2-D pyramid serves the suitability
index and the coarse searches. Scale indices
in this module are 0-based: ``scales[0]`` is the coarsest, ``scales[-1]`` the map.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gravnav.maps.array_cache import cached_array
from gravnav.maps.grid import GravityMap
from gravnav.maps.suitability import SuitabilityConfig, default_cache_dir, lazy_ndimage
from gravnav.maps.suitability import suitability as compute_suitability

#: Bumped whenever the low-pass changes, so stale cache files are not reused.
LOWPASS_VERSION = "lowpass-v1"


def _normalized_lowpass(values: np.ndarray, smooth) -> np.ndarray:
    """``smooth(v m) / smooth(v)`` at finite entries, NaN at NaN entries."""
    valid = np.isfinite(values)
    if valid.all():
        return smooth(values)
    out = np.full(values.shape, np.nan)
    if not valid.any():
        return out
    num = smooth(np.where(valid, values, 0.0))
    den = smooth(valid.astype(np.float64))
    out[valid] = num[valid] / den[valid]
    return out


def lowpass_map(values: np.ndarray, sigma_cells: float) -> np.ndarray:
    """NaN-aware Gaussian low-pass of a grid (module docstring).

    Parameters
    ----------
    values : ndarray, shape (ny, nx)
        Grid values [any unit]; NaN = no coverage.
    sigma_cells : float
        Gaussian standard deviation [cells], >= 0 (0 returns a copy).

    Returns
    -------
    ndarray, shape (ny, nx)
    """
    v = np.asarray(values, dtype=np.float64)
    if not sigma_cells >= 0:
        raise ValueError(f"sigma_cells must be >= 0 [cells], got {sigma_cells!r}")
    if sigma_cells == 0:
        return v.copy()
    return _normalized_lowpass(v, lambda a: lazy_ndimage().gaussian_filter(a, float(sigma_cells), mode="nearest"))


def lowpass_cache_path(m: GravityMap, sigma_cells: float, cache_dir: Path | str | None = None) -> Path:
    """Where the low-pass of ``m`` by ``sigma_cells`` [cells] is cached (module docstring)."""
    h = hashlib.sha256()
    h.update(LOWPASS_VERSION.encode())
    h.update(m.content_hash().encode())
    h.update(repr(float(sigma_cells)).encode())
    d = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    return d / f"lowpass-{h.hexdigest()}.npy"


def cached_lowpass_map(m: GravityMap, sigma_cells: float, *, cache_dir: Path | str | None = None,
                       cache: bool = True) -> np.ndarray:
    """:func:`lowpass_map` of ``m.values``, read from the cache when it holds it (else computed and stored).

    ``cache=False`` neither reads nor writes; the values are bit for bit those :func:`lowpass_map` returns.
    """
    path = lowpass_cache_path(m, sigma_cells, cache_dir) if cache else None
    return cached_array(path, m.shape, lambda: lowpass_map(m.values, sigma_cells), "low-pass")


def lowpass_sequence(z: np.ndarray, sigma_samples: float, *, axis: int = -1) -> np.ndarray:
    """NaN-aware Gaussian low-pass of a measured sequence along track.

    Parameters
    ----------
    z : array_like
        Sequence(s) of measurements [mGal], samples along ``axis``; NaN = missing.
    sigma_samples : float
        Gaussian standard deviation [samples], >= 0 (0 returns a copy); see
        :meth:`MultiScaleMap.along_track_sigma_samples`.
    axis : int
        The along-track axis (default last).

    Returns
    -------
    ndarray
        Same shape; NaN exactly where ``z`` is NaN.
    """
    z = np.asarray(z, dtype=np.float64)
    if not sigma_samples >= 0:
        raise ValueError(f"sigma_samples must be >= 0 [samples], got {sigma_samples!r}")
    if sigma_samples == 0 or z.size == 0:
        return z.copy()
    return _normalized_lowpass(
        z, lambda a: lazy_ndimage().gaussian_filter1d(a, float(sigma_samples), axis=axis, mode="nearest")
    )


@dataclass(frozen=True, eq=False)
class MultiScaleMap:
    """A map with its Gaussian low-passed scales and their suitability (ALGORITHM.md §3).

    Parameters
    ----------
    scales : tuple of GravityMap
        Coarse .. fine [mGal]; ``scales[-1]`` is the map itself.
    suitability : tuple of GravityMap
        ``A_s`` in [0, 1] per scale, on the same grid as the scale.
    sigmas_cells : tuple of float
        Gaussian low-pass sigma per scale [cells]; 0.0 for the finest.
    """

    scales: tuple[GravityMap, ...]
    suitability: tuple[GravityMap, ...]
    sigmas_cells: tuple[float, ...]

    def __post_init__(self):
        object.__setattr__(self, "scales", tuple(self.scales))
        object.__setattr__(self, "suitability", tuple(self.suitability))
        object.__setattr__(self, "sigmas_cells", tuple(float(s) for s in self.sigmas_cells))
        n = len(self.scales)
        if n < 1:
            raise ValueError("scales must hold at least one map")
        if len(self.suitability) != n:
            raise ValueError(f"suitability must have one map per scale ({n}), got {len(self.suitability)}")
        if len(self.sigmas_cells) != n:
            raise ValueError(f"sigmas_cells must have one entry per scale ({n}), got {len(self.sigmas_cells)}")
        if self.sigmas_cells[-1] != 0.0:
            raise ValueError(f"sigmas_cells[-1] (the finest scale) must be 0.0, got {self.sigmas_cells[-1]}")
        for s, (m, a) in enumerate(zip(self.scales, self.suitability)):
            if a.shape != m.shape:
                raise ValueError(f"suitability[{s}] shape {a.shape} differs from scales[{s}] shape {m.shape}")

    @property
    def finest(self) -> GravityMap:
        """The map itself (``scales[-1]``)."""
        return self.scales[-1]

    @property
    def n_scales(self) -> int:
        """Number of scales ``S``."""
        return len(self.scales)

    def along_track_sigma_samples(self, s: int, spacing_m: float) -> float:
        """Along-track Gaussian sigma [samples] matching scale ``s`` (0-based).

        Parameters
        ----------
        s : int
            Scale index (0 = coarsest, ``n_scales - 1`` = the map; negative allowed).
        spacing_m : float
            Along-track distance between consecutive samples [m], > 0.

        Returns
        -------
        float
            ``sigmas_cells[s] * cell_size / spacing_m``; 0 at the finest scale.
        """
        if not spacing_m > 0:
            raise ValueError(f"spacing_m must be > 0 [m], got {spacing_m!r}")
        return self.sigmas_cells[s] * self.scales[s].cell_size / float(spacing_m)


def default_sigmas_cells(n_scales: int) -> tuple[float, ...]:
    """``sigma_s = 2^(S - s)`` [cells] for ``s = 1 .. S-1``, e.g. ``(4.0, 2.0)`` for ``S = 3``."""
    return tuple(float(2 ** (n_scales - s)) for s in range(1, n_scales))


def build_pyramid(
    m: GravityMap,
    *,
    n_scales: int = 3,
    sigmas_cells: tuple[float, ...] | None = None,
    suitability: SuitabilityConfig | None = None,
    cache_dir: Path | str | None = None,
    cache: bool = True,
) -> MultiScaleMap:
    """Build the multi-scale pyramid of ``m`` with the suitability of every scale.

    Parameters
    ----------
    m : GravityMap
        The map [mGal] (becomes the finest scale, unchanged).
    n_scales : int
        Number of scales ``S`` >= 1 (default 3; 1 = the map alone).
    sigmas_cells : tuple of float, optional
        Low-pass sigmas [cells] of the ``S - 1`` coarser scales, coarse .. fine,
        strictly decreasing and positive; default :func:`default_sigmas_cells`
        (``(4.0, 2.0)`` for ``S = 3``).
    suitability : SuitabilityConfig, optional
        Suitability configuration (default ``SuitabilityConfig()``).
    cache_dir : path, optional
        Cache directory of the suitability and the low-passed scales (None = the default one).
    cache : bool
        ``False`` disables both caches.

    Returns
    -------
    MultiScaleMap
    """
    if isinstance(n_scales, bool) or int(n_scales) != n_scales or n_scales < 1:
        raise ValueError(f"n_scales must be an integer >= 1, got {n_scales!r}")
    n_scales = int(n_scales)
    sig = default_sigmas_cells(n_scales) if sigmas_cells is None else tuple(float(s) for s in sigmas_cells)
    if len(sig) != n_scales - 1:
        raise ValueError(f"sigmas_cells must have n_scales - 1 = {n_scales - 1} entries, got {len(sig)}: {sig!r}")
    if any(not s > 0 for s in sig) or any(a <= b for a, b in zip(sig, sig[1:])):
        raise ValueError(f"sigmas_cells must be positive and strictly decreasing (coarse .. fine), got {sig!r}")
    config = SuitabilityConfig() if suitability is None else suitability
    scales = tuple(
        m.with_values(cached_lowpass_map(m, s, cache_dir=cache_dir, cache=cache), name=f"{m.name}@sigma{s:g}")
        for s in sig
    ) + (m,)
    suit = tuple(compute_suitability(sm, config, cache_dir=cache_dir, cache=cache) for sm in scales)
    return MultiScaleMap(scales=scales, suitability=suit, sigmas_cells=sig + (0.0,))
