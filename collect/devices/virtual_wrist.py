"""A wrist pose for input devices that are not a mocap suit: keys, a gamepad, a VR controller.

Keys and sticks give velocities; ``VirtualWrist`` integrates them into a tool target (a displacement
from the start in the robot base frame, and an absolute tool rotation) and hands the teleop
pipeline the human wrist pose that the wrist mapping turns back into that target. So these sources
go through the same relative-position / absolute-orientation mapping, re-anchoring, IK and safety
chain as the suit. A VR controller's pose is a wrist pose already: ``xr_to_smplx`` converts WebXR's
frame to SMPL-X model space.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Where the virtual wrist starts, SMPL-X model space (m): only differences of it reach the robot.
WRIST_START = np.array([-0.25, 1.05, 0.30])
# WebXR's reference space: x right, y up, z toward the user (facing -z). SMPL-X model space: x to
# the body's left, y up, z forward. A half turn about y maps one onto the other.
XR_TO_SMPLX = np.diag([-1.0, 1.0, -1.0])

# Keys of the viewer page (KeyboardEvent.key) -> (axis, sign). Axes: move right/forward/up, turn
# pitch/yaw/roll (about the view's right, the base's up, the view's forward), grip.
KEY_AXES = {
    "ArrowRight": ("move", 0, 1.0),
    "ArrowLeft": ("move", 0, -1.0),
    "ArrowUp": ("move", 1, 1.0),
    "ArrowDown": ("move", 1, -1.0),
    "PageUp": ("move", 2, 1.0),
    "e": ("move", 2, 1.0),
    "PageDown": ("move", 2, -1.0),
    "d": ("move", 2, -1.0),
    "i": ("turn", 0, 1.0),
    "k": ("turn", 0, -1.0),
    "j": ("turn", 1, 1.0),
    "l": ("turn", 1, -1.0),
    "u": ("turn", 2, -1.0),
    "o": ("turn", 2, 1.0),
    "g": ("grip", 0, 1.0),
    "h": ("grip", 0, -1.0),
}
SPEED_KEYS = {"1": 0, "2": 1, "3": 2}


def key_axes(held) -> tuple[np.ndarray, np.ndarray, float]:
    """(move (3,), turn (3,), grip rate) in -1..1 from the keys held (unknown keys are ignored)."""
    move, turn, grip = np.zeros(3), np.zeros(3), np.zeros(1)
    for key in held:
        hit = KEY_AXES.get(key) or KEY_AXES.get(str(key).lower() if len(str(key)) == 1 else key)
        if hit is not None:
            {"move": move, "turn": turn, "grip": grip}[hit[0]][hit[1]] += hit[2]
    return np.clip(move, -1, 1), np.clip(turn, -1, 1), float(np.clip(grip[0], -1, 1))


def dead_zone(v, zone: float) -> np.ndarray:
    """Stick values inside ``zone`` read 0; outside, rescaled so that full deflection is still 1."""
    v = np.asarray(v, float)
    mag = np.abs(v)
    return np.where(mag <= zone, 0.0, np.sign(v) * (mag - zone) / max(1e-9, 1.0 - zone))


def pad_axes(axes, buttons, zone: float) -> tuple[np.ndarray, np.ndarray, float | None]:
    """A gamepad in the standard layout (the browser's Gamepad API "standard" mapping; the evdev
    pad maps to it) -> (move, turn, closure). Left stick: move right/forward; right stick: up/down
    (y) and yaw (x); bumpers: roll; d-pad up/down: pitch; right trigger: the hand's closure."""
    a = dead_zone(list(axes[:4]) + [0.0] * (4 - len(axes[:4])), zone)
    b = list(buttons) + [0.0] * max(0, 16 - len(buttons))
    move = np.array([a[0], -a[1], -a[3]])
    turn = np.array([b[12] - b[13], -a[2], b[5] - b[4]])
    return np.clip(move, -1, 1), np.clip(turn, -1, 1), float(np.clip(b[7], 0.0, 1.0))


def view_axes(T_base_camera: np.ndarray | None) -> np.ndarray:
    """(3, 3): the columns are the base-frame directions of "right", "forward" and "up" as a person
    looking through this camera sees them. Right and forward lie on the table (horizontal); for a
    camera looking straight down, forward is the image's up. None: the base frame's own axes."""
    if T_base_camera is None:
        return np.eye(3)
    R = np.asarray(T_base_camera, float)[:3, :3]
    up = np.array([0.0, 0.0, 1.0])
    right = R[:, 0] - up * R[2, 0]
    if np.linalg.norm(right) < 1e-6:
        right = np.array([0.0, -1.0, 0.0])
    right /= np.linalg.norm(right)
    forward = np.cross(up, right)  # away from the viewer, on the table
    return np.stack([right, forward, up], axis=1)


class VirtualWrist:
    """Integrates velocity commands into a tool target and gives the wrist pose that maps to it."""

    def __init__(self, mapper, tool_rotation: np.ndarray, reach_m: float = 0.8):
        """``mapper``: the rig's wrist mapping (its ``human_rotation_for`` and
        ``human_displacement_for`` invert it), handed in so that devices never import teleop."""
        self.mapper, self.reach_m = mapper, reach_m
        self.R_start = np.asarray(tool_rotation, float).copy()
        self.axes = np.eye(3)
        self.reset()

    def reset(self) -> None:
        """Back to the start: no displacement, the home tool rotation, the hand open."""
        self.dp = np.zeros(3)
        self.R_tool = self.R_start.copy()
        self.closure = 0.0

    def integrate(self, move, turn, dt_s: float, speed_m_s: float, rot_speed_rad_s: float) -> None:
        """``move`` (right, forward, up) and ``turn`` (pitch, yaw, roll) in -1..1, held for ``dt_s``."""
        if dt_s <= 0:
            return
        dp = self.dp + self.axes @ (np.asarray(move, float) * speed_m_s * dt_s)
        n = np.linalg.norm(dp)
        self.dp = dp if n <= self.reach_m else dp * (self.reach_m / n)
        # turn = (pitch, yaw, roll): about the view's right, the up axis and the view's forward.
        w = self.axes[:, [0, 2, 1]] @ (np.asarray(turn, float) * rot_speed_rad_s * dt_s)
        if np.any(w):
            self.R_tool = Rotation.from_rotvec(w).as_matrix() @ self.R_tool  # about base-frame axes

    def wrist_pose(self) -> np.ndarray:
        """(4, 4) the human wrist pose (SMPL-X model space) that the wrist mapping maps to the target."""
        T = np.eye(4)
        T[:3, :3] = self.mapper.human_rotation_for(self.R_tool)
        T[:3, 3] = WRIST_START + self.mapper.human_displacement_for(self.dp)
        return T


def xr_to_smplx(position, quat_xyzw, grip_to_wrist_rpy_deg=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) a WebXR grip pose (reference space, right-handed, y up, -z ahead) as the wrist's pose
    in SMPL-X model space; ``grip_to_wrist_rpy_deg`` is the fixed rotation from the controller's
    grip frame to the operator's wrist frame."""
    R_xr = Rotation.from_quat(np.asarray(quat_xyzw, float)).as_matrix()
    T = np.eye(4)
    R_grip_wrist = Rotation.from_euler("xyz", grip_to_wrist_rpy_deg, degrees=True).as_matrix()
    T[:3, :3] = XR_TO_SMPLX @ R_xr @ XR_TO_SMPLX.T @ R_grip_wrist
    T[:3, 3] = XR_TO_SMPLX @ np.asarray(position, float)
    return T
