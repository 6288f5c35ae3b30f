"""Mapping properties: skeleton FK, the wrist map across re-anchoring, the glove maps and calibration."""

import json

import numpy as np
import pytest
from conftest import run_cli
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from collect.config import MappingConfig
from collect.robots.models import LEAP_LOWER, LEAP_UPPER
from collect.teleop.hand import GripperAdapter, JointMap, VacuumAdapter
from collect.teleop.skeleton import JOINT_INDEX, PARENTS, REST_POSITIONS, Skeleton
from collect.teleop.wrist import WristMapper

vec3 = arrays(np.float64, 3, elements=st.floats(-1.0, 1.0))


def test_skeleton_rest_pose_and_chain_fk_agree_with_full_fk():
    sk = Skeleton()
    R, P = sk.forward(np.zeros((55, 3)), np.zeros(3))
    assert np.allclose(P, REST_POSITIONS) and np.allclose(R, np.eye(3))
    rng = np.random.default_rng(0)
    rv, root = rng.normal(0, 0.4, (55, 3)), rng.normal(0, 0.2, 3)
    R, P = sk.forward(rv, root)
    for joint in ("right_wrist", "left_index3", "head"):
        p, r = sk.joint_pose(rv, root, joint)
        j = JOINT_INDEX[joint]
        assert np.allclose(p, P[j] - sk.world_origin) and np.allclose(r, R[j])
    # Bone lengths are preserved by any rotation.
    for i in range(1, 55):
        assert np.isclose(np.linalg.norm(P[i] - P[PARENTS[i]]), np.linalg.norm(sk.offsets[i]))


def test_per_operator_skeleton_override(tmp_path):
    f = tmp_path / "u03.json"
    f.write_text(json.dumps({"offsets": {"right_elbow": [-0.30, -0.05, -0.04]}}))
    sk = Skeleton.from_file(f)
    assert np.allclose(sk.offsets[JOINT_INDEX["right_elbow"]], [-0.30, -0.05, -0.04])
    # The forearm below keeps its own length.
    assert np.allclose(sk.offsets[JOINT_INDEX["right_wrist"]], Skeleton().offsets[JOINT_INDEX["right_wrist"]])
    f.write_text(json.dumps({"offsets": {"right_elbw": [0, 0, 0]}}))
    with pytest.raises(ValueError, match="right_elbw"):
        Skeleton.from_file(f)


@given(vec3, vec3, vec3, vec3, st.floats(0.2, 3.0))
def test_wrist_map_is_continuous_across_reanchoring(p_w_a, p_w_b, p_e0, delta, scale):
    m = WristMapper(MappingConfig(scale=scale))
    m.anchor(p_w_a, p_e0)
    p_e_before, _ = m.map(p_w_b, np.eye(3))
    # The robot is at p_e_before when teleop resumes; the operator has moved meanwhile.
    m.anchor(p_w_b + delta, p_e_before)
    p_e_after, _ = m.map(p_w_b + delta, np.eye(3))
    assert np.allclose(p_e_after, p_e_before)  # no jump at re-anchoring
    p_e_moved, _ = m.map(p_w_b + 2 * delta, np.eye(3))
    assert np.allclose(p_e_moved - p_e_after, scale * (m.R_bh @ delta))  # relative motion, scaled


def test_wrist_orientation_is_absolute():
    m = WristMapper(MappingConfig())
    m.anchor(np.zeros(3), np.zeros(3))
    R_w = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    _, R_e = m.map(np.zeros(3), R_w)
    assert np.allclose(m.human_rotation_for(R_e), R_w)


MAP = JointMap.load("udcap_leap_right", LEAP_LOWER, LEAP_UPPER)


@settings(max_examples=200)
@given(arrays(np.float64, 28, elements=st.floats(-1e6, 1e6)))
def test_hand_map_outputs_never_leave_limits(glove):
    q = MAP(glove)
    assert np.all(q >= MAP.lower) and np.all(q <= MAP.upper)


@given(
    arrays(np.float64, 28, elements=st.floats(-90, 0)),
    arrays(np.float64, 28, elements=st.floats(10, 120)),
    st.lists(st.sampled_from([1.0, -1.0]), min_size=16, max_size=16),
)
def test_calibration_sends_glove_min_max_to_joint_min_max(lo, span_hi, signs):
    hi = lo + span_hi
    base = JointMap(MAP.source, MAP.scale, MAP.bias, np.array(signs), MAP.lower, MAP.upper, MAP.names)
    cal, flat = base.calibrated(lo, hi)
    assert not flat.any()
    q_lo, q_hi = cal(lo), cal(hi)
    for i, r in enumerate(signs):
        want_lo, want_hi = (MAP.lower[i], MAP.upper[i]) if r > 0 else (MAP.upper[i], MAP.lower[i])
        assert np.isclose(q_lo[i], want_lo) and np.isclose(q_hi[i], want_hi)


def test_calibration_keeps_defaults_for_values_that_barely_moved():
    lo, hi = np.zeros(28), np.full(28, 60.0)
    hi[7] = 2.0  # index yaw hardly moved
    cal, flat = MAP.calibrated(lo, hi)
    assert flat[0] and flat.sum() == 1
    assert cal.scale[0] == MAP.scale[0] and cal.bias[0] == MAP.bias[0]


def test_map_file_errors_are_clear(tmp_path):
    bad = tmp_path / "m.toml"
    bad.write_text("[[joint]]\nglove = 40\nscale = 1.0\n")
    with pytest.raises(ValueError, match="16 \\[\\[joint\\]\\]"):
        JointMap.load(str(bad), LEAP_LOWER, LEAP_UPPER)
    bad.write_text("\n".join(["[[joint]]\nglove = 40\nscale = 1.0\n"] * 16))
    with pytest.raises(ValueError, match="glove in 0..27"):
        JointMap.load(str(bad), LEAP_LOWER, LEAP_UPPER)


def test_gripper_and_vacuum_adapters():
    g = GripperAdapter(glove_index=6, open_deg=0, closed_deg=80)
    v = np.zeros(28)
    v[6] = 40
    assert np.isclose(g(v)[0], 0.5)
    vac = VacuumAdapter(glove_index=6, on_deg=50, off_deg=30)
    states = []
    for x in [0, 40, 55, 45, 35, 25, 40, 60]:
        v[6] = x
        states.append(vac(v)[0])
    assert states == [0, 0, 1, 1, 1, 0, 0, 1]  # hysteresis: 45 and 35 keep it on, 40 keeps it off


def test_calibrate_glove_cli_then_record_uses_the_operators_map(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text(f'[rig]\ncalibration_root = "{tmp_path / "cal"}"\n')
    r = run_cli("calibrate", "glove", "--operator", "u07", "--rig", rig, "--seconds", "4", "--speed", "4")
    assert r.returncode == 0, r.stderr
    path = tmp_path / "cal" / "operators" / "u07" / "udcap_leap_right.toml"
    m = JointMap.load(str(path), LEAP_LOWER, LEAP_UPPER)
    assert not np.allclose(m.scale, MAP.scale)  # really calibrated
    lo = np.zeros(28)
    assert np.isclose(m(lo)[1], LEAP_LOWER[1])  # open hand -> joint 1 at its min
    r = run_cli(
        "record",
        "--task",
        "tests/data/short.toml",
        "--operator",
        "u07",
        "--rig",
        rig,
        "--speed",
        "10",
        "--out",
        tmp_path / "ds",
    )
    assert r.returncode == 0, r.stderr
    from collect.episode.reader import read_episode

    (ep,) = (tmp_path / "ds").rglob("episode_000.mcap")
    assert read_episode(ep).metadata["episode"]["glove_map"] == str(path)
