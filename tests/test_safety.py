"""The safety filter: limits, per-cycle velocity and acceleration, and the hold-if-unsafe guards."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from collect.robots.leap import HandModel
from collect.teleop.safety import CommandSafety, HoldIfUnsafe, JointSafetyFilter

LO, HI = np.array([-1.0, -2.0, 0.0]), np.array([1.0, 2.0, 0.5])
DT, VMAX, AMAX = 0.01, 3.0, 20.0

targets = st.lists(
    arrays(np.float64, 3, elements=st.one_of(st.floats(-1e6, 1e6), st.just(np.nan), st.just(np.inf))),
    min_size=1,
    max_size=80,
)


@given(targets)
def test_commands_stay_in_limits_and_within_velocity_and_acceleration(seq):
    f = JointSafetyFilter(LO, HI, VMAX, AMAX, DT)
    f.reset(np.zeros(3))
    q_prev, v_prev = f.q.copy(), np.zeros(3)
    for target in seq:
        q = f(target)
        assert np.all(np.isfinite(q)) and np.all(q >= LO - 1e-12) and np.all(q <= HI + 1e-12)
        v = (q - q_prev) / DT
        assert np.all(np.abs(v) <= VMAX + 1e-9)
        assert np.all(np.abs(v - v_prev) <= AMAX * DT + 1e-9)
        q_prev, v_prev = q, v


def test_reaches_a_reachable_target_without_overshoot():
    f = JointSafetyFilter(LO, HI, VMAX, AMAX, DT)
    f.reset(np.zeros(3))
    goal = np.array([0.5, -1.0, 0.25])
    trace = np.array([f(goal) for _ in range(300)])
    assert np.allclose(trace[-1], goal, atol=1e-9)
    # Braking is planned in discrete time; what is left is below one cycle's a*dt^2 (2 mrad here).
    slack = AMAX * DT * DT
    assert np.all(trace[:, 0] <= goal[0] + slack) and np.all(trace[:, 1] >= goal[1] - slack)
    assert np.all(trace[:, 2] <= goal[2] + slack)


@settings(max_examples=60, deadline=None)
@given(st.lists(arrays(np.float64, 16, elements=st.floats(-3, 3)), min_size=1, max_size=25))
def test_no_colliding_hand_configuration_is_ever_passed(seq):
    hand = HandModel.project_right()
    f = JointSafetyFilter(hand.lower, hand.upper, 8.48, 200.0, DT)
    guard = HoldIfUnsafe(hand.in_collision, "self-collision")
    safety = CommandSafety(f, [guard])
    safety.reset(np.zeros(16))
    for target in seq:
        q = safety(target)
        assert q is not None and not hand.in_collision(q)


def test_guard_holds_the_last_safe_command():
    unsafe = lambda q: q[0] > 0.3  # noqa: E731
    f = JointSafetyFilter(LO, HI, VMAX, AMAX, DT)
    s = CommandSafety(f, [HoldIfUnsafe(unsafe, "x")])
    s.reset(np.zeros(3))
    out = [s(np.array([1.0, 0.0, 0.0])) for _ in range(100)]
    assert max(q[0] for q in out) <= 0.3
    assert s.guards[0].rejected > 0
    # Back to a safe target: it moves again.
    assert s(np.array([-0.5, 0.0, 0.0]))[0] < out[-1][0]


def test_a_target_within_reach_is_sent_as_itself():
    """Bit for bit, so that a guard which already checked that configuration knows its answer."""
    f = JointSafetyFilter(LO, HI, VMAX, AMAX, DT)
    f.reset(np.zeros(3))
    goal = np.array([0.5, -1.0, 0.25])
    for _ in range(300):
        q = f(goal)
    near = goal + np.array([1e-3, -7e-4, 3e-4])  # one cycle away (within v and a limits)
    clipped = f.clipped_cycles
    assert np.array_equal(f(near), near) and f.clipped_cycles == clipped
    far = goal + 1.0
    q = f(far)
    assert not np.allclose(q, np.clip(far, LO, HI)) and f.clipped_cycles == clipped + 1
