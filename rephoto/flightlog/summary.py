"""What a flight log holds: per topic its schema, message count, span and mean rate; the flight's span.

``summarize(path)`` reads a finished MCAP file by its index, and a file cut short (the ``.part`` a
crashed flight leaves) record by record up to where it ends (``truncated``). ``format_summary`` is the
text ``rephoto log summary`` prints.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from rephoto.errors import InputFileError


@dataclass
class _Topic:
    schema: str = ""
    messages: int = 0
    start_ns: int | None = None
    end_ns: int | None = None

    def add(self, t_ns: int) -> None:
        self.messages += 1
        self.start_ns = t_ns if self.start_ns is None else min(self.start_ns, t_ns)
        self.end_ns = t_ns if self.end_ns is None else max(self.end_ns, t_ns)

    def to_dict(self) -> dict[str, Any]:
        span = (self.end_ns - self.start_ns) / 1e9 if self.start_ns is not None and self.end_ns is not None else 0.0
        # mean rate over the topic's own span: n messages make n - 1 intervals
        rate = (self.messages - 1) / span if span > 0 else 0.0
        return {"schema": self.schema, "messages": self.messages, "rate_hz": rate, "span_s": span,
                "start_ns": self.start_ns, "end_ns": self.end_ns}


@dataclass
class _Scan:
    topics: dict[str, _Topic] = field(default_factory=dict)

    def add(self, topic: str, schema: str, t_ns: int) -> None:
        entry = self.topics.setdefault(topic, _Topic())
        entry.schema = schema
        entry.add(t_ns)


def _read_indexed(path: Path, scan: _Scan) -> None:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            scan.add(channel.topic, schema.name if schema else "", message.log_time)


def _read_stream(path: Path, scan: _Scan) -> None:
    """Record by record, for a file without its summary and footer."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schema_names: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    with open(path, "rb") as f:
        for r in StreamReader(f).records:
            if isinstance(r, Schema):
                schema_names[r.id] = r.name
            elif isinstance(r, Channel):
                channels[r.id] = (r.topic, schema_names.get(r.schema_id, ""))
            elif isinstance(r, Message) and r.channel_id in channels:
                scan.add(*channels[r.channel_id], r.log_time)


def _utc(t_ns: int | None) -> str | None:
    return None if t_ns is None else datetime.fromtimestamp(t_ns / 1e9, UTC).isoformat(timespec="milliseconds")


def summarize(path: str | Path) -> dict[str, Any]:
    """``{"file", "topics": {topic: {schema, messages, rate_hz, span_s, start_ns, end_ns}}, "duration_s",
    "start_ns", "end_ns", "start_utc", "end_utc", "messages", "truncated"}``; InputFileError when unreadable."""
    from mcap.exceptions import McapError

    path = Path(path)
    errors = (OSError, McapError, ValueError, EOFError)
    scan, truncated = _Scan(), False
    try:
        _read_indexed(path, scan)
    except errors as e:
        if isinstance(e, FileNotFoundError | IsADirectoryError | PermissionError):
            raise InputFileError(f"cannot read MCAP {path}: {e}") from None
        scan, truncated = _Scan(), True
        try:
            _read_stream(path, scan)
        except errors as e2:
            if not scan.topics:
                raise InputFileError(f"cannot read MCAP {path}: {e2 or e}") from None
    starts = [t.start_ns for t in scan.topics.values() if t.start_ns is not None]
    ends = [t.end_ns for t in scan.topics.values() if t.end_ns is not None]
    start, end = (min(starts), max(ends)) if starts else (None, None)
    return {
        "file": str(path),
        "topics": {name: scan.topics[name].to_dict() for name in sorted(scan.topics)},
        "duration_s": (end - start) / 1e9 if start is not None and end is not None else 0.0,
        "start_ns": start, "end_ns": end, "start_utc": _utc(start), "end_utc": _utc(end),
        "messages": sum(t.messages for t in scan.topics.values()),
        "truncated": truncated,
    }


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as ``rephoto log summary`` prints it: the flight, then one line per topic."""
    s = summary
    cut = " (cut short: read up to where it ends)" if s["truncated"] else ""
    span = f"{s['start_utc']} .. {s['end_utc']}" if s["start_utc"] else "no messages"
    lines = [f"{s['file']}: {s['duration_s']:.1f} s, {s['messages']} messages, {span}{cut}",
             f"  {'topic':<24} {'schema':<28} {'messages':>8} {'rate':>9} {'span':>8}"]
    for topic, t in s["topics"].items():
        lines.append(f"  {topic:<24} {t['schema']:<28} {t['messages']:>8} {t['rate_hz']:>6.2f} Hz "
                     f"{t['span_s']:>6.1f} s")
    return "\n".join(lines)
