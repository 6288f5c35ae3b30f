"""Operator wrist -> robot end-effector pose: relative position, absolute orientation.

    p_e(t) = p_e(0) + S R_bh (p_w(t) - p_w(0))
    R_e(t) = R_bh R_w(t) R_wt

R_bh is the human world frame (feet midpoint, SMPL-X axes) seen from the robot base, R_wt the fixed
rotation from the human wrist frame to the tool frame; both come from config as roll/pitch/yaw in
degrees. ``anchor`` re-takes p_w(0) and p_e(0) when teleop (re)starts, so that the robot does not
jump when the operator has moved during preview or align.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from collect.config import MappingConfig


def rpy_deg_to_matrix(rpy_deg) -> np.ndarray:
    return Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()


class WristMapper:
    def __init__(self, cfg: MappingConfig):
        self.scale = cfg.scale
        self.R_bh = rpy_deg_to_matrix(cfg.human_to_robot_rpy_deg)
        self.R_wt = rpy_deg_to_matrix(cfg.wrist_to_tool_rpy_deg)
        self.lowpass_hz = cfg.lowpass_hz
        self.p_w0: np.ndarray | None = None
        self.p_e0: np.ndarray | None = None
        self._filtered: np.ndarray | None = None
        self._last_t_ns: int | None = None

    @property
    def anchored(self) -> bool:
        return self.p_w0 is not None

    def reset(self) -> None:
        """Forget the anchors (a new episode starts from a new pose)."""
        self.p_w0 = self.p_e0 = self._filtered = self._last_t_ns = None

    def anchor(self, p_w: np.ndarray, p_e: np.ndarray) -> None:
        self.p_w0 = np.array(p_w, float)
        self.p_e0 = np.array(p_e, float)
        self._filtered = self.p_w0.copy()

    def _filter(self, p_w: np.ndarray, t_ns: int | None) -> np.ndarray:
        if self.lowpass_hz <= 0 or t_ns is None or self._last_t_ns is None or self._filtered is None:
            self._filtered = np.array(p_w, float)
        else:
            dt = max(0.0, (t_ns - self._last_t_ns) / 1e9)
            alpha = 1.0 - math.exp(-2 * math.pi * self.lowpass_hz * dt)
            self._filtered = self._filtered + alpha * (p_w - self._filtered)
        self._last_t_ns = t_ns
        return self._filtered

    def map(self, p_w: np.ndarray, R_w: np.ndarray, t_ns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        if not self.anchored:
            raise RuntimeError("wrist mapping used before anchor()")
        p = self._filter(np.asarray(p_w, float), t_ns)
        p_e = self.p_e0 + self.scale * (self.R_bh @ (p - self.p_w0))
        R_e = self.R_bh @ np.asarray(R_w, float) @ self.R_wt
        return p_e, R_e

    def human_rotation_for(self, R_e: np.ndarray) -> np.ndarray:
        """The wrist rotation R_w that maps to tool rotation R_e (used by the scripted operator)."""
        return self.R_bh.T @ R_e @ self.R_wt.T

    def human_displacement_for(self, dp_e: np.ndarray) -> np.ndarray:
        return self.R_bh.T @ np.asarray(dp_e, float) / self.scale
