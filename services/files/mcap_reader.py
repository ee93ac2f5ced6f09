"""Reading gravnav session files (MCAP): in log-time order, summarized, or walked record by record.

:func:`iter_session` gives the messages of a finished file in log-time order;
:func:`summarize` tells what a file holds (per-topic counts and times, per-publisher
sequence gaps from the decoded headers, metadata) and works on truncated files
too, through :func:`scan_records`, the truncation-tolerant walk that
``services.files.mcap_tools.recover`` also uses. The format is
``services.files.mcap_format``.
"""

from __future__ import annotations

import hashlib

import io
import os
from typing import IO, Iterable, Iterator

from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, ChunkIndex, Footer, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from gravnav.conventions import ns_to_s
from messages.codec import DecodeError, decode
from messages.sequence import SequenceTracker
from messages.types import MESSAGE_BY_KIND, Control
from services.files.mcap_format import (
    FOOTER_LEN,
    KNOWN_OPCODES,
    MAGIC,
    MESSAGE_ENCODING,
    RECORD_HEAD,
    McapSessionError,
    SessionMessage,
    kind_of_channel,
)

__all__ = ["McapSessionError", "RecordScan", "SessionMessage", "has_footer", "iter_session", "scan_records", "summarize",
           "summarize_files"]


# ------------------------------------------------------------------ low-level reading
def _open(path: str | os.PathLike) -> IO[bytes]:
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise McapSessionError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise McapSessionError(f"{path}: is a directory, not an MCAP file") from None
    except OSError as exc:
        raise McapSessionError(f"{path}: cannot open ({exc.strerror or exc})") from None
    if f.read(len(MAGIC)) != MAGIC:
        f.close()
        raise McapSessionError(f"{path}: not an MCAP file (bad magic bytes)")
    return f


def _file_size(f: IO[bytes]) -> int:
    return os.fstat(f.fileno()).st_size


def has_footer(f: IO[bytes]) -> bool:
    """True when the stream ends with a footer record and the closing magic (a finished file)."""
    size = _file_size(f)
    tail = 1 + 8 + FOOTER_LEN + len(MAGIC)
    if size < len(MAGIC) + tail:
        return False
    f.seek(size - tail)
    data = f.read(tail)
    opcode, length = RECORD_HEAD.unpack_from(data)
    return opcode == Opcode.FOOTER and length == FOOTER_LEN and data.endswith(MAGIC)


def _parse_record(opcode: int, body: bytes) -> McapRecord | None:
    """Parse one top-level record from its opcode and body (None for unknown opcodes)."""
    stream = io.BytesIO(RECORD_HEAD.pack(opcode, len(body)) + body)
    reader = StreamReader(stream, skip_magic=True, emit_chunks=True, record_size_limit=None)
    try:
        return next(iter(reader.records))
    except Exception:
        if opcode in KNOWN_OPCODES:
            raise
        return None  # unknown record: StreamReader skipped it and hit the end


class RecordScan:
    """Sequential, truncation-tolerant walk over the records of an MCAP file.

    Iterating yields every top-level record in file order, with the contents of each
    chunk (schemas, channels, messages) in place of the chunk; a chunk whose CRC or
    decompression fails ends the walk. The walk stops at the footer, at the first
    record that does not fit in the file, or at the first unreadable record.

    Attributes
    ----------
    size : int
        File size [bytes].
    readable_until : int
        Offset [bytes] just past the last record read in full.
    footer : mcap.records.Footer or None
        The footer, when reached.
    complete : bool
        The footer and the closing magic were read.
    problem : str or None
        Why the walk stopped early ("truncated ...", "corrupt ..."), None when complete.
    chunks : int
        Chunks read in full.
    compressions : set of str
        Compressions of those chunks ("none" for uncompressed).
    indexed : bool
        Chunk index records were read (in the summary section).
    """

    def __init__(self, stream: IO[bytes]):
        self._f = stream
        self.size = _file_size(stream)
        self.readable_until = len(MAGIC)
        self.footer: Footer | None = None
        self.complete = False
        self.problem: str | None = None
        self.chunks = 0
        self.compressions: set[str] = set()
        self.indexed = False

    def __iter__(self) -> Iterator[McapRecord]:
        f, pos = self._f, len(MAGIC)
        while True:
            if pos + RECORD_HEAD.size > self.size:
                self.problem = f"truncated at byte {pos} of {self.size} (no footer)"
                return
            f.seek(pos)
            opcode, length = RECORD_HEAD.unpack(f.read(RECORD_HEAD.size))
            end = pos + RECORD_HEAD.size + length
            if end > self.size:
                self.problem = f"truncated at byte {pos} of {self.size} (record {opcode:#04x} of {length} bytes cut)"
                return
            body = f.read(length)
            try:
                record = _parse_record(opcode, body)
                inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else None
            except Exception as exc:
                self.problem = f"corrupt record {opcode:#04x} at byte {pos} ({type(exc).__name__}: {exc})"[:300]
                return
            pos = self.readable_until = end
            if inner is not None:
                self.chunks += 1
                self.compressions.add(record.compression or "none")
                yield from inner
            elif record is not None:
                self.indexed = self.indexed or isinstance(record, ChunkIndex)
                yield record
            if isinstance(record, Footer):
                self.footer = record
                if f.read(len(MAGIC)) == MAGIC:
                    self.complete = True
                    self.readable_until = end + len(MAGIC)
                else:
                    self.problem = "footer not followed by the closing magic bytes"
                return


def scan_records(path: str | os.PathLike) -> tuple[IO[bytes], RecordScan]:
    """Open ``path`` for a :class:`RecordScan` (the caller closes the returned stream).

    Raises
    ------
    McapSessionError
        Missing file or not MCAP.
    """
    f = _open(path)
    return f, RecordScan(f)


# ------------------------------------------------------------------ session reading
def iter_session(
    path: str | os.PathLike, topics: Iterable[str] | None = None, *, kinds: Iterable[str] | None = None
) -> Iterator[SessionMessage]:
    """The messages of a finished session file in log-time order (file order on ties).

    Parameters
    ----------
    path : path-like
        An MCAP file written by :class:`McapSessionWriter` (or any MCAP).
    topics : iterable of str, optional
        Keep only these topics.
    kinds : iterable of str, optional
        Keep only channels of these gravnav kinds.

    Yields
    ------
    SessionMessage
        ``(topic, kind, log_time_ns, payload bytes)``.

    Raises
    ------
    McapSessionError
        Missing, not MCAP, truncated (no footer: recover it first) or corrupt.
    """
    f = _open(path)
    try:
        if not has_footer(f):
            raise McapSessionError(f"{path}: truncated MCAP (no footer); rewrite it with `gravnav mcap recover`")
        try:
            f.seek(0)
            reader = SeekingReader(f, validate_crcs=True)
            wanted = None if topics is None else set(topics)
            if kinds is not None:
                kind_set = set(kinds)
                summary = reader.get_summary()
                if summary is not None:
                    by_kind = {
                        ch.topic
                        for ch in summary.channels.values()
                        if kind_of_channel(ch, summary.schemas.get(ch.schema_id)) in kind_set
                    }
                    wanted = by_kind if wanted is None else wanted & by_kind
            else:
                kind_set = None
            for schema, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
                kind = kind_of_channel(channel, schema)
                if kind_set is not None and kind not in kind_set:
                    continue
                yield SessionMessage(channel.topic, kind, message.log_time, message.data)
        except McapSessionError:
            raise
        except Exception as exc:  # anything the mcap reader raises on a damaged file
            raise McapSessionError(f"{path}: corrupt MCAP ({type(exc).__name__}: {exc})"[:300]) from exc
    finally:
        f.close()


def summarize(path: str | os.PathLike) -> dict:
    """What a session file holds, read sequentially (works on truncated files too).

    Returns
    -------
    dict
        ``path``, ``bytes``, ``profile``, ``library``; ``complete`` (footer present),
        ``has_summary``, ``indexed`` (chunk indexes present), ``chunks``,
        ``compression`` (list), ``problem`` (why reading stopped early, or None),
        ``readable_bytes``; ``metadata`` {name: {key: value}}; ``messages``,
        ``start_ns``, ``end_ns``, ``duration_s`` (log times); ``topics`` {topic:
        {kind, schema, encoding, count, first_ns, last_ns, publishers}}; ``streams``
        (one row per (kind, publisher): count, first_seq, last_seq, gaps, late,
        duplicates, from the decoded headers; an ``end_of_stream`` control adds the
        missing tail); ``gaps`` (total) and ``undecodable`` (msgpack payloads that
        failed to decode).

    Raises
    ------
    McapSessionError
        Missing file or not MCAP.
    """
    return summarize_files([path])


def summarize_files(paths) -> dict:
    """:func:`summarize` of the segments of one session as one (topics, streams and gaps across the files).

    The file facts (``bytes``, ``complete``, ``problem``, ...) are those of the last
    file; ``files`` lists each file's own (``path``, ``bytes``, ``complete``,
    ``problem``, ``messages``, ``repeated``). A message recorded in two segments (the
    source and the matchers publish again what a killed recorder had not flushed;
    same topic, same bytes) is counted once, where it was first recorded, as
    :func:`services.files.segments.iter_recorded` reads it; ``repeated`` counts the
    others.
    """
    summary = _Summary(once=len(paths) > 1)
    files = []
    for path in paths:
        f, scan = scan_records(path)
        summary.schemas, summary.channels = {}, {}  # ids are per file
        before, repeated_before = summary.messages, summary.repeated
        try:
            for record in scan:
                summary.add(record)
        finally:
            f.close()
        files.append({"path": str(path), "bytes": scan.size, "complete": scan.complete, "problem": scan.problem,
                      "messages": summary.messages - before, "repeated": summary.repeated - repeated_before})
    return {**summary.result(paths[-1], scan), "path": str(paths[0]), "files": files}


class _Summary:
    """What :func:`summarize` gathers while it walks the records."""

    def __init__(self, *, once: bool = False):
        self._seen: set[tuple[str, bytes]] | None = set() if once else None  # (topic, digest) across segments
        self.repeated = 0
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.topics: dict[str, dict] = {}
        self.metadata: dict[str, dict] = {}
        self.tracker = SequenceTracker()
        self.seqs: dict[tuple[str, str], list[int]] = {}
        self.header: Header | None = None
        self.messages = self.undecodable = self.orphans = 0
        self.start = self.end = None
        self.eos: list[Control] = []

    def add(self, record) -> None:
        if isinstance(record, Header):
            self.header = record
        elif isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Message):
            self._message(record)

    def _message(self, record: Message) -> None:
        channel = self.channels.get(record.channel_id)
        if channel is None:
            self.orphans += 1
            return
        if self._seen is not None:
            key = (channel.topic, hashlib.blake2b(record.data, digest_size=16).digest())
            if key in self._seen:
                self.repeated += 1
                return
            self._seen.add(key)
        self.messages += 1
        t = record.log_time
        self.start = t if self.start is None else min(self.start, t)
        self.end = t if self.end is None else max(self.end, t)
        schema = self.schemas.get(channel.schema_id)
        row = self.topics.get(channel.topic)
        if row is None:
            row = self.topics[channel.topic] = {
                "kind": kind_of_channel(channel, schema), "schema": schema.name if schema else "",
                "encoding": channel.message_encoding, "count": 0, "first_ns": t, "last_ns": t, "publishers": [],
            }
        row["count"] += 1
        row["first_ns"], row["last_ns"] = min(row["first_ns"], t), max(row["last_ns"], t)
        if channel.message_encoding == MESSAGE_ENCODING:
            self._decoded(record.data, row)

    def _decoded(self, data: bytes, row: dict) -> None:
        try:
            msg = decode(data)
        except DecodeError:
            self.undecodable += 1
            return
        if msg.publisher not in row["publishers"]:
            row["publishers"].append(msg.publisher)
        if type(getattr(msg, "t_ns", None)) is tuple:  # an epoch batch: its epochs count too
            row["epochs"] = row.get("epochs", 0) + len(msg.t_ns)
        self.tracker.track(msg)
        s = self.seqs.setdefault((msg.KIND, msg.publisher), [msg.seq, msg.seq])
        s[0], s[1] = min(s[0], msg.seq), max(s[1], msg.seq)
        if isinstance(msg, Control) and msg.command == "end_of_stream":
            self.eos.append(msg)

    def _streams(self) -> list[dict]:
        for msg in self.eos:  # a lost tail shows only against the announced last numbers
            for kind, last in msg.detail.items():
                if kind in MESSAGE_BY_KIND and type(last) is int and last >= 0:
                    self.tracker.end_of_stream(kind, msg.publisher, last)
        streams = []
        for (kind, publisher), st in sorted(self.tracker.streams().items()):
            first_seq, last_seq = self.seqs.get((kind, publisher), (None, None))
            streams.append({"kind": kind, "publisher": publisher, "count": st.received, "first_seq": first_seq,
                            "last_seq": last_seq, "gaps": st.gaps, "late": st.late, "duplicates": st.duplicates})
        return streams

    def result(self, path, scan: RecordScan) -> dict:
        streams = self._streams()
        header = self.header
        return {
            "path": str(path),
            "bytes": scan.size,
            "profile": header.profile if header else "",
            "library": header.library if header else "",
            "complete": scan.complete,
            "has_summary": bool(scan.footer is not None and scan.footer.summary_start != 0),
            "indexed": scan.indexed,
            "chunks": scan.chunks,
            "compression": sorted(scan.compressions),
            "problem": scan.problem,
            "readable_bytes": scan.readable_until,
            "metadata": self.metadata,
            "messages": self.messages,
            "start_ns": self.start,
            "end_ns": self.end,
            "duration_s": ns_to_s(self.end - self.start) if self.messages else 0.0,
            "topics": dict(sorted(self.topics.items())),
            "streams": streams,
            "gaps": self.tracker.gaps,
            "undecodable": self.undecodable,
            "orphan_messages": self.orphans,
            "repeated": self.repeated,
        }
