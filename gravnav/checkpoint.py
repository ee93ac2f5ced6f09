"""Checkpoints of a running matcher: its whole state on disk, the map left out.

A matcher restarted after a crash can go on from its last checkpoint instead of
re-initializing around the INS solution: the filter's particles, windows, random
generator and the streaming sampler (``gravnav.sampling.MatchingSampler``) are
restored as they were, and the epochs lost between the checkpoint and the
restart are bridged by the sampler like any other gap in the stream (ALGORITHM.md
§1: the belief propagation is carried across; the samples that fell inside are
skipped and scored as missing).

The reference map (a :class:`~gravnav.maps.pyramid.MultiScaleMap`: every scale's
grid and suitability) is by far the largest thing a matcher holds and never
changes, so it is not written: the pickle refers to it by a persistent id and
:func:`load_checkpoint` puts the caller's map (the same map, fetched again) in its
place. Anything the matcher derived from the map (e.g. stacked interpolation
tables) is written as it is.

A checkpoint is written to a temporary file and renamed over the old one, so a
crash while writing leaves the previous checkpoint whole (a process crash: the
page cache survives it; ``fsync=True`` also covers the machine going down).

Security: a checkpoint is a pickle. Load only the files your own service wrote
(the bench writes them inside its run folder).
"""

from __future__ import annotations

import io
import os
import pickle
import time
from pathlib import Path
from typing import Any

#: Format tag of the checkpoint files.
FORMAT = "gravnav.checkpoint/1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (unreadable, another format, another run)."""


def _map_refs(maps) -> dict[int, tuple]:
    """``id(object) -> persistent id`` of the map and everything it is made of."""
    refs: dict[int, tuple] = {id(maps): ("maps",)}
    for i, scale in enumerate(getattr(maps, "scales", ()) or ()):
        refs[id(scale)] = ("scale", i)
    for i, suit in enumerate(getattr(maps, "suitability", ()) or ()):
        refs[id(suit)] = ("suitability", i)
    return refs


def _resolve(maps, pid: tuple):
    kind = pid[0]
    if kind == "maps":
        return maps
    if kind == "scale":
        return maps.scales[pid[1]]
    if kind == "suitability":
        return maps.suitability[pid[1]]
    raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")


def dumps_checkpoint(state: dict[str, Any], maps) -> bytes:
    """The checkpoint bytes of ``state`` (a dict of picklable objects), ``maps`` referred to, not copied.

    Parameters
    ----------
    state : dict
        What to keep, e.g. ``{"matcher": ..., "sampler": ..., "k_offset": ...}``.
    maps : gravnav.maps.pyramid.MultiScaleMap
        The reference map the objects in ``state`` hold.
    """
    refs = _map_refs(maps)

    class _Pickler(pickle.Pickler):
        def persistent_id(self, obj):  # noqa: D401 - pickle protocol
            return refs.get(id(obj))

    buf = io.BytesIO()
    _Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump({"format": FORMAT, "written_unix_s": time.time(), **state})
    return buf.getvalue()


def loads_checkpoint(data: bytes, maps) -> dict[str, Any]:
    """The state of :func:`dumps_checkpoint` bytes, with ``maps`` in the place of the map.

    Raises
    ------
    CheckpointError
        When the bytes are not a checkpoint of this format.
    """

    class _Unpickler(pickle.Unpickler):
        def persistent_load(self, pid):  # noqa: D401 - pickle protocol
            return _resolve(maps, tuple(pid))

    try:
        state = _Unpickler(io.BytesIO(data)).load()
    except Exception as exc:  # a truncated or foreign file: never half a state
        raise CheckpointError(f"not a readable checkpoint: {exc!r}"[:300]) from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"not a {FORMAT} checkpoint")
    return state


def write_atomically(path: str | os.PathLike, data: bytes, *, fsync: bool = False) -> int:
    """Write ``data`` to ``path`` through a temporary file and a rename; return its size [bytes].

    A reader (or a process restarted after a crash) sees the old file or the new one,
    never half of one. ``fsync`` also forces the bytes to the disk first, which only
    matters if the machine itself may go down, and can take seconds on a busy disk.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    os.replace(tmp, path)
    return len(data)


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any], maps, *, fsync: bool = False) -> int:
    """Write ``state`` to ``path`` atomically (:func:`write_atomically`); return its size [bytes]."""
    return write_atomically(path, dumps_checkpoint(state, maps), fsync=fsync)


def load_checkpoint(path: str | os.PathLike, maps, **expect) -> dict[str, Any]:
    """Read the checkpoint at ``path``; ``expect`` (e.g. ``run_id=..., label=...``) must match its entries.

    Raises
    ------
    FileNotFoundError
        No checkpoint at ``path``.
    CheckpointError
        Unreadable, another format, or an entry differs from ``expect`` (named).
    """
    state = loads_checkpoint(Path(path).read_bytes(), maps)
    for key, want in expect.items():
        if state.get(key) != want:
            raise CheckpointError(f"checkpoint {key} is {state.get(key)!r}, expected {want!r}")
    return state
