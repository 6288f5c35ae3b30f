"""Benchmark: per-frame cost of the teleop pipeline on one core.

Streams every task's scripted operator (SMPL-X body frames and UDCAP glove frames) through
(a) body FK + wrist map + arm IK and (b) glove map + safety filter (joint limits, velocity,
acceleration, and the exact self-collision check of the hand), and reports p50/p99 per frame.
The ratio column is against the control cycle's budget (10 ms at 100 Hz) measured in the same run.
Last line: one JSON object with ``arm_p50_ms``, ``arm_p99_ms``, ``hand_p50_ms``, ``hand_p99_ms``,
``ik_fail_frac``, and the p99s against the control period, ``arm_p99_vs_budget``, ``hand_p99_vs_budget``.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from collect.config import known_tasks, load_rig, load_task
from collect.robots.leap import HandModel
from collect.robots.models import ArmKinematics
from collect.sim.operator import ScriptedOperator
from collect.teleop.hand import LeapAdapter
from collect.teleop.pipeline import TeleopPipeline
from collect.teleop.safety import CommandSafety, HoldIfUnsafe, JointSafetyFilter
from collect.teleop.skeleton import Skeleton
from collect.teleop.wrist import WristMapper


def main(frames_per_task: int = 1500) -> dict:
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        pinned = True
    except (AttributeError, OSError):
        pinned = False
    rig = load_rig()
    dt = 1.0 / rig.control_rate_hz
    kin = ArmKinematics.xarm6()
    hand = HandModel.project_right()
    arm_ms, hand_ms, fails, n = [], [], 0, 0
    for name in known_tasks():
        task = load_task(name)
        op = ScriptedOperator(task.operator.keyframes, Skeleton(), WristMapper(rig.mapping))
        adapter = LeapAdapter(rig.end_effector.glove_map, hand.lower, hand.upper)
        pipe = TeleopPipeline(Skeleton(), WristMapper(rig.mapping), kin, adapter)
        safety = CommandSafety(
            JointSafetyFilter(hand.lower, hand.upper, 8.48, 170.0, dt),
            [HoldIfUnsafe(hand.in_collision, "self-collision")],
        )
        safety.reset(adapter.open_q)
        q = np.asarray(rig.arm.home_q, float)
        pipe.anchor(op.body_frame(0), q)
        duration = task.operator.keyframes[-1].t
        for i in range(frames_per_task):
            t_ns = int(duration * 1e9 * i / frames_per_task)
            body, glove = op.body_frame(t_ns), op.glove_frame(t_ns)
            t0 = time.perf_counter()
            p_w, R_w = pipe.wrist_pose(body)
            p_e, R_e = pipe.mapper.map(p_w, R_w, body.t_ns)
            q_new, ok, _ = pipe.ik.solve(p_e, R_e, q)
            t1 = time.perf_counter()
            safety(adapter(glove.values_deg))
            t2 = time.perf_counter()
            if ok:
                q = q_new
            fails += not ok
            n += 1
            arm_ms.append((t1 - t0) * 1e3)
            hand_ms.append((t2 - t1) * 1e3)
    a, h = np.array(arm_ms), np.array(hand_ms)
    budget = dt * 1e3
    figures = {
        "arm_p50_ms": round(float(np.percentile(a, 50)), 4),
        "arm_p99_ms": round(float(np.percentile(a, 99)), 4),
        "hand_p50_ms": round(float(np.percentile(h, 50)), 4),
        "hand_p99_ms": round(float(np.percentile(h, 99)), 4),
        "ik_fail_frac": round(fails / n, 5),
        # against the control period, the budget every cycle has
        "arm_p99_vs_budget": round(float(np.percentile(a, 99)) / budget, 4),
        "hand_p99_vs_budget": round(float(np.percentile(h, 99)) / budget, 4),
    }
    print(
        f"teleop benchmark: {n} frames from {len(known_tasks())} tasks' scripted operators, "
        f"{'one core' if pinned else 'unpinned'}; budget {budget:.1f} ms per cycle at {rig.control_rate_hz:g} Hz"
    )
    print(f"{'stage':<44}{'p50 ms':>9}{'p99 ms':>9}{'p99/budget':>12}")
    print(
        f"{'body FK + wrist map + arm IK':<44}{figures['arm_p50_ms']:>9.3f}{figures['arm_p99_ms']:>9.3f}"
        f"{figures['arm_p99_ms'] / budget:>12.3f}"
    )
    print(
        f"{'glove map + safety (limits, vel, collision)':<44}{figures['hand_p50_ms']:>9.3f}"
        f"{figures['hand_p99_ms']:>9.3f}{figures['hand_p99_ms'] / budget:>12.3f}"
    )
    print(f"IK failures: {fails} of {n} frames")
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
