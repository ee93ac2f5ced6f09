"""Datum offset between ship gravity and the map, as an estimated state (ALGORITHM.md §9).

Ship gravity and satellite-derived grids differ by a near-constant offset ``b``
(several to ~15 mGal). Every gravity matcher offers ``bias = "none" | "mean" |
"state"``: none; the window mean of ``z - m`` removed (the offset re-estimated from
each window alone); or ``b`` carried as a state across windows by a scalar Kalman
filter (this module), subtracted from the measurements before matching::

    b_k = b_{k-1} + w_k,      w_k ~ N(0, q^2)           (q = process_sigma_mgal per sample)
    r_k = b_k + v_k,          v_k ~ N(0, R_k)           (r_k: the matcher's residual z - m)
    K = P / (P + R_k),  b <- b + K (r_k - b),  P <- (1 - K) P

with ``b_0 = 0`` and ``P_0 = sigma0^2``. Each matcher says what its residual and
``R_k`` are (module docstrings of tercom, iccp, particle_filter; SITAN has the bias in
its own EKF state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: The bias-handling modes of every gravity matcher.
BIAS_MODES = ("none", "mean", "state")


@dataclass
class BiasEstimator:
    """Scalar Kalman filter of the datum offset [mGal] (see the module docstring).

    Parameters
    ----------
    sigma0_mgal : float
        Prior standard deviation of ``b`` [mGal], > 0.
    process_sigma_mgal : float
        Random-walk standard deviation per matching sample [mGal], >= 0.
    """

    sigma0_mgal: float = 10.0
    process_sigma_mgal: float = 0.05

    def __post_init__(self):
        if not (math.isfinite(self.sigma0_mgal) and self.sigma0_mgal > 0):
            raise ValueError(f"bias_sigma0_mgal must be > 0, got {self.sigma0_mgal!r}")
        if not (math.isfinite(self.process_sigma_mgal) and self.process_sigma_mgal >= 0):
            raise ValueError(f"bias_process_sigma_mgal must be >= 0, got {self.process_sigma_mgal!r}")
        self.b = 0.0
        self.P = self.sigma0_mgal**2

    def predict(self) -> None:
        """One matching sample of random walk."""
        self.P += self.process_sigma_mgal**2

    def update(self, residual_mgal: float, variance_mgal2: float) -> bool:
        """Fold in one residual ``r`` with variance ``R`` [mGal^2]; False (no change) if either is not finite."""
        if not (math.isfinite(residual_mgal) and math.isfinite(variance_mgal2) and variance_mgal2 > 0):
            return False
        K = self.P / (self.P + variance_mgal2)
        self.b += K * (residual_mgal - self.b)
        self.P *= 1.0 - K
        return True

    @property
    def sigma_mgal(self) -> float:
        """Standard deviation of the estimate [mGal]."""
        return math.sqrt(self.P)

    def diagnostics(self) -> dict:
        return {"bias_mgal": float(self.b), "bias_sigma_mgal": self.sigma_mgal}
