"""MCAP episode log: one file per episode, written by its own thread, crash-safe.

The control loop only enqueues (topic, clock time, payload); serialisation, compression and disk
I/O happen in the writer thread, so the loop never waits on disk. The writer closes the current
chunk and flushes + fsyncs the file at least every ``flush_interval_s`` (0.5 s by default): after a
crash or ``kill -9`` the file holds every chunk closed before it, and ``collect recover`` rebuilds
a readable file from them.

Images are the one stream that may be dropped: when more than ``max_pending_images`` wait to be
written, a new image is dropped and counted (``dropped_images``), never a control-loop message.

A write that fails (a full disk, an I/O error, a removed drive) is reported, not raised: the
writer keeps what the disk refused in memory, sets ``error`` (and ``error_ns``), and the control
loop ends the episode on its next cycle. A reserve preallocated beside the file is given back on a
full disk, so that what was kept, the outcome and the footer still fit and the file is complete;
otherwise ``collect recover`` gets back every chunk written before the failure.

Encodings: camera images, calibrations and log lines use foxglove's protobuf schemas; joint
vectors, segments and events are JSON with a JSON Schema, which Foxglove plots and shows as trees.
"""

from __future__ import annotations

import errno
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
T_WRIST = "/input/wrist"  # a tracked wrist's pose (keys, gamepad, VR controller), SMPL-X model space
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
T_SIM_TASK = "/sim/task"  # the physics sim rig's success predicate and object poses
T_SCENE = "/scene"  # foxglove.SceneUpdate: the robot's and the objects' shapes, once per episode
T_TF = "/tf"  # foxglove.FrameTransforms: where those shapes' frames are


def image_topic(camera: str) -> str:
    return f"/camera/{camera}/image"


def calibration_topic(camera: str) -> str:
    return f"/camera/{camera}/calibration"


def camera_of(topic: str) -> str | None:
    """The camera an image topic belongs to, or None for any other topic."""
    parts = topic.split("/")
    return parts[2] if len(parts) == 4 and parts[1] == "camera" and parts[3] == "image" else None


_NUM_ARRAY = {"type": "array", "items": {"type": "number"}}
JSON_SCHEMAS: dict[str, dict] = {
    T_BODY: {
        "title": "collect.BodyFrame",
        "type": "object",
        "properties": {
            "t_ns": {"type": "integer"},
            "seq": {"type": "integer"},
            "local_rotvec": _NUM_ARRAY,
            "root_trans": _NUM_ARRAY,
        },
    },
    T_GLOVE: {
        "title": "collect.GloveFrame",
        "type": "object",
        "properties": {
            "t_ns": {"type": "integer"},
            "seq": {"type": "integer"},
            "side": {"type": "string"},
            "values_deg": _NUM_ARRAY,
            "closure": {"type": "number"},
        },
    },
    T_WRIST: {
        "title": "collect.WristPose",
        "type": "object",
        "properties": {
            "t_ns": {"type": "integer"},
            "seq": {"type": "integer"},
            "position": _NUM_ARRAY,
            "quat_xyzw": _NUM_ARRAY,
        },
    },
    T_PEDAL: {
        "title": "collect.PedalEvent",
        "type": "object",
        "properties": {"t_ns": {"type": "integer"}, "switch": {"type": "integer"}, "pressed": {"type": "boolean"}},
    },
    T_TARGET: {
        "title": "collect.Targets",
        "type": "object",
        "properties": {
            "arm_q": _NUM_ARRAY,
            "ee_q": _NUM_ARRAY,
            "ee_pos": _NUM_ARRAY,
            "ee_quat_xyzw": _NUM_ARRAY,
            "ik_ok": {"type": "boolean"},
            "mode": {"type": "string"},
        },
    },
    T_COMMAND: {
        "title": "collect.Command",
        "type": "object",
        "properties": {"arm_q": _NUM_ARRAY, "ee_q": _NUM_ARRAY, "mode": {"type": "string"}},
    },
    T_STATE: {
        "title": "collect.RobotState",
        "type": "object",
        "properties": {"arm_q": _NUM_ARRAY, "ee_q": _NUM_ARRAY, "ee_pos": _NUM_ARRAY},
    },
    T_PREVIEW: {
        "title": "collect.PreviewState",
        "type": "object",
        "properties": {"arm_q": _NUM_ARRAY, "ee_q": _NUM_ARRAY, "ee_pos": _NUM_ARRAY},
    },
    T_ALIGN: {
        "title": "collect.AlignTrajectory",
        "type": "object",
        "properties": {
            "duration_s": {"type": "number"},
            "waypoints": {"type": "array", "items": _NUM_ARRAY},
            "planner": {"type": "string"},
        },
    },
    T_MODE: {
        "title": "collect.ModeChange",
        "type": "object",
        "properties": {
            "t_ns": {"type": "integer"},
            "mode": {"type": "string"},
            "previous": {"type": "string"},
            "reason": {"type": "string"},
        },
    },
    T_SEGMENT: {
        "title": "collect.Segment",
        "type": "object",
        "properties": {
            "index": {"type": "integer"},
            "kind": {"type": "string"},
            "start_ns": {"type": "integer"},
            "end_ns": {"type": "integer"},
            "excluded": {"type": "boolean"},
        },
    },
    T_EVENT: {
        "title": "collect.EpisodeEvent",
        "type": "object",
        "properties": {"t_ns": {"type": "integer"}, "event": {"type": "string"}},
    },
    T_SIM_TASK: {
        "title": "collect.SimTask",
        "type": "object",
        "properties": {
            "t_ns": {"type": "integer"},
            "success": {"type": "boolean"},
            "holding": {"type": "boolean"},
            "detail": {"type": "string"},
        },
    },
    T_LOOP: {
        "title": "collect.LoopStats",
        "type": "object",
        "properties": {
            "cycles": {"type": "integer"},
            "missed_cycles": {"type": "integer"},
            "rate_hz": {"type": "number"},
            "period_err_p50_ms": {"type": "number"},
            "period_err_p99_ms": {"type": "number"},
            "dropped_frames": {"type": "integer"},
        },
    },
}


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def encode_json(obj) -> bytes:
    return json.dumps(obj, default=_json_default, separators=(",", ":")).encode()


DEFAULT_RESERVE_BYTES = 4 * 1024 * 1024


class EpisodeFile:
    """The file under the MCAP writer: bytes the disk refuses are kept in memory and the error is
    recorded instead of raised, so the writer's state stays whole while the loop stops."""

    def __init__(self, path: Path, clock, reserve_bytes: int = DEFAULT_RESERVE_BYTES):
        self.path, self.clock = path, clock
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)  # never overwrite an episode
        self.offset = 0  # bytes the writer has written (on disk + pending)
        self.on_disk = 0
        self.pending = bytearray()
        self.error: OSError | None = None
        self.error_ns: int | None = None
        self.reserve: Path | None = path.with_name(f".{path.name}.reserve")
        try:
            fd = os.open(self.reserve, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            try:
                os.posix_fallocate(fd, 0, reserve_bytes)
            finally:
                os.close(fd)
        except OSError:
            self._drop_reserve()  # no room or no fallocate here: no reserve, the episode may still fit

    def _drop_reserve(self) -> bool:
        if self.reserve is None:
            return False
        try:
            self.reserve.unlink()
        except FileNotFoundError:
            pass
        self.reserve = None
        return True

    def _fail(self, exc: OSError) -> None:
        if self.error is None:
            self.error_ns = self.clock.now_ns()
            self.error = exc

    def _write_out(self, data) -> int:
        view, done = memoryview(data), 0
        while done < len(view):
            done += os.write(self.fd, view[done:])
        return done

    def write(self, data) -> int:
        n = len(data)
        self.offset += n
        if self.error is not None:
            self.pending += data
            return n
        done = 0
        try:
            view = memoryview(data)
            while done < n:
                done += os.write(self.fd, view[done:])
        except OSError as exc:
            self.pending += bytes(data[done:])
            self._fail(exc)
        self.on_disk += done
        return n

    def tell(self) -> int:
        return self.offset

    def flush(self) -> None:  # os.write is unbuffered; sync() is the durable step
        pass

    def sync(self) -> None:
        if self.error is None:
            try:
                os.fsync(self.fd)
            except OSError as exc:
                self._fail(exc)

    def close(self) -> bool:
        """Write what was kept (into the reserve's room on a full disk); True if the file is whole."""
        if self.error is not None and self.error.errno == errno.ENOSPC and self._drop_reserve():
            try:
                self.on_disk += self._write_out(self.pending)
                self.pending.clear()
                os.fsync(self.fd)
            except OSError:
                pass
        else:
            self.sync()
        self._drop_reserve()
        os.close(self.fd)
        return not self.pending and self.on_disk == self.offset


class EpisodeLog:
    """Writes one episode's MCAP file from a background thread."""

    def __init__(
        self,
        path: str | Path,
        clock,
        flush_interval_s: float = 0.5,
        max_pending_images: int = 64,
        compression: str = "zstd",
        reserve_bytes: int = DEFAULT_RESERVE_BYTES,
    ):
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
        self.messages_flushed = 0  # messages in chunks that reached the disk whole
        self.bytes_written = 0
        self.complete: bool | None = None  # after close: the file is whole (footer on disk)
        self._error: BaseException | None = None
        self._error_ns: int | None = None
        self._fh = EpisodeFile(self.path, clock, reserve_bytes)
        self._writer = Writer(
            self._fh,
            chunk_size=4 * 1024 * 1024,
            compression=CompressionType.ZSTD if compression == "zstd" else CompressionType.LZ4,
        )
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

    @property
    def error(self) -> BaseException | None:
        """Why writing failed (the disk's error, or the writer thread's), or None; read every cycle."""
        return self._error if self._error is not None else self._fh.error

    @property
    def error_ns(self) -> int | None:
        return self._error_ns if self._error is not None else self._fh.error_ns

    def describe_error(self) -> str:
        exc = self.error
        if exc is None:
            return ""
        if isinstance(exc, OSError) and exc.errno is not None:
            code = errno.errorcode.get(exc.errno, exc.errno)
            return f"{exc.strerror or os.strerror(exc.errno)} ({code}) writing {self.path}"
        return f"{type(exc).__name__}: {exc} writing {self.path}"

    def close(self) -> bool:
        """Finish the file; True if it is whole. Never raises: ``error`` says what went wrong."""
        if self._closed:
            return bool(self.complete)
        self._closed = True
        self._queue.put(("stop", "", 0, None))
        self._thread.join()
        return bool(self.complete)

    # -- writer thread -----------------------------------------------------------------------
    def _channel(self, topic: str, kind: str, message=None) -> int:
        ch = self._channels.get(topic)
        if ch is not None:
            return ch
        if kind == "json":
            schema = JSON_SCHEMAS.get(topic, {"type": "object"})
            sid = self._writer.register_schema(
                name=schema.get("title", topic), encoding="jsonschema", data=json.dumps(schema).encode()
            )
            ch = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        else:
            from mcap_protobuf.schema import register_schema

            sid = register_schema(self._writer, type(message))
            ch = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid)
        self._channels[topic] = ch
        return ch

    def _flush(self):
        self._writer.flush()
        self._fh.sync()
        self.bytes_written = self._fh.on_disk
        if self._fh.error is None:
            self.messages_flushed = self.messages_written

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
        except BaseException as exc:  # keep the loop alive; the loop reads `error` every cycle
            self._error_ns = self.clock.now_ns()
            self._error = exc
        finally:
            self.complete = self._fh.close() and self._error is None
            self.bytes_written = self._fh.on_disk
