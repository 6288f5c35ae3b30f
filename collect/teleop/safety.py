"""The last step before any robot: joint limits, per-cycle velocity and acceleration limits.

Its output is what is sent and what is logged as 'command sent'. The velocity toward the target is
also capped by sqrt(2 a d), the speed from which the joint can still stop within the remaining
distance d, so a target that stops suddenly does not make the joint overshoot it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

# The end effector's acceleration limit as a multiple of its velocity limit (1/s: from rest to full
# speed in 1/20 s), as the rig sets it.
EE_ACCELERATION_PER_VELOCITY = 20.0


class JointSafetyFilter:
    def __init__(self, lower, upper, velocity_limit, acceleration_limit, dt: float):
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        n = self.lower.shape
        self.vmax = np.broadcast_to(np.asarray(velocity_limit, float), n).copy()
        self.amax = np.broadcast_to(np.asarray(acceleration_limit, float), n).copy()
        self.dt = float(dt)
        # The per-cycle constants, computed once (the same values, in the same order of operations,
        # as written out in __call__'s comments: the results are bit for bit those).
        adt = self.amax * self.dt
        self._adt, self._neg_adt, self._neg_vmax = adt, -adt, -self.vmax
        self._stop_c0, self._stop_c1, self._stop_c2 = adt * adt / 4, 2.0 * self.amax, adt / 2
        self.q: np.ndarray | None = None
        self.v = np.zeros(n)
        self.clipped_cycles = 0

    def reset(self, q) -> None:
        """Start from a measured position at rest (episode start, after a hold)."""
        self.q = np.clip(np.asarray(q, float).copy(), self.lower, self.upper)
        self.v = np.zeros_like(self.q)

    def __call__(self, target) -> np.ndarray:
        # Runs every cycle for every limb: few numpy calls (np.minimum/np.maximum, not np.clip or np.allclose).
        if self.q is None:
            raise RuntimeError("safety filter used before reset()")
        target = np.asarray(target, float)
        if target.shape != self.q.shape or not np.isfinite(target).all():
            # A malformed target never reaches the robot: brake to a hold where the command is.
            self.clipped_cycles += 1
            target = self.q
        lower, upper, vmax, dt = self.lower, self.upper, self.vmax, self.dt
        goal = np.minimum(np.maximum(target, lower), upper)
        d = goal - self.q
        # Fastest speed from which braking at amax (one step of adt = amax*dt per cycle) still
        # stops within |d|: v^2 / 2a + v dt / 2 <= |d|, i.e.
        # v_stop = sqrt(adt * adt / 4 + 2 amax |d|) - adt / 2 (the constants precomputed).
        v_stop = np.sqrt(self._stop_c0 + self._stop_c1 * np.abs(d)) - self._stop_c2
        v_cap = np.minimum(vmax, v_stop)
        v_des = np.minimum(np.maximum(d / dt, -v_cap), v_cap)
        v = self.v + np.minimum(np.maximum(v_des - self.v, self._neg_adt), self._adt)
        v = np.minimum(np.maximum(v, self._neg_vmax), vmax)
        # Hard joint limits last (reached only if a target jumped next to a limit at speed).
        q = np.minimum(np.maximum(self.q + v * dt, lower), upper)
        # A goal within reach is sent as itself, not as q + (goal - q) / dt * dt (which differs in
        # the last bits): so a guard that has already checked that exact configuration (the hand
        # step's exact collision check) knows its answer.
        gap = np.abs(q - goal)
        q = np.where(gap <= 1e-12, goal, q)
        v = (q - self.q) / dt
        if (gap > 1e-8 + 1e-5 * np.abs(goal)).any():  # np.allclose's tolerance
            self.clipped_cycles += 1
        self.v = v
        self.q = q
        return q.copy()


def bisect_segment(
    is_unsafe, origin: np.ndarray, d: np.ndarray, safe: float, unsafe: float, steps: int
) -> tuple[float, float]:
    """Bisection on the segment ``origin + t * d`` between the fraction ``safe`` (the side kept) and
    ``unsafe`` (the side ``is_unsafe`` rejects): ``steps`` checks, each at the middle; returns the
    narrowed ``(safe, unsafe)``. Every ``safe`` it moves to was checked."""
    for _ in range(steps):
        mid = 0.5 * (safe + unsafe)
        if is_unsafe(origin + mid * d):
            unsafe = mid
        else:
            safe = mid
    return safe, unsafe


class HoldIfUnsafe:
    """Pass a joint command only if ``is_unsafe(q)`` is False; otherwise fall back to the nearest
    safe option along the way: bisection on the segment from the last safe command toward q keeps
    the furthest point the checker accepts (``bisect_steps`` checks; 0 = hold the last safe q).

    Used for the hand's exact self-collision check (the checker comes from the hand model: coal
    through pinocchio) and for the arm's workspace box (the checker runs FK). Every returned q has
    been passed by the checker, so no configuration it calls unsafe is ever sent.
    """

    def __init__(self, is_unsafe, name: str, bisect_steps: int = 0):
        self.is_unsafe, self.name, self.bisect_steps = is_unsafe, name, bisect_steps
        self.last_safe: np.ndarray | None = None
        self.rejected = 0

    def reset(self, q) -> None:
        q = np.asarray(q, float).copy()
        self.last_safe = q if not self.is_unsafe(q) else None

    def __call__(self, q) -> tuple[np.ndarray | None, bool]:
        """(command to send, whether q passed). None when nothing safe is known yet: send nothing."""
        q = np.asarray(q, float)
        if not self.is_unsafe(q):
            self.last_safe = q.copy()
            return q.copy(), True
        self.rejected += 1
        if self.last_safe is None:
            return None, False
        d = q - self.last_safe
        a, _ = bisect_segment(self.is_unsafe, self.last_safe, d, 0.0, 1.0, self.bisect_steps)
        if a > 0.0:
            self.last_safe = self.last_safe + a * d  # checked: safe
        return self.last_safe.copy(), False


def workspace_checker(fk, lo, hi) -> Callable[[np.ndarray], bool]:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)

    def outside(q) -> bool:
        p, _ = fk(q)
        return bool(np.any(p < lo) or np.any(p > hi))

    return outside


# Bisection steps of a guard's fallback toward a rejected command (``guarded_chain``): the arm's
# workspace check is FK (a few us a step), so it gets the finer hold point.
WORKSPACE_BISECT_STEPS = 5
# The hand's self-collision guard: each step is an exact check, and its targets are the corrector's,
# >= 0.2 mm clear of contact, so a coarser hold point costs no tracking.
SELF_COLLISION_BISECT_STEPS = 3


def guarded_chain(
    is_unsafe,
    name: str,
    lower,
    upper,
    velocity_limit,
    acceleration_limit,
    dt: float,
    bisect_steps: int = WORKSPACE_BISECT_STEPS,
) -> CommandSafety:
    """The rig's safety chain for one limb: its joint filter, then ``is_unsafe`` (None: no guard)
    with ``bisect_steps`` bisection steps toward a rejected command to find the nearest safe point
    on the way."""
    joint_filter = JointSafetyFilter(lower, upper, velocity_limit, acceleration_limit, dt)
    return CommandSafety(joint_filter, [HoldIfUnsafe(is_unsafe, name, bisect_steps)] if is_unsafe else [])


def end_effector_chain(collides, lower, upper, velocity_limit, dt: float) -> CommandSafety:
    """The rig's chain for the end effector (hand or gripper): its acceleration limit
    EE_ACCELERATION_PER_VELOCITY times its velocity limit, and the self-collision guard ``collides``
    (None: none) falling back in SELF_COLLISION_BISECT_STEPS exact checks."""
    return guarded_chain(
        collides,
        "self-collision",
        lower,
        upper,
        velocity_limit,
        velocity_limit * EE_ACCELERATION_PER_VELOCITY,
        dt,
        SELF_COLLISION_BISECT_STEPS,
    )


class CommandSafety:
    """Joint limits + velocity/acceleration limits, then the guards; the result is what is sent."""

    def __init__(self, joint_filter: JointSafetyFilter, guards=()):
        self.joint_filter, self.guards = joint_filter, list(guards)

    def reset(self, q) -> None:
        self.joint_filter.reset(q)
        for g in self.guards:
            g.reset(self.joint_filter.q)

    def __call__(self, target) -> np.ndarray | None:
        q = self.joint_filter(target)
        for g in self.guards:
            q_safe, ok = g(q)
            if not ok:
                if q_safe is not None:
                    self.joint_filter.reset(q_safe)  # hold, at rest, at the last safe command
                return q_safe
        return q
