"""MCAP episode log: one file per episode, written by its own thread, crash-safe.

The control loop only enqueues (topic, clock time, payload); serialisation, compression and disk
I/O happen in the writer thread, so the loop never waits on disk. The writer closes the current
chunk and flushes + fsyncs the file at least every ``flush_interval_s`` (0.5 s by default): after a
crash or ``kill -9`` the file holds every chunk closed before it, and ``collect recover`` rebuilds
a readable file from them.

Images are the one stream that may be dropped: when more than ``max_pending_images`` wait to be
written, a new image is dropped and counted (``dropped_images``), never a control-loop message.

Encodings: camera images, calibrations and log lines use foxglove's protobuf schemas; joint
vectors, segments and events are JSON with a JSON Schema, which Foxglove plots and shows as trees.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from collect.clock import wall_ns

# Topics -------------------------------------------------------------------------------------
T_BODY = "/input/body"
T_GLOVE = "/input/glove"
T_PEDAL = "/input/pedal"
T_TARGET = "/teleop/target"
T_COMMAND = "/robot/command"
T_STATE = "/robot/state"
T_PREVIEW = "/preview/state"
T_ALIGN = "/align/trajectory"
T_MODE = "/mode"
T_SEGMENT = "/episode/segments"
T_EVENT = "/episode/events"
T_LOOP = "/loop/stats"
T_LOG = "/log"


def image_topic(camera: str) -> str:
    return f"/camera/{camera}/image"


def calibration_topic(camera: str) -> str:
    return f"/camera/{camera}/calibration"


_NUM_ARRAY = {"type": "array", "items": {"type": "number"}}
JSON_SCHEMAS: dict[str, dict] = {
    T_BODY: {"title": "collect.BodyFrame", "type": "object", "properties": {
        "t_ns": {"type": "integer"}, "seq": {"type": "integer"},
        "local_rotvec": _NUM_ARRAY, "root_trans": _NUM_ARRAY}},
    T_GLOVE: {"title": "collect.GloveFrame", "type": "object", "properties": {
        "t_ns": {"type": "integer"}, "seq": {"type": "integer"}, "side": {"type": "string"},
        "values_deg": _NUM_ARRAY}},
    T_PEDAL: {"title": "collect.PedalEvent", "type": "object", "properties": {
        "t_ns": {"type": "integer"}, "switch": {"type": "integer"}, "pressed": {"type": "boolean"}}},
    T_TARGET: {"title": "collect.Targets", "type": "object", "properties": {
        "arm_q": _NUM_ARRAY, "ee_q": _NUM_ARRAY, "ee_pos": _NUM_ARRAY, "ee_quat_xyzw": _NUM_ARRAY,
        "ik_ok": {"type": "boolean"}, "mode": {"type": "string"}}},
    T_COMMAND: {"title": "collect.Command", "type": "object", "properties": {
        "arm_q": _NUM_ARRAY, "ee_q": _NUM_ARRAY, "mode": {"type": "string"}}},
    T_STATE: {"title": "collect.RobotState", "type": "object", "properties": {
        "arm_q": _NUM_ARRAY, "ee_q": _NUM_ARRAY, "ee_pos": _NUM_ARRAY}},
    T_PREVIEW: {"title": "collect.PreviewState", "type": "object", "properties": {
        "arm_q": _NUM_ARRAY, "ee_q": _NUM_ARRAY, "ee_pos": _NUM_ARRAY}},
    T_ALIGN: {"title": "collect.AlignTrajectory", "type": "object", "properties": {
        "duration_s": {"type": "number"}, "waypoints": {"type": "array", "items": _NUM_ARRAY},
        "planner": {"type": "string"}}},
    T_MODE: {"title": "collect.ModeChange", "type": "object", "properties": {
        "t_ns": {"type": "integer"}, "mode": {"type": "string"}, "previous": {"type": "string"},
        "reason": {"type": "string"}}},
    T_SEGMENT: {"title": "collect.Segment", "type": "object", "properties": {
        "index": {"type": "integer"}, "kind": {"type": "string"},
        "start_ns": {"type": "integer"}, "end_ns": {"type": "integer"},
        "excluded": {"type": "boolean"}}},
    T_EVENT: {"title": "collect.EpisodeEvent", "type": "object", "properties": {
        "t_ns": {"type": "integer"}, "event": {"type": "string"}}},
    T_LOOP: {"title": "collect.LoopStats", "type": "object", "properties": {
        "cycles": {"type": "integer"}, "missed_cycles": {"type": "integer"},
        "rate_hz": {"type": "number"}, "period_err_p50_ms": {"type": "number"},
        "period_err_p99_ms": {"type": "number"}, "dropped_frames": {"type": "integer"}}},
}


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def encode_json(obj) -> bytes:
    return json.dumps(obj, default=_json_default, separators=(",", ":")).encode()


class EpisodeLog:
    """Writes one episode's MCAP file from a background thread."""

    def __init__(self, path: str | Path, clock, flush_interval_s: float = 0.5,
                 max_pending_images: int = 64, compression: str = "zstd"):
        self.path = Path(path)
        self.clock = clock
        self.flush_interval_s = flush_interval_s
        self.max_pending_images = max_pending_images
        # Clock time -> wall time (MCAP log_time is Unix ns so Foxglove shows real dates).
        self._mono0 = clock.now_ns()
        self._wall0 = wall_ns()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._pending_images = 0
        self._pending_lock = threading.Lock()
        self.dropped_images = 0
        self.messages_written = 0
        self.bytes_written = 0
        self.error: BaseException | None = None
        self._fh = open(self.path, "xb")  # never overwrite a recorded episode
        self._writer = Writer(self._fh, chunk_size=4 * 1024 * 1024,
                              compression=CompressionType.ZSTD if compression == "zstd" else CompressionType.LZ4)
        self._writer.start(profile="", library="collect")
        self._channels: dict[str, int] = {}
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"mcap-{self.path.name}", daemon=True)
        self._thread.start()

    # -- producer side (any thread; never blocks) -------------------------------------------
    def log_time(self, t_ns: int) -> int:
        return self._wall0 + (t_ns - self._mono0)

    def write(self, topic: str, t_ns: int, payload: dict) -> None:
        self._queue.put(("json", topic, t_ns, payload))

    def write_proto(self, topic: str, t_ns: int, message) -> None:
        self._queue.put(("proto", topic, t_ns, message))

    def write_image(self, topic: str, t_ns: int, message) -> bool:
        """Queue a protobuf image; returns False (and counts a drop) when the writer is behind."""
        with self._pending_lock:
            if self._pending_images >= self.max_pending_images:
                self.dropped_images += 1
                return False
            self._pending_images += 1
        self._queue.put(("image", topic, t_ns, message))
        return True

    def metadata(self, name: str, data: dict) -> None:
        """MCAP metadata record; values are stringified (JSON for anything but str)."""
        flat = {k: v if isinstance(v, str) else json.dumps(v, default=_json_default) for k, v in data.items()}
        self._queue.put(("meta", name, 0, flat))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(("stop", "", 0, None))
        self._thread.join()
        if self.error is not None:
            raise RuntimeError(f"writing {self.path} failed: {self.error}") from self.error

    # -- writer thread -----------------------------------------------------------------------
    def _channel(self, topic: str, kind: str, message=None) -> int:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        if kind == "json":
            schema = JSON_SCHEMAS.get(topic, {"type": "object"})
            sid = self._writer.register_schema(name=schema.get("title", topic), encoding="jsonschema",
                                               data=json.dumps(schema).encode())
            ch = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        else:
            from mcap_protobuf.schema import register_schema

            sid = register_schema(self._writer, type(message))
            ch = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid)
        self._channels[topic] = ch
        return ch

    def _flush(self):
        self._writer.flush()
        os.fsync(self._fh.fileno())
        self.bytes_written = self._fh.tell()

    def _run(self):
        last_flush = time.monotonic()
        try:
            while True:
                timeout = max(0.005, self.flush_interval_s - (time.monotonic() - last_flush))
                try:
                    kind, topic, t_ns, payload = self._queue.get(timeout=timeout)
                except queue.Empty:
                    kind = None
                if kind == "stop":
                    break
                if kind == "meta":
                    self._writer.add_metadata(topic, payload)
                elif kind is not None:
                    ch = self._channel(topic, "json" if kind == "json" else "proto", payload)
                    data = encode_json(payload) if kind == "json" else payload.SerializeToString()
                    lt = self.log_time(t_ns)
                    self._writer.add_message(channel_id=ch, log_time=lt, data=data, publish_time=lt)
                    self.messages_written += 1
                    if kind == "image":
                        with self._pending_lock:
                            self._pending_images -= 1
                if time.monotonic() - last_flush >= self.flush_interval_s:
                    self._flush()
                    last_flush = time.monotonic()
            self._writer.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self.bytes_written = self._fh.tell()
        except BaseException as exc:  # keep the loop alive; close() reports it
            self.error = exc
        finally:
            self._fh.close()
