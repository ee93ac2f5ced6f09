"""Message types of the gravnav bus: one frozen keyword-only dataclass per message.

Every message carries the header of :class:`Message` (schema version, run id,
publisher id, per-publisher sequence number, int-ns stamp) followed by its payload.
Units follow ``gravnav/conventions.py``: positions are local ENU metres about the
map origin, ``[..., 0]`` east and ``[..., 1]`` north; gravity in mGal; times in
integer nanoseconds. Positions, velocities, covariances, geometry and times are
finite (``Real``, ``Vec2``, ``Mat2``: a NaN or an infinity is refused by the
constructor and the decoder); a NaN marks a missing value only where a field says
so (a gravity reading, map cells, point values), and an infinity is never valid. The field annotations are the single source of the codec
(``messages/codec.py``) and of the JSON Schemas (``messages/schema.py``); each class's
``Attributes`` section is the field documentation copied into the schemas.

Constructors normalize values (numpy scalars to Python scalars, array-likes to
read-only C-ordered float64 arrays, lists to tuples, dicts copied) and raise
TypeError / ValueError naming the bad field. Equality compares content: arrays with
``array_equal`` (NaN equals NaN), floats with NaN equal to NaN. Messages holding
arrays or dicts are not hashable.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal, get_type_hints

import numpy as np

from messages.fields import Bounds, FieldSpec, Finite, Shape, Spec, spec_from_hint

#: Version of the wire contract written by this code (the ``v`` key on the wire).
SCHEMA_VERSION = 4
#: Versions the decoder accepts: 3 has the same kinds as 4 without the epoch batches, so its messages (a session
#: recorded before) read as they are.
SUPPORTED_SCHEMA_VERSIONS = frozenset({3, SCHEMA_VERSION})

Count = Annotated[int, Bounds(ge=0)]
#: A finite float (no NaN, no infinity): positions, times, geometry.
Real = Annotated[float, Finite()]
NonNegative = Annotated[float, Bounds(ge=0.0), Finite()]
Positive = Annotated[float, Bounds(gt=0.0), Finite()]
#: A finite float or NaN (a missing value), never an infinity.
RealOrMissing = Annotated[float, Finite(nan=True)]
Vec2 = Annotated[np.ndarray, Shape(2), Finite()]
Mat2 = Annotated[np.ndarray, Shape(2, 2), Finite()]
#: The INS error state of the belief model (``gravnav.world.ins``: 12 states), its matrices.
INS_STATES = 12
InsMatrix = Annotated[np.ndarray, Shape(INS_STATES, INS_STATES), Finite()]
Vector = Annotated[np.ndarray, Shape("n"), Finite(nan=True)]
Points = Annotated[np.ndarray, Shape("n", 2), Finite()]
PointValues = Annotated[np.ndarray, Shape("n", 2), Finite(nan=True)]
Grid = Annotated[np.ndarray, Shape("ny", "nx"), Finite(nan=True)]
Covariances = Annotated[np.ndarray, Shape("n", 2, 2), Finite()]
Readings = Annotated[np.ndarray, Shape("n"), Finite(nan=True)]
#: Times of validity of a batch's epochs [ns], strictly increasing.
Times = tuple[int, ...]
Scalars = dict[str, bool | int | float | str]

ControlCommand = Literal["start", "stop", "end_of_stream", "shutdown"]
ServiceState = Literal["starting", "ready", "running", "done", "error"]
ErrorCode = Literal["bad_request", "unknown_map", "unknown_scale", "outside_map", "too_large", "internal"]


@dataclass(frozen=True, kw_only=True, eq=False)
class Message:
    """Header common to every message (abstract: publish one of the subclasses).

    Attributes
    ----------
    schema_version : int
        Version of the wire contract (``SCHEMA_VERSION``); the ``v`` key on the wire.
    run_id : str
        Identifier of the bench run the message belongs to ("" for run-independent
        services such as a shared map server).
    publisher : str
        Identifier of the publishing process instance, unique on the bus.
    seq : int
        Sequence number of this message among the messages of the same kind from the
        same publisher: 0, 1, 2, ... without holes; receivers count gaps.
    stamp_ns : int
        Wall-clock publication time [ns] since the Unix epoch.
    """

    KIND: ClassVar[str] = ""
    _FIELDS: ClassVar[tuple[FieldSpec, ...]] = ()
    _NORMALIZERS: ClassVar[tuple] = ()
    _WIRE_CHECKS: ClassVar[tuple] = ()

    schema_version: int = SCHEMA_VERSION
    run_id: str
    publisher: str
    seq: Count
    stamp_ns: Count

    def __post_init__(self):
        normalizers = type(self).__dict__.get("_NORMALIZERS")  # set on registered types only, not inherited
        if not normalizers:
            raise TypeError(f"{type(self).__name__} is not a registered message type")
        values = self.__dict__  # frozen, no __slots__: normalize in place through the instance dict
        for name, normalize in normalizers:
            values[name] = normalize(values[name], name)
        if self.schema_version not in SUPPORTED_SCHEMA_VERSIONS:
            raise ValueError(f"schema_version must be one of {sorted(SUPPORTED_SCHEMA_VERSIONS)}, got {self.schema_version}")
        self._check()

    def _check(self) -> None:
        """Cross-field checks of a subclass (raise ValueError naming the field)."""

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        return all(f.spec.equal(getattr(self, f.name), getattr(other, f.name)) for f in self._FIELDS)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, kw_only=True, eq=False)
class InsSolution(Message):
    """Dead-reckoned INS navigation solution (the drifting prior).

    Attributes
    ----------
    t_ns : int
        Time of validity [ns] on the run clock.
    position : ndarray (2,) float64
        INS position, east / north about the map origin [m].
    velocity : ndarray (2,) float64
        INS velocity, east / north [m/s].
    covariance : ndarray (2, 2) float64
        Position error covariance claimed by the INS [m^2].
    """

    KIND: ClassVar[str] = "ins"
    t_ns: int
    position: Vec2
    velocity: Vec2
    covariance: Mat2


@dataclass(frozen=True, kw_only=True, eq=False)
class GravitySample(Message):
    """One gravimeter measurement of the gravity anomaly.

    Attributes
    ----------
    t_ns : int
        Time of validity [ns] on the run clock.
    anomaly_mgal : float
        Measured gravity anomaly [mGal]; NaN = no valid measurement.
    """

    KIND: ClassVar[str] = "gravity"
    t_ns: int
    anomaly_mgal: RealOrMissing


@dataclass(frozen=True, kw_only=True, eq=False)
class Truth(Message):
    """True vehicle state (for the evaluator and the recorder only, never for matchers).

    Attributes
    ----------
    t_ns : int
        Time of validity [ns] on the run clock.
    position : ndarray (2,) float64
        True position, east / north about the map origin [m].
    velocity : ndarray (2,) float64
        True velocity, east / north [m/s].
    """

    KIND: ClassVar[str] = "truth"
    t_ns: int
    position: Vec2
    velocity: Vec2


def _check_batch(msg, *arrays: str) -> None:
    """A batch's epochs: at least one, strictly increasing ``t_ns``, every array one row per epoch."""
    n = len(msg.t_ns)
    if n == 0:
        raise ValueError("t_ns must hold at least one epoch")
    if any(b <= a for a, b in zip(msg.t_ns, msg.t_ns[1:])):
        raise ValueError("t_ns must be strictly increasing")
    for name in arrays:
        rows = getattr(msg, name).shape[0]
        if rows != n:
            raise ValueError(f"{name} must have one row per epoch ({n}), got {rows}")


@dataclass(frozen=True, kw_only=True, eq=False)
class InsBatch(Message):
    """Consecutive INS solutions in one message (unpaced streams; WIRE.md, "Epoch batches").

    Epoch ``i`` of the batch is the :class:`InsSolution` ``t_ns[i]``, ``position[i]``,
    ``velocity[i]``, ``covariance[i]``.

    Attributes
    ----------
    t_ns : list of int
        Times of validity [ns] on the run clock, strictly increasing.
    position : ndarray (n, 2) float64
        INS positions, east / north about the map origin [m].
    velocity : ndarray (n, 2) float64
        INS velocities, east / north [m/s].
    covariance : ndarray (n, 2, 2) float64
        Position error covariances claimed by the INS [m^2].
    """

    KIND: ClassVar[str] = "ins_batch"
    t_ns: Times
    position: Points
    velocity: Points
    covariance: Covariances

    def _check(self):
        _check_batch(self, "position", "velocity", "covariance")


@dataclass(frozen=True, kw_only=True, eq=False)
class GravityBatch(Message):
    """Consecutive gravimeter measurements in one message (unpaced streams; WIRE.md, "Epoch batches").

    Attributes
    ----------
    t_ns : list of int
        Times of validity [ns] on the run clock, strictly increasing.
    anomaly_mgal : ndarray (n,) float64
        Measured gravity anomalies [mGal]; NaN = no valid measurement at that epoch.
    """

    KIND: ClassVar[str] = "gravity_batch"
    t_ns: Times
    anomaly_mgal: Readings

    def _check(self):
        _check_batch(self, "anomaly_mgal")


@dataclass(frozen=True, kw_only=True, eq=False)
class TruthBatch(Message):
    """Consecutive true vehicle states in one message (evaluator and recorder only; WIRE.md, "Epoch batches").

    Attributes
    ----------
    t_ns : list of int
        Times of validity [ns] on the run clock, strictly increasing.
    position : ndarray (n, 2) float64
        True positions, east / north about the map origin [m].
    velocity : ndarray (n, 2) float64
        True velocities, east / north [m/s].
    """

    KIND: ClassVar[str] = "truth_batch"
    t_ns: Times
    position: Points
    velocity: Points

    def _check(self):
        _check_batch(self, "position", "velocity")


@dataclass(frozen=True, kw_only=True, eq=False)
class Fix(Message):
    """Position fix of one matcher at one matching sample.

    Attributes
    ----------
    matcher : str
        Name of the matcher that produced the fix (as in the key ``fix/<matcher>``).
    k : int
        Index of the matching sample (0-based) in the run.
    t_ns : int
        Time of validity [ns] on the run clock.
    position : ndarray (2,) float64
        Estimated position, east / north about the map origin [m].
    covariance : ndarray (2, 2) float64 or None
        Estimated position error covariance [m^2]; null when the matcher gives none.
    matched : bool
        True when the fix comes from a match; false when it is the INS prior passed on.
    diagnostics : dict of str to bool, int, float or str
        Matcher-specific diagnostics (e.g. effective sample size, match residual [mGal]).
    compute_ms : float
        Wall-clock compute time of this step [ms].
    """

    KIND: ClassVar[str] = "fix"
    matcher: str
    k: Count
    t_ns: int
    position: Vec2
    covariance: Mat2 | None
    matched: bool
    diagnostics: Scalars
    compute_ms: NonNegative


@dataclass(frozen=True, kw_only=True, eq=False)
class MapInfo(Message):
    """Description of a map served on ``gravnav/map/<map>/info``.

    Attributes
    ----------
    map_name : str
        Name of the map (as in the key ``gravnav/map/<map>``).
    content_hash : str
        Hash of the finest grid's content (``GravityMap.content_hash()``).
    n_scales : int
        Number of scales of the multi-scale pyramid (scale 0 coarsest, n_scales-1 finest).
    shape : array of 2 int
        Grid shape (ny, nx) [nodes] of every scale.
    x0, y0 : float
        East / north coordinate of node (0, 0) [m]; rows run south to north.
    dx, dy : float
        Node spacing east / north [m], > 0.
    lon0, lat0 : float or None
        Geographic origin of the local frame [deg]; null for a purely local map.
    sigmas_cells : array of float
        Gaussian low-pass sigma of each scale [cells]; 0 for the finest.
    method : str
        Interpolation method of the map service (e.g. "bilinear", "bicubic").
    """

    KIND: ClassVar[str] = "map_info"
    map_name: str
    content_hash: str
    n_scales: Annotated[int, Bounds(ge=1)]
    shape: tuple[Count, Count]
    x0: Real
    y0: Real
    dx: Positive
    dy: Positive
    lon0: Real | None
    lat0: Real | None
    sigmas_cells: tuple[NonNegative, ...]
    method: str

    def _check(self):
        if len(self.sigmas_cells) != self.n_scales:
            raise ValueError(f"sigmas_cells must have n_scales={self.n_scales} entries, got {len(self.sigmas_cells)}")


@dataclass(frozen=True, kw_only=True, eq=False)
class TileRequest(Message):
    """Query payload for ``gravnav/map/<map>/tile``: the nodes of one scale inside a box.

    Attributes
    ----------
    map_name : str
        Name of the map.
    scale : int
        Scale index (0 coarsest .. n_scales-1 finest).
    x_min, x_max : float
        East extent of the requested box [m].
    y_min, y_max : float
        North extent of the requested box [m].
    """

    KIND: ClassVar[str] = "tile_request"
    map_name: str
    scale: Count
    x_min: Real
    x_max: Real
    y_min: Real
    y_max: Real

    def _check(self):
        if not self.x_min <= self.x_max:
            raise ValueError(f"x_min must be <= x_max, got {self.x_min} > {self.x_max}")
        if not self.y_min <= self.y_max:
            raise ValueError(f"y_min must be <= y_max, got {self.y_min} > {self.y_max}")


@dataclass(frozen=True, kw_only=True, eq=False)
class TileReply(Message):
    """Reply to a `TileRequest`: a sub-grid of one scale and its suitability.

    Attributes
    ----------
    map_name : str
        Name of the map.
    scale : int
        Scale index of the tile.
    x0, y0 : float
        East / north coordinate of the tile's node (0, 0) [m]; rows run south to north.
    dx, dy : float
        Node spacing east / north [m], > 0.
    values : ndarray (ny, nx) float64
        Gravity anomaly at the nodes [mGal]; NaN = no coverage.
    suitability : ndarray (ny, nx) float64
        Matching suitability index A in [0, 1] at the nodes (ALGORITHM.md §4); NaN = unknown.
    """

    KIND: ClassVar[str] = "tile_reply"
    map_name: str
    scale: Count
    x0: Real
    y0: Real
    dx: Positive
    dy: Positive
    values: Grid
    suitability: Grid

    def _check(self):
        if self.suitability.shape != self.values.shape:
            raise ValueError(f"suitability must have the shape of values {self.values.shape}, got {self.suitability.shape}")


@dataclass(frozen=True, kw_only=True, eq=False)
class PointRequest(Message):
    """Query payload for ``gravnav/map/<map>/point``: anomaly and gradient at points.

    Attributes
    ----------
    map_name : str
        Name of the map.
    scale : int
        Scale index (0 coarsest .. n_scales-1 finest).
    points : ndarray (n, 2) float64
        Query points, east / north about the map origin [m].
    """

    KIND: ClassVar[str] = "point_request"
    map_name: str
    scale: Count
    points: Points


@dataclass(frozen=True, kw_only=True, eq=False)
class PointReply(Message):
    """Reply to a `PointRequest`, one row per requested point.

    Attributes
    ----------
    values : ndarray (n,) float64
        Interpolated anomaly [mGal]; NaN outside the map or its coverage.
    gradients : ndarray (n, 2) float64
        Anomaly gradient east / north [mGal/m]; NaN outside.
    """

    KIND: ClassVar[str] = "point_reply"
    values: Vector
    gradients: PointValues

    def _check(self):
        if self.gradients.shape[0] != self.values.shape[0]:
            raise ValueError(f"gradients must have one row per value ({self.values.shape[0]}), got {self.gradients.shape[0]}")


@dataclass(frozen=True, kw_only=True, eq=False)
class ErrorReply(Message):
    """Reply to a query that cannot be answered.

    Attributes
    ----------
    code : str
        Machine-readable reason: "bad_request", "unknown_map", "unknown_scale",
        "outside_map", "too_large" or "internal".
    message : str
        Human-readable explanation.
    """

    KIND: ClassVar[str] = "error"
    code: ErrorCode
    message: str


@dataclass(frozen=True, kw_only=True, eq=False)
class Metrics(Message):
    """Live accuracy of one matcher, published by the evaluator for its newest scored fix (at most every 0.1 s per matcher, and for its last fix).

    Attributes
    ----------
    matcher : str
        Name of the matcher.
    k : int
        Matching sample index of the latest scored fix.
    error_m : float
        Horizontal position error of the latest fix [m].
    rmse_m : float
        Root-mean-square horizontal error over the scored fixes so far [m].
    n : int
        Number of fixes scored so far.
    """

    KIND: ClassVar[str] = "metrics"
    matcher: str
    k: Count
    error_m: NonNegative
    rmse_m: NonNegative
    n: Count


@dataclass(frozen=True, kw_only=True, eq=False)
class Control(Message):
    """Run control on ``gravnav/<run>/control``.

    Attributes
    ----------
    command : str
        "start", "stop", "end_of_stream" or "shutdown".
    detail : dict of str to bool, int, float or str
        Command arguments; end_of_stream carries the last sequence number published
        per message kind (e.g. {"ins": 999, "gravity": 999}).
    """

    KIND: ClassVar[str] = "control"
    command: ControlCommand
    detail: Scalars


@dataclass(frozen=True, kw_only=True, eq=False)
class ServiceStatus(Message):
    """Health and counters of one service, on ``gravnav/<run>/status/<service>``.

    Attributes
    ----------
    service : str
        Service name (e.g. "simulator", "matcher").
    state : str
        "starting", "ready", "running", "done" or "error".
    received : int
        Messages received so far.
    published : int
        Messages published so far.
    dropped_malformed : int
        Received payloads dropped because they failed to decode.
    gaps : int
        Sequence numbers missing from the received streams.
    detail : dict of str to bool, int, float or str
        Service-specific extra information (e.g. an error text).
    """

    KIND: ClassVar[str] = "status"
    service: str
    state: ServiceState
    received: Count
    published: Count
    dropped_malformed: Count
    gaps: Count
    detail: Scalars


@dataclass(frozen=True, kw_only=True, eq=False)
class RunInfo(Message):
    """Description of a run by its source: every fact a process in any language needs to join it.

    The publisher of the run's ``run_info`` is the run's *source*: the only publisher
    whose ``ins``, ``gravity``, ``truth``, ``sample`` and ``end_of_stream`` a reader takes.
    The ``belief_*`` fields are what every matcher is told about the errors it faces
    (ALGORITHM.md §11), as a map's producer and a sensor's datasheet state them; the
    belief's raw rate and matching interval are ``sample_rate_hz`` and ``match_interval_s``.

    Attributes
    ----------
    scenario : str
        Scenario name.
    seed : int
        Root random seed of the run.
    config_json : str
        The resolved run configuration as a JSON document (gravnav's own services rebuild
        the scenario from it; a matcher needs nothing from it, every fact it needs is a field).
    matchers : array of str
        Labels of the matchers taking part.
    map_name : str
        Name of the run's map on the map service: its queryables are ``gravnav/map/<map_name>/...``.
    duration_ns : int
        Length of the run clock [ns]: times of validity ``t_ns`` lie in ``[0, duration_ns]``.
    sample_rate_hz : float
        Rate of the raw INS and gravimeter epochs [Hz].
    match_interval_s : float
        Interval between two matching samples [s] (ALGORITHM.md §1).
    belief_map_error_sigma_mgal : float
        Belief: standard deviation of the map error [mGal].
    belief_map_error_correlation_m : float
        Belief: correlation length of the map error along track [m].
    belief_gravimeter_sigma_mgal : float
        Belief: white noise of one raw gravimeter reading [mGal].
    belief_datum_mgal : float
        Belief: prior mean of the datum offset, measured minus map [mGal].
    belief_datum_sigma_mgal : float
        Belief: prior standard deviation of the datum offset [mGal].
    belief_ins_gyro_bias_deg_h : float
        Belief INS grade: gyro bias 1-sigma, each axis [deg/h].
    belief_ins_accel_bias_ug : float
        Belief INS grade: accelerometer bias 1-sigma, each horizontal axis [micro-g].
    belief_ins_gyro_arw_deg_sqrt_h : float
        Belief INS grade: gyro angle random walk [deg/sqrt(h)].
    belief_ins_accel_vrw_ug_sqrt_hz : float
        Belief INS grade: accelerometer white-noise density [micro-g/sqrt(Hz)].
    belief_ins_bias_correlation_time_s : float or None
        Belief INS grade: correlation time of first-order Gauss-Markov biases [s]; null
        for random-constant biases.
    belief_ins_initial_position_sigma_m : float
        Belief INS grade: initial position error 1-sigma per horizontal axis [m].
    belief_ins_initial_velocity_sigma_ms : float
        Belief INS grade: initial velocity error 1-sigma per axis [m/s].
    belief_ins_initial_tilt_sigma_deg : float
        Belief INS grade: initial tilt 1-sigma [deg].
    belief_ins_initial_heading_sigma_deg : float
        Belief INS grade: initial heading error 1-sigma [deg].
    """

    KIND: ClassVar[str] = "run_info"
    scenario: str
    seed: int
    config_json: str
    matchers: tuple[str, ...]
    map_name: str
    duration_ns: Count
    sample_rate_hz: Positive
    match_interval_s: Positive
    belief_map_error_sigma_mgal: Positive
    belief_map_error_correlation_m: Positive
    belief_gravimeter_sigma_mgal: Positive
    belief_datum_mgal: Real
    belief_datum_sigma_mgal: Positive
    belief_ins_gyro_bias_deg_h: NonNegative
    belief_ins_accel_bias_ug: NonNegative
    belief_ins_gyro_arw_deg_sqrt_h: NonNegative
    belief_ins_accel_vrw_ug_sqrt_hz: NonNegative
    belief_ins_bias_correlation_time_s: Positive | None
    belief_ins_initial_position_sigma_m: NonNegative
    belief_ins_initial_velocity_sigma_ms: NonNegative
    belief_ins_initial_tilt_sigma_deg: NonNegative
    belief_ins_initial_heading_sigma_deg: NonNegative


@dataclass(frozen=True, kw_only=True, eq=False)
class Sample(Message):
    """One matching sample of a run (ALGORITHM.md §1), on ``gravnav/<run>/sample``.

    The run's source forms it from its own raw epochs with the sampler every gravnav
    matcher uses (``gravnav.sampling.MatchingSampler``, the belief INS model) and
    publishes it right after the epoch that completes it. A matcher's fix for it
    carries its ``k`` and ``t_ns``.

    Attributes
    ----------
    k : int
        Index of the matching sample in the run (0-based).
    t_ns : int
        Time tag [ns] on the run clock: the raw epoch nearest to the mean time of the
        readings it averages (the interval's middle when it has none).
    end_t_ns : int
        Time [ns] on the run clock of the raw epoch that completed the sample (the
        interval's end; `t_ns` at k = 0).
    ins_position : ndarray (2,) float64
        INS indicated position at the tag, east / north about the map origin [m].
    ins_covariance : ndarray (2, 2) float64
        INS position error covariance claimed at the tag [m^2].
    ins_displacement : ndarray (2,) float64
        INS displacement since the previous sample's tag, east / north [m]; zero at k = 0.
    ins_increment_covariance : ndarray (2, 2) float64
        Covariance of the change of the INS position error between the previous tag and
        this one, by the belief INS error model [m^2]; zero at k = 0.
    anomaly_mgal : float
        Mean of the finite raw gravity readings of the interval [mGal]; NaN when there is none.
    n_readings : int
        Number of finite raw readings averaged into `anomaly_mgal`.
    dt_s : float
        Time since the previous sample's tag [s] (`match_interval_s` at k = 0).
    speed_m_s : float
        INS speed over ground over the interval [m/s] (`|ins_displacement| / dt_s`; at k = 0
        the INS speed of the epoch).
    ins_transition : ndarray (12, 12) float64
        Transition of the belief model's whole INS error state (ALGORITHM.md §5,
        ``gravnav.world.ins``) from the previous tag to this one: ``x_k = Phi x_{k-1} + w``;
        identity at k = 0 (since schema version 3).
    ins_process_noise : ndarray (12, 12) float64
        Covariance of ``w`` over the same interval; zero at k = 0 (since version 3).
    ins_error_covariance : ndarray (12, 12) float64
        The belief model's covariance of the whole INS error state at the tag, propagated
        from the start of the run (`ins_covariance` is what the INS itself claims; since version 3).
    """

    KIND: ClassVar[str] = "sample"
    k: Count
    t_ns: int
    end_t_ns: int
    ins_position: Vec2
    ins_covariance: Mat2
    ins_displacement: Vec2
    ins_increment_covariance: Mat2
    anomaly_mgal: RealOrMissing
    n_readings: Count
    dt_s: Positive
    speed_m_s: NonNegative
    ins_transition: InsMatrix
    ins_process_noise: InsMatrix
    ins_error_covariance: InsMatrix

    def _check(self):
        if not self.t_ns <= self.end_t_ns:
            raise ValueError(f"end_t_ns must be >= t_ns, got {self.end_t_ns} < {self.t_ns}")


@dataclass(frozen=True, kw_only=True, eq=False)
class Progress(Message):
    """How far one consumer of a run's stream has got, on ``gravnav/<run>/progress/<service>/<id>``.

    Consumers the run waits for (matchers, recorder, evaluator) publish it every few
    dozen epochs, as a heartbeat, and at the end; unpaced, the run's source never runs
    more than a window of epochs ahead of the slowest live one (flow control).

    Attributes
    ----------
    service : str
        Service name of the consumer (as in the key).
    epochs : int
        Raw epochs of the stream it has fully handled so far.
    t_ns : int
        Time of validity [ns] on the run clock of the last epoch it has fully handled; -1 before the first.
    done : bool
        True once it has handled the whole stream (after ``end_of_stream``).
    """

    KIND: ClassVar[str] = "progress"
    service: str
    epochs: Count
    t_ns: int
    done: bool


#: Every message type, in a fixed order.
MESSAGE_TYPES: tuple[type[Message], ...] = (
    InsSolution,
    GravitySample,
    Truth,
    Fix,
    MapInfo,
    TileRequest,
    TileReply,
    PointRequest,
    PointReply,
    ErrorReply,
    Metrics,
    Control,
    ServiceStatus,
    RunInfo,
    Progress,
    Sample,
    InsBatch,
    GravityBatch,
    TruthBatch,
)
#: Message type by its ``KIND``.
MESSAGE_BY_KIND: dict[str, type[Message]] = {cls.KIND: cls for cls in MESSAGE_TYPES}

#: Wire key of a field whose map key differs from its attribute name.
WIRE_NAMES = {"schema_version": "v"}
#: Map keys every message has before its fields.
RESERVED_WIRE_KEYS = ("kind",)


def _compile_fields(cls: type[Message]) -> tuple[FieldSpec, ...]:
    hints = get_type_hints(cls, include_extras=True)
    return tuple(
        FieldSpec(f.name, WIRE_NAMES.get(f.name, f.name), spec_from_hint(hints[f.name])) for f in dataclasses.fields(cls)
    )


def _register() -> None:
    assert len(MESSAGE_BY_KIND) == len(MESSAGE_TYPES), "duplicate KIND"
    for cls in MESSAGE_TYPES:
        cls._FIELDS = _compile_fields(cls)
        cls._NORMALIZERS = tuple((f.name, f.spec.normalize) for f in cls._FIELDS)
        cls._WIRE_CHECKS = tuple(
            (f.name, f.spec.from_wire) for f in cls._FIELDS if type(f.spec).from_wire is not Spec.from_wire
        )
        assert cls.KIND and not {f.wire for f in cls._FIELDS} & set(RESERVED_WIRE_KEYS), cls


_register()


def message_fields(cls: type[Message]) -> tuple[FieldSpec, ...]:
    """The field specs of a message type, header first, in wire order."""
    if cls not in MESSAGE_TYPES:
        raise TypeError(f"{cls!r} is not a message type")
    return cls._FIELDS
