"""One contract for the simulated and the real drivers: whatever the rig is built with, the loop
can rely on the same behaviour. Real drivers run at their boundary (emulated bus, fake SDK)."""

import numpy as np
import pytest
from conftest import FakeClock, wait_until
from dxl_emulator import DxlBus
from test_drivers import HOME, FakeInputDevice, FakeRealSense, FakeXArmAPI

from collect.robots.models import LEAP_LOWER, LEAP_UPPER, ArmKinematics
from collect.robots.sim import SimArm, SimEndEffector


def _sim_arm():
    k = ArmKinematics.xarm6()
    a = SimArm(k.joint_names, HOME, k.lower, k.upper, 3.14, FakeClock())
    return a, (lambda: None)


def _xarm():
    from collect.robots.xarm import XArmDriver

    clock = FakeClock()
    a = XArmDriver("10.0.0.2", ArmKinematics.xarm6(), 3.14, 100, clock, api_factory=FakeXArmAPI)
    a.tick = lambda: clock.advance(10_000_000)
    return a, (lambda: None)


@pytest.fixture(params=["sim", "xarm"])
def arm(request):
    a, cleanup = {"sim": _sim_arm, "xarm": _xarm}[request.param]()
    a.connect()
    yield a
    a.close()
    cleanup()


def test_arm_contract(arm):
    from collect.robots.base import Arm

    assert isinstance(arm, Arm)  # every member the loop relies on (fault and error_code included)
    assert arm.fault == "" and arm.error_code in (None, 0)
    q0 = arm.read_q()
    assert q0.shape == (6,) and np.allclose(q0, HOME, atol=1e-6)
    assert tuple(arm.joint_names) == tuple(f"joint{i}" for i in range(1, 7))
    k = ArmKinematics.xarm6()
    wild = np.array([9.0, 9.0, 9.0, -9.0, 9.0, -9.0])
    getattr(arm, "tick", lambda: None)()
    sent = arm.send_q(wild)
    assert np.all(sent >= k.lower - 1e-9) and np.all(sent <= k.upper + 1e-9)  # never beyond the limits
    arm.hold()
    assert arm.read_q().shape == (6,)


def _sim_hand():
    return SimEndEffector("leap", 16, np.zeros(16), LEAP_LOWER, LEAP_UPPER, 8.48, FakeClock()), (lambda: None)


def _dxl_hand():
    from collect.robots.leap_dynamixel import LeapDynamixel

    bus = DxlBus()
    return LeapDynamixel(bus.port), bus.close


def _gripper():
    from collect.robots.xarm import XArmDriver, XArmGripper

    a = XArmDriver("10.0.0.2", ArmKinematics.xarm6(), 3.14, 100, FakeClock(), api_factory=FakeXArmAPI)
    a.connect()
    return XArmGripper(a), a.close


def _vacuum():
    from collect.robots.xarm import XArmDriver, XArmVacuum

    a = XArmDriver("10.0.0.2", ArmKinematics.xarm6(), 3.14, 100, FakeClock(), api_factory=FakeXArmAPI)
    a.connect()
    return XArmVacuum(a), a.close


def _sim_gripper():
    return SimEndEffector("gripper", 1, np.zeros(1), [0.0], [1.0], 2.0, FakeClock()), (lambda: None)


@pytest.fixture(params=["sim-leap", "dynamixel-leap", "sim-gripper", "xarm-gripper", "xarm-vacuum"])
def end_effector(request):
    ee, cleanup = {
        "sim-leap": _sim_hand,
        "dynamixel-leap": _dxl_hand,
        "sim-gripper": _sim_gripper,
        "xarm-gripper": _gripper,
        "xarm-vacuum": _vacuum,
    }[request.param]()
    ee.connect()
    yield ee
    ee.close()
    cleanup()


def test_end_effector_contract(end_effector):
    from collect.robots.base import EndEffector

    ee = end_effector
    assert isinstance(ee, EndEffector) and ee.fault == ""
    ee.hold()  # holding before any command is allowed
    assert ee.kind in ("leap", "gripper", "vacuum") and ee.dof == (16 if ee.kind == "leap" else 1)
    q = ee.read_q()
    assert q.shape == (ee.dof,)
    lo = np.asarray(LEAP_LOWER if ee.kind == "leap" else [0.0])
    hi = np.asarray(LEAP_UPPER if ee.kind == "leap" else [1.0])
    sent = ee.send_q(np.full(ee.dof, 50.0))
    assert sent.shape == (ee.dof,) and np.all(sent <= hi + 1e-3) and np.all(sent >= lo - 1e-3)
    sent = ee.send_q(np.full(ee.dof, -50.0))
    assert np.all(sent >= lo - 1e-3)


def _sim_camera():
    from collect.devices.camera import SimCamera
    from collect.messages import CameraIntrinsics

    K = CameraIntrinsics(64, 48, 60, 60, 32, 24)
    return SimCamera("c", K, np.eye(4), 30, lambda T, K: np.zeros((K.height, K.width, 3), np.uint8), FakeClock())


def _realsense():
    from collect.devices.camera import RealSenseCamera

    return RealSenseCamera("c", "123456", 640, 480, 30, FakeClock(), rs=FakeRealSense())


def _opencv(tmp_path):
    import cv2

    from collect.devices.camera import OpenCVCamera
    from collect.messages import CameraIntrinsics

    video = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for _ in range(20):
        w.write(np.zeros((48, 64, 3), np.uint8))
    w.release()
    return OpenCVCamera("c", str(video), 64, 48, 10, CameraIntrinsics(64, 48, 60, 60, 32, 24), FakeClock())


@pytest.mark.parametrize("make", ["sim", "realsense", "opencv"])
def test_camera_contract(make, tmp_path):
    from collect.devices.camera import Camera

    cam = {"sim": _sim_camera, "realsense": _realsense, "opencv": lambda: _opencv(tmp_path)}[make]()
    assert isinstance(cam, Camera)
    try:
        K = cam.intrinsics
        f = cam.grab()
        assert f.color.shape == (K.height, K.width, 3) and f.color.dtype == np.uint8 and f.jpeg[:2] == b"\xff\xd8"
        assert f.depth_m is None or f.depth_m.shape == (K.height, K.width)
        assert cam.latest is f and cam.frames == 1
        got = []
        cam.start(lambda fr: got.append(fr) or True)
        assert wait_until(lambda: len(got) >= 2)
        cam.stop()
        assert cam.delivered >= 2
    finally:
        cam.close()


@pytest.mark.parametrize("make", ["scripted", "web", "evdev"])
def test_pedal_contract(make):
    import evdev

    from collect.config import PedalAction
    from collect.devices.pedal import EvdevPedal, ScriptedPedal
    from collect.preview.viewer import WebPedal

    clock = FakeClock()
    if make == "scripted":
        p = ScriptedPedal((PedalAction(0.0, "press"), PedalAction(0.01, "release")), "three_switch", clock)
        p.restart(clock.now_ns())
        clock.advance(int(0.5e9))
    elif make == "web":
        p = WebPedal(clock)
        p.press(0, True)
        p.press(0, False)
    else:
        dev = FakeInputDevice()
        p = EvdevPedal(dev, ("KEY_A", "KEY_B", "KEY_C"), clock)
        dev.push(evdev.ecodes.KEY_A, 1)
        dev.push(evdev.ecodes.KEY_A, 0)
        assert wait_until(lambda: p._q.qsize() >= 2)
    try:
        events = p.poll()
        assert [(e.switch, e.pressed) for e in events] == [(0, True), (0, False)]
        assert all(isinstance(e.t_ns, int) for e in events) and p.poll() == []
        assert isinstance(p.description, str) and p.description
    finally:
        p.close()


@pytest.mark.parametrize(
    "make", ["scripted-body", "scripted-glove", "vmc", "udcap", "rebocap", "replay", "web-body", "webxr-hand"]
)
def test_input_source_contract(make, tmp_path):
    """Every input source has the members the loop relies on: latest, restart, close, description
    and its stream counters."""
    import dataclasses

    from test_devices import FakeRebocapSdk

    from collect.config import load_rig, load_task
    from collect.devices.base import BodySource, HandSource
    from collect.devices.streams import StreamStats
    from collect.rig import body_source, hand_source, input_sources

    clock = FakeClock()
    cfg, task = load_rig(), load_task("hang")
    if make.startswith("scripted"):
        script, body, hand = input_sources(cfg, task, clock)
        src, proto = (body, BodySource) if make == "scripted-body" else (hand, HandSource)
        (hand if src is body else body).close()
    elif make == "vmc":
        src, proto = (
            body_source(
                dataclasses.replace(cfg, body=dataclasses.replace(cfg.body, source="vmc", port=0)), clock, None
            ),
            BodySource,
        )
    elif make == "udcap":
        src, proto = (
            hand_source(
                dataclasses.replace(cfg, hand_input=dataclasses.replace(cfg.hand_input, source="udcap", port=0)),
                clock,
                None,
            ),
            HandSource,
        )
    elif make in ("web-body", "webxr-hand"):
        from collect.rig import virtual_inputs
        from collect.robots.models import ArmKinematics

        kind = make.split("-")[0]
        vcfg = dataclasses.replace(
            cfg,
            body=dataclasses.replace(cfg.body, source=kind),
            hand_input=dataclasses.replace(cfg.hand_input, source=kind),
        )
        virtual = virtual_inputs(vcfg, clock, ArmKinematics.from_config(cfg.arm.model, cfg.arm.tool_offset_m))
        if make == "web-body":
            src, proto = body_source(vcfg, clock, None, virtual), BodySource
        else:
            src, proto = hand_source(vcfg, clock, None, virtual), HandSource
    elif make == "rebocap":
        from collect.devices.body import RebocapSource

        src, proto = RebocapSource(clock, 7690, sdk_module=FakeRebocapSdk()), BodySource
    else:
        from collect.devices.body import amass_replay

        path = tmp_path / "m.npz"
        np.savez(path, poses=np.zeros((5, 165)), trans=np.zeros((5, 3)), mocap_frame_rate=30.0)
        src, proto = amass_replay(path, clock), BodySource
    try:
        assert isinstance(src, proto) and isinstance(src.stats, StreamStats) and src.description
        src.restart(clock.now_ns())
        assert set(src.stats.since(src.stats.snapshot())) >= {
            "packets",
            "frames",
            "malformed",
            "disconnects",
            "malformed_by_reason",
            "last_error",
        }
    finally:
        src.close()
