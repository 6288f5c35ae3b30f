"""Align: move the real robot to the last preview configuration.

The ``Planner`` and ``Trajectory`` interfaces the loop relies on, and the simplest planner behind
them: a minimum-jerk joint-space interpolation timed so that no joint exceeds its velocity or
acceleration limit, with no collision check (``[arm] planner = "joint"``). The default planner is
``collect.preview.planner.OmplPlanner`` (OMPL over the exact collision check, toppra timing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

# Minimum-jerk profile s(u) = 10u^3 - 15u^4 + 6u^5: peak ds/du = 1.875, peak d2s/du2 = 5.7735.
PEAK_VEL = 1.875
PEAK_ACC = 5.7735


def min_jerk(u: float) -> float:
    u = min(1.0, max(0.0, u))
    return u**3 * (10 - 15 * u + 6 * u * u)


class Trajectory(Protocol):
    duration_s: float
    arm_to: np.ndarray  # the goal: the loop checks arrival against it
    planner: str  # which planner made it (logged on /align/trajectory)
    timings: dict  # its planning times in ms, by stage

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(arm q, end-effector q) at t_s seconds after the align started."""

    def waypoints(self, n: int = 20) -> list[list[float]]: ...


class Planner(Protocol):
    def plan(self, arm_from, arm_to, ee_from, ee_to) -> Trajectory:
        """A timed path from the robot's q to the preview's; PlanningError when there is none."""


@dataclass
class JointTrajectory:
    arm_from: np.ndarray
    arm_to: np.ndarray
    ee_from: np.ndarray
    ee_to: np.ndarray
    duration_s: float
    planner: str = "joint-interpolation"
    timings: dict = field(default_factory=dict)

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        s = min_jerk(t_s / self.duration_s) if self.duration_s > 0 else 1.0
        return (self.arm_from + s * (self.arm_to - self.arm_from), self.ee_from + s * (self.ee_to - self.ee_from))

    def waypoints(self, n: int = 20) -> list[list[float]]:
        return [self.sample(self.duration_s * i / (n - 1))[0].tolist() for i in range(n)]


class PlanningError(RuntimeError):
    pass


def checked_request(
    arm_from, arm_to, ee_from, ee_to, lower, upper
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The plan request as float arrays, or PlanningError when the goal is not finite or is
    outside the joint limits (every planner refuses those the same way)."""
    arm_from, arm_to = np.asarray(arm_from, float), np.asarray(arm_to, float)
    ee_from, ee_to = np.asarray(ee_from, float), np.asarray(ee_to, float)
    if not (np.all(np.isfinite(arm_to)) and np.all(np.isfinite(ee_to))):
        raise PlanningError("goal is not finite")
    if np.any(arm_to < lower - 1e-9) or np.any(arm_to > upper + 1e-9):
        raise PlanningError("goal outside the joint limits")
    return arm_from, arm_to, ee_from, ee_to


class JointInterpolationPlanner:
    def __init__(self, arm_vmax, arm_amax, ee_vmax, lower, upper, margin: float = 1.05):
        self.arm_vmax, self.arm_amax, self.ee_vmax = arm_vmax, arm_amax, ee_vmax
        self.lower, self.upper, self.margin = np.asarray(lower), np.asarray(upper), margin

    def plan(self, arm_from, arm_to, ee_from, ee_to) -> JointTrajectory:
        arm_from, arm_to, ee_from, ee_to = checked_request(arm_from, arm_to, ee_from, ee_to, self.lower, self.upper)
        d = np.abs(arm_to - arm_from)
        t_vel = PEAK_VEL * d.max(initial=0.0) / np.min(self.arm_vmax)
        t_acc = np.sqrt(PEAK_ACC * d.max(initial=0.0) / np.min(self.arm_amax))
        t_ee = PEAK_VEL * np.abs(ee_to - ee_from).max(initial=0.0) / self.ee_vmax
        duration = self.margin * max(t_vel, t_acc, t_ee)
        return JointTrajectory(arm_from, arm_to, ee_from, ee_to, float(duration))
