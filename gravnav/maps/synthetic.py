"""Synthetic anomaly fields and the map-error field of the simulated world (ALGORITHM.md §2, §8).

Every generator takes an injected :class:`numpy.random.Generator` and returns a
:class:`~gravnav.maps.grid.GravityMap` [mGal] on a local grid of ``nx x ny`` nodes
with spacing ``spacing_m`` [m], centred on the local origin (``x0 = -(nx-1) dx / 2``,
likewise ``y0``), ``frame=None``.

Scenario fields (the paper's three test regions, §8)
-----------------------------------------------------
* :func:`strong_field` -- seamounts, i.e. isotropic Gaussian bumps
  ``A_k exp(-|p - c_k|^2 / (2 w_k^2))`` with ``A_k`` tens of mGal and widths
  ``w_k`` (the Gaussian sigma) of 3-10 km at random centres ``c_k``; a trench
  ``-D exp(-d^2 / (2 W^2))`` with ``d`` the distance to a random straight line;
  and a mild planar regional trend. Gradients of several mGal/km.
* :func:`flat_field` -- smooth Gaussian-correlated noise (see below) rescaled so
  that its RMS gradient magnitude (``np.gradient``) is exactly
  ``rms_gradient_mgal_per_km`` (default 0.2 mGal/km); the total range is then a
  few mGal.
* :func:`striped_field` -- parallel ridges ``a sin(2 pi (p . n) / P + phi)``, ``n``
  the unit normal to the ridge crests, ``P`` the period, ``phi`` a random phase,
  plus a small correlated perturbation. Along the crests every shift matches.

Map error (§2)
--------------
The truth field is ``truth = reference + e + b`` with ``b`` a constant datum offset
and ``e`` Gaussian-filtered white noise. Definition of "correlation length l":
``e`` has the Gaussian correlation function

    ``C(r) = sigma^2 exp(-r^2 / (2 l^2))``,  so ``corr(l) = exp(-1/2) ~= 0.607``.

White noise filtered with a Gaussian kernel of standard deviation ``s`` has the
correlation ``exp(-r^2 / (4 s^2))``, so the filter sigma is ``s = l / sqrt(2)``
[m], i.e. ``l / (sqrt(2) dx)`` cells east and ``l / (sqrt(2) dy)`` cells north.
The noise is generated on a grid padded by the kernel radius and cropped, so the
field is stationary up to the border. The sample is then demeaned (the datum
offset is a separate term) and rescaled to have exactly the standard deviation
``sigma`` over the grid. ``correlation_m = 0`` gives white noise.
"""

from __future__ import annotations

import math

import numpy as np

from gravnav.maps.grid import GravityMap
from gravnav.maps.suitability import lazy_ndimage

#: Gaussian kernel radius used by scipy's gaussian_filter [sigmas].
_TRUNCATE = 4.0


def _check_grid(nx: int, ny: int, spacing_m: float) -> None:
    if int(nx) != nx or nx < 2:
        raise ValueError(f"nx must be an integer >= 2, got {nx!r}")
    if int(ny) != ny or ny < 2:
        raise ValueError(f"ny must be an integer >= 2, got {ny!r}")
    if not spacing_m > 0:
        raise ValueError(f"spacing_m must be > 0 [m], got {spacing_m!r}")


def _local_grid(nx: int, ny: int, spacing_m: float):
    """Origin and node coordinates of a grid centred on the local origin [m]."""
    _check_grid(nx, ny, spacing_m)
    x0 = -0.5 * (nx - 1) * spacing_m
    y0 = -0.5 * (ny - 1) * spacing_m
    x = x0 + spacing_m * np.arange(nx)
    y = y0 + spacing_m * np.arange(ny)
    return x0, y0, x, y


def correlated_noise(rng: np.random.Generator, shape: tuple[int, int], sigma_cells: tuple[float, float]) -> np.ndarray:
    """Zero-mean, unit-std Gaussian-filtered white noise.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness.
    shape : (ny, nx)
        Output shape.
    sigma_cells : (float, float)
        Gaussian filter standard deviation along rows (north) and columns (east)
        [cells]; 0 gives white noise. The resulting correlation function is
        ``exp(-r^2 / (4 sigma^2))`` (see the module docstring).

    Returns
    -------
    ndarray, shape ``shape``
        Demeaned and scaled to unit sample standard deviation.
    """
    ny, nx = shape
    sy, sx = (float(s) for s in sigma_cells)
    if sy < 0 or sx < 0:
        raise ValueError(f"sigma_cells must be >= 0, got {sigma_cells!r}")
    py = int(math.ceil(_TRUNCATE * sy)) + 1 if sy > 0 else 0
    px = int(math.ceil(_TRUNCATE * sx)) + 1 if sx > 0 else 0
    white = rng.standard_normal((ny + 2 * py, nx + 2 * px))
    if sy > 0 or sx > 0:
        white = lazy_ndimage().gaussian_filter(white, (sy, sx), mode="constant", truncate=_TRUNCATE)
    e = white[py : py + ny, px : px + nx]
    e = e - e.mean()
    std = e.std()
    return e / std if std > 0 else e


def map_error_field(
    grid: GravityMap, rng: np.random.Generator, *, sigma_mgal: float = 1.0, correlation_m: float = 5000.0
) -> np.ndarray:
    """Spatially correlated map-error field on ``grid``'s nodes (ALGORITHM.md §2).

    Parameters
    ----------
    grid : GravityMap
        Supplies the shape and spacing (values are not used).
    rng : numpy.random.Generator
        Source of randomness.
    sigma_mgal : float
        Standard deviation of the error over the grid [mGal]; met exactly.
    correlation_m : float
        Correlation length ``l`` [m] of the Gaussian correlation function
        ``exp(-r^2 / (2 l^2))`` (correlation 0.607 at lag ``l``); 0 = white.

    Returns
    -------
    ndarray, shape (ny, nx)
        Zero-mean error [mGal] with ``std == sigma_mgal``.
    """
    if not sigma_mgal >= 0:
        raise ValueError(f"sigma_mgal must be >= 0 [mGal], got {sigma_mgal!r}")
    if not correlation_m >= 0:
        raise ValueError(f"correlation_m must be >= 0 [m], got {correlation_m!r}")
    s = correlation_m / math.sqrt(2.0)
    e = correlated_noise(rng, grid.shape, (s / grid.dy, s / grid.dx))
    return sigma_mgal * e


def truth_field(
    reference: GravityMap,
    rng: np.random.Generator,
    *,
    error_sigma_mgal: float = 1.0,
    correlation_m: float = 5000.0,
    datum_offset_mgal: float = 0.0,
) -> GravityMap:
    """The simulated world's anomaly: ``reference + map error + datum offset`` (ALGORITHM.md §2).

    Parameters
    ----------
    reference : GravityMap
        The map the matchers see [mGal].
    rng : numpy.random.Generator
        Source of randomness for the map error.
    error_sigma_mgal : float
        Map-error standard deviation [mGal] (default 1.0).
    correlation_m : float
        Map-error correlation length [m] (default 5000), see :func:`map_error_field`.
    datum_offset_mgal : float
        Constant offset added everywhere [mGal] (default 0).

    Returns
    -------
    GravityMap
        Same grid, frame and interpolation method as ``reference``; NaN where the
        reference is NaN.
    """
    e = map_error_field(reference, rng, sigma_mgal=error_sigma_mgal, correlation_m=correlation_m)
    return reference.with_values(reference.values + e + float(datum_offset_mgal), name=f"{reference.name}-truth")


def strong_field(
    rng: np.random.Generator,
    *,
    nx: int = 500,
    ny: int = 500,
    spacing_m: float = 500.0,
    seamount_density_per_1000km2: float = 2.5,
    seamount_amplitude_mgal: tuple[float, float] = (20.0, 60.0),
    seamount_width_m: tuple[float, float] = (3000.0, 10000.0),
    trench_depth_mgal: float = 60.0,
    trench_width_m: float = 8000.0,
    regional_gradient_mgal_per_km: float = 0.05,
    name: str = "strong",
) -> GravityMap:
    """Strong-feature region: seamounts and a trench on a mild regional trend.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness (positions, amplitudes, widths, orientations).
    nx, ny : int
        Number of nodes east / north.
    spacing_m : float
        Node spacing [m].
    seamount_density_per_1000km2 : float
        Mean number of seamounts per 1000 km^2 of map; the count is
        ``round(density * area)``, at least 1. Centres are uniform over the map
        extended by 10 km on every side.
    seamount_amplitude_mgal : (float, float)
        Range of the (uniform) peak amplitudes [mGal].
    seamount_width_m : (float, float)
        Range of the (uniform) Gaussian widths (sigma) [m].
    trench_depth_mgal : float
        Depth of the trench's Gaussian trough [mGal] (the trough is negative).
    trench_width_m : float
        Gaussian width (sigma) of the trench across its axis [m].
    regional_gradient_mgal_per_km : float
        Magnitude of the planar regional trend [mGal/km], random direction.
    name : str
        Map label.

    Returns
    -------
    GravityMap
        Anomaly [mGal]; RMS gradient of several mGal/km at the defaults.
    """
    x0, y0, x, y = _local_grid(nx, ny, spacing_m)
    lo_a, hi_a = seamount_amplitude_mgal
    lo_w, hi_w = seamount_width_m
    if not 0 < lo_w <= hi_w:
        raise ValueError(
            f"seamount_width_m must be an increasing pair of positive widths [m], got {seamount_width_m!r}"
        )
    if not lo_a <= hi_a:
        raise ValueError(f"seamount_amplitude_mgal must be an increasing pair [mGal], got {seamount_amplitude_mgal!r}")
    if not seamount_density_per_1000km2 >= 0:
        raise ValueError(f"seamount_density_per_1000km2 must be >= 0, got {seamount_density_per_1000km2!r}")
    if not trench_width_m > 0:
        raise ValueError(f"trench_width_m must be > 0 [m], got {trench_width_m!r}")
    margin = 10_000.0
    area_km2 = ((x[-1] - x[0] + 2 * margin) * (y[-1] - y[0] + 2 * margin)) / 1e6
    k = max(1, int(round(seamount_density_per_1000km2 * area_km2 / 1000.0)))
    cx = rng.uniform(x[0] - margin, x[-1] + margin, k)
    cy = rng.uniform(y[0] - margin, y[-1] + margin, k)
    amp = rng.uniform(lo_a, hi_a, k)
    w = rng.uniform(lo_w, hi_w, k)
    # separable Gaussians: field = Ey^T diag(amp) Ex, (ny, k) @ (k, nx)
    ex = np.exp(-0.5 * ((x[None, :] - cx[:, None]) / w[:, None]) ** 2)
    ey = np.exp(-0.5 * ((y[None, :] - cy[:, None]) / w[:, None]) ** 2)
    values = (ey.T * amp) @ ex

    # trench: a straight line through a point near the centre, random orientation
    half = 0.25 * np.array([x[-1] - x[0], y[-1] - y[0]])
    c = rng.uniform(-half, half)
    theta = rng.uniform(0.0, np.pi)
    normal = np.array([np.cos(theta), np.sin(theta)])
    d = (x[None, :] - c[0]) * normal[0] + (y[:, None] - c[1]) * normal[1]
    values -= trench_depth_mgal * np.exp(-0.5 * (d / trench_width_m) ** 2)

    # regional planar trend
    phi = rng.uniform(0.0, 2 * np.pi)
    g = regional_gradient_mgal_per_km / 1000.0
    values += g * (np.cos(phi) * x[None, :] + np.sin(phi) * y[:, None])
    return GravityMap(values, x0, y0, spacing_m, spacing_m, None, name)


def flat_field(
    rng: np.random.Generator,
    *,
    nx: int = 500,
    ny: int = 500,
    spacing_m: float = 500.0,
    correlation_m: float = 6000.0,
    rms_gradient_mgal_per_km: float = 0.2,
    name: str = "flat",
) -> GravityMap:
    """Weak-feature flat region: smooth correlated noise with a low gradient.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness.
    nx, ny : int
        Number of nodes east / north.
    spacing_m : float
        Node spacing [m].
    correlation_m : float
        Gaussian correlation length [m] (module docstring), default 6 km.
    rms_gradient_mgal_per_km : float
        RMS of ``|grad m|`` over the grid, by ``np.gradient`` [mGal/km]; met
        exactly. For a Gaussian field it is ``sqrt(2) std / l``, so the defaults
        give a standard deviation ~0.85 mGal and a total range ~5 mGal.
    name : str
        Map label.

    Returns
    -------
    GravityMap
        Zero-mean anomaly [mGal].
    """
    x0, y0, _, _ = _local_grid(nx, ny, spacing_m)
    if not correlation_m > 0:
        raise ValueError(f"correlation_m must be > 0 [m], got {correlation_m!r}")
    if not rms_gradient_mgal_per_km >= 0:
        raise ValueError(f"rms_gradient_mgal_per_km must be >= 0 [mGal/km], got {rms_gradient_mgal_per_km!r}")
    s = correlation_m / math.sqrt(2.0) / spacing_m
    e = correlated_noise(rng, (ny, nx), (s, s))
    gy, gx = np.gradient(e, spacing_m / 1000.0)
    rms = math.sqrt(float(np.mean(gx**2 + gy**2)))
    values = e * (rms_gradient_mgal_per_km / rms)
    return GravityMap(values, x0, y0, spacing_m, spacing_m, None, name)


def striped_field(
    rng: np.random.Generator,
    *,
    nx: int = 500,
    ny: int = 500,
    spacing_m: float = 500.0,
    period_m: float = 15_000.0,
    heading_deg: float = 45.0,
    amplitude_mgal: float = 15.0,
    perturbation_mgal: float = 1.0,
    perturbation_correlation_m: float = 5000.0,
    name: str = "striped",
) -> GravityMap:
    """Repetitive striped region: parallel sinusoidal ridges plus a small perturbation.

    ``m(p) = amplitude sin(2 pi (p . n) / period + phi) + perturbation``, with ``n``
    the unit normal to the crests (heading ``heading_deg + 90``) and ``phi``
    uniform in [0, 2 pi).

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of randomness (phase, perturbation).
    nx, ny : int
        Number of nodes east / north.
    spacing_m : float
        Node spacing [m].
    period_m : float
        Ridge spacing [m] (the paper's region: 10-20 km); more than 2 cells.
    heading_deg : float
        Direction of the ridge crests [deg, clockwise from north].
    amplitude_mgal : float
        Sinusoid amplitude [mGal] (~10-20).
    perturbation_mgal : float
        Standard deviation of the correlated perturbation [mGal].
    perturbation_correlation_m : float
        Gaussian correlation length of the perturbation [m].
    name : str
        Map label.

    Returns
    -------
    GravityMap
        Anomaly [mGal].
    """
    x0, y0, x, y = _local_grid(nx, ny, spacing_m)
    if not period_m > 2 * spacing_m:
        raise ValueError(f"period_m must exceed two cells ({2 * spacing_m} m), got {period_m!r}")
    if not perturbation_mgal >= 0:
        raise ValueError(f"perturbation_mgal must be >= 0 [mGal], got {perturbation_mgal!r}")
    if not perturbation_correlation_m >= 0:
        raise ValueError(f"perturbation_correlation_m must be >= 0 [m], got {perturbation_correlation_m!r}")
    psi = np.deg2rad(heading_deg + 90.0)
    n_east, n_north = np.sin(psi), np.cos(psi)
    phase = rng.uniform(0.0, 2 * np.pi)
    u = x[None, :] * n_east + y[:, None] * n_north
    values = amplitude_mgal * np.sin(2 * np.pi * u / period_m + phase)
    s = perturbation_correlation_m / math.sqrt(2.0) / spacing_m
    values = values + perturbation_mgal * correlated_noise(rng, (ny, nx), (s, s))
    return GravityMap(values, x0, y0, spacing_m, spacing_m, None, name)
