"""The deterministic world a scenario builds for one seed (ALGORITHM.md §2).

``build_world(config, seed)`` draws, from independent child streams of
``numpy.random.SeedSequence(seed)``:

1. the truth field = reference map + correlated map error (+ datum offset); with
   ``world.map_error_process = "gmN"`` (a diagnostic world) the truth field is the map
   plus the datum and the error is an order-N Markov process along the true track
   (:func:`gravnav.map_error_process.sample_along_track`, same stream), added to
   what the gravimeter reads;
2. the INS errors along the true track (the simulator's own error model);
3. the gravimeter noise, z = truth(p_true) + v.

A cruise scenario (``trajectory.kind = "track"``, :mod:`gravnav.scenario.cruise`)
takes the true track from a real ship track; with ``gravimeter.source = "track"`` z
is the measured anomaly at the record epochs (NaN elsewhere) and the truth field is
the reference map itself. ``build_world`` resolves the config first
(:func:`~gravnav.scenario.cruise.resolve_cruise`) and ``World.config`` is the
resolved one.

The reference map, its pyramid and suitability depend on the scenario only and
are built once per process. The matchers see the reference map, never the truth.
Each matcher gets its own generator from :func:`matcher_rng` (seed and name), so a
matcher's stream of random numbers is the same offline and inside a service.
"""

from __future__ import annotations

import dataclasses
import functools
import zlib
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from gravnav.configio import ConfigError
from gravnav.conventions import knots_to_ms
from gravnav.maps.grid import GravityMap
from gravnav.maps.pyramid import MultiScaleMap
from gravnav.maps import synthetic
from gravnav.map_error_process import sample_along_track
from gravnav.pcrlb import along_track_distance
from gravnav.sampling import MatchingSample, MatchingSampler, RawEpoch
from gravnav.scenario.config import ScenarioConfig
from gravnav.scenario.reference import reference_maps  # noqa: F401  (re-exported for callers of this module)
from gravnav.scenario.cruise import (  # resolve_cruise is re-exported for callers of this module
    measured_readings,
    navigation_track,
    resolve_cruise,
    start_point,
    track_trajectory,
)
from gravnav.world.ins import InsErrorModel, InsSolution, simulate_ins
from gravnav.world.tracks import ShipTrack
from gravnav.world.trajectory import Trajectory, lawnmower_for_duration, waypoint_track

#: Latitude assumed for a synthetic map without geographic frame [deg].
SYNTHETIC_LATITUDE_DEG = 30.0


def matcher_rng(seed: int, name: str) -> np.random.Generator:
    """The generator a matcher ``name`` gets in run ``seed`` (stable across processes)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(name.encode())]))


def belief_model_for(config: ScenarioConfig, maps: MultiScaleMap) -> InsErrorModel:
    """The matcher's belief INS error model for ``config`` over ``maps`` (a fresh object)."""
    return InsErrorModel(config.belief_grade, latitude_of(maps.finest))


def matching_sampler_for(config: ScenarioConfig, maps: MultiScaleMap) -> MatchingSampler:
    """A fresh streaming sampler with the belief model and the interval of ``config``.

    The offline runner and the matcher service both build their sampler here, so
    they form bit-identical matching samples from the same raw epochs. An
    unresolved cruise config (``match_interval_s = "auto"``) is resolved first.
    """
    if config.sampling.match_interval_s == "auto":
        config = resolve_cruise(config)
    return MatchingSampler(belief_model_for(config, maps), match_interval_s=config.sampling.match_interval_s,
                           epoch_period_s=1.0 / config.sampling.sample_rate_hz)


def latitude_of(ref: GravityMap) -> float:
    """Latitude of the map origin [deg] (the INS error model needs one)."""
    return float(ref.frame.lat0) if ref.frame is not None else SYNTHETIC_LATITUDE_DEG


def build_trajectory(config: ScenarioConfig, ref: GravityMap, track: ShipTrack | None = None) -> Trajectory:
    """The true track of a scenario, in the map frame.

    For ``trajectory.kind = "track"`` the ship track (``track``, default: read from
    the config) resampled at the raw rate. Leaving the map is a ConfigError unless
    ``trajectory.allow_off_map``.
    """
    tc = config.trajectory
    if tc.kind == "track":
        traj = track_trajectory(config, ref, track if track is not None else navigation_track(config))
        return _check_on_map(traj, ref, tc.allow_off_map)
    start = start_point(tc, ref)
    speed = knots_to_ms(tc.speed_kn)
    dt = 1.0 / config.sampling.sample_rate_hz
    duration = tc.duration_h * 3600.0
    if tc.kind == "lawnmower":
        traj = lawnmower_for_duration(
            duration,
            origin=start,
            leg_length_m=tc.leg_length_km * 1000.0,
            leg_spacing_m=tc.leg_spacing_km * 1000.0,
            heading_deg=tc.heading_deg,
            speed_ms=speed,
            dt=dt,
            turn_radius_m=tc.turn_radius_m,
        )
    else:
        pts = start + np.asarray(tc.waypoints_m, dtype=float)
        traj = waypoint_track(pts, speed_ms=speed, dt=dt, turn_radius_m=tc.turn_radius_m or 500.0)
    return _check_on_map(traj, ref, tc.allow_off_map)


def _check_on_map(traj: Trajectory, ref: GravityMap, allow_off_map: bool) -> Trajectory:
    if not allow_off_map and not ref.contains(traj.p).all():
        off = int(np.count_nonzero(~ref.contains(traj.p)))
        raise ConfigError(
            f"trajectory: the track leaves the reference map {ref.name!r} for {off} of {len(traj)} epochs "
            f"(extent x {ref.extent[0]:.0f}..{ref.extent[1]:.0f} m, y {ref.extent[2]:.0f}..{ref.extent[3]:.0f} m); "
            "set trajectory.allow_off_map = true to let the matchers coast on the INS there"
        )
    return traj


@dataclass(frozen=True, eq=False)
class World:
    """Everything one seeded run of a scenario contains.

    Attributes
    ----------
    config : ScenarioConfig
        The *resolved* config (:func:`~gravnav.scenario.cruise.resolve_cruise`):
        a cruise's matching interval and duration are filled in.
    seed : int
    maps : MultiScaleMap
        The matcher's reference map (all scales + suitability).
    truth : GravityMap
        The field the gravimeter measures (reference + map error + offset). For
        measured gravity (``gravimeter.source = "track"``) the reference map itself:
        the real field has no separate model. Built on first use from ``make_truth``
        (a world without its sensors, the bus evaluator's, never needs it: the
        Gaussian error field and ``scipy.ndimage`` are then not paid for).
    trajectory : Trajectory
        The true track.
    ins : InsSolution or None
        The INS indicated track, velocity and propagated covariance; None in a
        world built without its sensors (``build_world(..., sensors=False)``).
    z : ndarray, shape (K,), or None
        Gravimeter readings at the raw rate [mGal]; NaN when there is none
        (off the map, or between the records of a measured track); None without
        the sensors.
    track : ShipTrack or None
        The (cleaned, sliced) ship track a cruise scenario navigates (after any
        calibration leg), else None.
    """

    config: ScenarioConfig
    seed: int
    maps: MultiScaleMap
    make_truth: Callable[[], GravityMap] = field(repr=False)
    trajectory: Trajectory
    ins: InsSolution | None
    z: np.ndarray | None
    track: ShipTrack | None = None

    @property
    def reference(self) -> GravityMap:
        return self.maps.finest

    @functools.cached_property
    def truth(self) -> GravityMap:
        """The truth field (see the class docstring), built once."""
        return self.make_truth()

    def raw_epochs(self) -> Iterator[RawEpoch]:
        """The 1 Hz sensor stream in time order."""
        ins = self.ins
        if ins is None or self.z is None:
            raise ValueError("this world was built without its sensors (build_world(..., sensors=False))")
        for i in range(len(ins.t)):
            yield RawEpoch(t=float(ins.t[i]), p_ins=ins.p_ins[i], v_ins=ins.v_ins[i], P_ins=ins.P_ins[i], z=float(self.z[i]))

    def belief_model(self) -> InsErrorModel:
        """A fresh belief INS error model for a matcher (never the simulator's object)."""
        return belief_model_for(self.config, self.maps)

    def sampler(self) -> MatchingSampler:
        """A fresh streaming sampler with the belief model and the scenario's interval."""
        return matching_sampler_for(self.config, self.maps)

    def matching_samples(self) -> list[MatchingSample]:
        """All matching samples of the run, formed by the same streaming sampler a service uses."""
        sampler = self.sampler()
        out = []
        for epoch in self.raw_epochs():
            s = sampler.push(epoch)
            if s is not None:
                out.append(s)
        return out

    def truth_at(self, t: np.ndarray) -> np.ndarray:
        """True positions at times ``t`` [s] (raw epochs), shape (len(t), 2) [m]."""
        idx = np.searchsorted(self.trajectory.t, np.asarray(t) - 1e-9)
        return self.trajectory.p[idx]


def build_world(config: ScenarioConfig, seed: int, *, sensors: bool = True) -> World:
    """Build the seeded world of ``config`` (deterministic in ``seed``); ``World.config`` is the resolved config.

    ``sensors=False`` leaves out the INS and the gravimeter (``ins`` and ``z`` None; maps, truth field and
    trajectory are the same to the bit, each has its own seed stream): what scoring and the bound need when the
    matching samples come from the run's source (the bus evaluator).
    """
    config = resolve_cruise(config)
    maps = reference_maps(config.map)
    ref = maps.finest
    track = navigation_track(config) if config.trajectory.kind == "track" else None
    traj = build_trajectory(config, ref, track)
    ss_map, ss_ins, ss_grav = np.random.SeedSequence(int(seed)).spawn(3)
    w = config.world
    measured = config.gravimeter.source == "track"
    along_track = not measured and w.map_error_process != "field"
    make_truth = functools.partial(_truth_field, w, ref, ss_map, measured=measured, along_track=along_track,
                                   method=truth_interpolation(config))
    if not sensors:
        return World(config=config, seed=int(seed), maps=maps, make_truth=make_truth, trajectory=traj, ins=None, z=None,
                     track=track)
    truth = make_truth()
    world_ins = InsErrorModel(config.ins, latitude_of(ref))
    ins = simulate_ins(traj, world_ins, np.random.default_rng(ss_ins))
    if measured:
        z = measured_readings(track, traj) + config.gravimeter.systematic(traj.t)
    else:
        g_true = truth.interp(traj.p)
        if along_track:
            g_true = g_true + sample_along_track(w.map_error_process, w.map_error_sigma_mgal, w.map_error_one_over_e_m,
                                                 along_track_distance(traj.p), np.random.default_rng(ss_map))
        z = config.gravimeter.measure(g_true, traj.t, np.random.default_rng(ss_grav))
    world = World(config=config, seed=int(seed), maps=maps, make_truth=make_truth, trajectory=traj, ins=ins, z=z,
                  track=track)
    world.__dict__["truth"] = truth  # the cached_property's slot: built once, here, for the readings
    return world


def truth_interpolation(config) -> str:
    """How the simulated truth field is read between the grid's nodes: ``world.truth_method``, or the map's method."""
    method = config.world.truth_method
    return config.map.method if method == "map" else method


def _truth_field(w, ref: GravityMap, ss_map: np.random.SeedSequence, *, measured: bool,
                 along_track: bool, method: str) -> GravityMap:
    """The field the gravimeter measures (``World.truth``), from the world config ``w`` and the map-error seed,
    read with ``method`` between the nodes."""
    if measured:
        return ref
    if along_track:  # the diagnostic world: the misfit is a Markov process along the true track
        truth = ref.with_values(ref.values + float(w.datum_offset_mgal), name=f"{ref.name}-truth")
    else:
        truth = synthetic.truth_field(
            ref,
            np.random.default_rng(ss_map),
            error_sigma_mgal=w.map_error_sigma_mgal,
            correlation_m=w.map_error_correlation_m,
            datum_offset_mgal=w.datum_offset_mgal,
        )
    return truth if truth.method == method else dataclasses.replace(truth, method=method)
