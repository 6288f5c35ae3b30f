"""The plain dataclasses that flow between the stages (devices -> teleop -> modes -> robots -> log).

Every message carries ``t_ns``, the rig clock's monotonic time (ordering, rates, latencies).
Wall-clock time is attached once per episode by the log, which turns clock time into MCAP log time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SMPLX_NUM_JOINTS = 55
UDCAP_NUM_VALUES = 28


@dataclass
class BodyFrame:
    """One SMPL-X body frame: local joint rotations (axis-angle, rad) and root translation (m)."""

    t_ns: int
    local_rotvec: np.ndarray  # (55, 3), relative to the parent joint
    root_trans: np.ndarray  # (3,), model space (y up)
    seq: int = 0
    # A tracked wrist instead of a skeleton (keys, gamepad, VR controller): its 4x4 pose in model
    # space. None: the wrist comes from the joint rotations by forward kinematics.
    wrist: np.ndarray | None = None


@dataclass
class GloveFrame:
    """One glove frame: the 28 UDCAP values of one hand, in degrees (see facts/devices.md)."""

    t_ns: int
    values_deg: np.ndarray  # (28,)
    side: str = "right"
    seq: int = 0
    closure: float | None = None  # a hand closure 0..1 (keys, triggers) instead of glove angles


@dataclass(frozen=True)
class PedalEvent:
    """A pedal switch changed. ``switch`` 0 is the preview switch on every layout."""

    t_ns: int
    switch: int
    pressed: bool


@dataclass
class CameraFrame:
    t_ns: int
    camera: str
    color: np.ndarray | None = None  # (H, W, 3) uint8 RGB
    depth_m: np.ndarray | None = None  # (H, W) float32, aligned to color
    jpeg: bytes | None = None  # already encoded, when the source encodes


@dataclass(frozen=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


@dataclass
class RobotState:
    t_ns: int
    arm_q: np.ndarray
    ee_q: np.ndarray  # end-effector joints (16 for LEAP, 1 for gripper/vacuum)
    ok: bool = True
    error: str = ""


@dataclass
class Command:
    """Joint targets for the arm and the end effector."""

    t_ns: int
    arm_q: np.ndarray
    ee_q: np.ndarray
    info: dict = field(default_factory=dict)
