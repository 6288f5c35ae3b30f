"""The scripted operator: frames at every time, including around and past the last keyframe."""

import numpy as np

from collect.config import MappingConfig, known_tasks, load_task
from collect.robots.models import ArmKinematics
from collect.sim.operator import ScriptedOperator
from collect.teleop.hand import LeapAdapter
from collect.teleop.pipeline import TeleopPipeline
from collect.teleop.skeleton import Skeleton
from collect.teleop.wrist import WristMapper


def test_frames_exist_for_any_time_near_the_end():
    task = load_task("tests/data/cycles.toml")
    op = ScriptedOperator(task.operator.keyframes, Skeleton(), WristMapper(MappingConfig()))
    end = task.operator.keyframes[-1].t
    # Times that land where the minimum-jerk polynomial rounds above 1 must not leave the range.
    for t in np.concatenate([np.linspace(end - 0.02, end, 4001), [end + 1.0, 100.0]]):
        rv, root = op.body_at(float(t))
        assert np.all(np.isfinite(rv)) and np.all(np.isfinite(root))


def test_every_task_script_maps_through_the_pipeline_to_the_keyframes():
    from collect.robots.leap import HandModel

    hand = HandModel.project_right(with_collision=False)
    kin = ArmKinematics.xarm6()
    home = np.array([0.0, -0.3255, -0.5602, 0.0, 0.8857, 0.0])
    for name in known_tasks():
        task = load_task(name)
        op = ScriptedOperator(task.operator.keyframes, Skeleton(), WristMapper(MappingConfig()))
        pipe = TeleopPipeline(
            Skeleton(), WristMapper(MappingConfig()), kin, LeapAdapter("udcap_leap_right", hand.lower, hand.upper)
        )
        q = home.copy()
        pipe.anchor(op.body_frame(0), q)
        p0, _ = kin.fk(q)
        for kf in task.operator.keyframes:
            for t in np.linspace(max(0.0, kf.t - 0.5), kf.t, 6):  # walk there (IK is warm-started)
                tg = pipe.step(op.body_frame(int(t * 1e9)), op.glove_frame(int(t * 1e9)), q)
                q = tg.arm_q
            assert tg.ik_ok, (name, kf.t)
            # The robot tool goes where the keyframe says, within 2 cm (the human-arm solve is regularised).
            assert np.linalg.norm((tg.ee_pos - p0) - np.asarray(kf.pos)) < 0.02, (name, kf.t, tg.ee_pos - p0)
