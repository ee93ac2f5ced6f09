r"""The map error as a 2-D Gaussian-correlated field of position, in a finite linear basis (ALGORITHM.md §11).

The along-track Gauss-Markov models of :mod:`gravnav.map_error_process` forget the misfit
after a few correlation lengths *of distance sailed*; a misfit of the map is a function of
*position*, so a track that turns back within a correlation length of where it has been
meets a misfit it has already measured. This module writes a stationary Gaussian-correlated
field

.. math::

    \mathrm{Cov}[e(p), e(q)] = \sigma^2 \exp(-|p - q|^2 / L^2)
    \qquad (L \text{ the 1/e length [m]})

as a sum of Gaussian bumps on a square lattice ``c_j = Delta (i, j)`` with independent weights,

.. math::

    e(p) = \sum_j w_j\, g(p - c_j), \qquad g(r) = \exp(-|r|^2 / a^2), \quad a = L / \sqrt 2,
    \qquad w_j \sim N(0, \tau^2),

whose covariance is ``tau^2 sum_j g(p - c_j) g(q - c_j)``; the sum over the lattice is
``(pi a^2 / 2 Delta^2) exp(-|p - q|^2 / (2 a^2))`` up to a ripple of relative size
``~ 4 exp(-pi^2 a^2 / (2 Delta^2))`` (Poisson summation; 3e-2 at ``Delta = a``, 1e-3 at
``Delta = 0.7 a``), i.e. the wanted kernel with ``tau^2 = 2 sigma^2 Delta^2 / (pi a^2)``
(computed here numerically, over one lattice cell, with the truncation included). Bumps
farther than ``radius = 2.5 a`` from a point are left out there (``g^2 < 4e-6``).

The field is linear in ``w``: a filter carries ``w`` as linear states (``mpf`` with
``map_error_model = "field"``) with the measurement row ``phi(p) = [g(p - c_j)]_j``.
The lattice is lazy: a bump becomes a state the first time a position comes within its
radius (an unvisited bump's weight is independent of everything measured, so it can join
the state late with its prior ``tau^2``), and a filter may forget the bumps it has left far
behind (``forget``: their exact marginalization), so that a long track carries a bounded
state: about ``pi (3 radius)^2 / Delta^2`` ~ 280 bumps when it forgets beyond three radii.
"""

from __future__ import annotations

import math

import numpy as np


class GaussianFieldBasis:
    """Lazy square lattice of Gaussian bumps representing a Gaussian-correlated field.

    Parameters
    ----------
    sigma_mgal : float
        Standard deviation of the field [mGal].
    correlation_m : float
        Its 1/e length L [m].
    spacing_factor : float
        Lattice spacing over the bump width ``a = L / sqrt(2)`` [-]. Default 0.8.
    radius_factor : float
        Truncation radius over ``a`` [-]. Default 2.5.
    """

    def __init__(self, sigma_mgal: float, correlation_m: float, spacing_factor: float = 0.8,
                 radius_factor: float = 2.5):
        if not (math.isfinite(sigma_mgal) and sigma_mgal > 0):
            raise ValueError(f"sigma_mgal must be > 0, got {sigma_mgal!r}")
        if not (math.isfinite(correlation_m) and correlation_m > 0):
            raise ValueError(f"correlation_m must be > 0, got {correlation_m!r}")
        self.width_m = correlation_m / math.sqrt(2.0)
        self.spacing_m = spacing_factor * self.width_m
        self.radius_m = radius_factor * self.width_m
        self.weight_variance = sigma_mgal**2 / self._mean_sum_of_squares()
        self._index: dict[tuple[int, int], int] = {}
        self._ij = np.empty((0, 2), dtype=int)  # the bumps' lattice indices
        self.centres = np.empty((0, 2))

    def _mean_sum_of_squares(self) -> float:
        """Mean of ``sum_j g(p - c_j)^2`` over one lattice cell, with the truncation [-]."""
        n = int(math.ceil(self.radius_m / self.spacing_m)) + 1
        ij = np.arange(-n, n + 1) * self.spacing_m
        c = np.stack(np.meshgrid(ij, ij, indexing="ij"), -1).reshape(-1, 2)
        u = (np.arange(8) + 0.5) / 8 * self.spacing_m
        p = np.stack(np.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)
        r2 = ((p[:, None, :] - c[None, :, :]) ** 2).sum(-1)
        g = np.where(r2 <= self.radius_m**2, np.exp(-r2 / self.width_m**2), 0.0)
        return float((g**2).sum(1).mean())

    @property
    def size(self) -> int:
        """Number of bumps in the state [-]."""
        return len(self.centres)

    def activate(self, positions: np.ndarray) -> int:
        """Add the bumps within the radius of the positions' bounding box [m]; returns how many were added."""
        p = np.asarray(positions, dtype=float).reshape(-1, 2)
        lo = np.floor((p.min(0) - self.radius_m) / self.spacing_m).astype(int)
        hi = np.ceil((p.max(0) + self.radius_m) / self.spacing_m).astype(int)
        new = [(i, j) for i in range(lo[0], hi[0] + 1) for j in range(lo[1], hi[1] + 1) if (i, j) not in self._index]
        for key in new:
            self._index[key] = len(self._index)
        if new:
            self._ij = np.vstack([self._ij, np.asarray(new, dtype=int)])
            self.centres = self._ij * self.spacing_m
        return len(new)

    def forget(self, centre: np.ndarray, distance_m: float) -> np.ndarray:
        """Drop the bumps farther than ``distance_m`` from ``centre`` [m]; returns the indices of those kept.

        Dropping a weight from a Gaussian state is its exact marginalization; a bump dropped and met again
        joins anew with its prior (what was learnt there is forgotten, never double-counted).
        """
        keep = np.flatnonzero(((self.centres - np.asarray(centre, dtype=float)) ** 2).sum(1) <= distance_m**2)
        if keep.size < self.size:
            self._ij = self._ij[keep]
            self.centres = self._ij * self.spacing_m
            self._index = {(int(i), int(j)): n for n, (i, j) in enumerate(self._ij)}
        return keep

    def local(self, centre: np.ndarray, reach_m: float) -> np.ndarray:
        """Indices of the bumps within ``radius + reach_m`` of ``centre`` [m]."""
        d2 = ((self.centres - np.asarray(centre, dtype=float)) ** 2).sum(1)
        return np.flatnonzero(d2 <= (self.radius_m + reach_m) ** 2)

    def rows(self, positions: np.ndarray, index: np.ndarray) -> np.ndarray:
        """``phi(p)`` restricted to the bumps ``index``: shape (n, len(index)) [-]."""
        p = np.asarray(positions, dtype=float).reshape(-1, 2)
        ij = self._ij[index]
        if ij.size == 0:
            return np.zeros((len(p), 0))
        # separable: g = exp(-dx^2 / a^2) exp(-dy^2 / a^2) over the lattice's few columns and rows
        lo = ij.min(0)
        dx2 = (p[:, :1] - np.arange(lo[0], ij[:, 0].max() + 1) * self.spacing_m) ** 2
        dy2 = (p[:, 1:] - np.arange(lo[1], ij[:, 1].max() + 1) * self.spacing_m) ** 2
        i, j = ij[:, 0] - lo[0], ij[:, 1] - lo[1]
        g = np.exp(-dx2 / self.width_m**2)[:, i] * np.exp(-dy2 / self.width_m**2)[:, j]
        g[dx2[:, i] + dy2[:, j] > self.radius_m**2] = 0.0
        return g

    def covariance(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The represented covariance ``tau^2 phi(p) phi(q)^T`` [mGal^2] (the bumps must be active)."""
        idx = np.arange(self.size)
        return self.weight_variance * self.rows(p, idx) @ self.rows(q, idx).T
