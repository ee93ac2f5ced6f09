"""The map service: serves reference maps (multi-scale pyramids with suitability) on queryables.

For every map it serves, under the name :func:`services.runtime.run_context.map_name_for`
of the scenario's map config, the service answers three queryables
(``messages.keys.map_queryable``):

``gravnav/map/<map>/info``
    query without payload -> :class:`~messages.types.MapInfo` (geometry of every
    scale, geographic origin, low-pass sigmas, interpolation method, and the
    ``content_hash`` of the finest grid).
``gravnav/map/<map>/tile``
    :class:`~messages.types.TileRequest` -> :class:`~messages.types.TileReply`: the
    nodes of scale ``s`` lying inside the box ``[x_min, x_max] x [y_min, y_max]``
    (inclusive, with a tolerance of :data:`NODE_TOLERANCE_CELLS` cells so a box
    edge computed onto a node keeps it), and the suitability on the same nodes. A
    box that meets the node extent but holds no node (it falls between two node
    columns or rows) gets an empty tile (0 rows or 0 columns).
``gravnav/map/<map>/point``
    :class:`~messages.types.PointRequest` -> :class:`~messages.types.PointReply`:
    ``GravityMap.interp`` and ``GravityMap.gradient`` of scale ``s`` at the points
    (NaN in coverage gaps).

Errors are answered with an :class:`~messages.types.ErrorReply` message as an
ordinary (``ok``) reply payload, so a client decodes ``TileReply | ErrorReply``
in one place: ``bad_request`` (no payload, not a valid message of the expected
kind, or a ``map_name`` differing from the key's), ``unknown_scale``,
``outside_map`` (the box does not meet the node extent; for points: how many
points lie outside it) and ``too_large`` (more than ``--max-tile-cells`` nodes, or
points). Every reply counts as ``published`` in the runtime counters, a
``bad_request`` also as ``dropped_malformed``; the answered / error counts per
code are logged when the service stops.
Only an unexpected failure of the service itself is answered with ``reply_err``
(raw UTF-8 text, by :meth:`services.runtime.service.ServiceRuntime.queryable`). A query on
a map that is not served matches no queryable and gets no reply.

Replies carry run id ``""`` (the service is run-independent) and a per-kind
sequence number of this instance. The liveliness token ``gravnav/alive/map/<id>``
is declared once every map is loaded and every queryable declared.

Command line::

    python -m services.map --preset strong --preset paper-sim --set map.method=bicubic \\
        --mode client --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np
import zenoh

from gravnav.maps.grid import GravityMap
from gravnav.maps.pyramid import MultiScaleMap
from messages import keys
from messages.codec import DecodeError, decode, encode
from messages.types import ErrorReply, MapInfo, Message, PointReply, PointRequest, TileReply, TileRequest
from services.runtime.logs import log_event, setup_logging
from services.runtime.service import ServiceRuntime, exit_process
from services.runtime.zenoh_config import add_zenoh_args, zenoh_config_from_args

#: Default largest tile answered [nodes] (``--max-tile-cells``).
DEFAULT_MAX_TILE_CELLS = 4_000_000
#: A node this close to a box edge [cells] counts as inside the box.
NODE_TOLERANCE_CELLS = 1e-9

_log = logging.getLogger("gravnav.services.map")


class MapRequestError(Exception):
    """A query the service answers with an ``ErrorReply`` (``code`` is its ErrorReply code)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True)
class NodeRange:
    """Rows ``i0 .. i1 - 1`` and columns ``j0 .. j1 - 1`` of a grid (half-open)."""

    i0: int
    i1: int
    j0: int
    j1: int

    @property
    def n_cells(self) -> int:
        """Number of nodes in the range."""
        return max(self.i1 - self.i0, 0) * max(self.j1 - self.j0, 0)


def _axis_range(lo: float, hi: float, origin: float, step: float, n: int) -> tuple[int, int] | None:
    """Half-open index range of the nodes ``origin + k step`` (``0 <= k < n``) inside ``[lo, hi]``.

    None when ``[lo, hi]`` does not meet ``[origin, origin + (n - 1) step]``.
    """
    f_lo = (lo - origin) / step
    f_hi = (hi - origin) / step
    tol = NODE_TOLERANCE_CELLS
    if f_hi < -tol or f_lo > (n - 1) + tol:
        return None
    k0 = int(math.ceil(min(max(f_lo - tol, 0.0), n - 1.0)))
    k1 = int(math.floor(min(max(f_hi + tol, 0.0), n - 1.0))) + 1
    return k0, max(k1, k0)


def nodes_in_box(grid: GravityMap, x_min: float, x_max: float, y_min: float, y_max: float) -> NodeRange | None:
    """The nodes of ``grid`` inside the box [m], or None when the box misses the node extent."""
    ny, nx = grid.shape
    cols = _axis_range(x_min, x_max, grid.x0, grid.dx, nx)
    rows = _axis_range(y_min, y_max, grid.y0, grid.dy, ny)
    if cols is None or rows is None:
        return None
    return NodeRange(rows[0], rows[1], cols[0], cols[1])


def points_outside(grid: GravityMap, points: np.ndarray) -> np.ndarray:
    """True where ``points[n, 2]`` [m] lies outside the node extent (tolerance as ``GravityMap``)."""
    ny, nx = grid.shape
    fx = (points[:, 0] - grid.x0) / grid.dx
    fy = (points[:, 1] - grid.y0) / grid.dy
    tol = NODE_TOLERANCE_CELLS
    inside = (fx >= -tol) & (fx <= nx - 1 + tol) & (fy >= -tol) & (fy <= ny - 1 + tol)
    return ~inside


class MapServer:
    """The answers of the map service, payload bytes in, payload bytes out (no zenoh here).

    Parameters
    ----------
    maps : dict of str to MultiScaleMap
        The served maps by bus name.
    make : callable
        ``make(cls, **payload) -> Message``: header filler (``Stamper.make``); called
        under a lock, so sequence numbers stay consecutive across zenoh threads.
    max_tile_cells : int
        Largest tile answered [nodes]; bigger requests get ``too_large``.
    """

    def __init__(self, maps: dict[str, MultiScaleMap], make: Callable[..., Message], *, max_tile_cells: int = DEFAULT_MAX_TILE_CELLS):
        if max_tile_cells < 1:
            raise ValueError(f"max_tile_cells must be >= 1, got {max_tile_cells}")
        self.maps = dict(maps)
        self.max_tile_cells = int(max_tile_cells)
        self._make = make
        self._lock = threading.Lock()
        self._hashes = {name: m.finest.content_hash() for name, m in self.maps.items()}
        self._counts: dict[str, int] = {"answered": 0, "errors": 0}

    # -- counters
    def _count(self, name: str) -> None:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + 1

    @property
    def counters(self) -> dict[str, int]:
        """Snapshot: ``answered`` (successful replies), ``errors`` and ``error_<code>`` per code."""
        with self._lock:
            return dict(self._counts)

    def _message(self, cls, **payload) -> bytes:
        with self._lock:
            msg = self._make(cls, **payload)
        return encode(msg)

    def _error(self, exc: MapRequestError) -> bytes:
        self._count("errors")
        self._count(f"error_{exc.code}")
        return self._message(ErrorReply, code=exc.code, message=exc.message)

    # -- answers
    def info(self, name: str) -> bytes:
        """The encoded ``MapInfo`` of map ``name``."""
        m = self.maps[name]
        finest = m.finest
        frame = finest.frame
        reply = self._message(
            MapInfo,
            map_name=name,
            content_hash=self._hashes[name],
            n_scales=m.n_scales,
            shape=finest.shape,
            x0=finest.x0,
            y0=finest.y0,
            dx=finest.dx,
            dy=finest.dy,
            lon0=None if frame is None else float(frame.lon0),
            lat0=None if frame is None else float(frame.lat0),
            sigmas_cells=m.sigmas_cells,
            method=finest.method,
        )
        self._count("answered")
        return reply

    def _request(self, name: str, data: bytes | None, cls):
        if data is None:
            raise MapRequestError("bad_request", f"a {cls.KIND} payload is required")
        try:
            req = decode(data, cls)
        except DecodeError as exc:
            raise MapRequestError("bad_request", f"undecodable {cls.KIND}: {exc}"[:500]) from exc
        if req.map_name != name:
            raise MapRequestError("bad_request", f"map_name {req.map_name!r} does not match the queried map {name!r}")
        m = self.maps[name]
        if not req.scale < m.n_scales:
            raise MapRequestError("unknown_scale", f"scale {req.scale} not in 0..{m.n_scales - 1} of map {name!r}")
        return req, m

    def tile(self, name: str, data: bytes | None) -> tuple[bytes, str | None]:
        """Answer a tile query on map ``name``: ``(encoded TileReply or ErrorReply, error code or None)``."""
        try:
            req, m = self._request(name, data, TileRequest)
            grid, suit = m.scales[req.scale], m.suitability[req.scale]
            rng = nodes_in_box(grid, req.x_min, req.x_max, req.y_min, req.y_max)
            if rng is None:
                x0, x1, y0, y1 = grid.extent
                raise MapRequestError(
                    "outside_map",
                    f"box x [{req.x_min}, {req.x_max}] y [{req.y_min}, {req.y_max}] m misses the map extent "
                    f"x [{x0}, {x1}] y [{y0}, {y1}] m",
                )
            if rng.n_cells > self.max_tile_cells:
                raise MapRequestError("too_large", f"tile of {rng.n_cells} nodes exceeds the limit of {self.max_tile_cells}")
            rows, cols = slice(rng.i0, rng.i1), slice(rng.j0, rng.j1)
            reply = self._message(
                TileReply,
                map_name=name,
                scale=req.scale,
                # node 0 unchanged (not x0 + 0 * dx, which turns -0.0 into 0.0)
                x0=grid.x0 if rng.j0 == 0 else grid.x0 + rng.j0 * grid.dx,
                y0=grid.y0 if rng.i0 == 0 else grid.y0 + rng.i0 * grid.dy,
                dx=grid.dx,
                dy=grid.dy,
                values=grid.values[rows, cols],
                suitability=suit.values[rows, cols],
            )
        except MapRequestError as exc:
            return self._error(exc), exc.code
        self._count("answered")
        return reply, None

    def point(self, name: str, data: bytes | None) -> tuple[bytes, str | None]:
        """Answer a point query on map ``name``: ``(encoded PointReply or ErrorReply, error code or None)``."""
        try:
            req, m = self._request(name, data, PointRequest)
            grid = m.scales[req.scale]
            if len(req.points) > self.max_tile_cells:
                raise MapRequestError("too_large", f"{len(req.points)} points exceed the limit of {self.max_tile_cells}")
            outside = points_outside(grid, req.points)
            n_out = int(np.count_nonzero(outside))
            if n_out:
                raise MapRequestError(
                    "outside_map",
                    f"{n_out} of {len(req.points)} points lie outside map {name!r} (first at index {int(np.argmax(outside))})",
                )
            reply = self._message(PointReply, values=grid.interp(req.points), gradients=grid.gradient(req.points))
        except MapRequestError as exc:
            return self._error(exc), exc.code
        self._count("answered")
        return reply, None


# ------------------------------------------------------------------ loading
def load_maps(presets: list[str], overrides: list[str]) -> dict[str, MultiScaleMap]:
    """The reference maps of scenario ``presets`` (names or TOML paths) with ``--set`` ``overrides``.

    Presets building the same map config are served once. Raises ``ConfigError``
    (a ValueError naming the field) on a bad preset or override.
    """
    from gravnav.configio import merge
    from gravnav.scenario.config import load_scenario, parse_override
    from gravnav.scenario.world import reference_maps
    from services.runtime.run_context import map_name_for

    over: dict = {}
    for item in overrides:
        over = merge(over, parse_override(item))
    maps: dict[str, MultiScaleMap] = {}
    for preset in presets:
        cfg = load_scenario(preset, over)
        name = map_name_for(cfg.map)
        if name not in maps:
            maps[name] = reference_maps(cfg.map)
            stem = re.sub(r"-[0-9a-f]{8}$", "", name)
            if maps[name].finest.name != stem:
                # map_client names the rebuilt grid after the map-name stem
                log_event(_log, "grid_name_differs", logging.WARNING, map=name, grid_name=maps[name].finest.name)
    return maps


# ------------------------------------------------------------------ service
def build_parser() -> argparse.ArgumentParser:
    from gravnav.scenario.config import preset_names

    parser = argparse.ArgumentParser(
        prog="python -m services.map",
        description="gravnav map service: serves the reference maps of scenarios on gravnav/map/<map>/{info,tile,point}.",
        epilog="example:\n  gravnav serve map --preset paper-sim --mode client --connect tcp/127.0.0.1:7447",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--preset",
        action="append",
        default=[],
        metavar="NAME",
        help=f"scenario preset ({', '.join(preset_names())}) or TOML file whose map to serve (repeatable, at least one)",
    )
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE", help="config override applied to every preset, e.g. map.nx=120 (repeatable)"
    )
    parser.add_argument(
        "--from-run", metavar="RUN", default=None,
        help="also serve the map of run RUN (asks the run's source for its run description; the bench uses this)",
    )
    parser.add_argument(
        "--timeout", type=float, default=60.0, help="with --from-run: wait this long for the run description [s]"
    )
    parser.add_argument(
        "--max-tile-cells", type=int, default=DEFAULT_MAX_TILE_CELLS, metavar="N", help=f"largest tile answered [nodes] (default {DEFAULT_MAX_TILE_CELLS})"
    )
    add_zenoh_args(parser)
    parser.add_argument("--id", dest="instance", default=None, help="instance id (default map-<pid>-<hex>)")
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    return parser


def _declare(rt: ServiceRuntime, server: MapServer, name: str) -> None:
    info_key = keys.map_queryable(name, "info")
    tile_key = keys.map_queryable(name, "tile")
    point_key = keys.map_queryable(name, "point")

    def payload_of(query: zenoh.Query) -> bytes | None:
        return None if query.payload is None else query.payload.to_bytes()

    def on_info(query: zenoh.Query) -> None:
        query.reply(info_key, server.info(name))
        rt.count("published")

    def answer(key: str, handle: Callable[[str, bytes | None], tuple[bytes, str | None]]):
        def on_query(query: zenoh.Query) -> None:
            data = payload_of(query)
            reply, error = handle(name, data)
            query.reply(key, reply)
            rt.count("published")
            if error == "bad_request":
                rt.count("dropped_malformed")
                log_event(rt.log, "bad_request", logging.WARNING, key=key, bytes=0 if data is None else len(data))
            elif error is not None:
                log_event(rt.log, "query_error", logging.DEBUG, key=key, code=error)

        return on_query

    # info last: a client that sees the info answered can at once ask for tiles and points
    rt.queryable(tile_key, answer(tile_key, server.tile))
    rt.queryable(point_key, answer(point_key, server.point))
    rt.queryable(info_key, on_info)


def main(argv: list[str] | None = None) -> int:
    """Serve the maps until SIGTERM / SIGINT; return the exit code (2 on bad arguments)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.log_level.upper())
    if not args.preset and not args.from_run:
        parser.error("--preset: give at least one scenario preset or TOML file (or --from-run RUN)")
    if args.max_tile_cells < 1:
        parser.error(f"--max-tile-cells: must be >= 1, got {args.max_tile_cells}")
    try:
        config = zenoh_config_from_args(args)
        maps = load_maps(args.preset, args.overrides)
    except (ValueError, OSError) as exc:  # ConfigError is a ValueError; a missing grid file an OSError
        parser.error(str(exc).splitlines()[0] if str(exc) else repr(exc))
    with ServiceRuntime("map", config=config, instance=args.instance, logger=_log, announce=False) as rt:
        if args.from_run:
            from gravnav.scenario.world import reference_maps
            from services.runtime.run_context import fetch_run_info, map_name_for, scenario_from_run_info

            run_config = scenario_from_run_info(fetch_run_info(rt.session, args.from_run, timeout_s=args.timeout))
            maps.setdefault(map_name_for(run_config.map), reference_maps(run_config.map))
        server = MapServer(maps, rt.stamper.make, max_tile_cells=args.max_tile_cells)
        for name in maps:
            _declare(rt, server, name)
        rt.announce()
        log_event(
            _log,
            "ready",
            service="map",
            instance=rt.instance,
            maps=",".join(maps),
            shapes=",".join(f"{m.finest.shape[0]}x{m.finest.shape[1]}" for m in maps.values()),
            max_tile_cells=args.max_tile_cells,
        )
        rt.wait_stop()
        log_event(_log, "stopping", service="map", instance=rt.instance, **server.counters)
    return 0


if __name__ == "__main__":
    exit_process(main())
