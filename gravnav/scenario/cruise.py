"""Cruise scenarios: a real ship track as the true trajectory, and its gravity as the gravimeter.

A scenario with ``trajectory.kind = "track"`` takes its truth from a real cruise
(:mod:`gravnav.world.tracks`) instead of a synthetic pattern:

1. **Track.** ``trajectory.track`` is read and cleaned (bad navigation dropped and
   counted), then cut to the file records ``trajectory.track_slice = [i0, i1)``;
   times restart at 0 on the first record kept. A timeless ``lon lat value`` track
   gets its times from the along-track distance at ``trajectory.speed_kn``.
2. **Geometry.** ``track_placement = "geographic"``: the fixes are projected into the
   reference map's local frame, ``p_i = frame.forward(lon_i, lat_i)``.
   ``"start"``: the fixes are projected about the first fix (azimuthal-equidistant,
   north kept north) and translated so that fix lies at ``trajectory.start``: the
   real track *shape* laid over another grid. The fixes are then resampled at the
   raw rate, ``dt = 1 / sample_rate_hz``, by
   :func:`~gravnav.world.trajectory.from_track_points` (linear in position), and the
   INS is simulated from that true track with the configured grade, as for a
   synthetic track. A gap in the navigation (a port call, a lost log) is bridged by
   the same straight line at the implied slow speed: choose a ``track_slice``
   without long gaps (the presets do).
3. **Gravimeter.** ``gravimeter.source = "track"``: the measured free-air anomaly of
   each record is placed at the raw epoch nearest the record time,
   ``k_i = min(round(t_i / dt), K - 1)`` (records sharing an epoch are averaged), every other
   epoch is NaN, and the sampler averages the finite readings of each matching
   interval. No synthetic noise is added; the gravimeter's ``bias_mgal`` and
   ``drift_mgal_per_h`` (default 0) are. There is then no separate truth field: the
   world's ``truth`` *is* the reference map, the real sea surface being the only
   truth, and the datum offset and misfit between ship and grid are real and kept
   (ALGORITHM.md §9). ``gravimeter.source = "model"``: the usual simulated
   gravimeter on the truth field (reference + map error) along the real geometry.
4. **Matching interval.** ``sampling.match_interval_s = "auto"``: the median
   spacing of the track's gravity records (of all its records if fewer than two
   carry gravity), rounded to whole seconds, and never less than the raw sample
   period ``1 / sample_rate_hz``.

:func:`resolve_cruise` performs the parts of this that change the configuration
(the interval, and ``trajectory.duration_h`` set to the track's duration) and returns
the *resolved* config; :func:`gravnav.scenario.world.build_world` calls it, and its
``World.config`` is the resolved config, so the sampler, the results and a run
description carry the interval actually used. Resolving is idempotent.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache

import numpy as np

from gravnav.configio import ConfigError
from gravnav.conventions import LocalFrame
from gravnav.maps.grid import GravityMap
from gravnav.scenario.config import ScenarioConfig, TrajectoryConfig
from gravnav.world.tracks import ShipTrack, read_track
from gravnav.world.trajectory import Trajectory, from_track_points

__all__ = [
    "data_match_interval",
    "measured_readings",
    "resolve_cruise",
    "scenario_track",
    "track_positions",
    "track_trajectory",
]


@lru_cache(maxsize=16)
def _read(track: str, speed_kn: float | None, max_speed_kn: float) -> ShipTrack:
    return read_track(track, speed_kn=speed_kn, max_speed_kn=max_speed_kn)


def scenario_track(tc: TrajectoryConfig) -> ShipTrack:
    """The cleaned, sliced ship track of a ``kind = "track"`` trajectory config (file reads are cached).

    Raises
    ------
    ConfigError
        Naming ``trajectory.track`` (missing or unreadable file) or
        ``trajectory.track_slice`` (fewer than two usable records in it).
    """
    if tc.kind != "track" or not tc.track:
        raise ConfigError("trajectory.track: a track file is only used with trajectory.kind = 'track'")
    try:
        track = _read(tc.track, float(tc.speed_kn), float(tc.track_max_speed_kn))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"trajectory.track: {exc}") from exc
    if tc.track_slice is not None:
        try:
            track = track.sliced(*tc.track_slice)
        except ValueError as exc:
            raise ConfigError(f"trajectory.track_slice: {exc}") from exc
    return track


def data_match_interval(track: ShipTrack, sample_rate_hz: float) -> float:
    """The matching interval that follows the data [s] (see the module docstring, step 4)."""
    spacing = track.gravity_spacing_s()
    return float(max(np.rint(spacing), 1.0 / float(sample_rate_hz)))


#: Margin of the map region cut around a track [deg].
TRACK_REGION_MARGIN_DEG = 1.0


def track_region(track: ShipTrack, margin_deg: float = TRACK_REGION_MARGIN_DEG) -> tuple[float, float, float, float]:
    """``(lon_min, lon_max, lat_min, lat_max)`` [deg] of a track plus ``margin_deg`` (a track crossing 180 deg is not handled)."""
    lon, lat = np.asarray(track.lon, float), np.asarray(track.lat, float)
    return (float(np.floor(lon.min() - margin_deg)), float(np.ceil(lon.max() + margin_deg)),
            float(max(-90.0, np.floor(lat.min() - margin_deg))), float(min(90.0, np.ceil(lat.max() + margin_deg))))


def resolve_cruise(config: ScenarioConfig) -> ScenarioConfig:
    """The resolved config: for a track, ``sampling.match_interval_s`` and ``trajectory.duration_h`` filled in,
    and, for a geographically placed track on a grid without ``map.region``, the region
    around the track (:func:`track_region`: the bounding box plus 1 deg, whole degrees).

    A config without a track is returned unchanged. Idempotent.

    Raises
    ------
    ConfigError
        A missing/unreadable track, an empty slice, or ``gravimeter.source = "track"``
        on a track without gravity.
    """
    tc = config.trajectory
    if tc.kind != "track":
        return config
    track = scenario_track(tc)
    if config.gravimeter.source == "track" and track.n_gravity == 0:
        raise ConfigError(f"gravimeter.source: 'track' but {track.source} has no gravity records"
                          + (f" in records {list(tc.track_slice)}" if tc.track_slice else ""))
    interval = config.sampling.match_interval_s
    if interval == "auto":
        interval = data_match_interval(track, config.sampling.sample_rate_hz)
    map_cfg = config.map
    if map_cfg.region is None and map_cfg.source != "synthetic" and tc.track_placement == "geographic":
        map_cfg = dataclasses.replace(map_cfg, region=track_region(track))
    return dataclasses.replace(
        config,
        map=map_cfg,
        trajectory=dataclasses.replace(tc, duration_h=track.duration_s / 3600.0),
        sampling=dataclasses.replace(config.sampling, match_interval_s=float(interval)),
    )


def start_point(tc: TrajectoryConfig, ref: GravityMap) -> np.ndarray:
    """``trajectory.start`` in the map frame [m]."""
    if tc.start_frame == "lonlat":
        if ref.frame is None:
            raise ConfigError("trajectory.start_frame: 'lonlat' needs a geographic map; this map has no frame")
        return np.array(ref.frame.forward(*tc.start), dtype=float)
    return np.array(tc.start, dtype=float)


def track_positions(track: ShipTrack, tc: TrajectoryConfig, ref: GravityMap) -> np.ndarray:
    """The track's fixes in the map frame, shape (M, 2) [m] (step 2 of the module docstring)."""
    if tc.track_placement == "geographic":
        if ref.frame is None:
            raise ConfigError("trajectory.track_placement: 'geographic' needs a geographic map; "
                              "use 'start' to lay the track's shape over this map")
        x, y = ref.frame.forward(track.lon, track.lat)
        return np.column_stack([x, y])
    own = LocalFrame(float(track.lon[0]), float(track.lat[0]))
    x, y = own.forward(track.lon, track.lat)
    return start_point(tc, ref) + np.column_stack([x, y])


def track_trajectory(config: ScenarioConfig, ref: GravityMap, track: ShipTrack) -> Trajectory:
    """The true trajectory of a track at the raw rate (no off-map check)."""
    p = track_positions(track, config.trajectory, ref)
    return from_track_points(p, track.t, dt=1.0 / config.sampling.sample_rate_hz)


def measured_readings(track: ShipTrack, traj: Trajectory) -> np.ndarray:
    """The measured anomaly on the raw epochs of ``traj`` [mGal]: each gravity record at
    its nearest epoch (records sharing one averaged), NaN elsewhere."""
    n = len(traj)
    dt = traj.dt if n > 1 else 1.0
    # the trajectory spans [t_0, t_0 + floor((t_M - t_0) / dt) dt]: a last record past its
    # final epoch (non-integer record times) belongs to that epoch
    k = np.clip(np.rint((track.t - traj.t[0]) / dt).astype(np.int64), 0, n - 1)
    keep = track.measured
    sums = np.bincount(k[keep], weights=track.gravity[keep], minlength=n)
    counts = np.bincount(k[keep], minlength=n)
    z = np.full(n, np.nan)
    has = counts > 0
    z[has] = sums[has] / counts[has]
    return z
