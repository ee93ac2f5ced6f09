"""Scenario configuration: the world a run simulates (ALGORITHM.md §1-4).

A scenario is a TOML file (the presets ship in ``gravnav/scenario/presets``) with
the tables ``[map]``, ``[world]``, ``[trajectory]``, ``[ins]``, ``[belief]``,
``[gravimeter]``, ``[sampling]`` and ``[experiment]``; every field has the default
of ALGORITHM.md and an error in any field names it (``trajectory.speed_kn: ...``).

``[world]``, ``[ins]`` and ``[gravimeter]`` are the truth the simulator draws from;
``[belief]`` (:class:`~gravnav.belief.BeliefConfig`) is what the matchers are told
(ALGORITHM.md §11). The two are independent: changing the world never changes
what a matcher believes.

Cruise scenarios
----------------
``trajectory.kind = "track"`` makes the true trajectory a real ship track
(``trajectory.track``, read by :mod:`gravnav.world.tracks`), optionally cut to
``trajectory.track_slice``; ``gravimeter.source = "track"`` makes its measured
free-air anomaly the gravimeter, ``"model"`` simulates readings on the truth field
along it. ``sampling.match_interval_s = "auto"`` lets the matching interval follow
the data (the median spacing of the track's gravity records). Such a config is
*resolved* by :func:`gravnav.scenario.cruise.resolve_cruise`, which fills in the
interval and the track's duration; see that module.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from gravnav.belief import Belief, BeliefConfig
from gravnav.configio import ConfigError, from_dict, load_toml, merge, to_dict
from gravnav.map_error_process import MAP_ERROR_MODELS
from gravnav.world.gravimeter import GravimeterModel
from gravnav.world.ins import InsGrade
from gravnav.world.tracks import DEFAULT_MAX_SPEED_KN

PRESET_PACKAGE = "gravnav.scenario.presets"


@dataclass(frozen=True, kw_only=True)
class MapConfig:
    """The reference map and its pyramid.

    Parameters
    ----------
    source : str
        A grid file name (found through the data path) or path, or ``"synthetic"``.
    synthetic : {"strong", "flat", "striped"} or None
        The synthetic field type when ``source = "synthetic"``.
    seed : int
        Seed of the synthetic geography (fixed per scenario, not per run).
    nx, ny : int
        Synthetic grid size [cells].
    spacing_m : float
        Synthetic grid spacing [m].
    region : [lon_min, lon_max, lat_min, lat_max] or None
        Geographic crop of a real grid [deg] (required for global grids).
    grid_spacing_m : float, "native" or None
        Local metric grid spacing of a projected real grid [m]; None or "native" =
        the grid's own (its latitude spacing in metres; "native" overrides an
        inherited spacing in a preset).
    method : {"bilinear", "bicubic"}
        Interpolation method.
    n_scales : int
        Pyramid scales S.
    scale_sigmas_cells : list of float
        Gaussian low-pass sigma of the coarser scales, coarse first [cells].
    suit_window : int
        Suitability window [cells].
    """

    source: str = "AK_gulf_grav.nc"
    synthetic: Literal["strong", "flat", "striped"] | None = None
    seed: int = 0
    nx: int = 300
    ny: int = 300
    spacing_m: float = 500.0
    region: tuple[float, float, float, float] | None = None
    grid_spacing_m: float | Literal["native"] | None = None
    method: Literal["bilinear", "bicubic"] = "bilinear"
    n_scales: int = 3
    scale_sigmas_cells: tuple[float, ...] = (4.0, 2.0)
    suit_window: int = 9

    @property
    def resample_spacing_m(self) -> float | None:
        """The asked local spacing [m], None for the grid's own."""
        return None if self.grid_spacing_m in (None, "native") else float(self.grid_spacing_m)

    def __post_init__(self):
        if self.source == "synthetic" and self.synthetic is None:
            raise ConfigError("map.synthetic: required when map.source = 'synthetic' (strong, flat or striped)")
        if self.n_scales < 1:
            raise ConfigError(f"map.n_scales: must be >= 1, got {self.n_scales}")
        if len(self.scale_sigmas_cells) != self.n_scales - 1:
            raise ConfigError(
                f"map.scale_sigmas_cells: needs n_scales - 1 = {self.n_scales - 1} values, got {len(self.scale_sigmas_cells)}"
            )
        if isinstance(self.grid_spacing_m, float) and not self.grid_spacing_m > 0:
            raise ConfigError(f"map.grid_spacing_m: must be > 0 [m] or 'native', got {self.grid_spacing_m}")
        if self.nx < 16 or self.ny < 16 or self.spacing_m <= 0:
            raise ConfigError("map.nx/ny/spacing_m: a synthetic grid needs at least 16 x 16 cells and a positive spacing")


@dataclass(frozen=True, kw_only=True)
class WorldConfig:
    """How the truth field differs from the matcher's map (ALGORITHM.md §2).

    Parameters
    ----------
    map_error_sigma_mgal : float
        Standard deviation of the correlated map-error field [mGal].
    map_error_correlation_m : float
        Its correlation length [m].
    datum_offset_mgal : float
        Constant offset truth - map [mGal].
    map_error_process : {"field", "gm1", ..., "gm6"}
        ``"field"`` (default): the error is a Gaussian-correlated field on the map's grid
        (:func:`gravnav.maps.synthetic.truth_field`), met wherever the track goes. ``"gmN"``:
        a diagnostic world whose misfit is the order-N Markov process along the true track
        (:func:`gravnav.map_error_process.sample_along_track`: the marginalized filter's own
        model) with the same sigma and the same 1/e distance (``map_error_correlation_m``
        times sqrt(2)); the truth field is then the map plus the datum, and the bound of
        that world is the filter's exact one (its efficiency without model mismatch). Not a
        field: a track that crosses itself meets two unrelated errors.
    truth_method : {"map", "bilinear", "bicubic"}
        How the truth field is read between the grid's nodes. ``"map"`` (default): as the
        matchers read their map (``map.method``). Read bilinearly, the truth's gradient jumps
        at every node line of the grid: a mark in the measured sequence that a real, smooth
        field does not have, which the matchers' bilinear map shares and the bound credits
        (measured on realistic-alaska: its exact bound 252 m bilinear, 397 m bicubic).
        ``"bicubic"`` reads the truth smoothly whatever the matchers do; the bound then
        linearizes the truth's own reading, so the difference between the two readings is
        a misfit the matchers meet and the bound does not count.
    """

    map_error_sigma_mgal: float = 1.0
    map_error_correlation_m: float = 5000.0
    datum_offset_mgal: float = 0.0
    map_error_process: str = "field"
    truth_method: str = "map"

    @property
    def map_error_one_over_e_m(self) -> float:
        """Where the map error's correlation falls to 1/e [m]: ``sqrt(2) l`` of the Gaussian field (module
        :mod:`gravnav.maps.synthetic`), and the length of the Markov process that replaces it."""
        return self.map_error_correlation_m * math.sqrt(2.0)

    def __post_init__(self):
        if self.map_error_process not in ("field", *MAP_ERROR_MODELS):
            raise ConfigError(f"world.map_error_process: must be 'field' or one of {', '.join(MAP_ERROR_MODELS)}, "
                              f"got {self.map_error_process!r}")
        if self.truth_method not in ("map", "bilinear", "bicubic"):
            raise ConfigError(f"world.truth_method: must be 'map', 'bilinear' or 'bicubic', got {self.truth_method!r}")
        if self.map_error_sigma_mgal < 0:
            raise ConfigError("world.map_error_sigma_mgal: must be >= 0")
        if self.map_error_correlation_m <= 0:
            raise ConfigError("world.map_error_correlation_m: must be > 0")


@dataclass(frozen=True, kw_only=True)
class TrajectoryConfig:
    """The true track.

    Parameters
    ----------
    kind : {"lawnmower", "waypoints", "track"}
        A synthetic pattern, or a real ship track read from ``track``.
    start : [east, north] or [lon, lat]
        Start of the track: metres in the map frame, or degrees (``start_frame``).
        For ``kind = "track"`` only used with ``track_placement = "start"``.
    start_frame : {"map", "lonlat"}
        How ``start`` is given; "lonlat" needs a geographic map.
    heading_deg : float
        Direction of the first leg [deg, clockwise from north].
    leg_length_km, leg_spacing_km : float
        Lawnmower leg length and spacing [km].
    speed_kn : float
        Speed over ground [kn] (4-6 kn in the paper). For ``kind = "track"`` only
        used by a timeless track (``lon lat value``), whose times it gives.
    duration_h : float
        Duration [h]. For ``kind = "track"`` the track's own duration, filled in
        by :func:`~gravnav.scenario.cruise.resolve_cruise` (a given value is replaced).
    turn_radius_m : float or None
        Turn radius [m]; None = half the leg spacing.
    waypoints_m : list of [east, north]
        Waypoints in the map frame [m] for ``kind = "waypoints"``.
    track : str or None
        Track file for ``kind = "track"``: a name found through the data path
        (:func:`gravnav.data_path.find_data_file`) or a path; MGD77T (``.m77t``),
        MGD77 (``.mgd77``, ``.m77``) or ``lon lat [time] value`` text.
    track_slice : [i0, i1] or None
        Use the file's data records ``i0 <= i < i1`` (0-based, as in the file,
        bad records included in the count); None = all.
    track_placement : {"geographic", "start"}
        "geographic": the track where it was sailed (projected into the map frame;
        needs a geographic map). "start": the track's shape, in metres east/north of
        its first fix (azimuthal-equidistant about that fix, north kept north), moved
        so that the first fix lies at ``start``: real geometry over any grid.
    track_max_speed_kn : float
        Navigation sanity limit [kn]: fixes implying a faster speed are dropped.
    allow_off_map : bool
        False: a track leaving the reference map is a configuration error. True:
        allowed; there the map gives NaN and the matchers coast on the INS.
    """

    kind: Literal["lawnmower", "waypoints", "track"] = "lawnmower"
    start: tuple[float, float] = (0.0, 0.0)
    start_frame: Literal["map", "lonlat"] = "map"
    heading_deg: float = 90.0
    leg_length_km: float = 20.0
    leg_spacing_km: float = 3.0
    speed_kn: float = 5.0
    duration_h: float = 8.0
    turn_radius_m: float | None = None
    waypoints_m: tuple[tuple[float, float], ...] = ()
    track: str | None = None
    track_slice: tuple[int, int] | None = None
    track_placement: Literal["geographic", "start"] = "geographic"
    track_max_speed_kn: float = DEFAULT_MAX_SPEED_KN
    allow_off_map: bool = False

    def __post_init__(self):
        if not 0 < self.speed_kn <= 30:
            raise ConfigError(f"trajectory.speed_kn: must be in (0, 30], got {self.speed_kn}")
        if self.duration_h <= 0:
            raise ConfigError(f"trajectory.duration_h: must be > 0, got {self.duration_h}")
        if self.kind == "lawnmower" and (self.leg_length_km <= 0 or self.leg_spacing_km <= 0):
            raise ConfigError("trajectory.leg_length_km/leg_spacing_km: must be > 0")
        if self.kind == "waypoints" and len(self.waypoints_m) < 2:
            raise ConfigError("trajectory.waypoints_m: needs at least two waypoints for kind = 'waypoints'")
        if self.kind == "track" and not (self.track and self.track.strip()):
            raise ConfigError("trajectory.track: required for kind = 'track' (a track file name or path)")
        if self.track_slice is not None:
            i0, i1 = self.track_slice
            if i0 < 0 or i1 < i0 + 2:
                raise ConfigError(f"trajectory.track_slice: needs 0 <= i0 and i1 >= i0 + 2 (records i0 <= i < i1), "
                                  f"got {list(self.track_slice)}")
        if not self.track_max_speed_kn > 0:
            raise ConfigError(f"trajectory.track_max_speed_kn: must be > 0, got {self.track_max_speed_kn}")


@dataclass(frozen=True, kw_only=True)
class SamplingConfig:
    """Rates (ALGORITHM.md §1).

    Parameters
    ----------
    sample_rate_hz : float
        Raw INS / gravimeter rate [Hz].
    match_interval_s : float or "auto"
        Interval between matching samples [s]. ``"auto"`` (``kind = "track"``
        only): the interval follows the data, the median spacing of the track's
        gravity records rounded to whole seconds, never less than the raw sample
        period; :func:`~gravnav.scenario.cruise.resolve_cruise` replaces
        ``"auto"`` with that number.
    """

    sample_rate_hz: float = 1.0
    match_interval_s: float | Literal["auto"] = 60.0

    def __post_init__(self):
        if self.sample_rate_hz <= 0:
            raise ConfigError("sampling.sample_rate_hz: must be > 0")
        if self.match_interval_s == "auto":
            return
        if self.match_interval_s * self.sample_rate_hz < 1:
            raise ConfigError("sampling.match_interval_s: must span at least one raw sample")


@dataclass(frozen=True, kw_only=True)
class GravimeterConfig(GravimeterModel):
    """The gravimeter: where the readings come from, and the simulated model's errors.

    Parameters
    ----------
    source : {"model", "track"}
        "model": readings simulated on the truth field along the true track
        (:class:`~gravnav.world.gravimeter.GravimeterModel`). "track": the real
        free-air anomaly measured along a ``kind = "track"`` trajectory is the
        gravimeter: no synthetic noise is added (``noise_mgal`` is not applied;
        ``bias_mgal`` and ``drift_mgal_per_h``, default 0, still are, to perturb
        real data on purpose).
    noise_mgal, bias_mgal, drift_mgal_per_h : float
        As :class:`~gravnav.world.gravimeter.GravimeterModel`.
    """

    source: Literal["model", "track"] = "model"

    def __post_init__(self):
        super().__post_init__()
        if self.source not in ("model", "track"):
            raise ValueError(f"source: expected 'model' or 'track', got {self.source!r}")


@dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    """What to run on the scenario by default.

    Parameters
    ----------
    matchers : list of str
        Matcher names (registry or plugins).
    seeds : int
        Monte Carlo runs (seeds ``seed0 .. seed0 + seeds - 1``).
    seed0 : int
        First seed.
    success_radius_m : float
        Matching success radius [m].
    matcher_options : table of tables
        Per-matcher config overrides, e.g. ``[experiment.matcher_options.pf] n_particles = 500``.
    score_from : int
        First scored matching sample (0-based) [-]; default 59, the paper's window
        L = 60 (every matcher is compared on the same samples). A cruise with few,
        sparse samples uses shorter windows and scores from their end.
    score_on : {"grid", "all"}
        Which of those samples are scored: "grid" (default) only those taken while
        the ship is on the reference map (off it every matcher coasts on the INS;
        those are reported separately as off-grid), "all" every one. A synthetic
        track never leaves its map, so there the two are the same.
    estimated_bound : bool
        Simulated gravity: also compute the bound a cruise would have, its misfit model
        fitted to the residuals along the true track (``pcrlb_estimated_rmse_m``;
        :mod:`gravnav.experiment.bound`), to set beside the world's exact bound. A cruise
        always computes it. Costs a maximum-likelihood fit per seed (10-17 s of CPU
        for a 12-h track of 60-s samples).
    """

    matchers: tuple[str, ...] = ("ins", "tercom", "iccp", "sitan", "pf", "pc-mapf-gm")
    seeds: int = 10
    seed0: int = 0
    success_radius_m: float = 500.0
    matcher_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    score_from: int = 59
    score_on: Literal["grid", "all"] = "grid"
    estimated_bound: bool = False

    def __post_init__(self):
        if self.score_on not in ("grid", "all"):
            raise ConfigError(f"experiment.score_on: expected 'grid' or 'all', got {self.score_on!r}")
        if self.seeds < 1:
            raise ConfigError("experiment.seeds: must be >= 1")
        if self.score_from < 0:
            raise ConfigError(f"experiment.score_from: must be >= 0, got {self.score_from}")
        if not self.matchers:
            raise ConfigError("experiment.matchers: needs at least one matcher")


@dataclass(frozen=True, kw_only=True)
class ScenarioConfig:
    """A whole scenario; see the module docstring."""

    name: str = "custom"
    description: str = ""
    map: MapConfig = field(default_factory=MapConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    ins: InsGrade = field(default_factory=InsGrade)
    belief: BeliefConfig = field(default_factory=BeliefConfig)
    gravimeter: GravimeterConfig = field(default_factory=GravimeterConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)

    def __post_init__(self):
        if self.trajectory.kind != "track":
            if self.gravimeter.source == "track":
                raise ConfigError("gravimeter.source: 'track' needs trajectory.kind = 'track' (a real cruise)")
            if self.sampling.match_interval_s == "auto":
                raise ConfigError("sampling.match_interval_s: 'auto' follows a track's gravity records; "
                                  "it needs trajectory.kind = 'track'")

    @property
    def belief_grade(self) -> InsGrade:
        """The matcher's belief about the INS grade (``[belief.ins]``, else a copy of the declared ``[ins]`` grade)."""
        return self.belief.ins if self.belief.ins is not None else dataclasses.replace(self.ins)

    def navigator_belief(self) -> Belief:
        """The resolved :class:`~gravnav.belief.Belief` every matcher of this scenario is built with.

        Needs a resolved matching interval (a cruise's ``"auto"`` is filled in by
        :func:`~gravnav.scenario.cruise.resolve_cruise`).
        """
        if self.sampling.match_interval_s == "auto":
            raise ConfigError("sampling.match_interval_s: 'auto' must be resolved (resolve_cruise) before the belief")
        return Belief.from_config(self.belief, ins=self.belief_grade, gravimeter_rate_hz=self.sampling.sample_rate_hz,
                                  match_interval_s=float(self.sampling.match_interval_s))

    def to_dict(self) -> dict:
        return to_dict(self)


def preset_names() -> list[str]:
    """Names of the scenario presets shipped with gravnav."""
    files = resources.files(PRESET_PACKAGE).iterdir()
    return sorted(f.name[:-5] for f in files if f.name.endswith(".toml"))


def _preset_dict(name: str, seen: tuple[str, ...] = ()) -> dict:
    if name not in preset_names():
        raise ConfigError(f"scenario: unknown preset {name!r}; available: {', '.join(preset_names())}")
    if name in seen:
        raise ConfigError(f"scenario: preset inheritance cycle {' -> '.join((*seen, name))}")
    text = resources.files(PRESET_PACKAGE).joinpath(f"{name}.toml").read_bytes()
    import tomllib

    data = tomllib.loads(text.decode())
    base = data.pop("inherits", None)
    if base:
        data = merge(_preset_dict(base, (*seen, name)), data)
    return data


def scenario_dict(name_or_path: str | Path) -> dict:
    """The raw (merged) dict of a preset name or a TOML file path (``inherits`` resolved)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            raise ConfigError(f"scenario: no such file {p}")
        data = load_toml(p)
        base = data.pop("inherits", None)
        return merge(_preset_dict(base), data) if base else data
    return _preset_dict(str(name_or_path))


#: Fields that belong to another one: set for one track (grid), they are dropped when an
#: override names another track (grid) without setting them too.
_BOUND_TO = {("trajectory", "track"): ("track_slice",), ("map", "source"): ("region",)}


def without_stale_fields(data: dict, overrides: dict) -> dict:
    """``overrides`` plus ``None`` for a preset's record slice (region) when they change its track (grid)."""
    out = dict(overrides)
    for (table, key), bound in _BOUND_TO.items():
        new = overrides.get(table, {})
        if not isinstance(new, dict) or key not in new or new[key] == data.get(table, {}).get(key):
            continue
        out[table] = {**{b: None for b in bound if b not in new}, **new}
    return out


def load_scenario(name_or_path: str | Path, overrides: dict | None = None) -> ScenarioConfig:
    """Resolve a preset name or TOML file (plus dotted-dict overrides) into a :class:`ScenarioConfig`.

    An override that names another ``trajectory.track`` (``map.source``) drops the
    preset's ``trajectory.track_slice`` (``map.region``), which belonged to its own
    track (grid), unless it sets that too.
    """
    data = scenario_dict(name_or_path)
    if overrides:
        data = merge(data, without_stale_fields(data, overrides))
    return from_dict(ScenarioConfig, data)


def parse_override(text: str) -> dict:
    """``"trajectory.speed_kn=4.5"`` -> ``{"trajectory": {"speed_kn": 4.5}}`` (value parsed as TOML)."""
    import tomllib

    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected FIELD=VALUE, e.g. trajectory.duration_h=2")
    key, value = text.split("=", 1)
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    out: dict = {}
    node = out
    parts = key.strip().split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = parsed
    return out
