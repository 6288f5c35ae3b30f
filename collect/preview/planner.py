"""Align planner: OMPL (RRT-Connect + path simplification) over an exact collision check, toppra time
parameterisation within the arm's velocity and acceleration limits.

This is what mplib wraps, without mplib (its newest release needs numpy < 2). The validity check is
injected (the rig builds it from the robot model: pinocchio + coal, self-collision and table), so
the preview package never imports a robot driver. Same interface as the backbone's
``JointInterpolationPlanner``: ``plan(arm_from, arm_to, ee_from, ee_to)`` returns a trajectory with
``duration_s``, ``sample(t)`` and ``waypoints()``, or raises ``PlanningError`` with a reason.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from collect.preview.align import PEAK_VEL, PlanningError, checked_request, min_jerk


@dataclass
class TimedTrajectory:
    arm: object  # toppra trajectory (callable) or a piecewise min-jerk fallback
    ee_from: np.ndarray
    ee_to: np.ndarray
    arm_duration_s: float
    duration_s: float
    path: np.ndarray  # the planned joint-space waypoints
    arm_to: np.ndarray
    timings: dict = field(default_factory=dict)
    planner: str = "ompl-rrtconnect+toppra"

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        ta = min(max(t_s, 0.0), self.arm_duration_s)
        qa = np.asarray(self.arm(ta), float) if ta < self.arm_duration_s else self.arm_to.copy()
        s = min_jerk(t_s / self.duration_s) if self.duration_s > 0 else 1.0
        return qa, self.ee_from + s * (self.ee_to - self.ee_from)

    def waypoints(self, n: int = 30) -> list[list[float]]:
        return [self.sample(self.duration_s * i / (n - 1))[0].tolist() for i in range(n)]


class _PiecewiseMinJerk:
    """Stop-and-go along straight joint-space segments (each one validated by the planner)."""

    def __init__(self, path, vmax, amax):
        self.path = np.asarray(path, float)
        d = np.abs(np.diff(self.path, axis=0)).max(axis=1)
        self.durs = np.maximum(PEAK_VEL * d / vmax, np.sqrt(5.7735 * d / amax)) * 1.05
        self.starts = np.concatenate([[0.0], np.cumsum(self.durs)])
        self.duration = float(self.starts[-1])

    def __call__(self, t):
        i = int(np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.durs) - 1))
        u = (t - self.starts[i]) / self.durs[i] if self.durs[i] > 0 else 1.0
        return self.path[i] + min_jerk(u) * (self.path[i + 1] - self.path[i])


class OmplPlanner:
    def __init__(
        self,
        is_valid,
        why_invalid,
        lower,
        upper,
        velocity_limit: float,
        acceleration_limit: float,
        ee_velocity_limit: float,
        timeout_s: float = 1.0,
        resolution: float = 0.01,
        check_dt: float = 0.01,
        simplify_s: float = 0.2,
    ):
        self.is_valid, self.why_invalid = is_valid, why_invalid
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.vmax, self.amax, self.ee_vmax = float(velocity_limit), float(acceleration_limit), float(ee_velocity_limit)
        self.timeout_s, self.resolution, self.check_dt, self.simplify_s = timeout_s, resolution, check_dt, simplify_s

    # -- geometry --------------------------------------------------------------------------------
    def _segment_valid(self, a, b) -> bool:
        n = int(np.ceil(np.abs(b - a).max() / self.resolution)) + 1
        return all(self.is_valid(a + (b - a) * u) for u in np.linspace(0.0, 1.0, n))

    def _search(self, start, goal) -> np.ndarray:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_WARN)
        space = ob.RealVectorStateSpace(len(start))
        bounds = ob.RealVectorBounds(len(start))
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper)):
            bounds.setLow(i, float(lo))
            bounds.setHigh(i, float(hi))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        n = len(start)
        ss.setStateValidityChecker(lambda s: self.is_valid(np.array([s[i] for i in range(n)])))
        # Motion checks every `resolution` rad; OMPL takes it as a fraction of the space's extent.
        ss.getSpaceInformation().setStateValidityCheckingResolution(self.resolution / space.getMaximumExtent())
        s0, s1 = space.allocState(), space.allocState()
        for i in range(n):
            s0[i], s1[i] = float(start[i]), float(goal[i])
        ss.setStartAndGoalStates(s0, s1)
        ss.setPlanner(og.RRTConnect(ss.getSpaceInformation()))
        solved = ss.solve(self.timeout_s)
        if not ss.haveExactSolutionPath():
            raise PlanningError(f"no collision-free path found in {self.timeout_s:g} s ({solved})")
        ss.simplifySolution(self.simplify_s)
        path = ss.getSolutionPath()
        return np.array([[st[i] for i in range(n)] for st in path.getStates()])

    def warm_up(self) -> None:
        """Import and first-call costs (toppra's first trajectory takes ~0.6 s here) are paid at
        start-up, not at the operator's first align."""
        from ompl import base as ob  # noqa: F401

        mid = (np.clip(self.lower, -1, 1) + np.clip(self.upper, -1, 1)) / 2
        self._time(np.array([mid, mid + 0.1]))

    # -- timing -----------------------------------------------------------------------------------
    def _time(self, path: np.ndarray):
        import toppra as ta
        import toppra.algorithm as algo
        import toppra.constraint as constraint

        n = path.shape[1]
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        ss = np.concatenate([[0.0], np.cumsum(seg)])
        ss /= ss[-1]
        spline = ta.SplineInterpolator(ss, path)  # fitted to the raw waypoints (no resampling)
        vlim = np.tile([-self.vmax, self.vmax], (n, 1))
        alim = np.tile([-self.amax, self.amax], (n, 1))
        inst = algo.TOPPRA(
            [constraint.JointVelocityConstraint(vlim), constraint.JointAccelerationConstraint(alim)],
            spline,
            parametrizer="ParametrizeConstAccel",
        )
        traj = inst.compute_trajectory()
        if traj is None:
            return None
        return traj

    def _timed_ok(self, f, duration: float) -> bool:
        ts = np.arange(0.0, duration, self.check_dt)
        qs = np.array([f(t) for t in ts] + [f(duration)])
        if np.any(qs < self.lower - 1e-6) or np.any(qs > self.upper + 1e-6):
            return False
        v = np.diff(qs, axis=0) / self.check_dt
        if np.any(np.abs(v) > self.vmax * 1.02):
            return False
        acc = np.diff(v, axis=0) / self.check_dt
        if len(acc) and np.any(np.abs(acc) > self.amax * 1.05):  # toppra's spline fit overshoot guard
            return False
        return all(self.is_valid(q) for q in qs)

    def plan(self, arm_from, arm_to, ee_from, ee_to) -> TimedTrajectory:
        t0 = time.perf_counter()
        a, b, ee_from, ee_to = checked_request(arm_from, arm_to, ee_from, ee_to, self.lower, self.upper)
        if not self.is_valid(b):
            raise PlanningError(f"goal in collision: {self.why_invalid(b)}")
        if not self.is_valid(a):
            raise PlanningError(f"start in collision: {self.why_invalid(a)}")
        if np.abs(b - a).max() < 1e-6:
            path = np.array([a, b])
        elif self._segment_valid(a, b):
            path = np.array([a, b])  # the straight joint-space line is free: no search needed
        else:
            path = self._search(a, b)
        t1 = time.perf_counter()
        planner = "ompl-rrtconnect+toppra" if len(path) > 2 else "direct+toppra"
        arm = None
        if len(path) >= 2 and np.abs(b - a).max() >= 1e-6:
            traj = self._time(path)
            if traj is not None and self._timed_ok(traj, traj.duration):
                arm, arm_duration = traj, float(traj.duration)
        if arm is None:  # toppra's spline left the checked path: stop and go along it instead
            pw = _PiecewiseMinJerk(path, self.vmax, self.amax)
            arm, arm_duration = pw, pw.duration
            planner = planner.replace("toppra", "piecewise-min-jerk")
        t2 = time.perf_counter()
        ee_duration = PEAK_VEL * float(np.abs(ee_to - ee_from).max(initial=0.0)) / self.ee_vmax * 1.05
        duration = max(arm_duration, ee_duration)
        return TimedTrajectory(
            arm,
            ee_from,
            ee_to,
            arm_duration,
            duration,
            path,
            b,
            {"search_ms": (t1 - t0) * 1e3, "timing_ms": (t2 - t1) * 1e3},
            planner,
        )
