"""A recorded session in numbered segments: ``session.mcap``, ``session-1.mcap``, ``session-2.mcap``, ...

A recorder restarted during its run (the bench restarts a recorder that died)
goes on in the next segment of the same session instead of overwriting the file
(``services/recorder.py``); the previous segment, cut by the death, is recovered
into a finished file (``services.files.mcap_tools.recover``). The segments of a
session are the consecutive files ``<stem>-<n><suffix>`` after the first whose
``gravnav`` metadata names the same run id; :func:`iter_recorded` reads them as one
session in log-time order, which ``gravnav replay``, ``gravnav mcap info`` and the
evaluator's rebuild use. A message in two segments (the source publishes again, as
they were, the messages a restarted recorder may lack: ``services.runtime.resend``)
is read once, where it was first recorded.
"""

from __future__ import annotations

import hashlib
import heapq
import os
from pathlib import Path
from typing import Iterable, Iterator

from mcap.records import Channel, Message, Metadata, Schema

from services.files.mcap_format import METADATA_NAME, McapSessionError, SessionMessage, kind_of_channel
from services.files.mcap_reader import iter_session, scan_records


def segment_path(first: str | os.PathLike, n: int) -> Path:
    """Segment ``n`` of the session whose first file is ``first`` (``n`` = 0: ``first`` itself)."""
    first = Path(first)
    return first if n == 0 else first.with_name(f"{first.stem}-{n}{first.suffix}")


def recorded_run_id(path: str | os.PathLike) -> str | None:
    """The run id of the ``gravnav`` metadata record of a session file (read from its start; None if none)."""
    try:
        f, scan = scan_records(path)
    except McapSessionError:
        return None
    try:
        for record in scan:
            if isinstance(record, Metadata) and record.name == METADATA_NAME:
                return record.metadata.get("run_id")
    finally:
        f.close()
    return None


def session_segments(first: str | os.PathLike) -> list[Path]:
    """The files of the session starting at ``first``: it, then each next segment of the same run id."""
    out = [Path(first)]
    run_id = recorded_run_id(first)
    n = 1
    while run_id is not None and segment_path(first, n).is_file() and recorded_run_id(segment_path(first, n)) == run_id:
        out.append(segment_path(first, n))
        n += 1
    return out


def next_segment(first: str | os.PathLike, run_id: str) -> int:
    """The segment number a recorder of ``run_id`` writing ``first`` goes on in: 0 unless ``first`` is of this run."""
    if not Path(first).is_file() or recorded_run_id(first) != run_id:
        return 0
    return len(session_segments(first))


def scan_recorded(first: str | os.PathLike, kinds: Iterable[str]) -> Iterator[tuple[str, bytes]]:
    """``(topic, payload)`` of every message of ``kinds`` in every segment, in file order.

    Tolerant of unfinished files (read up to the last complete chunk): this reads
    a session while its recorder is still writing it.
    """
    wanted = set(kinds)
    for path in session_segments(first):
        f, scan = scan_records(path)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        try:
            for record in scan:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    channel = channels[record.channel_id]
                    if kind_of_channel(channel, schemas.get(channel.schema_id)) in wanted:
                        yield channel.topic, record.data
        finally:
            f.close()


def iter_recorded(first: str | os.PathLike, topics: Iterable[str] | None = None, *,
                  kinds: Iterable[str] | None = None) -> Iterator[SessionMessage]:
    """:func:`~services.files.mcap_reader.iter_session` over every segment of the session, in log-time order."""
    topics = None if topics is None else list(topics)
    kinds = None if kinds is None else list(kinds)
    parts = [iter_session(p, topics, kinds=kinds) for p in session_segments(first)]
    return _once(heapq.merge(*parts, key=lambda m: m.log_time_ns)) if len(parts) > 1 else parts[0]


def _once(messages: Iterator[SessionMessage]) -> Iterator[SessionMessage]:
    """``messages`` without the repeats of one already read (same topic, same bytes)."""
    seen: set[tuple[str, bytes]] = set()
    for m in messages:
        key = (m.topic, hashlib.blake2b(m.payload, digest_size=16).digest())
        if key not in seen:
            seen.add(key)
            yield m
