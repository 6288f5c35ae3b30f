"""Robot models: the project's xArm6 and LEAP models against the published facts and vendor files."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from collect.robots.leap import JOINT_NAMES, TIP_FRAMES, HandModel
from collect.robots.models import ArmKinematics
from collect.teleop.ik import DlsIk

VENDOR = Path(__file__).resolve().parents[2] / "shared" / "robots"
needs_vendor = pytest.mark.skipif(not (VENDOR / "leap_hand").exists(), reason="../shared/robots not present")


def test_xarm6_home_flange_pose_matches_the_facts():
    kin = ArmKinematics.xarm6()
    p, R = kin.fk(np.zeros(6))
    assert np.allclose(p, [0.207, 0.0, 0.112], atol=1e-5)
    roll, pitch, yaw = Rotation.from_matrix(R).as_euler("xyz", degrees=True)
    assert abs(abs(roll) - 180) < 0.01 and abs(pitch) < 0.01 and abs(yaw) < 0.01


def test_ik_reaches_and_refuses_unreachable():
    kin = ArmKinematics.xarm6()
    ik = DlsIk(kin)
    rng = np.random.default_rng(3)
    q0 = np.array([0.0, -0.3255, -0.5602, 0.0, 0.8857, 0.0])
    for _ in range(20):
        q_true = np.clip(q0 + rng.uniform(-0.3, 0.3, 6), kin.lower, kin.upper)
        p, R = kin.fk(q_true)
        q, ok, err = ik.solve(p, R, q0)
        assert ok and err < 1e-3
        assert np.all(q >= kin.lower) and np.all(q <= kin.upper)
    q, ok, _ = ik.solve([3.0, 0.0, 0.3], np.eye(3), q0)  # 3 m away: out of reach
    assert not ok


@pytest.mark.skipif(not (VENDOR / "xarm6").exists(), reason="../shared/robots not present")
def test_xarm6_joint_origins_match_the_vendor_kinematics():
    import yaml

    from collect.robots.models import XARM6_JOINT_ORIGINS

    vendor = yaml.safe_load((VENDOR / "xarm6" / "xarm6_default_kinematics.yaml").read_text())["kinematics"]
    for i, (xyz, rpy) in enumerate(XARM6_JOINT_ORIGINS):
        v = vendor[f"joint{i + 1}"]
        assert np.allclose(xyz, [v["x"], v["y"], v["z"]]) and np.allclose(rpy, [v["roll"], v["pitch"], v["yaw"]])


def test_broad_phase_matches_the_all_pairs_check():
    h = HandModel.project_right()
    rng = np.random.default_rng(9)
    qs = np.concatenate([rng.uniform(h.lower, h.upper, (300, 16)), rng.uniform(h.lower, h.upper, (300, 16)) * 0.4])
    a = [h.in_collision(q) for q in qs]
    b = [h.in_collision_all_pairs(q) for q in qs]
    assert a == b and 0.2 < np.mean(a) < 0.95


def test_hand_distance_is_positive_when_free_and_negative_in_collision():
    h = HandModel.project_right()
    assert h.min_distance(np.zeros(16)) > 0
    rng = np.random.default_rng(5)
    for q in rng.uniform(h.lower, h.upper, (50, 16)):
        if h.in_collision(q):
            assert h.min_distance(q) <= 1e-6
            break
    else:
        pytest.fail("no colliding sample found")


@needs_vendor
def test_leap_fingertips_match_the_vendor_urdf():
    ours = HandModel.project_right(with_collision=False)
    vendor = HandModel.from_urdf_file(str(VENDOR / "leap_hand" / "leap_hand_right.urdf"))
    assert np.allclose(ours.lower, vendor.lower) and np.allclose(ours.upper, vendor.upper)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(300):
        q = rng.uniform(ours.lower, ours.upper)
        a = ours.frame_positions(q, list(TIP_FRAMES))
        b = vendor.frame_positions(q, list(TIP_FRAMES))
        worst = max(worst, float(np.abs(a - b).max()))
    assert worst < 5e-5  # 0.05 mm: the published origins are rounded (1.57079 for pi/2)


def test_joint_order_is_by_name_not_by_pinocchio_position():
    h = HandModel.project_right(with_collision=False)
    names = [h.model.names[j] for j in range(1, h.model.njoints)]
    assert names != list(JOINT_NAMES)  # pinocchio's order differs (depth first) ...
    for i, n in enumerate(JOINT_NAMES):  # ... and the index maps each name to its own q slot
        assert h.index[i] == h.model.idx_qs[h.model.getJointId(n)]
    q = np.zeros(16)
    q[12] = 1.0  # move only the thumb's first joint
    before = h.frame_positions(np.zeros(16), list(TIP_FRAMES))
    after = h.frame_positions(q, list(TIP_FRAMES))
    moved = np.linalg.norm(after - before, axis=1) > 1e-6
    assert list(moved) == [False, False, False, True]  # index, middle, ring still; thumb moved


@needs_vendor
def test_leap_collision_agrees_with_the_vendor_geometry():
    ours = HandModel.project_right()
    vendor = HandModel.from_urdf_file(str(VENDOR / "leap_hand" / "leap_hand_right.urdf"), with_collision=True)
    rng = np.random.default_rng(1)
    qs = rng.uniform(ours.lower, ours.upper, (300, 16)) * 0.5
    a = np.array([ours.in_collision(q) for q in qs])
    b = np.array([vendor.in_collision(q) for q in qs])
    assert not ours.in_collision(np.zeros(16))
    # Ours never misses a vendor collision by more than a sample or two, and agrees overall.
    assert (b & ~a).mean() <= 0.01
    assert (a == b).mean() >= 0.95


def test_user_urdf_replaces_the_arm_model(tmp_path):
    from collect.robots.models import xarm6_urdf

    path = tmp_path / "arm.urdf"
    path.write_text(xarm6_urdf())
    kin = ArmKinematics.from_config(str(path))
    assert np.allclose(kin.fk(np.zeros(6))[0], [0.207, 0.0, 0.112], atol=1e-5)
    with pytest.raises(FileNotFoundError):
        ArmKinematics.from_config(str(tmp_path / "missing.urdf"))
