"""The simulated gravimeter (ALGORITHM.md §2).

``z(t) = g_true(p_true(t)) + b + d t / 3600 + n(t)``, ``n ~ N(0, sigma_g^2)`` white,
with the truth anomaly ``g_true`` [mGal] already evaluated along the true track,
a constant bias ``b`` [mGal] and a linear drift ``d`` [mGal/h] counted from the
start of the run (``t = 0``). A NaN truth value (off the map) stays NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GravimeterModel"]


@dataclass(frozen=True, kw_only=True)
class GravimeterModel:
    """Gravimeter error model.

    Parameters
    ----------
    noise_mgal : float
        White measurement noise 1-sigma [mGal], >= 0. Default 0.5.
    bias_mgal : float
        Constant bias [mGal]. Default 0.
    drift_mgal_per_h : float
        Linear drift rate [mGal/h] from ``t = 0``. Default 0.
    """

    noise_mgal: float = 0.5
    bias_mgal: float = 0.0
    drift_mgal_per_h: float = 0.0

    def __post_init__(self):
        for name in ("noise_mgal", "bias_mgal", "drift_mgal_per_h"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value)):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.noise_mgal < 0:
            raise ValueError(f"noise_mgal must be >= 0, got {self.noise_mgal!r}")

    def systematic(self, t) -> np.ndarray:
        """Bias + drift at times ``t`` [s] -> [mGal]."""
        return self.bias_mgal + self.drift_mgal_per_h * (np.asarray(t, dtype=float) / 3600.0)

    def measure(self, truth_values, t, rng: np.random.Generator) -> np.ndarray:
        """Readings along the track.

        Parameters
        ----------
        truth_values : array_like, shape (K,)
            True anomaly at the true positions [mGal] (NaN off the map).
        t : array_like, shape (K,)
            Time since the start of the run [s].
        rng : numpy.random.Generator
            Noise source.

        Returns
        -------
        z : ndarray, shape (K,)
            Measured anomaly [mGal].
        """
        g = np.asarray(truth_values, dtype=float)
        t = np.asarray(t, dtype=float)
        if g.shape != t.shape or g.ndim != 1:
            raise ValueError(f"truth_values and t must be 1-D of the same shape, got {g.shape} and {t.shape}")
        return g + self.systematic(t) + self.noise_mgal * rng.standard_normal(g.shape)
