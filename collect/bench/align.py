"""Benchmark: the align planner (OMPL RRT-Connect + simplification + toppra) on the project's
xArm6 with its end-effector box and the table, over random reachable goals from random starts.

Baseline in the same run: the backbone's straight joint-space interpolation (no collision check),
whose path length is the straight distance by construction. Reports planning time p50/p99, the
fraction of problems solved (and of baseline paths that would have collided), and the executed
path length over the straight joint-space distance. Last line: one JSON object with
``plan_p50_ms``, ``plan_p99_ms``, ``success_frac``, ``path_ratio``, and against the straight joint
interpolation of the same problems ``baseline_collision_frac``, ``plan_p50_vs_baseline``.
"""

from __future__ import annotations

import json
import time

import numpy as np

from collect.config import load_rig
from collect.preview.align import JointInterpolationPlanner, PlanningError
from collect.preview.planner import OmplPlanner
from collect.robots.models import ArmCollision, ArmKinematics


def _length(traj, dt=0.01):
    ts = np.arange(0.0, traj.duration_s + dt, dt)
    qs = np.array([traj.sample(min(t, traj.duration_s))[0] for t in ts])
    return float(np.abs(np.diff(qs, axis=0)).sum(axis=0).sum()), qs


def main(n: int = 200, seed: int = 0) -> dict:
    rig = load_rig()
    kin = ArmKinematics.xarm6()
    col = ArmCollision(kin, rig.end_effector.collision_box_m, rig.table_top_m, rig.table_xy_m)
    valid = lambda q: not col.in_collision(q)  # noqa: E731
    planner = OmplPlanner(
        valid,
        col.reason,
        kin.lower,
        kin.upper,
        rig.arm.velocity_limit_rad_s,
        rig.arm.acceleration_limit_rad_s2,
        8.48,
        timeout_s=rig.arm.planning_timeout_s,
    )
    planner.warm_up()
    base = JointInterpolationPlanner(
        rig.arm.velocity_limit_rad_s, rig.arm.acceleration_limit_rad_s2, 8.48, kin.lower, kin.upper
    )
    rng = np.random.default_rng(seed)
    home = np.asarray(rig.arm.home_q)
    # Reachable goals: random arm configurations around the working pose, collision-free.
    lo, hi = np.maximum(kin.lower, -np.pi), np.minimum(kin.upper, np.pi)

    def sample():
        while True:
            q = np.clip(home + rng.normal(0.0, 0.9, 6), lo, hi)
            if valid(q):
                return q

    times, base_times, ratios, ok, base_collide, searched = [], [], [], 0, 0, 0
    for _ in range(n):
        a, b = sample(), sample()
        t0 = time.perf_counter()
        try:
            traj = planner.plan(a, b, np.zeros(16), np.zeros(16))
        except PlanningError:
            times.append(time.perf_counter() - t0)
            continue
        times.append(time.perf_counter() - t0)
        ok += 1
        searched += traj.planner.startswith("ompl")
        length, _ = _length(traj)
        straight = float(np.abs(b - a).sum())
        ratios.append(length / straight if straight > 0 else 1.0)
        t0 = time.perf_counter()
        bt = base.plan(a, b, np.zeros(16), np.zeros(16))
        base_times.append(time.perf_counter() - t0)
        _, qs = _length(bt)
        base_collide += any(not valid(q) for q in qs[::2])
    figures = {
        "plan_p50_ms": round(float(np.percentile(times, 50) * 1e3), 3),
        "plan_p99_ms": round(float(np.percentile(times, 99) * 1e3), 3),
        "success_frac": round(ok / n, 4),
        "path_ratio": round(float(np.mean(ratios)), 4),
    }
    bp50 = float(np.percentile(base_times, 50) * 1e3)
    # The baseline of the same run: straight joint interpolation, which checks nothing.
    figures["baseline_collision_frac"] = round(base_collide / max(len(base_times), 1), 4)
    figures["plan_p50_vs_baseline"] = round(figures["plan_p50_ms"] / max(bp50, 1e-9), 1)
    print(f"align benchmark: {n} random collision-free start/goal pairs on the xArm6 + end-effector box + table")
    print(f"{'planner':<40}{'p50 ms':>9}{'p99 ms':>9}{'solved':>8}{'collides':>10}{'path ratio':>12}")
    print(
        f"{'OMPL RRT-Connect + simplify + toppra':<40}{figures['plan_p50_ms']:>9.2f}{figures['plan_p99_ms']:>9.2f}"
        f"{ok:>8d}{0:>10d}{figures['path_ratio']:>12.3f}"
    )
    print(
        f"{'baseline: straight joint interpolation':<40}{bp50:>9.3f}{np.percentile(base_times, 99) * 1e3:>9.3f}"
        f"{len(base_times):>8d}{base_collide:>10d}{1.0:>12.3f}"
    )
    print(
        f"searches needed (straight line in collision): {searched} of {ok}; the baseline would have "
        f"driven through a collision on {base_collide} of {len(base_times)} (ratio of plan time: "
        f"{figures['plan_p50_ms'] / max(bp50, 1e-9):.0f}x at p50)"
    )
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
