"""An on-disk cache of grids read from files and projected to the local frame.

Reading a netCDF grid costs a process xarray's import, the decode and pyproj's
projection (0.6-1 s of CPU each time); the bench starts several processes that read
the same grid (the map service, the source, the evaluator), and every run reads it
again. The projected :class:`~gravnav.maps.grid.GravityMap` is therefore kept as an
``.npz`` file and loaded in milliseconds, bit for bit what the reader returned.

Key: SHA-256 of :data:`READER_VERSION`, the file's name and a BLAKE2b digest of
its bytes (about 2 ms per MB; modification times are too coarse to tell two
quick writes apart) and the reader's keyword arguments (region, spacing, frame,
...), so an edited or replaced file is read again. Stored under
``$GRAVNAV_CACHE/maps`` (else ``~/.cache/gravnav/maps``, beside the suitability
cache), written to a temporary file and renamed into place so that concurrent
processes never see half a file; an unreadable entry is read from the source again
and rewritten. ``GRAVNAV_MAP_CACHE=0`` turns the cache off. Only derived arrays are
kept there, outside the repository.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from gravnav.conventions import LocalFrame
from gravnav.maps.grid import GravityMap

#: Bumped whenever a reader's output changes, so stale entries are not reused.
READER_VERSION = "map-readers-v1"
#: Set to "0" to read every grid from its file.
ENV_VAR = "GRAVNAV_MAP_CACHE"


def cache_dir() -> Path:
    """``$GRAVNAV_CACHE/maps`` if ``GRAVNAV_CACHE`` is set, else ``~/.cache/gravnav/maps``."""
    root = os.environ.get("GRAVNAV_CACHE")
    base = Path(root).expanduser() if root else Path.home() / ".cache" / "gravnav"
    return base / "maps"


def _jsonable(value):
    if isinstance(value, LocalFrame):
        return {"lon0": float(value.lon0), "lat0": float(value.lat0)}
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value if value is None or isinstance(value, (str, int, float, bool)) else repr(value)


def cache_key(path: Path, kwargs: dict) -> str:
    """SHA-256 (hex) of the reader version, the file's name and content and the reader's arguments."""
    digest = hashlib.blake2b(digest_size=32)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    ident = {"version": READER_VERSION, "name": path.name, "content": digest.hexdigest(),
             "kwargs": {k: _jsonable(v) for k, v in sorted(kwargs.items())}}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def _load(file: Path) -> GravityMap | None:
    try:
        with np.load(file, allow_pickle=False) as z:
            geo = z["geometry"]
            meta = json.loads(str(z["meta"]))
            frame = LocalFrame(float(z["frame"][0]), float(z["frame"][1])) if z["frame"].size else None
            return GravityMap(z["values"], float(geo[0]), float(geo[1]), float(geo[2]), float(geo[3]), frame,
                              meta["name"], meta["method"])
    except (OSError, ValueError, KeyError, json.JSONDecodeError):
        return None


def _store(file: Path, m: GravityMap) -> None:
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".map-", suffix=".npz.tmp", dir=file.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, values=m.values, geometry=np.array([m.x0, m.y0, m.dx, m.dy], dtype=np.float64),
                         frame=np.array([] if m.frame is None else [m.frame.lon0, m.frame.lat0], dtype=np.float64),
                         meta=np.array(json.dumps({"name": m.name, "method": m.method})))
            os.chmod(tmp, 0o644)  # mkstemp makes 0600; a cache is meant to be shared
            os.replace(tmp, file)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as exc:  # a read-only or full disk costs speed, never the run
        warnings.warn(f"map cache not written ({file}): {exc}", RuntimeWarning, stacklevel=3)


def cached_read(path: Path, kwargs: dict, read: Callable[[], GravityMap]) -> GravityMap:
    """``read()``, or the cached map it returned for this file and these arguments (module docstring)."""
    if os.environ.get(ENV_VAR, "1") == "0":
        return read()
    file = cache_dir() / f"map-{cache_key(path, kwargs)}.npz"
    hit = _load(file) if file.is_file() else None
    if hit is not None:
        return hit
    m = read()
    _store(file, m)
    return m
