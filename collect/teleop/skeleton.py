"""SMPL-X skeleton: the 55-joint tree, rest offsets and forward kinematics.

Joint order and parents are SMPL-X's (collect/smplx.py). Rest positions are approximate
neutral-body values in SMPL-X model space (y up, facing +z, x to the body's left); the arm and hand
offsets are the published ones, the right side mirrors the left. A per-operator JSON/TOML file
can override any joint's rest offset. The model weights are not needed and never loaded.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from collect.smplx import JOINT_INDEX, JOINT_NAMES, PARENTS  # noqa: F401  (re-exported)


def _fwd_left_up_to_smplx(v):
    """The facts give arm offsets as (x forward, y left, z up); SMPL-X axes are (left, up, fwd)."""
    x, y, z = v
    return np.array([y, z, x])


def _rest_positions() -> np.ndarray:
    """Approximate rest joint positions of a neutral body, SMPL-X model space (m)."""
    p = np.zeros((55, 3))
    body = {
        "pelvis": (0.003, -0.351, 0.012),
        "left_hip": (0.061, -0.444, -0.014),
        "spine1": (0.004, -0.239, -0.025),
        "left_knee": (0.109, -0.826, -0.005),
        "spine2": (0.008, -0.105, 0.000),
        "left_ankle": (0.072, -1.226, -0.044),
        "spine3": (0.006, -0.048, 0.025),
        "left_foot": (0.121, -1.282, 0.083),
        "neck": (0.000, 0.170, -0.012),
        "left_collar": (0.076, 0.078, -0.006),
        "head": (0.005, 0.327, 0.036),
        "left_shoulder": (0.170, 0.122, -0.018),
        "jaw": (0.002, 0.280, 0.050),
        "left_eye_smplhf": (0.031, 0.360, 0.070),
    }
    for name, xyz in body.items():
        p[JOINT_INDEX[name]] = xyz
    offsets_left = {  # facts/smplx.md, (fwd, left, up)
        "left_elbow": ("left_shoulder", (-0.0425, 0.2541, -0.0722)),
        "left_wrist": ("left_elbow", (-0.0025, 0.252, 0.0232)),
        "left_index1": ("left_wrist", (0.0194, 0.1019, -0.0087)),
        "left_middle1": ("left_wrist", (-0.004, 0.1094, -0.0063)),
        "left_ring1": ("left_wrist", (-0.0273, 0.0974, -0.0093)),
        "left_pinky1": ("left_wrist", (-0.0437, 0.084, -0.0145)),
        "left_thumb1": ("left_wrist", (0.0256, 0.0406, -0.018)),
    }
    for name, (parent, off) in offsets_left.items():
        p[JOINT_INDEX[name]] = p[JOINT_INDEX[parent]] + _fwd_left_up_to_smplx(off)
    # Phalanges: ~3 cm then ~2.5 cm, continuing along the wrist -> knuckle direction.
    for finger in ("index", "middle", "pinky", "ring", "thumb"):
        base = p[JOINT_INDEX[f"left_{finger}1"]]
        d = base - p[JOINT_INDEX["left_wrist"]]
        d /= np.linalg.norm(d)
        p[JOINT_INDEX[f"left_{finger}2"]] = base + 0.03 * d
        p[JOINT_INDEX[f"left_{finger}3"]] = base + 0.055 * d
    # Mirror every left joint to the right (negate x).
    for i, name in enumerate(JOINT_NAMES):
        if name.startswith("left_"):
            j = JOINT_INDEX["right_" + name[5:]]
            p[j] = p[i] * np.array([-1.0, 1.0, 1.0])
    return p


REST_POSITIONS = _rest_positions()


class Skeleton:
    """Forward kinematics of the SMPL-X tree from local rotations and root translation."""

    def __init__(self, rest_positions: np.ndarray | None = None):
        rest = REST_POSITIONS.copy() if rest_positions is None else np.asarray(rest_positions, float)
        if rest.shape != (55, 3):
            raise ValueError(f"rest positions must be (55, 3), got {rest.shape}")
        self.rest = rest
        self.offsets = np.array([rest[i] - (rest[PARENTS[i]] if PARENTS[i] >= 0 else 0.0) for i in range(55)])
        # World frame of the paper: the midpoint between the feet, axes of SMPL-X.
        feet = (rest[JOINT_INDEX["left_foot"]] + rest[JOINT_INDEX["right_foot"]]) / 2
        self.world_origin = np.array([feet[0], feet[1], feet[2]])
        self._chains: dict[int, list[int]] = {}

    @classmethod
    def from_file(cls, path: str | Path) -> Skeleton:
        """Per-operator override: {"offsets": {"right_elbow": [x, y, z], ...}} (JSON or TOML),
        offsets from the parent joint in SMPL-X model space (m)."""
        path = Path(path)
        raw = path.read_bytes()
        data = tomllib.loads(raw.decode()) if path.suffix == ".toml" else json.loads(raw)
        sk = cls()
        rest = sk.rest.copy()
        for name, off in data.get("offsets", {}).items():
            if name not in JOINT_INDEX:
                raise ValueError(f"{path}: offsets.{name}: expected an SMPL-X joint name")
            off = np.asarray(off, float)
            if off.shape != (3,) or not np.all(np.isfinite(off)):
                raise ValueError(f"{path}: offsets.{name} = {off.tolist()}: expected 3 finite numbers")
            i = JOINT_INDEX[name]
            delta = (rest[PARENTS[i]] + off) - rest[i] if PARENTS[i] >= 0 else off - rest[i]
            # Move the joint and everything below it, so the children keep their own offsets.
            for j in range(55):
                if j == i or i in sk.chain(j):
                    rest[j] += delta
        return cls(rest)

    def chain(self, joint: int) -> list[int]:
        """Joint indices from the root to ``joint``, inclusive."""
        if joint not in self._chains:
            c, j = [], joint
            while j >= 0:
                c.append(j)
                j = PARENTS[j]
            self._chains[joint] = c[::-1]
        return self._chains[joint]

    def forward(self, local_rotvec: np.ndarray, root_trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global rotations (55, 3, 3) and positions (55, 3) in model space."""
        local = Rotation.from_rotvec(np.asarray(local_rotvec, float).reshape(55, 3)).as_matrix()
        R = np.empty((55, 3, 3))
        P = np.empty((55, 3))
        for i in range(55):
            pi = PARENTS[i]
            if pi < 0:
                R[i] = local[i]
                P[i] = self.rest[i] + root_trans
            else:
                R[i] = R[pi] @ local[i]
                P[i] = P[pi] + R[pi] @ self.offsets[i]
        return R, P

    def joint_pose(
        self, local_rotvec: np.ndarray, root_trans: np.ndarray, joint: int | str
    ) -> tuple[np.ndarray, np.ndarray]:
        """Global (position, rotation) of one joint in the world frame (feet midpoint), computed
        along its chain only: the per-frame teleop path needs the wrist, not all 55 joints."""
        j = JOINT_INDEX[joint] if isinstance(joint, str) else joint
        chain = self.chain(j)
        rv = np.asarray(local_rotvec, float).reshape(55, 3)[chain]
        local = Rotation.from_rotvec(rv).as_matrix()
        R = local[0]
        p = self.rest[chain[0]] + np.asarray(root_trans, float)
        for k in range(1, len(chain)):
            p = p + R @ self.offsets[chain[k]]
            R = R @ local[k]
        return p - self.world_origin, R
