"""INS-only "matcher" (ALGORITHM.md §6): the fix is the INS indicated position.

Its covariance is the propagated INS covariance P_INS,k.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gravnav.matchers.base import Fix, Matcher, MatcherConfig
from gravnav.matchers.registry import register
from gravnav.sampling import MatchingSample


@dataclass(frozen=True, kw_only=True)
class InsOnlyConfig(MatcherConfig):
    """INS-only has no parameters."""


@register
class InsOnly(Matcher):
    """Reports the INS position and P_INS unchanged."""

    name = "ins"
    config_type = InsOnlyConfig

    def reset(self, sample: MatchingSample) -> Fix:
        return self.step(sample)

    def step(self, sample: MatchingSample) -> Fix:
        on_map = bool(np.isfinite(self.maps.finest.interp(sample.p_ins))) if self.maps is not None else False
        return Fix(
            k=sample.k,
            t=sample.t,
            position=np.array(sample.p_ins, dtype=float),
            covariance=np.array(sample.P_ins, dtype=float),
            matched=True,
            diagnostics={"diverged": False, "on_map": on_map},
        )
