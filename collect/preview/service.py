"""The preview service: the virtual robot over every calibrated camera, composited in its own thread.

The control loop only hands it (mode, arm q, end-effector q) each cycle, a tuple swap; rendering
never blocks the loop. At its own rate the service takes each camera's newest frame, renders the
robot from that camera (one GL renderer per view, made in the service thread), blends it in, lays
the views out in one frame with a header line, and publishes it as JPEG for the viewer. Camera
frames that arrive faster than the service composites are dropped and counted.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from collect.preview.calibration import CalibrationError, RigCalibration, calibration_path
from collect.preview.composite import composite, layout
from collect.preview.render import RobotRenderer

MODE_COLORS = {"PREVIEW": (60, 200, 255), "ALIGN": (255, 200, 60), "TELEOP": (120, 255, 120), "RESET": (200, 200, 200)}


@dataclass
class ViewPose:
    T_base_camera: np.ndarray
    K: object
    source: str  # "calibration" | "sim truth"


@dataclass
class PreviewStats:
    composited: int = 0
    dropped_frames: int = 0  # camera frames that were never composited (the service was behind)
    render_ms: list = field(default_factory=list)  # per view, the last 100
    composite_ms: list = field(default_factory=list)

    def summary(self) -> dict:
        def p50(x):
            return round(float(np.median(x)), 3) if x else None

        return {
            "composited": self.composited,
            "dropped_frames": self.dropped_frames,
            "render_ms_p50": p50(self.render_ms),
            "composite_ms_p50": p50(self.composite_ms),
        }


def camera_poses(rig, log=print) -> dict[str, ViewPose]:
    """Each camera's pose for the preview: from the rig's calibration file, else (sim cameras only)
    their true pose; a real camera with no calibration gets no virtual robot, and says so."""
    cfg = rig.cfg
    path = calibration_path(cfg.calibration_root, cfg.name)
    cal = None
    if path.exists():
        try:
            cal = RigCalibration.load(path)
            for w in cal.warnings(cfg.name, {c.name: c.intrinsics for c in rig.cameras}, cfg.calibration.max_age_days):
                log(f"warning: {w}")
        except CalibrationError as exc:
            log(f"warning: {exc}; ignoring it")
            cal = None
    out = {}
    for cam in rig.cameras:
        c = cal.cameras.get(cam.name) if cal is not None else None
        if c is not None and (c.width, c.height) == (cam.intrinsics.width, cam.intrinsics.height):
            out[cam.name] = ViewPose(c.pose, cam.intrinsics, "calibration")
        elif cam.T_base_camera is not None:
            out[cam.name] = ViewPose(np.asarray(cam.T_base_camera), cam.intrinsics, "sim truth")
            if cal is None:
                log(
                    f"note: camera {cam.name!r} has no calibration ({path}); the sim rig uses its true pose. "
                    "Run `collect calibrate cameras` to calibrate it from images."
                )
        else:
            log(f"warning: camera {cam.name!r} has no calibration ({path}): no virtual robot in that view")
    return out


def draw_path(
    img: np.ndarray, points_base: np.ndarray, T_base_camera: np.ndarray, K, color=(255, 200, 60)
) -> np.ndarray:
    """A polyline of base-frame points (the planned tool path) projected into a camera image."""
    from collect.preview.calibration import inv
    from collect.preview.tags import project

    T = inv(np.asarray(T_base_camera, float))
    pc = points_base @ T[:3, :3].T + T[:3, 3]
    front = pc[:, 2] > 0.05
    if front.sum() < 2:
        return img
    uv = project(K, np.eye(4), pc[front])
    out = img.copy()
    pts = np.round(uv).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(out, [pts], False, color, 2, cv2.LINE_AA)
    cv2.circle(out, tuple(pts[-1, 0]), 5, color, -1, cv2.LINE_AA)  # the goal
    return out


def draw_target(img: np.ndarray, pos_base, closure, T_base_camera, K, color=(80, 255, 120)) -> np.ndarray:
    """A cross at the tool target (base frame) and a bar of the hand's closure, over a view."""
    from collect.preview.calibration import inv
    from collect.preview.tags import project

    T = inv(np.asarray(T_base_camera, float))
    pc = T[:3, :3] @ np.asarray(pos_base, float) + T[:3, 3]
    out = img.copy()
    if pc[2] > 0.05:
        u, v = np.round(project(K, np.eye(4), pc[None])[0]).astype(int)
        cv2.drawMarker(out, (int(u), int(v)), color, cv2.MARKER_CROSS, 18, 2, cv2.LINE_AA)
        cv2.circle(out, (int(u), int(v)), 10, color, 1, cv2.LINE_AA)
    if closure is not None:
        h = out.shape[0]
        cv2.rectangle(out, (8, h - 18), (108, h - 8), (90, 90, 90), 1)
        cv2.rectangle(out, (8, h - 18), (8 + int(100 * float(closure)), h - 8), color, -1)
        cv2.putText(out, "hand", (112, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1, cv2.LINE_AA)
    return out


class PreviewService:
    def __init__(
        self,
        geometry,
        cameras: list,
        poses: dict[str, ViewPose],
        cfg,
        status: dict | None = None,
        renderers: dict | None = None,
    ):
        """``renderers``: camera name -> a renderer made beforehand (e.g. RobotRenderProcess, so the
        GL work runs out of this process); without one, a RobotRenderer is made in the thread."""
        self.geometry, self.cameras, self.poses, self.cfg = geometry, cameras, poses, cfg
        self.status = status if status is not None else {}
        self._state: tuple | None = None  # (mode, arm_q, ee_q)
        self._path: np.ndarray | None = None  # the align plan's tool path (N, 3), base frame
        self._target: tuple | None = None  # (tool target (3,), closure) from a virtual input
        self._renderers: dict = dict(renderers or {})
        self._last_frame_count: dict[str, int] = {}
        self.stats = PreviewStats()
        self.latest_jpeg: bytes | None = None
        self.latest_seq = 0
        self.new_frame = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # The loop's side: cheap, never blocks.
    def show(self, mode: str, arm_q, ee_q) -> None:
        self._state = (mode, np.array(arm_q, float), np.array(ee_q, float))

    def show_target(self, pos_base, closure: float | None) -> None:
        """The tool target that keys, a pad or a VR controller ask for, and the hand's closure."""
        self._target = (np.array(pos_base, float), closure)

    def set_path(self, points_base: np.ndarray | None) -> None:
        """The planned tool path of the coming align, drawn over every view during ALIGN."""
        self._path = None if points_base is None else np.asarray(points_base, float)

    def robot_visible(self, mode: str) -> bool:
        return mode in ("PREVIEW", "ALIGN") or (self.cfg.show_in_teleop and mode == "TELEOP")

    def _renderer(self, name: str, K) -> RobotRenderer:
        r = self._renderers.get(name)
        if r is None:
            r = self._renderers[name] = RobotRenderer(
                self.geometry, K.width, K.height, tuple(c / 255 for c in self.cfg.tint_rgb)
            )
        return r

    def compose(self, frames: dict, state: tuple | None) -> np.ndarray:
        """One composited multi-view frame from the cameras' frames and the state to show."""
        mode = state[0] if state is not None else "RESET"
        views = []
        for cam in self.cameras:
            frame = frames.get(cam.name)
            if frame is None or frame.color is None:
                K = cam.intrinsics
                img = np.zeros((K.height, K.width, 3), np.uint8)
                cv2.putText(img, "no frame yet", (20, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (200, 200, 200), 2)
                views.append((cam.name, img))
                continue
            img = frame.color
            vp = self.poses.get(cam.name)
            if vp is not None and state is not None and self.robot_visible(mode):
                t0 = time.perf_counter()
                rendered = self._renderer(cam.name, vp.K).render(state[1], state[2], vp.T_base_camera, vp.K)
                t1 = time.perf_counter()
                depth = frame.depth_m if self.cfg.occlusion else None
                img = composite(img, rendered, depth, self.cfg.opacity, self.cfg.tint_rgb)
                if mode == "ALIGN" and self._path is not None:
                    img = draw_path(img, self._path, vp.T_base_camera, vp.K)
                t2 = time.perf_counter()
                self.stats.render_ms = (self.stats.render_ms + [(t1 - t0) * 1e3])[-100:]
                self.stats.composite_ms = (self.stats.composite_ms + [(t2 - t1) * 1e3])[-100:]
            if vp is not None and self._target is not None and mode in ("PREVIEW", "TELEOP"):
                img = draw_target(img, *self._target, vp.T_base_camera, vp.K)
            views.append((cam.name, img))
        s = self.status
        header = f"{mode}   {s.get('task', '')}   episode {s.get('episode', '-')}   {s.get('elapsed_s', 0.0):6.1f} s"
        if s.get("outcome"):
            header += f"   {s['outcome']}"
        return layout(views, header=header, mode_color=MODE_COLORS.get(mode, (255, 255, 255)))

    def step(self) -> bytes | None:
        frames = {}
        for cam in self.cameras:
            frames[cam.name] = cam.latest
            count, last = cam.frames, self._last_frame_count.get(cam.name)
            if last is not None and count - last > 1:
                self.stats.dropped_frames += count - last - 1
            self._last_frame_count[cam.name] = count
        img = self.compose(frames, self._state)
        ok, jpg = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
        if not ok:
            return None
        with self.new_frame:
            self.latest_jpeg = jpg.tobytes()
            self.latest_seq += 1
            self.new_frame.notify_all()
        self.stats.composited += 1
        self.status["preview_dropped"] = self.stats.dropped_frames
        return self.latest_jpeg

    def _run(self) -> None:
        period = 1.0 / self.cfg.fps
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.step()
            except Exception as exc:  # a broken render must not take the session down
                self.status["preview_error"] = f"{type(exc).__name__}: {exc}"
                self._stop.wait(1.0)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()  # behind: the camera frames meanwhile count as dropped
            else:
                self._stop.wait(delay)
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="preview", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3)
            self._thread = None
