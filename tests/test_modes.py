"""The mode state machine, alone and inside the episode loop, under arbitrary pedal sequences."""

import dataclasses
from concurrent import futures

import numpy as np
from conftest import SHORT_TASK, FakeClock
from hypothesis import given, settings
from hypothesis import strategies as st

from collect.config import load_rig, load_task
from collect.devices.pedal import FAILURE, PREVIEW, SUCCESS, OutcomeDecoder
from collect.messages import PedalEvent
from collect.preview.modes import Mode, ModeMachine

events = st.lists(
    st.tuples(st.sampled_from(["press", "release", "arrive", "fail"]), st.integers(0, 10**9)), max_size=60
)


@given(events, st.booleans())
def test_no_sequence_reaches_an_undefined_state(seq, preview_enabled):
    m = ModeMachine(preview_enabled)
    t = 0
    for kind, dt in seq:
        t += dt
        before = m.mode
        tr = {
            "press": lambda t=t: m.pedal(True, t),
            "release": lambda t=t: m.pedal(False, t),
            "arrive": lambda t=t: m.align_arrived(t),
            "fail": lambda t=t: m.align_failed(t, "x"),
        }[kind]()
        assert m.mode in Mode
        if tr is not None:
            assert tr.src is before and tr.dst is m.mode and tr.src is not tr.dst
        if not preview_enabled:
            assert m.mode is Mode.TELEOP
        # PREVIEW is entered only by a press, ALIGN only by a release from PREVIEW.
        if m.mode is Mode.PREVIEW and before is not Mode.PREVIEW:
            assert kind in ("press", "fail")
        if m.mode is Mode.ALIGN and before is not Mode.ALIGN:
            assert kind == "release" and before is Mode.PREVIEW


def test_preview_align_teleop_cycle():
    m = ModeMachine(True)
    assert m.pedal(True, 1).dst is Mode.PREVIEW
    assert m.pedal(True, 2) is None  # repeated press: no change
    assert m.pedal(False, 3).dst is Mode.ALIGN
    assert m.align_arrived(4).dst is Mode.TELEOP
    assert m.align_arrived(5) is None


def _ev(t_s, sw, pressed):
    return PedalEvent(int(t_s * 1e9), sw, pressed)


def test_single_pedal_gestures():
    d = OutcomeDecoder("single", tap_max_s=0.25, window_s=0.6)
    for e in (_ev(1.0, 0, True), _ev(1.1, 0, False), _ev(1.3, 0, True), _ev(1.4, 0, False)):
        assert d.feed(e) is None
    assert d.tick(int(1.5e9)) is None  # window still open
    mark = d.tick(int(2.1e9))
    assert mark.outcome == "success" and mark.t_ns == int(1.0e9)
    taps = [_ev(5 + 0.2 * k + dt, 0, p) for k in range(3) for dt, p in ((0, True), (0.08, False))]
    for e in taps:
        d.feed(e)
    assert d.tick(int(7e9)).outcome == "failure"
    # A long hold is a preview, never a gesture.
    d.feed(_ev(10, 0, True))
    d.feed(_ev(12, 0, False))
    assert d.tick(int(20e9)) is None


def test_three_switch_marks():
    d = OutcomeDecoder("three_switch")
    assert d.feed(_ev(1, SUCCESS, True)).outcome == "success"
    assert d.feed(_ev(2, FAILURE, True)).outcome == "failure"
    assert d.feed(_ev(3, PREVIEW, True)) is None


class ListPedal:
    description = "test pedal"

    def __init__(self, clock):
        self.clock, self.pending = clock, []

    def poll(self):
        now = self.clock.now_ns()
        out = [e for e in self.pending if e.t_ns <= now]
        self.pending = [e for e in self.pending if e.t_ns > now]
        return out

    def close(self):
        pass


class NullLog:
    dropped_images = 0
    error = error_ns = None  # a log that never fails

    def __init__(self):
        self.records = []  # dict payloads, as the JSON topics carry them
        self.protos = []  # foxglove protobuf messages (/scene, /tf)

    def log_time(self, t):
        return t

    def write(self, topic, t, payload):
        self.records.append((topic, t, payload))

    def write_proto(self, topic, t, message):
        self.protos.append((topic, t, message))


def make_loop(clock, condition="preview"):
    from collect.episode.loop import EpisodeLoop
    from collect.rig import build_rig

    rig_cfg = dataclasses.replace(load_rig(), cameras=())
    task = load_task(str(SHORT_TASK))
    task = dataclasses.replace(task, time_limit_s=1000.0, operator=dataclasses.replace(task.operator, pedal=()))
    rig = build_rig(rig_cfg, task, clock, keyboard=False)
    rig.pedal = ListPedal(clock)
    rig.reset_episode()
    log = NullLog()
    loop = EpisodeLoop(rig, rig.new_pipeline(), task, condition, log)
    sent_in = []
    real_send = rig.arm.send_q

    def spy(q):
        sent_in.append(loop.modes.mode)
        return real_send(q)

    rig.arm.send_q = spy
    return rig, loop, log, sent_in


pedal_seqs = st.lists(st.tuples(st.integers(1, 60), st.booleans()), min_size=1, max_size=12)


@settings(max_examples=25, deadline=None)
@given(pedal_seqs, st.sampled_from(["preview", "no-preview"]))
def test_loop_never_commands_the_robot_in_preview(seq, condition):
    clock = FakeClock()
    rig, loop, log, sent_in = make_loop(clock, condition)
    loop.begin(clock.now_ns())
    t = clock.now_ns()
    for cycles, pressed in seq:
        t += cycles * 10_000_000
        rig.pedal.pending.append(PedalEvent(t, PREVIEW, pressed))
    end = t + 300 * 10_000_000
    while clock.now_ns() < end:
        clock.advance(10_000_000)
        before, mode_before = rig.arm.commands_received, loop.modes.mode
        assert loop.step(clock.now_ns()) is None
        assert loop.modes.mode in Mode
        if mode_before is Mode.PREVIEW and loop.modes.mode is Mode.PREVIEW:
            assert rig.arm.commands_received == before  # the real robot got nothing
        if condition == "no-preview":
            assert loop.modes.mode is Mode.TELEOP
    assert Mode.PREVIEW not in sent_in
    res = loop.finish(clock.now_ns(), "success", "test")
    segs = res.segments
    assert segs[0]["start_ns"] == res.start_ns and segs[-1]["end_ns"] == res.end_ns
    for a, b in zip(segs, segs[1:]):
        assert a["end_ns"] == b["start_ns"]
    assert all(s["excluded"] == (s["kind"] == "preview") for s in segs)
    # Every command that reached the robot is logged as sent, with the mode it was sent in.
    cmds = [p for topic, _, p in log.records if topic == "/robot/command"]
    assert len(cmds) == len(sent_in)
    assert all(c["mode"] != "PREVIEW" for c in cmds)


def test_preview_holds_robot_and_align_reaches_preview_pose_then_resumes_without_jump():
    clock = FakeClock()
    rig, loop, log, sent_in = make_loop(clock)
    loop.begin(clock.now_ns())
    t0 = clock.now_ns()
    rig.pedal.pending += [PedalEvent(t0 + int(0.5e9), PREVIEW, True), PedalEvent(t0 + int(1.4e9), PREVIEW, False)]
    modes, goal, arrived = [], None, False
    last_cmd = None
    while clock.now_ns() < t0 + int(3.0e9):
        clock.advance(10_000_000)
        n = rig.arm.commands_received
        if loop.plan_future is not None:
            # The plan runs in wall time beside the loop, while this test's clock only moves when it
            # is advanced: wait for the plan, so that the align starts at a fake time that does not
            # depend on how loaded the machine is (on a busy CI VM the 1.6 s of fake time left ran out
            # in wall time before the plan came back).
            futures.wait([loop.plan_future], timeout=120)
        loop.step(clock.now_ns())
        modes.append(loop.modes.mode)
        if loop.modes.mode is Mode.PREVIEW:
            assert rig.arm.commands_received == n
        if loop.modes.mode is Mode.ALIGN and loop.traj is not None:  # None while the plan runs
            goal = loop.traj.arm_to.copy()
            assert np.allclose(goal, loop.preview_arm)  # the goal is the last preview pose
        if modes[-1] is Mode.TELEOP and len(modes) > 1 and modes[-2] is Mode.ALIGN:
            arrived = True
            assert np.max(np.abs(rig.arm.read_q() - goal)) < 0.02
        if last_cmd is not None:
            # No command ever moves a joint more than one cycle's velocity limit.
            assert np.max(np.abs(loop.cmd_arm - last_cmd)) <= rig.cfg.arm.velocity_limit_rad_s * 0.01 + 1e-9
        last_cmd = loop.cmd_arm.copy()
    assert arrived and Mode.PREVIEW in modes and modes[-1] is Mode.TELEOP
    # The virtual robot moved during the preview while the real one held.
    previews = [p for topic, _, p in log.records if topic == "/preview/state"]
    assert np.max(np.abs(np.asarray(previews[-1]["arm_q"]) - np.asarray(previews[0]["arm_q"]))) > 0.01


def test_a_driver_fault_ends_the_episode_as_aborted_and_stops_commands():
    clock = FakeClock()
    rig, loop, log, sent_in = make_loop(clock)
    loop.begin(clock.now_ns())
    for _ in range(20):
        clock.advance(10_000_000)
        assert loop.step(clock.now_ns()) is None
    n = len(sent_in)
    rig.arm.fault = "xArm error C22: self-collision"  # what XArmDriver sets from its error callback
    rig.arm.error_code = 22
    clock.advance(10_000_000)
    result = loop.step(clock.now_ns())
    assert result is not None and result.outcome == "aborted" and "C22" in result.reason
    assert len(sent_in) == n
    events = [p for topic, _, p in log.records if topic == "/episode/events" and p.get("event") == "device_fault"]
    assert events and events[0]["code"] == 22


def test_an_episode_starts_with_no_anchors_and_no_carried_hand_correction():
    """The pipeline lives across episodes: begin() drops the wrist's anchors and the hand
    corrector's memory of the last frame's correction."""
    clock = FakeClock()
    rig, loop, log, sent_in = make_loop(clock)
    loop.begin(clock.now_ns())
    for _ in range(20):
        clock.advance(10_000_000)
        loop.step(clock.now_ns())
    pipe = loop.pipeline
    assert pipe.mapper.anchored
    forgotten = []

    class Corrector:  # the hand corrector's interface as the pipeline sees it
        def __call__(self, q):
            return q

        def forget(self):
            forgotten.append(True)

    pipe.corrector = Corrector()
    loop.begin(clock.now_ns())
    assert not pipe.mapper.anchored and forgotten == [True]


def test_the_loops_safety_chains_are_the_ones_the_benchmarks_measure():
    """The hand's self-collision guard falls back with SELF_COLLISION_BISECT_STEPS exact checks (the
    latency tail the retarget benchmark measures through ``hand_safety``), the arm's workspace guard
    with WORKSPACE_BISECT_STEPS; preview and robot alike."""
    from collect.bench.retarget import hand_safety
    from collect.teleop.safety import SELF_COLLISION_BISECT_STEPS, WORKSPACE_BISECT_STEPS

    rig, loop, _, _ = make_loop(FakeClock())
    assert SELF_COLLISION_BISECT_STEPS < WORKSPACE_BISECT_STEPS
    for chain in (loop.ee_safety, loop.preview_ee_safety):
        assert [g.bisect_steps for g in chain.guards] == [SELF_COLLISION_BISECT_STEPS]
    for chain in (loop.arm_safety, loop.preview_arm_safety):
        assert [g.bisect_steps for g in chain.guards] == [WORKSPACE_BISECT_STEPS]
    bench = hand_safety(rig.hand_model, rig.hand_model.in_collision, loop.dt)
    assert [g.bisect_steps for g in bench.guards] == [SELF_COLLISION_BISECT_STEPS]
    assert np.array_equal(bench.joint_filter.vmax, loop.ee_safety.joint_filter.vmax)
    assert np.array_equal(bench.joint_filter.amax, loop.ee_safety.joint_filter.amax)


def test_a_sped_up_sim_clock_waits_for_the_loop_instead_of_running_ahead():
    """Rig time stops at what the loop released (a slow machine slows the world, the loop misses
    no cycle); released to None it runs freely again, and it never goes back."""
    import time

    from collect.clock import ScaledClock

    clock = ScaledClock(1000.0)
    t0 = clock.now_ns()
    clock.release_until(t0 + 10_000_000)
    time.sleep(0.2)  # 200 s of rig time at x1000, were it free
    held = clock.now_ns()
    assert t0 < held <= t0 + 10_000_000
    clock.sleep_until(t0 + 5_000_000)  # inside the horizon: returns
    clock.release_until(None)
    time.sleep(0.002)
    free = clock.now_ns()
    assert free > held + 100_000_000  # x1000 from where it stopped, no jump back or ahead
    assert free < held + 100_000_000_000  # not the 200 s it spent held (100 ms of wall slack)
