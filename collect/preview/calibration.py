"""Camera calibration: where each camera is in the robot base frame (T_base_camera).

Fixed camera (eye-to-hand): a tag36h11 tag rides on a bracket at the end effector; the robot goes
through N poses that show the tag to the camera; each pose gives T_base_tool (FK) and T_camera_tag
(pupil-apriltags); OpenCV's hand-eye solver, fed the inverted robot poses as the eye-to-hand case
requires, returns T_base_camera (and the unknown T_tool_tag comes out of the same data).

Floating camera: T_base_camera = T_base_tag * inv(T_camera_tag) from a tag on the table whose base
pose was fixed first from a fixed camera.

The result is one JSON file per rig, ``<calibration_root>/<rig>/cameras.json``, with its date,
the intrinsics it was made with and the reprojection errors. Loading one that is old or does not
match the rig's cameras gives warnings, never a silent wrong overlay.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from collect.messages import CameraIntrinsics
from collect.preview.tags import FAMILY, TagDetection, project


class CalibrationError(RuntimeError):
    pass


def calibration_path(root: str | Path, rig_name: str) -> Path:
    return Path(root) / rig_name / "cameras.json"


def inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error in mm, rotation error in deg)."""
    d = inv(T_true) @ T_est
    return (
        float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1000.0),
        float(np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude())),
    )


def mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_matrix(np.array([t[:3, :3] for t in Ts])).mean().as_matrix()
    T[:3, 3] = np.mean([t[:3, 3] for t in Ts], axis=0)
    return T


def tool_tag_pose(calib) -> np.ndarray:
    """Where the config says the bracket holds the end-effector tag, in the tool frame (the sim
    rig mounts it exactly there; a real rig's is a guess that aims the calibration poses)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", calib.ee_tag_rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = calib.ee_tag_offset_m
    return T


def solve_eye_to_hand(T_base_tool: list[np.ndarray], T_camera_tag: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """T_base_camera and T_tool_tag from paired robot poses and tag detections (>= 3, varied)."""
    import cv2

    if len(T_base_tool) < 3 or len(T_base_tool) != len(T_camera_tag):
        raise CalibrationError(f"hand-eye needs at least 3 paired poses, got {len(T_base_tool)}")
    T_tool_base = [inv(T) for T in T_base_tool]  # eye-to-hand: the solver takes base->gripper
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in T_tool_base],
        [T[:3, 3] for T in T_tool_base],
        [T[:3, :3] for T in T_camera_tag],
        [T[:3, 3] for T in T_camera_tag],
        method=cv2.CALIB_HAND_EYE_PARK,
    )
    T_base_camera = np.eye(4)
    T_base_camera[:3, :3], T_base_camera[:3, 3] = R, np.ravel(t)
    T_tool_tag = mean_pose([inv(Tb) @ T_base_camera @ Tc for Tb, Tc in zip(T_base_tool, T_camera_tag)])
    return T_base_camera, T_tool_tag


def _pose_from(x) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_rotvec(x[:3]).as_matrix(), x[3:6]
    return T


def _pose_vec(T) -> np.ndarray:
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def refine_eye_to_hand(
    K, T_base_tool, detections: list[TagDetection], T_base_camera0: np.ndarray, T_tool_tag0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Joint least-squares refinement of (T_base_camera, T_tool_tag) on the tag corners' pixel
    reprojection error, from the closed-form hand-eye solution. The closed form weighs every
    detected rotation equally; a small tag's rotation is its noisiest part (a degree is common),
    so minimising the error where it is measured, in pixels, is what recovers millimetres."""
    from scipy.optimize import least_squares

    corners = [d.corner_points_tag() for d in detections]

    def residuals(x):
        T_cam_base = inv(_pose_from(x[:6]))
        T_tt = _pose_from(x[6:])
        return np.concatenate(
            [
                (project(K, T_cam_base @ Tb @ T_tt, c) - d.corners_px).ravel()
                for Tb, c, d in zip(T_base_tool, corners, detections)
            ]
        )

    x0 = np.concatenate([_pose_vec(T_base_camera0), _pose_vec(T_tool_tag0)])
    sol = least_squares(residuals, x0, method="lm")
    return _pose_from(sol.x[:6]), _pose_from(sol.x[6:])


def floating_camera_pose(T_base_tag: np.ndarray, T_camera_tag: np.ndarray) -> np.ndarray:
    return T_base_tag @ inv(T_camera_tag)


def reprojection_rms(K, T_base_camera, T_base_tags: list[np.ndarray], detections: list[TagDetection]) -> float:
    """RMS pixel distance between the detected tag corners and the corners predicted by the
    calibration (the camera pose, and the tag pose each observation implies)."""
    errs = []
    T_cam_base = inv(T_base_camera)
    for T_base_tag, det in zip(T_base_tags, detections):
        uv = project(K, T_cam_base @ T_base_tag, det.corner_points_tag())
        errs.append(np.sum((uv - det.corners_px) ** 2, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(errs)))) if errs else float("nan")


@dataclass
class CameraCalibration:
    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    T_base_camera: list  # 4x4 nested list
    method: str  # "eye_to_hand" | "floating"
    reprojection_rms_px: float
    views: int

    @property
    def pose(self) -> np.ndarray:
        return np.asarray(self.T_base_camera, float)

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)


@dataclass
class RigCalibration:
    rig: str
    created: str  # ISO 8601, UTC
    tag_family: str
    tag_size_m: float
    cameras: dict[str, CameraCalibration] = field(default_factory=dict)
    T_base_table_tag: list | None = None
    T_tool_tag: list | None = None

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        data = asdict(self)
        tmp.write_text(json.dumps(data, indent=1))
        tmp.replace(path)  # a crash mid-write never leaves half a calibration
        return path

    @classmethod
    def load(cls, path: str | Path) -> RigCalibration:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
            cams = {k: CameraCalibration(**v) for k, v in data.pop("cameras").items()}
            cal = cls(cameras=cams, **data)
            for c in cams.values():
                if np.asarray(c.T_base_camera, float).shape != (4, 4):
                    raise ValueError(f"camera {c.name}: T_base_camera is not 4x4")
        except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
            raise CalibrationError(f"{path}: not a camera calibration file ({type(exc).__name__}: {exc})") from None
        return cal

    def warnings(
        self, rig_name: str, cameras: dict[str, CameraIntrinsics], max_age_days: float, now: dt.datetime | None = None
    ) -> list[str]:
        """What makes this calibration doubtful for the rig as configured now."""
        out = []
        now = now or dt.datetime.now(dt.UTC)
        try:
            age = (now - dt.datetime.fromisoformat(self.created)).total_seconds() / 86400.0
        except ValueError:
            age = float("inf")
        if age > max_age_days:
            out.append(
                f"camera calibration is {age:.0f} days old (made {self.created}); "
                "run `collect calibrate cameras` if a camera or the robot moved"
            )
        if self.rig != rig_name:
            out.append(f"camera calibration was made for rig {self.rig!r}, not {rig_name!r}")
        for name, K in cameras.items():
            c = self.cameras.get(name)
            if c is None:
                out.append(f"camera {name!r} has no calibration: its preview is off")
                continue
            if (c.width, c.height) != (K.width, K.height):
                out.append(f"camera {name!r} was calibrated at {c.width}x{c.height}, runs at {K.width}x{K.height}")
            elif abs(c.fx - K.fx) > 0.01 * K.fx or abs(c.cx - K.cx) > 0.01 * K.width:
                out.append(f"camera {name!r}: intrinsics changed since calibration (fx {c.fx:.1f} -> {K.fx:.1f})")
        return out


def new_calibration(rig: str, tag_size_m: float) -> RigCalibration:
    return RigCalibration(rig, dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), FAMILY, tag_size_m)


def camera_entry(
    name: str, K: CameraIntrinsics, T: np.ndarray, method: str, rms: float, views: int
) -> CameraCalibration:
    return CameraCalibration(
        name, K.width, K.height, K.fx, K.fy, K.cx, K.cy, np.round(T, 9).tolist(), method, round(rms, 4), views
    )
