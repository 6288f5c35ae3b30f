"""Operator input sources against real sockets on loopback: good packets decode to the right values;
fuzzed streams raise nothing and produce no frame; a stalled stream makes the loop hold the robot."""

import dataclasses
import json
import os
import socket

import numpy as np
import pytest
from conftest import FakeClock, wait_until
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder
from scipy.spatial.transform import Rotation

from collect.devices import udcap
from collect.devices.body import RebocapSource, VmcSource, amass_replay, mcap_replay
from collect.teleop.skeleton import JOINT_INDEX


def _send(port, data):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(data, ("127.0.0.1", port))


GOOD = np.concatenate([np.linspace(-30, 90, 24), [1.0, 0.0, 0.0, 0.0]])

FUZZ_UDCAP = [
    os.urandom(200),
    b"",
    udcap.encode(GOOD)[:-7],  # truncated JSON
    b"[1, 2, 3]",
    json.dumps({"Glove": {"Parameter": [{"Name": "r0", "Value": 1.0}]}}).encode(),  # incomplete
    udcap.encode(np.where(np.arange(28) == 2, np.nan, GOOD)),  # json writes NaN, Python reads it
    udcap.encode(np.where(np.arange(28) == 3, 1e300, GOOD)),
    udcap.encode(np.where(np.arange(28) == 5, np.inf, GOOD)),
    udcap.encode(np.where(np.arange(28) == 25, 7.0, GOOD)),  # quaternion component out of range
    json.dumps({"Glove": {"Parameter": [{"Name": f"r{k}", "Value": "x"} for k in range(28)]}}).encode(),
    b"\xff\xfe" * 50,
]


def test_udcap_good_packet_then_fuzz_on_a_real_socket():
    clock = FakeClock()
    src = udcap.UdcapSource(clock, "127.0.0.1", 0, "right")
    try:
        assert src.latest() is None
        _send(src.port, udcap.encode(GOOD, "right"))
        assert wait_until(lambda: src.latest() is not None)
        frame = src.latest()
        assert np.allclose(frame.values_deg, GOOD) and frame.side == "right"
        # The left hand's packet does not feed the right hand.
        _send(src.port, udcap.encode(GOOD * 0.5, "left"))
        for data in FUZZ_UDCAP:
            _send(src.port, data)
        assert wait_until(lambda: src.stats.packets == 2 + len(FUZZ_UDCAP))
        assert src.stats.frames == 1
        assert src.stats.malformed == 1 + len(FUZZ_UDCAP)
        assert np.allclose(src.latest().values_deg, GOOD)  # nothing bad was passed on
        assert src._listener._thread.is_alive()
    finally:
        src.close()


def test_udcap_listens_on_loopback_by_default():
    src = udcap.UdcapSource(FakeClock(), port=0)
    try:
        assert src._listener.address == "127.0.0.1"
    finally:
        src.close()


def _vmc(bones, root=None, bundle=True):
    msgs = []
    if root is not None:
        b = OscMessageBuilder("/VMC/Ext/Root/Pos")
        for a in ["root", *root]:
            b.add_arg(a)
        msgs.append(b.build())
    for name, pos, quat in bones:
        b = OscMessageBuilder("/VMC/Ext/Bone/Pos")
        for a in [name, *pos, *quat]:
            b.add_arg(a)
        msgs.append(b.build())
    if not bundle:
        return msgs[0].dgram
    bb = OscBundleBuilder(IMMEDIATELY)
    for m in msgs:
        bb.add_content(m)
    return bb.build().dgram


def test_vmc_bones_map_to_smplx_joints_with_mirrored_axes():
    clock = FakeClock()
    src = VmcSource(clock, "127.0.0.1", 0)
    try:
        q_unity = Rotation.from_euler("xyz", [20, 30, 40], degrees=True).as_quat()
        _send(src.port, _vmc([("RightLowerArm", (0, 0, 0), q_unity)], root=(0.1, 0.9, 0.2, 0, 0, 0, 1)))
        assert wait_until(lambda: src.latest() is not None)
        f = src.latest()
        expect = Rotation.from_quat([q_unity[0], -q_unity[1], -q_unity[2], q_unity[3]]).as_rotvec()
        assert np.allclose(f.local_rotvec[JOINT_INDEX["right_elbow"]], expect, atol=1e-6)
        assert np.allclose(f.root_trans, [-0.1, 0.9, 0.2], atol=1e-6)
        fuzz = [
            os.urandom(64),
            b"/VMC/Ext/Bone/Pos\x00",
            _vmc([("RightHand", (0, 0, 0), (float("nan"), 0, 0, 1))]),
            _vmc([("RightHand", (1e9, 0, 0), (0, 0, 0, 1))]),
            _vmc([("RightHand", (0, 0, 0), (0, 0, 0, 0))]),
        ]
        b = OscMessageBuilder("/VMC/Ext/Bone/Pos")
        b.add_arg("RightHand")
        fuzz.append(b.build().dgram)  # too few arguments
        for data in fuzz:
            _send(src.port, data)
        assert wait_until(lambda: src.stats.packets == 1 + len(fuzz))
        assert src.stats.frames == 1 and src.stats.malformed == len(fuzz)
        assert np.allclose(src.latest().local_rotvec[JOINT_INDEX["right_wrist"]], 0)
    finally:
        src.close()


class FakeRebocapSdk:
    """The SDK wrapper's published surface (facts/devices.md): RebocapWsSdk(coordinate_type,
    use_global_rotation), pose and exception-close callbacks, open(port) -> code, close()."""

    class CoordinateType:
        DefaultCoordinate = 0
        UnityCoordinate = 1

    def __init__(self, open_code=0, old=False):
        self.open_code, self.old = open_code, old

    def RebocapWsSdk(self, coordinate_type=0, use_global_rotation=None):
        if self.old and use_global_rotation is not None:
            raise TypeError("RebocapWsSdk() got an unexpected keyword argument 'use_global_rotation'")
        outer = self
        outer.args = (coordinate_type, use_global_rotation)

        class Sdk:
            def set_pose_msg_callback(self, cb):
                outer.cb = cb

            def set_exception_close_callback(self, cb):
                outer.close_cb = cb

            def open(self, port):
                outer.port = port
                return outer.open_code

            def close(self):
                outer.closed = True

        outer.sdk = Sdk()
        return outer.sdk


def test_rebocap_decodes_pose24_and_rejects_bad_frames():
    fake = FakeRebocapSdk()
    src = RebocapSource(FakeClock(), 7690, sdk_module=fake)
    assert fake.port == 7690
    pose = np.tile([0.0, 0.0, 0.0, 1.0], (24, 1))
    pose[19] = Rotation.from_euler("x", 30, degrees=True).as_quat()  # right elbow
    fake.cb(fake.sdk, [0.0, 0.9, 0.1], pose.tolist(), -1, 0)
    f = src.latest()
    # Default preset (z backward) -> SMPL-X (z forward): z flips, the x rotation flips sign.
    assert np.allclose(f.root_trans, [0.0, 0.9, -0.1])
    assert np.allclose(f.local_rotvec[19], Rotation.from_euler("x", -30, degrees=True).as_rotvec())
    for bad in ([[np.nan] * 4] * 24, [[0, 0, 0, 0]] * 24, [[0, 0, 0, 1]] * 10):
        fake.cb(fake.sdk, [0, 0, 0], bad, -1, 0)
    fake.cb(fake.sdk, [1e6, 0, 0], pose.tolist(), -1, 0)
    assert src.stats.malformed == 4 and src.latest() is f
    assert fake.args == (0, False)  # the default coordinates, local rotations
    assert src.stats.errors == {"not finite": 1, "out of range": 2, "bad shape": 1}
    fake.close_cb(fake.sdk)  # the app quit: seen as a disconnect with its reason, not only a stall
    assert src.stats.disconnects == 1 and "connection closed" in src.stats.last_error
    old = FakeRebocapSdk(old=True)
    RebocapSource(FakeClock(), 7690, sdk_module=old)
    assert old.args == (0, None)  # an older wrapper: coordinate type only
    with pytest.raises(RuntimeError, match="cannot connect"):
        RebocapSource(FakeClock(), 7690, sdk_module=FakeRebocapSdk(open_code=2))
    with pytest.raises(RuntimeError, match="rebocap_ws_sdk"):
        RebocapSource(FakeClock(), 7690)  # the vendor wrapper is not installed here


def test_amass_replay_plays_frames_on_the_clock(tmp_path):
    n = 30
    poses = np.zeros((n, 165))
    poses[:, 3 * 19] = np.linspace(0, 1, n)  # right elbow, x component
    path = tmp_path / "motion.npz"
    np.savez(path, poses=poses, trans=np.zeros((n, 3)), betas=np.zeros(16), mocap_frame_rate=30.0)
    clock = FakeClock()
    src = amass_replay(path, clock)
    src.restart(clock.now_ns())
    assert src.latest().seq == 0
    clock.advance(int(0.5e9))
    f = src.latest()
    assert f.seq == 15 and np.isclose(f.local_rotvec[19, 0], 15 / 29)
    bad = tmp_path / "bad.npz"
    np.savez(bad, poses=np.zeros((5, 10)), trans=np.zeros((5, 3)), mocap_frame_rate=30.0)
    with pytest.raises(ValueError, match="expected"):
        amass_replay(bad, clock)


def test_mcap_replay_of_recorded_glove(tmp_path):
    from collect.episode import log as L

    clock = FakeClock()
    log = L.EpisodeLog(tmp_path / "e.mcap", clock)
    for i in range(10):
        log.write(
            L.T_GLOVE,
            clock.now_ns(),
            {"t_ns": clock.now_ns(), "seq": i, "side": "right", "values_deg": [float(i)] * 28},
        )
        clock.advance(10_000_000)
    log.close()
    src = mcap_replay(tmp_path / "e.mcap", clock, "/input/glove")
    src.restart(clock.now_ns())
    clock.advance(45_000_000)
    assert src.latest().values_deg[0] == 4.0


def test_stalled_glove_stream_holds_the_robot():
    from conftest import SHORT_TASK
    from test_modes import ListPedal, NullLog

    from collect.config import load_rig, load_task
    from collect.episode.loop import EpisodeLoop
    from collect.rig import build_rig

    clock = FakeClock()
    base = load_rig()
    cfg = dataclasses.replace(base, cameras=(), hand_input=dataclasses.replace(base.hand_input, source="udcap", port=0))
    task = load_task(str(SHORT_TASK))
    task = dataclasses.replace(task, time_limit_s=100.0, operator=dataclasses.replace(task.operator, pedal=()))
    rig = build_rig(cfg, task, clock, keyboard=False)
    rig.pedal = ListPedal(clock)
    try:
        rig.reset_episode()
        log = NullLog()
        loop = EpisodeLoop(rig, rig.new_pipeline(), task, "preview", log)
        loop.begin(clock.now_ns())
        port = rig.hand.port

        def cycle(send: bool):
            if send:
                n = rig.hand.stats.frames
                _send(port, udcap.encode(GOOD))
                assert wait_until(lambda: rig.hand.stats.frames > n)
            clock.advance(10_000_000)
            before = rig.arm.commands_received
            loop.step(clock.now_ns())
            return rig.arm.commands_received - before

        assert sum(cycle(True) for _ in range(20)) == 20 and not loop.stalled
        sent = [cycle(False) for _ in range(30)]  # 300 ms of silence > 100 ms timeout
        assert loop.stalled and sum(sent[12:]) == 0  # held once the timeout passed
        assert any(p.get("event") == "stall" for _, _, p in log.records)
        assert sum(cycle(True) for _ in range(5)) == 5 and not loop.stalled  # resumes
    finally:
        rig.close()
