"""Regular-grid gravity anomaly map with bilinear / bicubic interpolation (ALGORITHM.md §3).

Grid geometry
-------------
Node ``(i, j)`` (row ``i``, column ``j``) sits at ``x_j = x0 + j dx`` (east) and
``y_i = y0 + i dy`` (north), ``dx, dy > 0``: rows run south to north. Values are
gridline-registered at the nodes [mGal]. Outside ``[x0, x_{nx-1}] x [y0, y_{ny-1}]``
every query answers NaN; a NaN node propagates NaN to every point whose stencil
touches it (coverage gaps).

Interpolants
------------
With fractional cell coordinates ``u = (x - x0)/dx - j``, ``v = (y - y0)/dy - i``:

* bilinear: ``m = (1-u)(1-v) m00 + u(1-v) m01 + (1-u)v m10 + uv m11`` and the
  analytic gradient ``dm/dx = [(1-v)(m01-m00) + v(m11-m10)] / dx`` (likewise y);
* bicubic: Keys cubic convolution (a = -1/2, Catmull-Rom), separable
  ``m = sum_{r,c} w_r(v) w_c(u) m_{i+r, j+c}`` over the 4 x 4 stencil with
  ``r, c in {-1, 0, 1, 2}``, and the gradient from the kernel derivatives. At the
  border the stencil is completed by linear extrapolation of the edge nodes.

All methods are vectorized over any number of query points ``p[..., 2]``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from gravnav.conventions import LocalFrame

Method = Literal["bilinear", "bicubic"]


def _keys_weights(t: np.ndarray):
    """Catmull-Rom weights and their derivatives for offsets -1, 0, 1, 2 at fraction ``t``."""
    t2 = t * t
    t3 = t2 * t
    w = np.stack(
        [
            -0.5 * t3 + t2 - 0.5 * t,
            1.5 * t3 - 2.5 * t2 + 1.0,
            -1.5 * t3 + 2.0 * t2 + 0.5 * t,
            0.5 * t3 - 0.5 * t2,
        ],
        axis=-1,
    )
    dw = np.stack(
        [
            -1.5 * t2 + 2.0 * t - 0.5,
            4.5 * t2 - 5.0 * t,
            -4.5 * t2 + 4.0 * t + 0.5,
            1.5 * t2 - t,
        ],
        axis=-1,
    )
    return w, dw


def _ring_terms(r: np.ndarray, n: int):
    """Node ``r`` along an axis of ``n`` nodes (``-1 <= r <= n``) as two real ones: itself, or the padded
    ring's linear extrapolation ``2 v[0] - v[1]`` (``r = -1``) and ``2 v[n-1] - v[n-2]`` (``r = n``)."""
    lo, hi = r < 0, r > n - 1
    idx = np.stack([np.where(lo, 0, np.where(hi, n - 1, r)), np.where(lo, 1, np.where(hi, n - 2, r))], axis=-1)
    edge = lo | hi
    coef = np.stack([np.where(edge, 2.0, 1.0), np.where(edge, -1.0, 0.0)], axis=-1)
    return idx, coef


@dataclass(frozen=True, eq=False)
class GravityMap:
    """A gravity anomaly grid in the local metric frame.

    Parameters
    ----------
    values : ndarray, shape (ny, nx)
        Anomaly at the nodes [mGal]; row 0 is the southernmost. NaN = no coverage.
    x0, y0 : float
        East / north coordinate of node (0, 0) [m].
    dx, dy : float
        Node spacing east / north [m], both > 0.
    frame : LocalFrame or None
        The geographic origin of the local frame, when the grid came from one.
    name : str
        A short label (file stem or scenario name).
    method : {"bilinear", "bicubic"}
        Default interpolation method.
    """

    values: np.ndarray
    x0: float
    y0: float
    dx: float
    dy: float
    frame: LocalFrame | None = None
    name: str = "map"
    method: Method = "bilinear"
    _padded: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        v = np.ascontiguousarray(np.asarray(self.values, dtype=np.float64))
        if v.ndim != 2 or v.shape[0] < 2 or v.shape[1] < 2:
            raise ValueError(f"map values must be a 2-D grid of at least 2 x 2, got shape {v.shape}")
        if not (self.dx > 0 and self.dy > 0):
            raise ValueError(f"map spacing must be positive, got dx={self.dx}, dy={self.dy}")
        if self.method not in ("bilinear", "bicubic"):
            raise ValueError(f"map method must be 'bilinear' or 'bicubic', got {self.method!r}")
        v.setflags(write=False)
        object.__setattr__(self, "values", v)
        # one ring of linearly extrapolated nodes for the bicubic stencil
        p = np.pad(v, 1, mode="edge")
        p[0, 1:-1] = 2 * v[0] - v[1]
        p[-1, 1:-1] = 2 * v[-1] - v[-2]
        p[1:-1, 0] = 2 * v[:, 0] - v[:, 1]
        p[1:-1, -1] = 2 * v[:, -1] - v[:, -2]
        p[0, 0] = 2 * p[1, 0] - p[2, 0]
        p[0, -1] = 2 * p[1, -1] - p[2, -1]
        p[-1, 0] = 2 * p[-2, 0] - p[-3, 0]
        p[-1, -1] = 2 * p[-2, -1] - p[-3, -1]
        p.setflags(write=False)
        object.__setattr__(self, "_padded", p)

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)``."""
        return self.values.shape

    @property
    def x(self) -> np.ndarray:
        """Node east coordinates [m], shape (nx,)."""
        return self.x0 + self.dx * np.arange(self.shape[1])

    @property
    def y(self) -> np.ndarray:
        """Node north coordinates [m], shape (ny,)."""
        return self.y0 + self.dy * np.arange(self.shape[0])

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the nodes [m]."""
        ny, nx = self.shape
        return (self.x0, self.x0 + (nx - 1) * self.dx, self.y0, self.y0 + (ny - 1) * self.dy)

    @property
    def cell_size(self) -> float:
        """Mean node spacing ``(dx + dy) / 2`` [m]."""
        return 0.5 * (self.dx + self.dy)

    def contains(self, p) -> np.ndarray:
        """True where ``p[..., 2]`` [m] lies inside the node extent."""
        p = np.asarray(p, dtype=float)
        x0, x1, y0, y1 = self.extent
        return (p[..., 0] >= x0) & (p[..., 0] <= x1) & (p[..., 1] >= y0) & (p[..., 1] <= y1)

    def content_hash(self) -> str:
        """SHA-256 of the grid geometry and values (hex), for on-disk caches."""
        h = hashlib.sha256()
        h.update(np.array([self.x0, self.y0, self.dx, self.dy, *self.shape], dtype=np.float64).tobytes())
        h.update(self.values.tobytes())
        return h.hexdigest()

    def with_values(self, values: np.ndarray, name: str | None = None) -> GravityMap:
        """A map on the same grid with other node values."""
        return GravityMap(values, self.x0, self.y0, self.dx, self.dy, self.frame, name or self.name, self.method)

    # -------------------------------------------------------------- evaluation
    def _cells(self, p):
        p = np.asarray(p, dtype=np.float64)
        if p.shape[-1] != 2:
            raise ValueError(f"query points must have shape (..., 2), got {p.shape}")
        ny, nx = self.shape
        fx = (p[..., 0] - self.x0) / self.dx
        fy = (p[..., 1] - self.y0) / self.dy
        # a point on the last node row/column may land a rounding error outside: allow 1e-9 cell
        tol = 1e-9
        inside = (fx >= -tol) & (fx <= nx - 1 + tol) & (fy >= -tol) & (fy <= ny - 1 + tol)
        # np.clip's wrapper costs more than the arithmetic at the few points a window holds; same values
        fx = np.where(inside, np.minimum(np.maximum(fx, 0.0), nx - 1), 0.0)
        fy = np.where(inside, np.minimum(np.maximum(fy, 0.0), ny - 1), 0.0)
        j = np.minimum(fx.astype(np.intp), nx - 2)
        i = np.minimum(fy.astype(np.intp), ny - 2)
        return i, j, fx - j, fy - i, inside

    def _corners(self, i, j):
        """The node values ``m[i, j], m[i, j+1], m[i+1, j], m[i+1, j+1]`` (one flat ``take`` each)."""
        nx = self.shape[1]
        flat = self.values.reshape(-1)
        k = i * nx + j
        return flat.take(k), flat.take(k + 1), flat.take(k + nx), flat.take(k + (nx + 1))

    def _bicubic(self, i, j, u, v, *, gradient: bool):
        """Bicubic value (and, with ``gradient``, ``dm/dx``, ``dm/dy``) in cells ``(i, j)`` at fractions ``(u, v)``.

        The 4 x 4 stencil is taken as four rows of the padded grid (row ``r`` is grid row
        ``i - 1 + r``, columns ``j - 1 .. j + 2``; one flat ``take`` each), weighted by rows,
        then by columns."""
        nxp = self._padded.shape[1]
        flat = self._padded.reshape(-1)
        base = (i * nxp + j)[..., None] + np.arange(4)
        rows = [flat.take(base + r * nxp) for r in range(4)]
        wu, dwu = _keys_weights(u)
        wv, dwv = _keys_weights(v)
        col = sum(wv[..., r, None] * rows[r] for r in range(4))  # (..., 4): the stencil's columns, rows weighted
        m = (col * wu).sum(-1)
        if not gradient:
            return m, None, None
        dcol = sum(dwv[..., r, None] * rows[r] for r in range(4))
        return m, (col * dwu).sum(-1) / self.dx, (dcol * wu).sum(-1) / self.dy

    def stencil(self, p, method: Method | None = None):
        """The nodes a read of ``p[..., 2]`` [m] combines and their weights, for either method.

        A read is linear in the node values: ``value = sum(w * values.flat[k])``. The bicubic
        read's 4 x 4 stencil reaches one ring beyond the grid, whose nodes are linear
        extrapolations (``2 v[0] - v[1]`` per axis, their product at the corners), so each of
        its 16 nodes is written as up to four real ones.

        Returns
        -------
        k : ndarray of int, shape (..., S)
            Flat node indices (``S = 4`` bilinear, 64 bicubic; repeated indices add).
        w : ndarray, shape (..., S)
            Weights (summing to 1).
        inside : ndarray of bool, shape (...)
            Where ``p`` lies on the grid (elsewhere the stencil is that of node (0, 0)).
        """
        method = method or self.method
        i, j, u, v, inside = self._cells(p)
        ny, nx = self.shape
        if method == "bilinear":
            di, dj = np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])
            w = np.stack([(1 - u) * (1 - v), u * (1 - v), (1 - u) * v, u * v], axis=-1)
            return (i[..., None] + di) * nx + j[..., None] + dj, w, inside
        if method != "bicubic":
            raise ValueError(f"unknown interpolation method {method!r}")
        (wu, _), (wv, _) = _keys_weights(u), _keys_weights(v)
        r_idx, r_coef = _ring_terms(i[..., None] + np.arange(-1, 3), ny)  # (..., 4, 2)
        c_idx, c_coef = _ring_terms(j[..., None] + np.arange(-1, 3), nx)
        wr, wc = wv[..., :, None] * r_coef, wu[..., :, None] * c_coef
        k = r_idx[..., :, :, None, None] * nx + c_idx[..., None, None, :, :]
        w = wr[..., :, :, None, None] * wc[..., None, None, :, :]
        shape = k.shape[:-4] + (64,)
        return k.reshape(shape), w.reshape(shape), inside

    def value_and_gradient(self, p, method: Method | None = None):
        """Anomaly [mGal] and gradient ``[dm/dx, dm/dy]`` [mGal/m] at ``p[..., 2]`` [m].

        Returns
        -------
        m : ndarray, shape p.shape[:-1]
        grad : ndarray, shape p.shape[:-1] + (2,)
            Both NaN outside the map or where the stencil touches a NaN node.
        """
        method = method or self.method
        i, j, u, v, inside = self._cells(p)
        if method == "bilinear":
            m00, m01, m10, m11 = self._corners(i, j)
            a, b = 1 - u, 1 - v
            m = a * b * m00 + u * b * m01 + a * v * m10 + u * v * m11
            gx = (b * (m01 - m00) + v * (m11 - m10)) / self.dx
            gy = (a * (m10 - m00) + u * (m11 - m01)) / self.dy
        elif method == "bicubic":
            m, gx, gy = self._bicubic(i, j, u, v, gradient=True)
        else:
            raise ValueError(f"unknown interpolation method {method!r}")
        outside = ~inside
        m = np.where(inside, m, np.nan)
        grad = np.empty(m.shape + (2,))
        grad[..., 0], grad[..., 1] = gx, gy
        grad[outside] = np.nan
        return m, grad

    def interp(self, p, method: Method | None = None) -> np.ndarray:
        """Anomaly [mGal] at ``p[..., 2]`` [m]; NaN outside coverage."""
        method = method or self.method
        if method not in ("bilinear", "bicubic"):
            raise ValueError(f"unknown interpolation method {method!r}")
        i, j, u, v, inside = self._cells(p)
        if method == "bilinear":
            m00, m01, m10, m11 = self._corners(i, j)
            a = 1 - u
            m = (1 - v) * (a * m00 + u * m01) + v * (a * m10 + u * m11)
        else:
            m = self._bicubic(i, j, u, v, gradient=False)[0]
        return np.where(inside, m, np.nan)

    def gradient(self, p, method: Method | None = None) -> np.ndarray:
        """Gradient ``[dm/dx, dm/dy]`` [mGal/m] at ``p[..., 2]`` [m]."""
        return self.value_and_gradient(p, method)[1]

    def __call__(self, p) -> np.ndarray:
        return self.interp(p)
