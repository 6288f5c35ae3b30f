"""Read episode MCAP files back, and recover files a crash left without their footer."""

from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from collect.episode.log import T_EVENT, T_LOOP, T_MODE, T_SEGMENT


class EpisodeFileError(RuntimeError):
    """An episode file cannot be read as it is; the message says what to do."""


def _decode_meta(m: dict[str, str]) -> dict:
    out = {}
    for k, v in m.items():
        try:
            out[k] = json.loads(v)
        except (json.JSONDecodeError, TypeError):
            out[k] = v
    return out


@dataclass
class Episode:
    path: Path
    metadata: dict[str, dict] = field(default_factory=dict)
    segments: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    modes: list[dict] = field(default_factory=list)
    loop_stats: list[dict] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None

    @property
    def outcome(self) -> dict:
        return self.metadata.get("outcome", {})

    def included_segments(self) -> list[dict]:
        return [s for s in self.segments if not s["excluded"]]


def read_episode(path: str | Path) -> Episode:
    """Metadata, segments, events, mode changes and per-topic counts of one episode file."""
    path = Path(path)
    if not path.is_file():
        raise EpisodeFileError(f"{path}: no such episode file")
    ep = Episode(path)
    with open(path, "rb") as fh:
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
        except Exception as exc:  # mcap raises several types for a cut or foreign file
            raise EpisodeFileError(
                f"{path}: not a complete MCAP file ({type(exc).__name__}); if the recorder "
                f"crashed, run: collect recover {path}"
            ) from None
        if summary is None:
            raise EpisodeFileError(f"{path}: MCAP file has no summary; run: collect recover {path}")
        topics = {cid: ch.topic for cid, ch in summary.channels.items()}
        ep.counts = {topics[cid]: n for cid, n in summary.statistics.channel_message_counts.items()}
        for md in reader.iter_metadata():
            ep.metadata[md.name] = _decode_meta(md.metadata)
        wanted = [T_SEGMENT, T_EVENT, T_MODE, T_LOOP]
        for _schema, channel, message in reader.iter_messages(topics=wanted):
            rec = json.loads(message.data)
            {T_SEGMENT: ep.segments, T_EVENT: ep.events, T_MODE: ep.modes, T_LOOP: ep.loop_stats}[channel.topic].append(
                rec
            )
    ep.segments.sort(key=lambda s: s["start_ns"])
    for e in ep.events:
        if e["event"] == "start":
            ep.start_ns = e["t_ns"]
        elif e["event"] == "end":
            ep.end_ns = e["t_ns"]
    return ep


def check_segments(ep: Episode, tol_ns: int = 0) -> list[str]:
    """Problems with the segment cover: gaps, overlaps, or segments outside start..end."""
    problems = []
    segs = ep.segments
    if not segs:
        return ["no segments"]
    if ep.start_ns is not None and abs(segs[0]["start_ns"] - ep.start_ns) > tol_ns:
        problems.append(f"first segment starts at {segs[0]['start_ns']}, episode at {ep.start_ns}")
    if ep.end_ns is not None and abs(segs[-1]["end_ns"] - ep.end_ns) > tol_ns:
        problems.append(f"last segment ends at {segs[-1]['end_ns']}, episode at {ep.end_ns}")
    for a, b in zip(segs, segs[1:]):
        if b["start_ns"] - a["end_ns"] > tol_ns:
            problems.append(f"gap between segments {a['index']} and {b['index']}")
        elif a["end_ns"] - b["start_ns"] > tol_ns:
            problems.append(f"overlap between segments {a['index']} and {b['index']}")
    for s in segs:
        if s["end_ns"] < s["start_ns"]:
            problems.append(f"segment {s['index']} ends before it starts")
        if s["excluded"] != (s["kind"] == "preview"):
            problems.append(f"segment {s['index']} ({s['kind']}) has excluded = {s['excluded']}")
    return problems


# ----------------------------------------------------------------------------------------------
# Recovery


@dataclass
class Recovery:
    path: Path
    crashed_copy: Path
    messages: int
    last_log_time_ns: int | None
    closed_segment: dict | None


def _stream_records(fh):
    """Every complete record before the cut; a torn chunk or record at the end is dropped."""
    reader = StreamReader(fh, skip_magic=False, validate_crcs=True)
    it = iter(reader.records)
    while True:
        try:
            rec = next(it)
        except StopIteration:
            return
        except Exception:  # the torn tail: EOF inside a record, a bad CRC
            return
        yield rec


def recover(path: str | Path) -> Recovery:
    """Rewrite ``path`` from its complete chunks into a well-formed MCAP file.

    The crashed original is kept beside it as ``<name>.crashed`` (nothing is ever deleted). The
    segment that was open at the crash is closed at the last logged message and marked
    ``truncated``, and an ``outcome`` of ``incomplete`` is added when the episode had none.
    """
    path = Path(path)
    if not path.is_file():
        raise EpisodeFileError(f"{path}: no such episode file")
    with open(path, "rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise EpisodeFileError(f"{path}: not an MCAP file (bad magic); nothing to recover")
    try:
        read_episode(path)
    except EpisodeFileError:
        pass
    else:
        raise EpisodeFileError(f"{path}: file is complete; nothing to recover")

    # A recorder that died left its disk reserve beside the file: give the space back first.
    path.with_name(f".{path.name}.reserve").unlink(missing_ok=True)
    tmp = path.with_name(path.name + ".recovering")
    try:
        return _rewrite(path, tmp)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise EpisodeFileError(
            f"{path}: cannot write the recovered copy beside it ({exc.strerror or exc}); "
            "free some space and run collect recover again (the original is untouched)"
        ) from None


def _rewrite(path: Path, tmp: Path) -> Recovery:
    crashed = path.with_name(path.name + ".crashed")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    channel_topics: dict[int, str] = {}
    seen_metadata: set[str] = set()
    n = 0
    last_t = None
    modes, segments, events = [], [], []
    with open(path, "rb") as src, open(tmp, "wb") as dst:
        w = Writer(dst, compression=CompressionType.ZSTD)
        w.start(profile="", library="collect (recovered)")
        pending_schemas: dict[int, Schema] = {}
        for rec in _stream_records(src):
            if isinstance(rec, Schema):
                pending_schemas[rec.id] = rec
                if rec.id not in schemas:
                    schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                if rec.id not in channels:
                    sid = schemas.get(rec.schema_id, 0)
                    channels[rec.id] = w.register_channel(rec.topic, rec.message_encoding, sid, dict(rec.metadata))
                    channel_topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                if rec.channel_id not in channels:
                    continue
                w.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                n += 1
                last_t = rec.log_time if last_t is None else max(last_t, rec.log_time)
                topic = channel_topics[rec.channel_id]
                if topic in (T_MODE, T_SEGMENT, T_EVENT):
                    {T_MODE: modes, T_SEGMENT: segments, T_EVENT: events}[topic].append(json.loads(rec.data))
            elif isinstance(rec, Metadata):
                seen_metadata.add(rec.name)
                w.add_metadata(rec.name, dict(rec.metadata))
        closed = None
        # Close the segment that was open at the crash, from the last mode change to the last message.
        if modes and last_t is not None:
            closed_until = max((s["end_ns"] for s in segments), default=None)
            last_mode = modes[-1]
            start = closed_until if closed_until is not None else last_mode["t_ns"]
            # log_time (wall ns) = clock ns + a fixed offset per file; the mode record has both.
            end = last_t - (last_mode["log_time_ns"] - last_mode["t_ns"])
            if end > start:
                kind = {"TELEOP": "continuous", "PREVIEW": "preview", "ALIGN": "aligned"}[last_mode["mode"]]
                closed = {
                    "index": len(segments),
                    "kind": kind,
                    "start_ns": start,
                    "end_ns": end,
                    "excluded": kind == "preview",
                    "truncated": True,
                }
                sch = w.register_schema("collect.Segment", "jsonschema", b'{"type":"object"}')
                seg_ch = next((channels[c] for c, t in channel_topics.items() if t == T_SEGMENT), None)
                if seg_ch is None:
                    seg_ch = w.register_channel(T_SEGMENT, "json", sch)
                w.add_message(seg_ch, last_t, json.dumps(closed).encode(), last_t)
                ev_ch = next((channels[c] for c, t in channel_topics.items() if t == T_EVENT), None)
                if ev_ch is None:
                    ev_ch = w.register_channel(T_EVENT, "json", sch)
                w.add_message(
                    ev_ch, last_t, json.dumps({"t_ns": end, "event": "end", "truncated": True}).encode(), last_t
                )
        if "outcome" not in seen_metadata:
            all_segs = segments + ([closed] if closed else [])
            start = next((e["t_ns"] for e in events if e.get("event") == "start"), None)
            end = max((s["end_ns"] for s in all_segs), default=start)
            included = sum(s["end_ns"] - s["start_ns"] for s in all_segs if not s["excluded"]) / 1e9
            w.add_metadata(
                "outcome",
                {
                    "outcome": "incomplete",
                    "reason": "recorder stopped before the episode ended; recovered",
                    "start_ns": json.dumps(start),
                    "end_ns": json.dumps(end),
                    "wall_time_s": json.dumps((end - start) / 1e9 if start is not None else None),
                    "included_time_s": json.dumps(included),
                },
            )
        w.add_metadata(
            "recovery", {"source": path.name + ".crashed", "messages": str(n), "last_log_time_ns": str(last_t)}
        )
        w.finish()
        dst.flush()
        os.fsync(dst.fileno())
    os.replace(path, crashed)
    os.replace(tmp, path)
    return Recovery(path, crashed, n, last_t, closed)


def topic_counter(path: str | Path) -> Counter:
    return Counter(read_episode(path).counts)
