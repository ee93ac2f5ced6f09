"""Map readers: geographic grids (netCDF, Mercator img, EIGEN-6C4, ASCII) -> local metric maps.

Implements the "reference map" input of ALGORITHM.md §3 in the frame of §1: every
reader returns a :class:`~gravnav.maps.grid.GravityMap` on a regular grid in a
local azimuthal-equidistant frame (:class:`~gravnav.conventions.LocalFrame`) about
the centre of the grid's coverage, unless a frame is given.

Geographic grid -> local grid
-----------------------------
A geographic grid holds values ``g(lambda_j, phi_i)`` [mGal] at longitudes
``lambda_j`` and latitudes ``phi_i`` (rectilinear: the latitude spacing may vary,
as in a Mercator grid). The local grid has nodes ``x_k = k dx``, ``y_l = l dy``
(integers ``k, l``; the frame origin is a node). Each node is mapped back,
``(lambda, phi) = F^-1(x, y)`` (pyproj, vectorized), and valued by bilinear
interpolation in ``(lambda, phi)``::

    m(x, y) = (1-s)(1-t) g00 + s(1-t) g01 + (1-s)t g10 + st g11,
    s = (lambda - lambda_j)/(lambda_{j+1} - lambda_j),  t = (phi - phi_i)/(phi_{i+1} - phi_i).

The local grid is the largest axis-aligned rectangle of nodes whose inverse images
all lie inside the interpolable coverage ``[lambda_0, lambda_{n-1}] x [phi_0, phi_{m-1}]``
(the outermost value positions), so the map has no NaN rim. Default spacing
``dx = dy``: the length of the WGS84 meridian arc of one latitude spacing ``dphi``
centred on the frame's latitude (pyproj.Geod; ``~ M(phi_c) dphi`` with ``M`` the
meridian radius of curvature).

Registration
------------
Coordinates in a file are where the values are. Gridline registration: the
coverage is bounded by the outermost nodes. Pixel registration (GMT
``node_offset = 1``): values are cell means at cell centres and the reported
coverage (:attr:`GeographicGrid.coverage`) extends half a cell beyond the outermost
centres; interpolation still uses the centres.

Special files
-------------
* ``tasman_grav.nc`` (Sandwell & Smith img extract): ``y`` is Mercator latitude,
  ``phi = 2 atan(exp(y pi/180)) - 90 deg``, values in 0.1 mGal.
* ``earth-gravity-10arcmin.nc`` (EIGEN-6C4 at 10 km above the ellipsoid): the
  gravity disturbance ``dg = g(phi, h) - gamma(phi, h)`` [mGal] with ``gamma`` the
  WGS84 normal gravity (boule; Somigliana ``gamma_0 = gamma_e (1 + k sin^2 phi) /
  sqrt(1 - e^2 sin^2 phi)`` at ``h = 0``).
"""

from __future__ import annotations

import inspect
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from gravnav.conventions import LocalFrame, meridian_arc_m
from gravnav.maps.grid import GravityMap

Registration = Literal["gridline", "pixel"]

_LON_NAMES = ("lon", "longitude", "x", "long", "lons")
_LAT_NAMES = ("lat", "latitude", "y", "lats")
_ANGLE_TOL = 1e-9  # [deg] slack on coverage tests


# --------------------------------------------------------------------------- geometry
def mercator_to_latitude(y_deg) -> np.ndarray:
    """Spherical Mercator ordinate ``y`` [deg] -> latitude [deg]: ``2 atan(exp(y pi/180)) - 90``."""
    return np.degrees(2.0 * np.arctan(np.exp(np.radians(np.asarray(y_deg, dtype=float))))) - 90.0


def wrap_longitude(lon) -> np.ndarray:
    """Longitude(s) [deg] wrapped into [-180, 180)."""
    return (np.asarray(lon, dtype=float) + 180.0) % 360.0 - 180.0


def normal_gravity_mgal(lat_deg, height_m) -> np.ndarray:
    """WGS84 normal gravity ``gamma(phi, h)`` [mGal] at geodetic latitude [deg], height [m].

    Closed form valid on and above the ellipsoid (boule; Lakshmanan 1991 / Li & Götze 2001).
    """
    import boule

    lat = np.asarray(lat_deg, dtype=float)
    h = np.asarray(height_m, dtype=float)
    fn = boule.WGS84.normal_gravity
    if "coordinates" in inspect.signature(fn).parameters:  # boule >= 0.5
        lat_b, h_b = np.broadcast_arrays(lat, h)
        return np.asarray(fn((np.zeros_like(lat_b), lat_b, h_b)), dtype=float)
    return np.asarray(fn(lat, h), dtype=float)  # boule < 0.5: normal_gravity(latitude, height)


# ----------------------------------------------------------------- geographic grid
def _continuous_longitudes(lon: np.ndarray):
    """Order making ``lon`` strictly increasing without a wrap jump; returns (order, lon_out).

    Duplicated columns (-180 and 180, or 0 and 360) are dropped. The output starts at
    the first column after the largest longitude gap and keeps the input's convention
    (0..360 stays 0..360, -180..180 stays -180..180; a grid across the antimeridian
    runs past 180).
    """
    lon = np.asarray(lon, dtype=float)
    m = np.mod(lon, 360.0)
    order = np.argsort(m, kind="stable")
    ms = m[order]
    keep = np.r_[True, np.diff(ms) > 1e-9]
    order, ms = order[keep], ms[keep]
    if ms.size > 1:
        gaps = np.diff(np.r_[ms, ms[0] + 360.0])
        start = 0 if gaps[-1] >= gaps.max() - 1e-9 else int(np.argmax(gaps)) + 1
        order = np.roll(order, -start)
        ms = np.roll(ms, -start)
        ms = ms + 360.0 * np.r_[0.0, np.cumsum(np.diff(ms) < 0)]
    first = lon.min() + np.mod(ms[0] - lon.min(), 360.0)
    return order, ms + (first - ms[0])


def _crop_axes(lon: np.ndarray, lat: np.ndarray, region):
    """Indices of the columns / rows inside ``region`` and the cropped continuous longitudes.

    Returns ``(jx, lon_out, iy)``: columns ``jx`` ordered east from ``lon_min`` (duplicates
    removed), ``lon_out = lon_min + offset`` [deg], rows ``iy`` in file order.
    """
    lon_min, lon_max, lat_min, lat_max = (float(r) for r in region)
    if not lat_max > lat_min:
        raise ValueError(f"region latitude range must increase, got {lat_min}..{lat_max}")
    width = np.mod(lon_max - lon_min, 360.0)
    if width == 0.0 and lon_max != lon_min:
        width = 360.0
    off = np.mod(np.asarray(lon, dtype=float) - lon_min, 360.0)
    off = np.where(off > 360.0 - _ANGLE_TOL, off - 360.0, off)
    jx = np.nonzero(off <= width + _ANGLE_TOL)[0]
    jx = jx[np.argsort(off[jx], kind="stable")]
    if jx.size:
        jx = jx[np.r_[True, np.diff(off[jx]) > 1e-9]]
    lat = np.asarray(lat, dtype=float)
    iy = np.nonzero((lat >= lat_min - _ANGLE_TOL) & (lat <= lat_max + _ANGLE_TOL))[0]
    return jx, lon_min + off[jx], iy


@dataclass(frozen=True, eq=False)
class GeographicGrid:
    """A gravity grid in geographic coordinates, axes increasing (rows south -> north).

    Parameters
    ----------
    lon : ndarray, shape (nx,)
        Longitudes of the value positions [deg], strictly increasing and continuous
        (may run past 180, e.g. 170..190 or 0..360).
    lat : ndarray, shape (ny,)
        Geodetic latitudes of the value positions [deg], strictly increasing (spacing may vary).
    values : ndarray, shape (ny, nx)
        Anomaly [mGal]; NaN = no data.
    registration : {"gridline", "pixel"}
        Where the values sit relative to the coverage (see module docstring).
    name : str
        Label (file stem).
    source : str
        The file it came from, or "".
    coverage : tuple or None
        ``(lon_min, lon_max, lat_min, lat_max)`` [deg] covered by the grid; computed
        from the registration when None.
    """

    lon: np.ndarray
    lat: np.ndarray
    values: np.ndarray
    registration: Registration = "gridline"
    name: str = "map"
    source: str = ""
    coverage: tuple | None = field(default=None)

    def __post_init__(self):
        lon = np.array(self.lon, dtype=float)  # own copies: they are made read-only below
        lat = np.array(self.lat, dtype=float)
        v = np.array(self.values, dtype=float)
        where = f" in {self.source}" if self.source else ""
        if lon.ndim != 1 or lat.ndim != 1 or v.shape != (lat.size, lon.size):
            raise ValueError(
                f"grid{where}: values shape {v.shape} does not match lat ({lat.size},) x lon ({lon.size},)"
            )
        if lon.size < 2 or lat.size < 2:
            raise ValueError(f"grid{where} needs at least 2 x 2 values, got {v.shape}")
        if not (np.all(np.diff(lon) > 0) and np.all(np.diff(lat) > 0)):
            raise ValueError(f"grid{where}: lon and lat must be strictly increasing (use from_axes)")
        if self.registration not in ("gridline", "pixel"):
            raise ValueError(f"registration must be 'gridline' or 'pixel', got {self.registration!r}")
        for a in (lon, lat, v):
            a.setflags(write=False)
        object.__setattr__(self, "lon", lon)
        object.__setattr__(self, "lat", lat)
        object.__setattr__(self, "values", v)
        if self.coverage is None:
            if self.registration == "pixel":
                hx0, hx1 = 0.5 * (lon[1] - lon[0]), 0.5 * (lon[-1] - lon[-2])
                hy0, hy1 = 0.5 * (lat[1] - lat[0]), 0.5 * (lat[-1] - lat[-2])
                cov = (lon[0] - hx0, lon[-1] + hx1, lat[0] - hy0, lat[-1] + hy1)
            else:
                cov = (lon[0], lon[-1], lat[0], lat[-1])
            object.__setattr__(self, "coverage", tuple(float(c) for c in cov))

    @classmethod
    def from_axes(cls, lon, lat, values, **kw) -> GeographicGrid:
        """Build from axes in any order/convention: sorts rows south -> north, makes
        longitudes continuous (handles 0..360, -180..180, a grid across the antimeridian,
        a duplicated -180/180 column)."""
        lon = np.asarray(lon, dtype=float)
        lat = np.asarray(lat, dtype=float)
        v = np.asarray(values, dtype=float)
        if v.shape != (lat.size, lon.size):
            src = kw.get("source", "")
            raise ValueError(
                f"grid{' in ' + src if src else ''}: values shape {v.shape} does not match "
                f"lat ({lat.size},) x lon ({lon.size},)"
            )
        lat_order = np.argsort(lat, kind="stable")
        lon_order, lon_c = _continuous_longitudes(lon)
        return cls(lon_c, lat[lat_order], v[np.ix_(lat_order, lon_order)], **kw)

    @property
    def node_bounds(self) -> tuple[float, float, float, float]:
        """``(lon_min, lon_max, lat_min, lat_max)`` of the value positions [deg] (interpolable area)."""
        return (float(self.lon[0]), float(self.lon[-1]), float(self.lat[0]), float(self.lat[-1]))

    @property
    def shape(self) -> tuple[int, int]:
        return self.values.shape

    def _wrap_into(self, lon) -> np.ndarray:
        """Longitudes shifted by multiples of 360 into ``[lon[0], lon[0] + 360)``."""
        return self.lon[0] + np.mod(np.asarray(lon, dtype=float) - self.lon[0], 360.0)

    def interp(self, lon, lat) -> np.ndarray:
        """Bilinear value [mGal] at geographic points [deg] (any longitude convention); NaN outside."""
        lon_q = self._wrap_into(lon)
        lat_q = np.asarray(lat, dtype=float)
        lon_q, lat_q = np.broadcast_arrays(lon_q, lat_q)
        tol = _ANGLE_TOL
        # a point just below lon[0] wraps to lon[0] + 360 - eps; bring it back
        lon_q = np.where(lon_q > self.lon[-1] + tol, lon_q - 360.0, lon_q)
        inside = (
            (lon_q >= self.lon[0] - tol) & (lon_q <= self.lon[-1] + tol)
            & (lat_q >= self.lat[0] - tol) & (lat_q <= self.lat[-1] + tol)
        )
        lon_c = np.clip(lon_q, self.lon[0], self.lon[-1])
        lat_c = np.clip(lat_q, self.lat[0], self.lat[-1])
        j = np.clip(np.searchsorted(self.lon, lon_c, side="right") - 1, 0, self.lon.size - 2)
        i = np.clip(np.searchsorted(self.lat, lat_c, side="right") - 1, 0, self.lat.size - 2)
        s = (lon_c - self.lon[j]) / (self.lon[j + 1] - self.lon[j])
        t = (lat_c - self.lat[i]) / (self.lat[i + 1] - self.lat[i])
        g = self.values
        m = (1 - t) * ((1 - s) * g[i, j] + s * g[i, j + 1]) + t * ((1 - s) * g[i + 1, j] + s * g[i + 1, j + 1])
        return np.where(inside, m, np.nan)

    def crop(self, region) -> GeographicGrid:
        """The values inside ``region = (lon_min, lon_max, lat_min, lat_max)`` [deg]
        (longitudes in any convention; ``lon_max < lon_min`` crosses the antimeridian)."""
        jx, lon_new, iy = _crop_axes(self.lon, self.lat, region)
        if jx.size < 2 or iy.size < 2:
            raise ValueError(
                f"region {tuple(region)} holds {iy.size} x {jx.size} values of grid "
                f"{self.name!r} (coverage {self.coverage}); need at least 2 x 2"
            )
        return GeographicGrid(
            lon_new, self.lat[iy], self.values[np.ix_(iy, jx)], self.registration, self.name, self.source
        )

    def to_local(self, *, frame: LocalFrame | None = None, spacing_m=None, name: str | None = None) -> GravityMap:
        """Project onto a regular local metric grid (see module docstring)."""
        return project_to_local(self, frame=frame, spacing_m=spacing_m, name=name)


# ----------------------------------------------------------------- projection
def _spacing(grid: GeographicGrid, frame: LocalFrame, spacing_m) -> tuple[float, float]:
    if spacing_m is None:
        lat_mid = 0.5 * (grid.lat[1:] + grid.lat[:-1])
        dlat = float(np.interp(frame.lat0, lat_mid, np.diff(grid.lat)))
        d = meridian_arc_m(frame.lat0, dlat)
        return d, d
    sp = np.atleast_1d(np.asarray(spacing_m, dtype=float))
    if sp.size == 1:
        sp = np.r_[sp, sp]
    if sp.size != 2 or not np.all(np.isfinite(sp)) or not np.all(sp > 0):
        raise ValueError(f"spacing_m must be a positive number or (dx, dy) pair [m], got {spacing_m!r}")
    return float(sp[0]), float(sp[1])


def _row_runs(mask: np.ndarray):
    """Per row, the longest run of True: ``(left, right)`` column indices (right < left if none)."""
    ny, nx = mask.shape
    padded = np.zeros((ny, nx + 2), dtype=np.int8)
    padded[:, 1:-1] = mask
    d = np.diff(padded, axis=1)
    rs, cs = np.nonzero(d == 1)
    _, ce = np.nonzero(d == -1)  # same rows, same order: each run has one start and one end
    left = np.zeros(ny, dtype=np.int64)
    right = np.full(ny, -1, dtype=np.int64)
    if rs.size:
        order = np.lexsort((-(ce - cs), rs))
        r_sorted = rs[order]
        first = order[np.r_[True, r_sorted[1:] != r_sorted[:-1]]]
        left[rs[first]] = cs[first]
        right[rs[first]] = ce[first] - 1
    return left, right


def largest_rectangle(mask: np.ndarray, block: int = 256) -> tuple[int, int, int, int]:
    """Largest axis-aligned all-True rectangle in a boolean grid whose True cells form
    one interval per row (convex-like coverage); returns ``(i0, i1, j0, j1)`` inclusive.

    Searches all row ranges ``[i0, i1]``: width = min(right) - max(left) + 1 over the rows,
    area = width x height; vectorized in blocks of start rows to bound memory.
    """
    left, right = _row_runs(np.asarray(mask, dtype=bool))
    ny = left.size
    big = np.iinfo(np.int64).max // 4
    best = (0, -1, -1, 0, -1)  # area, i0, i1, j0, j1
    js = np.arange(ny)
    for b0 in range(0, ny, block):
        starts = np.arange(b0, min(b0 + block, ny))
        valid = js[None, :] >= starts[:, None]
        max_left = np.maximum.accumulate(np.where(valid, left[None, :], -big), axis=1)
        min_right = np.minimum.accumulate(np.where(valid, right[None, :], big), axis=1)
        width = min_right - max_left + 1
        height = js[None, :] - starts[:, None] + 1
        area = np.where(valid & (width > 0), width * height, 0)
        k = int(np.argmax(area))
        a = int(area.flat[k])
        if a > best[0]:
            r, j = divmod(k, ny)
            best = (a, int(starts[r]), int(j), int(max_left[r, j]), int(min_right[r, j]))
    if best[0] == 0:
        raise ValueError("no node of the local grid falls inside the coverage")
    return best[1], best[2], best[3], best[4]


def project_to_local(
    grid: GeographicGrid,
    *,
    frame: LocalFrame | None = None,
    spacing_m=None,
    name: str | None = None,
) -> GravityMap:
    """Resample a geographic grid onto the largest regular local grid inside its coverage.

    Parameters
    ----------
    grid : GeographicGrid
    frame : LocalFrame, optional
        Default: azimuthal equidistant about the centre of ``grid.coverage``.
    spacing_m : float or (float, float), optional
        Node spacing ``dx = dy`` or ``(dx, dy)`` [m]; default the latitude spacing
        of the grid at the frame's latitude, in metres.
    name : str, optional
        Map name; default ``grid.name``.

    Returns
    -------
    GravityMap
        Values [mGal], rows south -> north, nodes at integer multiples of the spacing
        (the frame origin is a node when inside), ``frame`` attached.
    """
    if frame is None:
        lo0, lo1, la0, la1 = grid.coverage
        frame = LocalFrame(lon0=float(wrap_longitude(0.5 * (lo0 + lo1))), lat0=float(0.5 * (la0 + la1)))
    dx, dy = _spacing(grid, frame, spacing_m)
    L0, L1, P0, P1 = grid.node_bounds
    # bounding box of the interpolable area in the local frame, from its densely sampled edge
    n = 512
    s = np.linspace(0.0, 1.0, n)
    edge_lon = np.concatenate([L0 + (L1 - L0) * s, np.full(n, L1), L1 - (L1 - L0) * s, np.full(n, L0)])
    edge_lat = np.concatenate([np.full(n, P0), P0 + (P1 - P0) * s, np.full(n, P1), P1 - (P1 - P0) * s])
    ex, ey = frame.forward(wrap_longitude(edge_lon), edge_lat)
    ex, ey = np.asarray(ex), np.asarray(ey)
    if not (np.all(np.isfinite(ex)) and np.all(np.isfinite(ey))):
        raise ValueError(f"grid {grid.name!r} coverage cannot be projected about {frame}")
    kx = np.arange(np.ceil(ex.min() / dx), np.floor(ex.max() / dx) + 1)
    ky = np.arange(np.ceil(ey.min() / dy), np.floor(ey.max() / dy) + 1)
    if kx.size < 2 or ky.size < 2:
        raise ValueError(f"grid {grid.name!r} coverage is smaller than two nodes at spacing {dx} x {dy} m")
    X, Y = np.meshgrid(kx * dx, ky * dy)
    lon, lat = frame.inverse(X, Y)
    lon = grid._wrap_into(lon)
    lon = np.where(lon > L1 + _ANGLE_TOL, lon - 360.0, lon)
    inside = (lon >= L0 - _ANGLE_TOL) & (lon <= L1 + _ANGLE_TOL) & (lat >= P0 - _ANGLE_TOL) & (lat <= P1 + _ANGLE_TOL)
    i0, i1, j0, j1 = largest_rectangle(inside)
    if i1 - i0 < 1 or j1 - j0 < 1:
        raise ValueError(f"grid {grid.name!r}: the coverage holds no 2 x 2 block of local nodes")
    sl = (slice(i0, i1 + 1), slice(j0, j1 + 1))
    values = grid.interp(lon[sl], lat[sl])
    return GravityMap(values, float(kx[j0] * dx), float(ky[i0] * dy), dx, dy, frame, name or grid.name)


def read_geographic_grid(lon, lat, values, *, frame: LocalFrame | None = None, spacing_m=None, name: str = "map",
                         registration: Registration = "gridline") -> GravityMap:
    """Project a lon/lat grid [deg] of values [mGal] onto a local metric grid.

    Rows and columns may come in any order; longitudes in 0..360 or -180..180.
    See :func:`project_to_local` for ``frame`` and ``spacing_m``.
    """
    grid = GeographicGrid.from_axes(lon, lat, values, registration=registration, name=name)
    return project_to_local(grid, frame=frame, spacing_m=spacing_m, name=name)


# ----------------------------------------------------------------- netCDF
def _netcdf_engine(path: Path) -> str:
    with open(path, "rb") as f:
        magic = f.read(8)
    if magic.startswith(b"\x89HDF"):
        return "h5netcdf"
    if magic.startswith(b"CDF"):
        return "scipy"  # classic netCDF-3
    raise ValueError(f"{path}: not a netCDF file (neither HDF5/netCDF-4 nor classic netCDF signature)")


def _check_file(path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"grid file {str(path)!r} does not exist")
    return path


def _coord_name(da, names: tuple[str, ...], axis: str) -> str | None:
    """The dim of ``da`` that is longitude (``axis="east"``) or latitude (``"north"``)."""
    for dim in da.dims:
        if str(dim).lower() in names:
            return dim
    for dim in da.dims:
        units = str(da[dim].attrs.get("units", "")).lower() if dim in da.coords else ""
        if units.startswith("degree") and (units.endswith(axis) or units.endswith("_" + axis[0])):
            return dim
    return None


def load_netcdf_geographic(
    path,
    *,
    variable: str | None = None,
    scale: float = 1.0,
    lat_transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> GeographicGrid:
    """Read a GMT / COARDS / CF netCDF grid into a :class:`GeographicGrid` (no projection).

    Parameters
    ----------
    path : path
    variable : str, optional
        Data variable; default ``z`` or else the only 2-D data variable.
    scale : float
        Factor applied to the decoded values (e.g. 0.1 for grids in 0.1 mGal).
    lat_transform : callable, optional
        Maps the file's latitude coordinate to geodetic latitude [deg] (e.g.
        :func:`mercator_to_latitude`); applied to the registration-aware coverage too.
    """
    import xarray as xr

    path = _check_file(path)
    engine = _netcdf_engine(path)
    with xr.open_dataset(path, engine=engine) as ds:
        if variable is None:
            two_d = [k for k, v in ds.data_vars.items() if v.ndim == 2]
            if "z" in ds.data_vars and ds["z"].ndim == 2:
                variable = "z"
            elif len(two_d) == 1:
                variable = two_d[0]
            else:
                raise ValueError(
                    f"{path}: cannot choose the grid variable among 2-D variables {two_d}; pass variable="
                )
        if variable not in ds.variables:
            raise ValueError(f"{path}: no variable {variable!r}; variables are {sorted(map(str, ds.variables))}")
        da = ds[variable]
        if da.ndim != 2:
            raise ValueError(f"{path}: variable {variable!r} has dims {da.dims}, expected a 2-D (lat, lon) grid")
        lon_name = _coord_name(da, _LON_NAMES, "east")
        lat_name = _coord_name(da, _LAT_NAMES, "north")
        if lon_name is None or lat_name is None or lon_name == lat_name:
            raise ValueError(f"{path}: cannot tell longitude and latitude apart in dims {da.dims} of {variable!r}")
        if lon_name not in ds.variables or lat_name not in ds.variables:
            raise ValueError(f"{path}: coordinate variables {lon_name!r}/{lat_name!r} missing (GMT x_range grids unsupported)")
        da = da.transpose(lat_name, lon_name)
        values = np.asarray(da.values, dtype=float)
        # CF packing not decoded by xarray (e.g. opened raw)
        if "scale_factor" in da.attrs:
            values = values * float(da.attrs["scale_factor"])
        if "add_offset" in da.attrs:
            values = values + float(da.attrs["add_offset"])
        lon = np.asarray(ds[lon_name].values, dtype=float)
        lat_file = np.asarray(ds[lat_name].values, dtype=float)
        offset = da.attrs.get("node_offset", ds.attrs.get("node_offset", 0))
        registration: Registration = "pixel" if int(np.asarray(offset).ravel()[0]) == 1 else "gridline"
    values = values * float(scale)
    if lat_transform is None:
        grid = GeographicGrid.from_axes(lon, lat_file, values, registration=registration, name=path.stem,
                                        source=str(path))
        return grid
    lat = lat_transform(lat_file)
    grid = GeographicGrid.from_axes(lon, lat, values, registration=registration, name=path.stem, source=str(path))
    if registration == "pixel":  # half a cell in the file's latitude coordinate, then transformed
        yf = np.sort(lat_file)
        y_edges = np.array([yf[0] - 0.5 * (yf[1] - yf[0]), yf[-1] + 0.5 * (yf[-1] - yf[-2])])
        lat_edges = np.sort(lat_transform(y_edges))
        lo0, lo1, _, _ = grid.coverage
        grid = GeographicGrid(grid.lon, grid.lat, grid.values, "pixel", grid.name, grid.source,
                              (lo0, lo1, float(lat_edges[0]), float(lat_edges[1])))
    return grid


def _cropped(grid: GeographicGrid, region) -> GeographicGrid:
    return grid if region is None else grid.crop(region)


def read_netcdf_grid(path, *, variable: str | None = None, frame: LocalFrame | None = None, spacing_m=None,
                     scale: float = 1.0, region=None) -> GravityMap:
    """A GMT / COARDS / CF netCDF lon/lat grid as a local :class:`GravityMap` [mGal after ``scale``],
    optionally cropped to ``region = (lon_min, lon_max, lat_min, lat_max)`` [deg] first."""
    grid = load_netcdf_geographic(path, variable=variable, scale=scale)
    return project_to_local(_cropped(grid, region), frame=frame, spacing_m=spacing_m)


def load_tasman_geographic(path) -> GeographicGrid:
    """``tasman_grav.nc``: Mercator latitude converted to geodetic, 0.1 mGal -> mGal."""
    return load_netcdf_geographic(path, variable="z", scale=0.1, lat_transform=mercator_to_latitude)


def read_tasman_grid(path, *, frame: LocalFrame | None = None, spacing_m=None, region=None) -> GravityMap:
    """``tasman_grav.nc`` (Sandwell & Smith V15.2 free-air, Mercator img extract) as a local map [mGal],
    optionally cropped to ``region`` [deg] (geodetic latitudes) first."""
    return project_to_local(_cropped(load_tasman_geographic(path), region), frame=frame, spacing_m=spacing_m)


# ----------------------------------------------------------------- EIGEN-6C4
def load_eigen6c4_disturbance(path, *, region) -> GeographicGrid:
    """Gravity disturbance ``g - gamma(phi, h)`` [mGal] of ``earth-gravity-10arcmin.nc``
    inside ``region = (lon_min, lon_max, lat_min, lat_max)`` [deg]."""
    import xarray as xr

    path = _check_file(path)
    if region is None:
        raise ValueError(f"{path}: a region (lon_min, lon_max, lat_min, lat_max) is required for a global grid")
    with xr.open_dataset(path, engine=_netcdf_engine(path)) as ds:
        for v in ("gravity", "height"):
            if v not in ds.variables:
                raise ValueError(f"{path}: no variable {v!r}; is this the EIGEN-6C4 earth-gravity grid?")
        lon_name = _coord_name(ds["gravity"], _LON_NAMES, "east")
        lat_name = _coord_name(ds["gravity"], _LAT_NAMES, "north")
        if lon_name is None or lat_name is None:
            raise ValueError(f"{path}: cannot find longitude/latitude dims in {ds['gravity'].dims}")
        lon = np.asarray(ds[lon_name].values, dtype=float)
        lat = np.asarray(ds[lat_name].values, dtype=float)
        jx, lon_sel, iy = _crop_axes(lon, lat, region)
        if jx.size < 2 or iy.size < 2:
            raise ValueError(f"{path}: region {tuple(region)} holds {iy.size} x {jx.size} nodes; need 2 x 2")
        g = ds["gravity"].transpose(lat_name, lon_name).isel({lat_name: iy, lon_name: jx})
        h = ds["height"].transpose(lat_name, lon_name).isel({lat_name: iy, lon_name: jx})
        gravity = np.asarray(g.values, dtype=float)
        height = np.asarray(h.values, dtype=float)
        lat_sel = lat[iy]
    rows = np.argsort(lat_sel)
    gravity, height, lat_sel = gravity[rows], height[rows], lat_sel[rows]
    disturbance = gravity - normal_gravity_mgal(lat_sel[:, None], height)
    return GeographicGrid(lon_sel, lat_sel, disturbance, "gridline", path.stem, str(path))


def read_eigen6c4_anomaly(path, *, region, frame: LocalFrame | None = None, spacing_m=None) -> GravityMap:
    """EIGEN-6C4 gravity disturbance at 10 km height [mGal] over ``region`` as a local map."""
    return project_to_local(load_eigen6c4_disturbance(path, region=region), frame=frame, spacing_m=spacing_m)


# ----------------------------------------------------------------- ASCII
def load_ascii_geographic(path, *, rel_tol: float = 1e-2) -> GeographicGrid:
    """Whitespace-separated ``lon lat value`` lines (``#`` comments) forming a regular grid.

    Every (lon, lat) node must appear exactly once and both axes must be evenly
    spaced within ``rel_tol`` of a spacing; otherwise ValueError says what is wrong.
    """
    path = _check_file(path)
    try:
        data = np.loadtxt(path, comments="#", ndmin=2, usecols=(0, 1, 2))
    except ValueError as e:
        raise ValueError(f"{path}: cannot read 'lon lat value' columns ({e})") from None
    if data.shape[0] < 4:
        raise ValueError(f"{path}: {data.shape[0]} points cannot form a grid of at least 2 x 2")
    lon_r = np.round(data[:, 0], 8)
    lat_r = np.round(data[:, 1], 8)
    ulon, jx = np.unique(lon_r, return_inverse=True)
    ulat, iy = np.unique(lat_r, return_inverse=True)
    nx, ny = ulon.size, ulat.size
    if nx < 2 or ny < 2:
        raise ValueError(f"{path}: not a regular grid: {ny} latitude(s) x {nx} longitude(s)")
    for axis, u in (("longitude", ulon), ("latitude", ulat)):
        d = np.diff(u)
        if np.max(np.abs(d - d.mean())) > rel_tol * d.mean():
            raise ValueError(
                f"{path}: not a regular grid: {axis} spacing varies from {d.min():g} to {d.max():g} deg"
            )
    counts = np.bincount(iy * nx + jx, minlength=nx * ny)
    if data.shape[0] != nx * ny or np.any(counts != 1):
        missing, dup = int(np.sum(counts == 0)), int(np.sum(counts > 1))
        raise ValueError(
            f"{path}: not a regular grid: {data.shape[0]} points for {ny} x {nx} nodes "
            f"({missing} node(s) missing, {dup} repeated)"
        )
    values = np.full((ny, nx), np.nan)
    values[iy, jx] = data[:, 2]
    return GeographicGrid.from_axes(ulon, ulat, values, registration="gridline", name=path.stem, source=str(path))


def read_ascii_grid(path, *, frame: LocalFrame | None = None, spacing_m=None, region=None) -> GravityMap:
    """An ASCII ``lon lat value`` grid [deg, deg, mGal] as a local map, optionally cropped to ``region`` [deg]."""
    return project_to_local(_cropped(load_ascii_geographic(path), region), frame=frame, spacing_m=spacing_m)


# ----------------------------------------------------------------- dispatch
def _resolve(path_or_name) -> Path:
    p = Path(path_or_name)
    if len(p.parts) == 1 and not p.is_absolute():
        from gravnav.data_path import find_data_file

        return find_data_file(p.name)
    return _check_file(p)


def _is_netcdf(path: Path) -> bool:
    if path.suffix.lower() in (".nc", ".grd", ".nc4", ".cdf", ".netcdf"):
        return True
    with open(path, "rb") as f:
        magic = f.read(4)
    return magic.startswith(b"\x89HDF") or magic.startswith(b"CDF")


def needs_region(path_or_name: str | os.PathLike) -> bool:
    """Whether a grid file is global and must be read with a ``region`` (EIGEN-6C4's ``earth-gravity*``)."""
    return Path(path_or_name).name.lower().startswith("earth-gravity")


def read_map(path_or_name: str | os.PathLike, **kw) -> GravityMap:
    """Read any supported grid as a local :class:`GravityMap`, choosing the reader by file.

    ``tasman*`` -> :func:`read_tasman_grid`; ``earth-gravity*`` ->
    :func:`read_eigen6c4_anomaly` (needs ``region=``); other netCDF ->
    :func:`read_netcdf_grid`; anything else -> :func:`read_ascii_grid`. A bare file name
    is looked up with :func:`gravnav.data_path.find_data_file`. Keyword arguments go
    to the chosen reader; every reader takes ``region=(lon_min, lon_max, lat_min,
    lat_max)`` [deg], a geographic crop applied before the projection. The result is
    kept in the map cache (:mod:`gravnav.maps.map_cache`): a second read of the same
    file with the same arguments, in any process, loads it without the reader.
    """
    path = _resolve(path_or_name)
    if needs_region(path) and kw.get("region") is None:
        raise ValueError(f"{path}: the global EIGEN-6C4 grid needs region=(lon_min, lon_max, lat_min, lat_max)")
    from gravnav.maps.map_cache import cached_read

    return cached_read(path, kw, lambda: _read_map_file(path, **kw))


def _read_map_file(path: Path, **kw) -> GravityMap:
    """:func:`read_map` without the cache."""
    stem = path.name.lower()
    try:
        if stem.startswith("tasman"):
            return read_tasman_grid(path, **kw)
        if stem.startswith("earth-gravity"):
            return read_eigen6c4_anomaly(path, **kw)
        if _is_netcdf(path):
            return read_netcdf_grid(path, **kw)
        return read_ascii_grid(path, **kw)
    except (OSError, KeyError, IndexError) as exc:  # h5py / netCDF / parser failures that do not say which file
        msg = str(exc).strip().strip("'\"") or type(exc).__name__
        if str(path) in msg:
            raise
        raise ValueError(f"{path}: not a readable gravity grid ({msg})") from exc
