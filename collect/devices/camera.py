"""Cameras: the interface and the simulated twin.

A camera runs in its own thread and hands each frame (JPEG-encoded in that thread) to a sink;
the control loop never waits for it. A frame the camera could not produce in time, or that the
sink refused because the log writer is behind, is dropped and counted. RealSense and OpenCV
drivers arrive with the hardware issue behind the same interface.
"""

from __future__ import annotations

import threading
from typing import Callable, Protocol

import cv2
import numpy as np

from collect.messages import CameraFrame, CameraIntrinsics


class Camera(Protocol):
    name: str
    intrinsics: CameraIntrinsics
    T_base_camera: np.ndarray | None  # known only for the sim camera (ground truth)
    dropped: int
    delivered: int
    latest: CameraFrame | None  # the newest frame, color (+ aligned depth where the camera has it)

    def grab(self) -> CameraFrame:
        """One frame now (calibration); the streaming path is ``start``."""

    def start(self, sink: Callable[[CameraFrame], bool]) -> None: ...

    def stop(self) -> None: ...


class SimCamera:
    def __init__(self, name: str, intrinsics: CameraIntrinsics, T_base_camera: np.ndarray,
                 fps: float, render: Callable[[np.ndarray, CameraIntrinsics], np.ndarray], clock,
                 jpeg_quality: int = 85):
        self.name, self.intrinsics, self.T_base_camera = name, intrinsics, T_base_camera
        self.fps, self.render, self.clock, self.jpeg_quality = fps, render, clock, jpeg_quality
        self.period_ns = int(1e9 / fps)
        self.dropped = 0
        self.delivered = 0
        self._sink: Callable[[CameraFrame], bool] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.latest: CameraFrame | None = None  # the newest frame (the preview reads it)
        self.frames = 0  # frames produced
        self.error = ""  # the last failure to produce a frame

    def set_sink(self, sink: Callable[[CameraFrame], bool] | None) -> None:
        with self._lock:
            self._sink = sink

    def reset_counters(self) -> None:
        self.dropped = self.delivered = 0

    def start(self, sink=None) -> None:
        if sink is not None:
            self.set_sink(sink)
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
            self._thread.start()

    def grab(self) -> CameraFrame:
        t = self.clock.now_ns()
        out = self.render(self.T_base_camera, self.intrinsics)
        rgb, depth = (out, None) if isinstance(out, np.ndarray) else (out.color, out.depth)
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
            if now > next_t:  # rendering fell behind: skip the frame slots we missed
                missed = (now - next_t) // self.period_ns + 1
                if sink is not None:
                    self.dropped += int(missed)
                next_t += int(missed) * self.period_ns

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None
