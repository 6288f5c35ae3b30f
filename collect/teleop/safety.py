"""The last step before any robot: joint limits, per-cycle velocity and acceleration limits.

Its output is what is sent and what is logged as 'command sent'. The velocity toward the target is
also capped by sqrt(2 a d), the speed from which the joint can still stop within the remaining
distance d, so a target that stops suddenly does not make the joint overshoot it.
"""

from __future__ import annotations

import numpy as np


class JointSafetyFilter:
    def __init__(self, lower, upper, velocity_limit, acceleration_limit, dt: float):
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        n = self.lower.shape
        self.vmax = np.broadcast_to(np.asarray(velocity_limit, float), n).copy()
        self.amax = np.broadcast_to(np.asarray(acceleration_limit, float), n).copy()
        self.dt = float(dt)
        self.q: np.ndarray | None = None
        self.v = np.zeros(n)
        self.clipped_cycles = 0

    def reset(self, q) -> None:
        """Start from a measured position at rest (episode start, after a hold)."""
        self.q = np.clip(np.asarray(q, float).copy(), self.lower, self.upper)
        self.v = np.zeros_like(self.q)

    def __call__(self, target) -> np.ndarray:
        if self.q is None:
            raise RuntimeError("safety filter used before reset()")
        target = np.asarray(target, float)
        if target.shape != self.q.shape or not np.all(np.isfinite(target)):
            # A malformed target never reaches the robot: hold where the command is.
            self.v = np.zeros_like(self.q)
            self.clipped_cycles += 1
            return self.q.copy()
        goal = np.clip(target, self.lower, self.upper)
        d = goal - self.q
        v_stop = np.sqrt(2.0 * self.amax * np.abs(d))
        v_cap = np.minimum(self.vmax, v_stop)
        v_des = np.clip(d / self.dt, -v_cap, v_cap)
        dv = np.clip(v_des - self.v, -self.amax * self.dt, self.amax * self.dt)
        v = self.v + dv
        q = np.clip(self.q + v * self.dt, self.lower, self.upper)
        if not np.allclose(q, goal):
            self.clipped_cycles += 1
        self.v = (q - self.q) / self.dt
        self.q = q
        return q.copy()
