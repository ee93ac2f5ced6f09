"""Tools on recorded session files: a human summary and the recovery of truncated files.

* :func:`info_text` renders :func:`services.files.mcap_reader.summarize` for people (what
  ``gravnav mcap info FILE`` prints);
* :func:`recover` rewrites a file whose writer died (no summary, a chunk cut in
  the middle) into a finished, indexed MCAP holding every message of every
  complete chunk, with the original header profile, schemas, channels, metadata
  and attachments, plus a ``gravnav.recovered`` metadata record saying what was
  kept.

Command line (also reachable through ``gravnav mcap``)::

    python -m services.files.mcap_tools info session.mcap
    python -m services.files.mcap_tools recover broken.mcap fixed.mcap
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import sys
from pathlib import Path

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import IndexType, Writer

from gravnav.conventions import ns_to_s
from services.files.mcap_format import McapSessionError, default_compression, utc_now_iso
from services.files.mcap_reader import scan_records, summarize_files
from services.files.segments import session_segments

#: Name of the metadata record :func:`recover` adds.
RECOVERED_METADATA = "gravnav.recovered"


def _iso(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    return _dt.datetime.fromtimestamp(ns_to_s(t_ns), _dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"  # pragma: no cover


def info_text(path: str | os.PathLike) -> str:
    """A human summary of a session file: index state, metadata, topics, sequence gaps.

    A session in segments (``session.mcap``, ``session-1.mcap``, ...: a recorder
    restarted during its run) is summarized as one: a line per file, then the
    topics and the sequence gaps across them.

    Raises
    ------
    services.files.mcap_format.McapSessionError
        Missing file or not MCAP.
    """
    s = summarize_files(session_segments(path))
    lines = [f"file:        {s['path']} ({_size(s['bytes'])})"]
    if len(s["files"]) > 1:
        lines[0] = f"session:     {len(s['files'])} segments (a recorder restarted during the run), read as one"
        for row in s["files"]:
            state = "complete" if row["complete"] else f"INCOMPLETE: {row['problem']}"
            again = f", {row['repeated']} already in an earlier segment" if row.get("repeated") else ""
            lines.append(f"segment:     {row['path']} ({_size(row['bytes'])}, {row['messages']} messages{again}, {state})")
    lines.append(f"profile:     {s['profile'] or '-'}   library: {s['library'] or '-'}")
    if s["complete"]:
        index = "summary and chunk index" if s["has_summary"] and s["indexed"] else ("summary" if s["has_summary"] else "no summary")
        state = f"complete, {index}"
    else:
        state = f"INCOMPLETE: {s['problem']}; readable {_size(s['readable_bytes'])} (run `gravnav mcap recover`)"
    lines.append(f"state:       {state}")
    lines.append(f"chunks:      {s['chunks']} ({', '.join(s['compression']) or '-'})")
    for name, meta in s["metadata"].items():
        lines.append(f"metadata:    {name}: " + ", ".join(f"{k}={v}" for k, v in meta.items()))
    lines.append(
        f"messages:    {s['messages']} over {s['duration_s']:.3f} s ({_iso(s['start_ns'])} .. {_iso(s['end_ns'])})"
    )
    if s.get("repeated"):
        lines.append(f"repeated:    {s['repeated']} messages recorded in two segments (published again after the "
                     "recorder's restart), counted once")
    if s["topics"]:
        width = max(len(t) for t in s["topics"])
        # a channel of another encoding (the Foxglove JSON views) shows its schema name
        labels = {topic: row["kind"] or row["schema"] or "?" for topic, row in s["topics"].items()}
        label_width = max(10, *(len(v) for v in labels.values()))
        lines.append("topics:")
        for topic, row in s["topics"].items():
            span = ns_to_s(row["last_ns"] - row["first_ns"])
            pubs = ",".join(row["publishers"]) or "-"
            epochs = f" ({row['epochs']} epochs)" if "epochs" in row else ""
            lines.append(f"  {topic:<{width}}  {labels[topic]:<{label_width}} {row['count']:>8}  {span:9.3f} s  from {pubs}"
                         + epochs)
    total_gaps = s["gaps"]
    lines.append(f"seq gaps:    {total_gaps}" + ("" if total_gaps else " (every stream complete)"))
    for st in s["streams"]:
        if st["gaps"] or st["late"] or st["duplicates"]:
            lines.append(
                f"  {st['kind']}/{st['publisher']}: seq {st['first_seq']}..{st['last_seq']}, {st['count']} received, "
                f"{st['gaps']} missing, {st['late']} late, {st['duplicates']} duplicates"
            )
    if s["undecodable"]:
        lines.append(f"undecodable: {s['undecodable']} payloads fail strict decoding")
    if s["orphan_messages"]:
        lines.append(f"orphans:     {s['orphan_messages']} messages reference an unknown channel")
    return "\n".join(lines)


def recover(path: str | os.PathLike, out: str | os.PathLike) -> dict:
    """Rewrite a (possibly truncated) MCAP file into a finished, indexed one.

    Keeps every record that could be read in full, in file order: messages of
    every complete chunk (a chunk cut by the truncation is lost whole, its data
    being compressed), schemas, channels, metadata and attachments. Messages keep
    their log time, publish time and sequence; channel and schema ids are
    renumbered.

    Parameters
    ----------
    path : path-like
        The damaged file.
    out : path-like
        The recovered file (overwritten; must differ from ``path``).

    Returns
    -------
    dict
        ``messages`` (kept), ``channels``, ``schemas``, ``metadata``,
        ``attachments``, ``orphan_messages`` (dropped: unknown channel),
        ``source_complete`` (the source was already finished), ``problem`` (why
        reading the source stopped early, or None), ``readable_bytes``.

    Raises
    ------
    services.files.mcap_format.McapSessionError
        Missing or non-MCAP source, or ``out`` equal to ``path``.
    OSError
        When ``out`` cannot be written.
    """
    if Path(out).resolve() == Path(path).resolve():
        raise McapSessionError(f"{out}: the recovered file must not overwrite its source")
    f, scan = scan_records(path)
    try:
        with open(out, "wb") as fout:
            writer = Writer(fout, compression=default_compression(), index_types=IndexType.ALL)
            copy = _RecordCopy(writer)
            for record in scan:
                copy.add(record)
            copy.ensure_started()
            report = {**copy.counts, "source_complete": scan.complete, "problem": scan.problem,
                      "readable_bytes": scan.readable_until}
            writer.add_metadata(RECOVERED_METADATA, {"source": str(path), "recovered": utc_now_iso(),
                                                     "messages": str(copy.counts["messages"]),
                                                     "source_problem": scan.problem or ""})
            writer.finish()
    finally:
        f.close()
    return report


class _RecordCopy:
    """Copies readable records into a new MCAP writer, renumbering schemas and channels."""

    def __init__(self, writer: Writer):
        self.writer = writer
        self.started = False
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.counts = {"messages": 0, "channels": 0, "schemas": 0, "metadata": 0, "attachments": 0, "orphan_messages": 0}

    def ensure_started(self, profile: str = "", library: str = "gravnav recover") -> None:
        """Start the output (a source without a header record gets one)."""
        if not self.started:
            self.writer.start(profile=profile, library=library)
            self.started = True

    def add(self, record) -> None:
        if isinstance(record, Header):
            self.ensure_started(record.profile, record.library)
            return
        self.ensure_started()
        w, c = self.writer, self.counts
        if isinstance(record, Schema):
            if record.id not in self.schema_ids:
                self.schema_ids[record.id] = w.register_schema(record.name, record.encoding, record.data)
                c["schemas"] += 1
        elif isinstance(record, Channel):
            if record.id not in self.channel_ids:
                self.channel_ids[record.id] = w.register_channel(
                    record.topic, record.message_encoding, self.schema_ids.get(record.schema_id, 0), dict(record.metadata))
                c["channels"] += 1
        elif isinstance(record, Message):
            cid = self.channel_ids.get(record.channel_id)
            if cid is None:
                c["orphan_messages"] += 1
                return
            w.add_message(cid, record.log_time, record.data, record.publish_time, record.sequence)
            c["messages"] += 1
        elif isinstance(record, Metadata):
            if record.name != RECOVERED_METADATA:
                w.add_metadata(record.name, dict(record.metadata))
                c["metadata"] += 1
        elif isinstance(record, Attachment):
            w.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
            c["attachments"] += 1


def main(argv: list[str] | None = None) -> int:
    """``info FILE`` or ``recover FILE OUT``; exit 0, or 2 with a one-line error."""
    parser = argparse.ArgumentParser(prog="python -m services.files.mcap_tools", description="gravnav session file tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    p_info = sub.add_parser("info", help="summarize a session file")
    p_info.add_argument("file")
    p_rec = sub.add_parser("recover", help="rewrite a truncated session file into an indexed one")
    p_rec.add_argument("file")
    p_rec.add_argument("out")
    args = parser.parse_args(argv)
    try:
        if args.command == "info":
            print(info_text(args.file))
        else:
            r = recover(args.file, args.out)
            state = "was complete" if r["source_complete"] else f"stopped: {r['problem']}"
            print(f"recovered {r['messages']} messages on {r['channels']} channels into {args.out} (source {state})")
    except (McapSessionError, OSError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
