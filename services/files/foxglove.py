"""Foxglove views of a run: bus messages and the map as Foxglove well-known JSON messages.

msgpack is not an encoding Foxglove decodes, so a session file recorded with
``--foxglove`` (``services/recorder.py``) also holds JSON channels (MCAP
``message_encoding`` "json", schema encoding "jsonschema") of three Foxglove
schemas, whose official JSON Schemas are kept in ``services/files/foxglove_schemas/``
(MIT, see the README there):

=================================  ==========================  =============================================
topic                              schema                      from
=================================  ==========================  =============================================
``/foxglove/truth``                ``foxglove.LocationFix``    every :class:`~messages.types.Truth`
``/foxglove/ins``                  ``foxglove.LocationFix``    every :class:`~messages.types.InsSolution`
``/foxglove/fix/<label>``          ``foxglove.LocationFix``    every :class:`~messages.types.Fix` of matcher ``<label>``
``/foxglove/poses/truth``          ``foxglove.PosesInFrame``   every Truth
``/foxglove/poses/ins``            ``foxglove.PosesInFrame``   every InsSolution
``/foxglove/poses/fix/<label>``    ``foxglove.PosesInFrame``   every Fix of ``<label>``
``/foxglove/map``                  ``foxglove.Grid``           the finest map scale, once
``/foxglove/suitability``          ``foxglove.Grid``           its suitability, once
=================================  ==========================  =============================================

The LocationFix topics feed Foxglove's Map panel, the PosesInFrame and Grid topics
its 3D panel (display frame ``map``).

Frames and units
----------------
* ``LocationFix``: ``latitude`` / ``longitude`` [deg] from the local position by
  the inverse of the map's :class:`~gravnav.conventions.LocalFrame`; ``altitude``
  0 m (sea surface). ``position_covariance`` is the 3 x 3 row-major ENU matrix
  ``[[Pee, Pen, 0], [Pne, Pnn, 0], [0, 0, 0]]`` [m^2] from the 2 x 2 horizontal
  covariance, with ``position_covariance_type`` 3 (KNOWN; the vertical variance is
  not estimated and left 0); a message without a finite covariance (Truth, a Fix
  whose covariance is null) has nine zeros and type 0 (UNKNOWN). ``velocity``
  (east, north, 0) [m/s] and ``heading`` [rad, clockwise from north, the gravnav
  convention] are set for Truth and InsSolution (heading only when moving). The
  covariance and velocity axes are the map frame's (grid east / north of the
  azimuthal-equidistant projection), which turn away from true east / north by the
  grid convergence: zero at the map origin, a few degrees at the edge of a regional
  map. ``frame_id`` names the stream (``truth``, ``ins``, ``fix/<label>``); ``color``
  is fixed per stream; a fix carries ``metadata`` (matcher, k, matched, compute_ms).
  A map without geographic frame (the synthetic presets) gives no LocationFix at all.
* ``PosesInFrame``: one pose per message, frame ``map`` (x east, y north, z 0 [m]);
  Truth and InsSolution poses point along their velocity (yaw counter-clockwise
  from east), a fix's pose has the identity orientation.
* ``Grid``: frame ``map``, FLOAT64 little-endian cells, rows south to north as in
  :class:`~gravnav.maps.grid.GravityMap` (row 0 at the bottom), so the recording
  keeps the map bit for bit. Map values are node-registered, so the grid's corner
  ``pose`` is half a cell south-west of node (0, 0): cell ``(i, j)`` is centred on
  node ``(x0 + j dx, y0 + i dy)``. Field ``anomaly`` [mGal] or ``suitability`` [0..1];
  NaN cells (no coverage) stay NaN.

Time base
---------
Every message's ``timestamp`` is its ``t_ns`` (time of validity on the run clock,
which the simulator starts at 0) split into ``{sec, nsec}``, so truth, INS and the
fixes of one epoch carry the very same stamp whatever their wall-clock arrival;
the grids carry 0, the origin of the run clock. The MCAP ``log_time`` of each JSON
message is the reception time of the bus message it was made from (the grids: when
they were written), so Foxglove plays them in step with the msgpack channels.
``t_ns < 0`` cannot be written (the schemas' ``sec`` is unsigned).

:class:`FoxgloveConverter` maps decoded messages to :class:`FoxgloveRecord` s
(topic, schema name, JSON bytes) without touching the bus; the recorder writes them
to the session file and ``services/foxglove_bridge.py`` serves them live.
``services.runtime.foxglove_feed.prepare_foxglove`` is the one bus-facing step both
share: it asks for the run description and the run's map to build the converter
and the grids.
"""

from __future__ import annotations

import base64
import functools
import json
import math
import zlib
from pathlib import Path
from typing import NamedTuple

import numpy as np

from gravnav.conventions import NS_PER_S, LocalFrame
from gravnav.maps.grid import GravityMap
from gravnav.maps.pyramid import MultiScaleMap
from messages.types import Fix, InsBatch, InsSolution, Message, Truth, TruthBatch

#: Folder of the official Foxglove JSON Schemas used here.
SCHEMA_DIR = Path(__file__).resolve().with_name("foxglove_schemas")
#: MCAP ``message_encoding`` of the Foxglove channels.
MESSAGE_ENCODING = "json"
#: MCAP schema encoding of the Foxglove channels.
SCHEMA_ENCODING = "jsonschema"
LOCATION_FIX = "foxglove.LocationFix"
POSES_IN_FRAME = "foxglove.PosesInFrame"
GRID = "foxglove.Grid"
#: Schema name -> file in :data:`SCHEMA_DIR`.
SCHEMA_FILES = {LOCATION_FIX: "LocationFix.json", POSES_IN_FRAME: "PosesInFrame.json", GRID: "Grid.json"}
#: Frame of the local (east, north) positions in the 3D panel.
MAP_FRAME = "map"
#: Prefix of every Foxglove topic.
TOPIC_PREFIX = "/foxglove"
MAP_TOPIC = f"{TOPIC_PREFIX}/map"
SUITABILITY_TOPIC = f"{TOPIC_PREFIX}/suitability"

#: ``foxglove.PositionCovarianceType``.
COVARIANCE_UNKNOWN, COVARIANCE_APPROXIMATED, COVARIANCE_DIAGONAL_KNOWN, COVARIANCE_KNOWN = 0, 1, 2, 3
#: ``foxglove.NumericType`` of a little-endian float64.
FLOAT64 = 8

_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
#: RGBA colours of the streams in the Map panel.
TRUTH_COLOR = {"r": 0.1, "g": 0.75, "b": 0.2, "a": 1.0}
INS_COLOR = {"r": 0.9, "g": 0.3, "b": 0.15, "a": 1.0}
_FIX_PALETTE = (
    (0.12, 0.47, 0.71),
    (0.58, 0.40, 0.74),
    (0.09, 0.75, 0.81),
    (0.89, 0.47, 0.76),
    (0.74, 0.74, 0.13),
    (0.55, 0.34, 0.29),
)


class _Epoch(NamedTuple):
    """One epoch of a batch, as the converter reads a message: time of validity [ns] and position [m]."""

    t_ns: int
    position: np.ndarray


class FoxgloveRecord(NamedTuple):
    """One JSON message for the session file: its topic, schema name and encoded bytes."""

    topic: str
    schema: str
    data: bytes


@functools.lru_cache(maxsize=None)
def schema_bytes(name: str) -> bytes:
    """The official JSON Schema of Foxglove schema ``name`` (e.g. ``"foxglove.Grid"``), as stored."""
    try:
        return (SCHEMA_DIR / SCHEMA_FILES[name]).read_bytes()
    except KeyError:
        raise ValueError(f"schema must be one of {sorted(SCHEMA_FILES)}, got {name!r}") from None


def encode_json(message: dict) -> bytes:
    """Compact UTF-8 JSON of ``message``; ValueError on NaN or infinity (not JSON)."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode("utf-8")


def foxglove_time(t_ns: int) -> dict:
    """``{"sec", "nsec"}`` of a time [ns] >= 0 (a Foxglove ``time``)."""
    t_ns = int(t_ns)
    if t_ns < 0:
        raise ValueError(f"t_ns must be >= 0 for a Foxglove timestamp, got {t_ns}")
    sec, nsec = divmod(t_ns, NS_PER_S)
    return {"sec": sec, "nsec": nsec}


def _finite_position(position) -> tuple[float, float]:
    p = np.asarray(position, dtype=float)
    if p.shape != (2,) or not np.isfinite(p).all():
        raise ValueError(f"position must be 2 finite values [m], got {p.tolist()}")
    return float(p[0]), float(p[1])


def enu_covariance(covariance) -> tuple[list[float], int]:
    """The 9 row-major ENU covariance values [m^2] and the covariance type of a 2 x 2 one.

    ``None`` or a non-finite matrix gives nine zeros and :data:`COVARIANCE_UNKNOWN`;
    otherwise the horizontal block is copied, the vertical row and column are 0, and
    the type is :data:`COVARIANCE_KNOWN`.
    """
    if covariance is None:
        return [0.0] * 9, COVARIANCE_UNKNOWN
    c = np.asarray(covariance, dtype=float)
    if c.shape != (2, 2):
        raise ValueError(f"covariance must be 2 x 2 [m^2], got shape {c.shape}")
    if not np.isfinite(c).all():
        return [0.0] * 9, COVARIANCE_UNKNOWN
    (ee, en), (ne, nn) = c.tolist()
    return [ee, en, 0.0, ne, nn, 0.0, 0.0, 0.0, 0.0], COVARIANCE_KNOWN


def location_fix(
    frame: LocalFrame,
    t_ns: int,
    position,
    *,
    covariance=None,
    velocity=None,
    frame_id: str = "",
    color: dict | None = None,
    metadata: dict | None = None,
) -> dict:
    """A ``foxglove.LocationFix`` of a local position.

    Parameters
    ----------
    frame : LocalFrame
        Geographic frame of the map the position is in.
    t_ns : int
        Time of validity [ns] on the run clock (the ``timestamp``).
    position : array (2,)
        East / north about the map origin [m].
    covariance : array (2, 2), optional
        Horizontal position covariance [m^2] (see :func:`enu_covariance`).
    velocity : array (2,), optional
        East / north velocity [m/s]; sets ``velocity`` and, when non-zero, ``heading``.
    frame_id : str
        Name of the stream.
    color : dict, optional
        ``{r, g, b, a}`` in [0, 1].
    metadata : dict, optional
        Extra key -> value pairs (values turned into str).

    Raises
    ------
    ValueError
        Non-finite position or velocity, or ``t_ns < 0``.
    """
    x, y = _finite_position(position)
    lon, lat = frame.inverse(x, y)
    cov, cov_type = enu_covariance(covariance)
    msg = {
        "timestamp": foxglove_time(t_ns),
        "frame_id": frame_id,
        "latitude": float(lat),
        "longitude": float(lon),
        "altitude": 0.0,
        "position_covariance": cov,
        "position_covariance_type": cov_type,
    }
    if velocity is not None:
        ve, vn = _finite_position(velocity)
        msg["velocity"] = {"x": ve, "y": vn, "z": 0.0}
        if ve or vn:
            msg["heading"] = math.atan2(ve, vn)  # clockwise from north
    if color is not None:
        msg["color"] = dict(color)
    if metadata:
        msg["metadata"] = [{"key": str(k), "value": str(v)} for k, v in metadata.items()]
    return msg


def yaw_quaternion(yaw: float) -> dict:
    """The quaternion ``{x, y, z, w}`` of a rotation by ``yaw`` [rad] about +z (counter-clockwise from east)."""
    return {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * yaw), "w": math.cos(0.5 * yaw)}


def poses_in_frame(t_ns: int, position, *, velocity=None, frame_id: str = MAP_FRAME) -> dict:
    """A ``foxglove.PosesInFrame`` holding the pose at one local position [m].

    The pose points along ``velocity`` [m/s] (east, north) when it is given and
    non-zero, else it has the identity orientation.
    """
    x, y = _finite_position(position)
    orientation = dict(_IDENTITY)
    if velocity is not None:
        ve, vn = _finite_position(velocity)
        if ve or vn:
            orientation = yaw_quaternion(math.atan2(vn, ve))
    pose = {"position": {"x": x, "y": y, "z": 0.0}, "orientation": orientation}
    return {"timestamp": foxglove_time(t_ns), "frame_id": frame_id, "poses": [pose]}


def grid_message(grid: GravityMap, *, field: str = "anomaly", t_ns: int = 0, frame_id: str = MAP_FRAME) -> dict:
    """A ``foxglove.Grid`` of a map's node values (FLOAT64, rows south to north).

    The corner ``pose`` is half a cell south-west of node (0, 0), so cell ``(i, j)``
    is centred on node ``(x0 + j dx, y0 + i dy)`` [m].
    """
    ny, nx = grid.shape
    cell = np.dtype("<f8")
    data = np.ascontiguousarray(grid.values, dtype=cell).tobytes()
    return {
        "timestamp": foxglove_time(t_ns),
        "frame_id": frame_id,
        "pose": {
            "position": {"x": float(grid.x0 - 0.5 * grid.dx), "y": float(grid.y0 - 0.5 * grid.dy), "z": 0.0},
            "orientation": dict(_IDENTITY),
        },
        "column_count": nx,
        "cell_size": {"x": float(grid.dx), "y": float(grid.dy)},
        "row_stride": nx * cell.itemsize,
        "cell_stride": cell.itemsize,
        "fields": [{"name": field, "offset": 0, "type": FLOAT64}],
        "data": base64.b64encode(data).decode("ascii"),
    }


def fix_color(label: str) -> dict:
    """A fixed colour ``{r, g, b, a}`` of matcher ``label`` (the same in every run)."""
    r, g, b = _FIX_PALETTE[zlib.crc32(label.encode("utf-8")) % len(_FIX_PALETTE)]
    return {"r": r, "g": g, "b": b, "a": 1.0}


def map_records(maps: MultiScaleMap) -> list[FoxgloveRecord]:
    """The ``/foxglove/map`` and ``/foxglove/suitability`` grids of the finest scale."""
    return [
        FoxgloveRecord(MAP_TOPIC, GRID, encode_json(grid_message(maps.finest, field="anomaly"))),
        FoxgloveRecord(SUITABILITY_TOPIC, GRID, encode_json(grid_message(maps.suitability[-1], field="suitability"))),
    ]


class FoxgloveConverter:
    """Maps the truth, INS and fix messages of a run to their Foxglove records.

    Parameters
    ----------
    frame : LocalFrame or None
        Geographic frame of the run's map; None (a map without one, or unknown)
        writes the PosesInFrame records only.
    matchers : sequence of str
        Matcher labels the run announced (``RunInfo.matchers``); only used to list
        the topics ahead (:meth:`topics`), fixes of any other matcher convert too.
    """

    def __init__(self, frame: LocalFrame | None, matchers=()):
        self.frame = frame
        self.matchers = tuple(matchers)

    def topics(self) -> list[tuple[str, str]]:
        """``(topic, schema name)`` of every stream the run will have, known ahead (a live server advertises them)."""
        out = []
        for stream in ("truth", "ins", *(f"fix/{m}" for m in self.matchers)):
            if self.frame is not None:
                out.append((f"{TOPIC_PREFIX}/{stream}", LOCATION_FIX))
            out.append((f"{TOPIC_PREFIX}/poses/{stream}", POSES_IN_FRAME))
        return out

    def convert(self, msg: Message) -> list[FoxgloveRecord]:
        """The records of one message: LocationFix (with a frame) and PosesInFrame; [] for other kinds.

        Raises
        ------
        ValueError
            A non-finite position or velocity, or ``t_ns < 0``: nothing of it can be written.
        """
        if isinstance(msg, Truth):
            return self._records("truth", msg, velocity=msg.velocity, color=TRUTH_COLOR)
        if isinstance(msg, InsSolution):
            return self._records("ins", msg, covariance=msg.covariance, velocity=msg.velocity, color=INS_COLOR)
        if isinstance(msg, TruthBatch):  # an epoch batch: the records of each of its epochs
            return [r for i, t in enumerate(msg.t_ns)
                    for r in self._records("truth", _Epoch(t, msg.position[i]), velocity=msg.velocity[i], color=TRUTH_COLOR)]
        if isinstance(msg, InsBatch):
            return [r for i, t in enumerate(msg.t_ns)
                    for r in self._records("ins", _Epoch(t, msg.position[i]), covariance=msg.covariance[i],
                                           velocity=msg.velocity[i], color=INS_COLOR)]
        if isinstance(msg, Fix):
            meta = {"matcher": msg.matcher, "k": msg.k, "matched": str(msg.matched).lower(), "compute_ms": msg.compute_ms}
            return self._records(f"fix/{msg.matcher}", msg, covariance=msg.covariance, color=fix_color(msg.matcher), metadata=meta)
        return []

    def _records(self, stream: str, msg, *, covariance=None, velocity=None, color=None, metadata=None) -> list[FoxgloveRecord]:
        """The records of one epoch of ``stream`` (``msg``: its ``t_ns`` and ``position``)."""
        out = []
        if self.frame is not None:
            fix = location_fix(
                self.frame, msg.t_ns, msg.position, covariance=covariance, velocity=velocity,
                frame_id=stream, color=color, metadata=metadata,
            )
            out.append(FoxgloveRecord(f"{TOPIC_PREFIX}/{stream}", LOCATION_FIX, encode_json(fix)))
        poses = poses_in_frame(msg.t_ns, msg.position, velocity=velocity)
        out.append(FoxgloveRecord(f"{TOPIC_PREFIX}/poses/{stream}", POSES_IN_FRAME, encode_json(poses)))
        return out
