"""Cameras: the interface and the simulated twin.

A camera runs in its own thread and hands each frame (JPEG-encoded in that thread) to a sink;
the control loop never waits for it. A frame the camera could not produce in time, or that the
sink refused because the log writer is behind, is dropped and counted. RealSense and OpenCV
drivers arrive with the hardware issue behind the same interface.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from collect.messages import CameraFrame, CameraIntrinsics


@runtime_checkable
class Camera(Protocol):
    """What the loop, the log and the preview rely on of a camera, real or simulated."""

    name: str
    intrinsics: CameraIntrinsics
    T_base_camera: np.ndarray | None  # known only for the sim camera (ground truth)
    frames: int  # frames produced
    dropped: int  # frames the sink refused or capture missed
    delivered: int  # frames the sink took
    latest: CameraFrame | None  # the newest frame, color (+ aligned depth where the camera has it)

    def grab(self) -> CameraFrame:
        """One frame now (calibration); the streaming path is ``start``."""

    def start(self, sink: Callable[[CameraFrame], bool] | None = None) -> None: ...

    def set_sink(self, sink: Callable[[CameraFrame], bool] | None) -> None:
        """Where each frame goes (the episode log); None: nowhere (between episodes)."""

    def reset_counters(self) -> None: ...

    def stop(self) -> None: ...


class ThreadedCamera:
    """A camera whose frames are produced in its own thread at its fps; subclasses implement
    ``_capture() -> (rgb, depth or None)``. Frames go to the sink (the episode log) and to
    ``latest`` (the preview); a frame the sink refuses, or a slot missed because capture was
    slow, is dropped and counted; a failed capture is counted, never a dead thread."""

    T_base_camera = None

    def __init__(self, name: str, intrinsics: CameraIntrinsics, fps: float, clock, jpeg_quality: int = 85):
        self.name, self.intrinsics, self.fps, self.clock = name, intrinsics, fps, clock
        self.jpeg_quality = jpeg_quality
        self.period_ns = int(1e9 / fps)
        self.dropped = 0
        self.delivered = 0
        self.frames = 0  # frames produced
        self.error = ""  # the last failure to produce a frame
        self.latest: CameraFrame | None = None  # the newest frame (the preview reads it)
        self._sink: Callable[[CameraFrame], bool] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def _capture(self) -> tuple[np.ndarray, np.ndarray | None]:
        raise NotImplementedError

    def set_sink(self, sink: Callable[[CameraFrame], bool] | None) -> None:
        with self._lock:
            self._sink = sink

    def reset_counters(self) -> None:
        self.dropped = self.delivered = 0

    def start(self, sink=None) -> None:
        if sink is not None:
            self.set_sink(sink)
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
            self._thread.start()

    def grab(self) -> CameraFrame:
        t = self.clock.now_ns()
        rgb, depth = self._capture()
        ok, jpg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        frame = CameraFrame(t, self.name, color=rgb, depth_m=depth, jpeg=jpg.tobytes() if ok else None)
        self.latest = frame
        self.frames += 1
        return frame

    def _run(self):
        next_t = self.clock.now_ns()
        while not self._stop.is_set():
            self.clock.sleep_until(next_t)
            if self._stop.is_set():
                break
            try:
                frame = self.grab()
            except Exception as exc:  # a failed frame is a lost frame, never a dead camera thread
                self.error = f"{type(exc).__name__}: {exc}"
                self.dropped += 1
                next_t = self.clock.now_ns() + self.period_ns
                continue
            with self._lock:
                sink = self._sink
            if sink is not None:
                if sink(frame):
                    self.delivered += 1
                else:
                    self.dropped += 1
            next_t += self.period_ns
            now = self.clock.now_ns()
            if now > next_t:  # capture fell behind: skip the frame slots we missed
                missed = (now - next_t) // self.period_ns + 1
                if sink is not None:
                    self.dropped += int(missed)
                next_t += int(missed) * self.period_ns

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None
        self.close()

    def close(self) -> None:
        pass


class SimCamera(ThreadedCamera):
    """The sim rig's camera: a known pose (the ground truth) and a render function."""

    def __init__(
        self,
        name: str,
        intrinsics: CameraIntrinsics,
        T_base_camera: np.ndarray,
        fps: float,
        render: Callable[[np.ndarray, CameraIntrinsics], np.ndarray],
        clock,
        jpeg_quality: int = 85,
    ):
        super().__init__(name, intrinsics, fps, clock, jpeg_quality)
        self.T_base_camera, self.render = T_base_camera, render
        self.description = f"sim camera {name}"

    def _capture(self):
        out = self.render(self.T_base_camera, self.intrinsics)
        return (out, None) if isinstance(out, np.ndarray) else (out.color, out.depth)


class OpenCVCamera(ThreadedCamera):
    """A plain RGB camera (a UVC webcam, or a video file) through OpenCV; intrinsics come from a
    calibration file (or the config's fx / fy with the centre as principal point)."""

    def __init__(
        self,
        name: str,
        source: str,
        width: int,
        height: int,
        fps: float,
        intrinsics: CameraIntrinsics,
        clock,
        jpeg_quality: int = 85,
    ):
        super().__init__(name, intrinsics, fps, clock, jpeg_quality)
        self.source = source
        self.cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
        if not self.cap.isOpened():
            raise OSError(f"camera {name}: OpenCV cannot open {source!r}")
        self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self.cap.set(cv2.CAP_PROP_FPS, fps)
        self.description = f"OpenCV camera {name} ({source})"

    def _capture(self):
        ok, bgr = self.cap.read()
        if not ok or bgr is None:
            raise OSError(f"camera {self.name}: no frame from {self.source!r}")
        if bgr.shape[:2] != (self.intrinsics.height, self.intrinsics.width):
            bgr = cv2.resize(bgr, (self.intrinsics.width, self.intrinsics.height), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(bgr[:, :, ::-1]), None

    def close(self) -> None:
        self.cap.release()


class RealSenseCamera(ThreadedCamera):
    """An Intel RealSense (pyrealsense2) by serial: color + depth aligned to color; the intrinsics
    and the depth scale come from the device."""

    def __init__(
        self,
        name: str,
        serial: str,
        width: int,
        height: int,
        fps: float,
        clock,
        jpeg_quality: int = 85,
        rs=None,
        timeout_ms: int = 1000,
    ):
        if rs is None:
            import pyrealsense2 as rs
        self.rs = rs
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if serial and serial not in serials:
            raise OSError(
                f"camera {name}: no RealSense with serial {serial} (connected: {', '.join(serials) or 'none'})"
            )
        self.pipeline = rs.pipeline()
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, int(fps))
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, int(fps))
        profile = self.pipeline.start(cfg)
        i = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()
        self.align = rs.align(rs.stream.color)
        self.timeout_ms = timeout_ms
        K = CameraIntrinsics(i.width, i.height, i.fx, i.fy, i.ppx, i.ppy, tuple(i.coeffs))
        super().__init__(name, K, fps, clock, jpeg_quality)
        self.serial = serial
        self.description = f"RealSense {name} (serial {serial or 'any'})"

    def _capture(self):
        frames = self.align.process(self.pipeline.wait_for_frames(self.timeout_ms))
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            raise OSError(f"camera {self.name}: incomplete frame set")
        rgb = np.asanyarray(color.get_data()).copy()
        d = np.asanyarray(depth.get_data()).astype(np.float32) * self.depth_scale
        return rgb, d

    def close(self) -> None:
        try:
            self.pipeline.stop()
        except Exception:
            pass
