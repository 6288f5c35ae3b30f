"""Align: plans reach the goal inside the limits, refuse goals in the table, failures keep PREVIEW,
and several preview-align cycles record end to end."""

import numpy as np
import pytest
from conftest import SMALL_RIG, FakeClock, run_cli

from collect.devices.pedal import PREVIEW
from collect.messages import PedalEvent
from collect.preview.align import PlanningError
from collect.preview.modes import Mode
from collect.preview.planner import OmplPlanner
from collect.robots.models import ArmCollision, ArmKinematics
from collect.teleop.ik import DlsIk

KIN = ArmKinematics.xarm6()
COL = ArmCollision(KIN)
VMAX, AMAX = 3.14, 20.0
HOME = np.array([0.0, -0.3255, -0.5602, 0.0, 0.8857, 0.0])


def planner(valid=None, why=None):
    return OmplPlanner(
        valid or (lambda q: not COL.in_collision(q)),
        why or COL.reason,
        KIN.lower,
        KIN.upper,
        VMAX,
        AMAX,
        8.48,
        timeout_s=2.0,
    )


def _check(traj, a, b, valid):
    dt = 0.01
    ts = np.arange(0.0, traj.duration_s + dt, dt)
    qs = np.array([traj.sample(min(t, traj.duration_s))[0] for t in ts])
    assert np.allclose(qs[0], a, atol=1e-4) and np.allclose(qs[-1], b, atol=1e-4)
    assert np.all(qs >= KIN.lower - 1e-9) and np.all(qs <= KIN.upper + 1e-9)
    v = np.diff(qs, axis=0) / dt
    assert np.all(np.abs(v) <= VMAX * 1.02)
    assert np.all(np.abs(np.diff(v, axis=0)) / dt <= AMAX * 1.05)
    assert all(valid(q) for q in qs)


def test_plans_reach_the_goal_inside_limits_and_free_of_collision():
    rng = np.random.default_rng(0)
    p = planner()
    valid = lambda q: not COL.in_collision(q)  # noqa: E731
    done = 0
    while done < 12:
        a, b = (np.clip(HOME + rng.normal(0, 0.8, 6), KIN.lower, KIN.upper) for _ in range(2))
        if not (valid(a) and valid(b)):
            continue
        traj = p.plan(a, b, np.zeros(16), np.ones(16) * 0.5)
        _check(traj, a, b, valid)
        assert np.allclose(traj.sample(traj.duration_s)[1], 0.5)  # the hand arrives at its preview q too
        done += 1


def test_search_goes_around_what_the_straight_line_hits():
    # A forbidden slab in joint 1 between start and goal, passable only with joint 2 raised.
    valid = lambda q: not (abs(q[0]) < 0.2 and q[1] < 0.6)  # noqa: E731
    p = planner(valid, lambda q: "in the slab")
    a, b = HOME.copy(), HOME.copy()
    a[0], b[0] = -0.8, 0.8
    traj = p.plan(a, b, np.zeros(16), np.zeros(16))
    assert traj.planner.startswith("ompl") and len(traj.path) > 2
    _check(traj, a, b, valid)


def test_a_goal_inside_the_table_is_refused_with_a_reason():
    from scipy.spatial.transform import Rotation

    q, ok, _ = DlsIk(KIN).solve(
        [0.45, 0.0, -0.02], Rotation.from_euler("xyz", [180, 0, 0], degrees=True).as_matrix(), HOME
    )
    assert ok
    with pytest.raises(PlanningError, match="inside the table"):
        planner().plan(HOME, q, np.zeros(16), np.zeros(16))
    with pytest.raises(PlanningError, match="joint limits"):
        planner().plan(HOME, KIN.upper + 0.1, np.zeros(16), np.zeros(16))


class FailingPlanner:
    def plan(self, *a):
        raise PlanningError("goal in collision: link6 inside the table")


def test_planning_failure_keeps_preview_says_why_and_moves_nothing():
    from test_modes import make_loop

    clock = FakeClock()
    rig, loop, log, sent_in = make_loop(clock)
    loop.planner = FailingPlanner()
    loop.begin(clock.now_ns())
    t0 = clock.now_ns()
    rig.pedal.pending += [PedalEvent(t0 + int(0.3e9), PREVIEW, True), PedalEvent(t0 + int(0.6e9), PREVIEW, False)]
    n_before_release = None
    for _ in range(120):
        clock.advance(10_000_000)
        if clock.now_ns() >= t0 + int(0.6e9) and n_before_release is None:
            n_before_release = rig.arm.commands_received
        loop.step(clock.now_ns())
    assert loop.modes.mode is Mode.PREVIEW
    assert rig.arm.commands_received == n_before_release  # no motion after the failed plan
    events = [p for topic, _, p in log.records if topic == "/episode/events"]
    assert any(e["event"] == "align_failed" and "table" in e["reason"] for e in events)
    assert "align failed" in loop.status["message"] and "table" in loop.status["message"]


def test_several_preview_align_cycles_end_to_end(tmp_path):
    from collect.episode.reader import check_segments, read_episode

    r = run_cli("record", "--task", "tests/data/cycles.toml", "--speed", "5", "--out", tmp_path, "--rig", SMALL_RIG)
    assert r.returncode == 0, r.stdout + r.stderr
    (f,) = tmp_path.rglob("episode_000.mcap")
    ep = read_episode(f)
    kinds = [s["kind"] for s in ep.segments]
    assert kinds.count("preview") == 3 and kinds.count("aligned") == 3, kinds
    assert check_segments(ep) == [] and ep.counts["/align/trajectory"] == 3
    assert ep.outcome["outcome"] == "success"
