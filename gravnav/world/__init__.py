"""The simulated world: true trajectories, the INS error model, the gravimeter (ALGORITHM.md §2).

Everything here is *truth*. A matcher never sees these objects; it only gets the
published stream (INS indicated position and covariance, gravimeter readings) and
builds its own belief models.
"""

from gravnav.world.gravimeter import GravimeterModel
from gravnav.world.ins import (
    InsCovariancePropagator,
    InsErrorModel,
    InsGrade,
    InsSolution,
    simulate_ins,
)
from gravnav.world.trajectory import (
    Trajectory,
    from_track_points,
    lawnmower,
    lawnmower_for_duration,
    waypoint_track,
)

__all__ = [
    "GravimeterModel",
    "InsCovariancePropagator",
    "InsErrorModel",
    "InsGrade",
    "InsSolution",
    "simulate_ins",
    "Trajectory",
    "from_track_points",
    "lawnmower",
    "lawnmower_for_duration",
    "waypoint_track",
]
