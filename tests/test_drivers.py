"""Hardware drivers at their protocol / SDK boundary: the LEAP hand on an emulated Dynamixel bus
(through the real dynamixel-sdk), the xArm through a fake XArmAPI, the pedal through evdev."""

import math
import time

import numpy as np
import pytest
from conftest import wait_until
from dxl_emulator import SYNC_WRITE, DxlBus

from collect.robots.leap_dynamixel import DynamixelError, LeapDynamixel, to_ticks
from collect.robots.models import LEAP_LOWER, LEAP_UPPER


@pytest.fixture
def bus():
    b = DxlBus()
    yield b
    b.close()


def test_leap_connect_configures_every_motor(bus):
    hand = LeapDynamixel(bus.port, kp=600, kp_side=450, kd=200, kd_side=150, current_limit_ma=350)
    hand.connect()
    try:
        for i in range(16):
            side = i in (0, 4, 8)
            assert bus.value(i, 11, 1) == 5  # current-based position
            assert bus.value(i, 64, 1) == 1 and bus.value(i, 9, 1) == 0
            assert bus.value(i, 84, 2) == (450 if side else 600) and bus.value(i, 80, 2) == (150 if side else 200)
            assert bus.value(i, 102, 2) == 350
        assert bus.bad_packets == 0
    finally:
        hand.close()
    assert all(bus.value(i, 64, 1) == 0 for i in range(16))  # torque off at close


def test_leap_goal_positions_offset_by_pi_in_name_order_and_clipped(bus):
    hand = LeapDynamixel(bus.port)
    hand.connect()
    try:
        q = np.linspace(-2.0, 3.0, 16)  # some beyond the limits
        sent = hand.send_q(q)
        clipped = np.clip(q, LEAP_LOWER, LEAP_UPPER)
        assert wait_until(lambda: bus.value(15, 116, 4) != 0)  # the bus emulator has taken the sync write
        for i in range(16):  # motor id i gets joint '<i>'
            assert bus.value(i, 116, 4) == round((clipped[i] + math.pi) * 4096 / (2 * math.pi))
        assert np.allclose(sent, clipped, atol=2 * math.pi / 4096)
        assert np.allclose(hand.read_q(), clipped, atol=2 * math.pi / 4096)
        assert to_ticks(np.array([0.0]))[0] == 2048  # URDF 0 = hardware pi = flat
        bus.set_value(3, 126, 2, -120)  # present current, signed
        hand.read_q()
        assert hand.current_ma[3] == -120
    finally:
        hand.close()


def test_leap_retries_corrupt_replies_then_holds_and_marks(bus):
    hand = LeapDynamixel(bus.port, retries=2)
    hand.connect()
    try:
        good = hand.send_q(np.full(16, 0.3))
        assert wait_until(lambda: bus.value(15, 116, 4) != 0)
        bus.corrupt_next = 2  # two bad CRCs: retried, no fault
        assert np.allclose(hand.read_q(), good, atol=1e-3) and hand.fault == "" and hand.comm_errors >= 1
        bus.drop_next = 10_000  # the bus goes silent: timeouts
        q = hand.read_q()
        assert "holding" in hand.fault and np.allclose(q, good, atol=1e-3)  # the last good state
        writes = sum(1 for r in bus.received if r[1] == SYNC_WRITE)
        hand.send_q(np.full(16, 1.0))
        assert sum(1 for r in bus.received if r[1] == SYNC_WRITE) == writes  # nothing more is sent
    finally:
        bus.drop_next = 0
        hand.close()


def test_leap_connect_retries_a_lost_ping_reply(bus):
    bus.drop_next = 1  # motor 0's first ping reply is lost: retried, not reported missing
    hand = LeapDynamixel(bus.port, retries=1)
    hand.connect()
    try:
        assert hand.comm_errors >= 1 and hand.fault == ""
    finally:
        hand.close()


def test_leap_missing_motor_or_port_is_a_clear_error():
    b = DxlBus(ids=range(15))
    try:
        with pytest.raises(DynamixelError, match=r"no reply from motor\(s\) \[15\]"):
            LeapDynamixel(b.port, retries=0).connect()
    finally:
        b.close()
    with pytest.raises(DynamixelError, match="cannot open /dev/nonexistent-dxl"):
        LeapDynamixel("/dev/nonexistent-dxl").connect()


def test_leap_motor_error_status_fails_start_up(bus):
    bus.error_byte = 0x02  # an instruction error in every status packet
    with pytest.raises(DynamixelError, match="motor 0 write"):
        LeapDynamixel(bus.port, retries=1).connect()


# ------------------------------------------------------------------ xArm

import threading  # noqa: E402

from conftest import FakeClock  # noqa: E402

from collect.robots.models import ArmKinematics  # noqa: E402
from collect.robots.xarm import XArmDriver, XArmError, XArmGripper, XArmVacuum  # noqa: E402

HOME = np.array([0.0, -0.3255, -0.5602, 0.0, 0.8857, 0.0])


class FakeXArmAPI:
    """The XArmAPI surface the driver uses; records every call; can block, fail and raise errors."""

    def __init__(self, ip, connected=True, error_code=0):
        self.ip, self._connected, self.error_code = ip, connected, 0
        self._pending_error = error_code
        self.calls = []
        self.q = HOME.copy()
        self.callbacks = {}
        self.block = threading.Event()
        self.block.set()  # set = calls do not block
        self.in_call = threading.Event()
        self.servo_return = 0
        self.gripper_pos = 850

    connected = property(lambda self: self._connected and ("connect",) in self.calls)

    def _rec(self, *c):
        self.calls.append(c)

    def register_error_warn_changed_callback(self, fn):
        self._rec("register_error_warn")
        self.callbacks["error"] = fn

    def register_connect_changed_callback(self, fn):
        self._rec("register_connect")
        self.callbacks["connect"] = fn

    def register_state_changed_callback(self, fn):
        self._rec("register_state")

    def connect(self):
        self._rec("connect")
        self.error_code = self._pending_error

    def disconnect(self):
        self._rec("disconnect")

    def motion_enable(self, enable=True):
        self._rec("motion_enable", enable)
        return 0

    def set_mode(self, m):
        self._rec("set_mode", m)
        return 0

    def set_state(self, s):
        self._rec("set_state", s)
        return 0

    def clean_error(self):
        self._rec("clean_error")
        return 0

    def clean_warn(self):
        self._rec("clean_warn")
        return 0

    def emergency_stop(self):
        self._rec("emergency_stop")

    def get_servo_angle(self, is_radian=True):
        return 0, list(self.q) + [0.0]

    def set_servo_angle_j(self, angles, is_radian=True):
        self.in_call.set()
        self.block.wait(5)
        self._rec("set_servo_angle_j", tuple(angles))
        self.in_call.clear()
        if self.servo_return == 0:
            self.q = np.asarray(angles)
        return self.servo_return

    def set_gripper_enable(self, on):
        self._rec("set_gripper_enable", on)
        return 0

    def set_gripper_mode(self, m):
        self._rec("set_gripper_mode", m)
        return 0

    def set_gripper_position(self, pos, wait=False, speed=None):
        self._rec("set_gripper_position", pos)
        self.gripper_pos = pos
        return 0

    def get_gripper_position(self):
        return 0, self.gripper_pos

    def set_vacuum_gripper(self, on):
        self._rec("set_vacuum_gripper", on)
        return 0

    def servo_commands(self):
        return [np.array(c[1]) for c in self.calls if c[0] == "set_servo_angle_j"]


@pytest.fixture
def xarm():
    clock = FakeClock()
    fake = {}

    def factory(ip):
        fake["api"] = FakeXArmAPI(ip)
        return fake["api"]

    d = XArmDriver(
        "192.168.1.208", ArmKinematics.xarm6(), velocity_limit=3.14, rate_hz=100, clock=clock, api_factory=factory
    )
    d.connect()
    yield d, fake["api"], clock
    d.close()


def test_xarm_start_sequence_callbacks_first_then_servo_mode(xarm):
    d, api, _ = xarm
    names = [c[0] for c in api.calls]
    assert names.index("register_error_warn") < names.index("connect")
    assert names.index("register_connect") < names.index("connect")
    seq = [c for c in api.calls if c[0] in ("motion_enable", "set_mode", "set_state")]
    assert seq == [("motion_enable", True), ("set_mode", 1), ("set_state", 0)]
    assert np.allclose(d.read_q(), HOME)


def test_xarm_clips_velocity_limits_10mm_and_rate(xarm):
    d, api, clock = xarm
    target = HOME + np.array([1.0, 0, 0, 0, 0, 0])
    clock.advance(10_000_000)
    sent = d.send_q(target)
    assert abs(sent[0] - HOME[0]) <= 3.14 / 100 + 1e-9  # one period of the velocity limit
    p0, _ = d.kin.fk(HOME)
    p1, _ = d.kin.fk(sent)
    assert np.linalg.norm(p1 - p0) <= 0.010 + 1e-6  # servo mode: at most 10 mm per command
    clock.advance(1_000_000)  # 1 ms later: above 250 Hz, not sent
    again = d.send_q(target)
    assert np.allclose(again, sent) and d.skipped_rate == 1
    beyond = HOME.copy()
    beyond[2] = 5.0
    clock.advance(10_000_000)
    assert d.send_q(beyond)[2] <= d.upper[2] + 1e-9
    assert wait_until(lambda: len(api.servo_commands()) >= 1)


def test_xarm_blocking_sdk_call_never_blocks_the_loop_newest_command_wins(xarm):
    d, api, clock = xarm
    api.block.clear()  # the next set_servo_angle_j blocks (SDK issue 154)
    clock.advance(10_000_000)
    first = d.send_q(HOME + 0.01)
    assert wait_until(api.in_call.is_set)
    returned = []
    for k in range(5):  # the loop keeps going while the SDK call is stuck
        clock.advance(10_000_000)
        returned.append(d.send_q(HOME + 0.01 * (k + 2)))
    assert api.in_call.is_set() and len(returned) == 5  # all returned while the call was blocked
    api.block.set()
    assert wait_until(lambda: len(api.servo_commands()) >= 2)
    time.sleep(0.05)
    cmds = api.servo_commands()
    assert np.allclose(cmds[0], first) and np.allclose(cmds[-1], returned[-1]) and len(cmds) == 2


def test_xarm_error_callback_stops_streaming_and_recovery(xarm):
    d, api, clock = xarm
    api.callbacks["error"]({"error_code": 22, "warn_code": 0})
    assert d.fault == "xArm error C22: self-collision" and d.error_code == 22
    n = len(api.servo_commands())
    clock.advance(10_000_000)
    d.send_q(HOME + 0.01)
    time.sleep(0.05)
    assert len(api.servo_commands()) == n  # nothing reaches the arm after an error
    d.recover()
    tail = [c for c in api.calls if c[0] in ("clean_error", "clean_warn", "motion_enable", "set_mode", "set_state")][
        -5:
    ]
    assert tail == [("clean_error",), ("clean_warn",), ("motion_enable", True), ("set_mode", 1), ("set_state", 0)]
    assert d.fault == ""
    clock.advance(10_000_000)
    d.send_q(HOME + 0.01)
    assert wait_until(lambda: len(api.servo_commands()) == n + 1)


def test_xarm_emergency_stop_and_bad_return_code(xarm):
    d, api, clock = xarm
    api.servo_return = -9
    clock.advance(10_000_000)
    d.send_q(HOME + 0.01)
    assert wait_until(lambda: d.fault != "")
    assert "-9" in d.fault and "emergency stop" in d.fault
    d.recover()
    api.servo_return = 0
    d.emergency_stop()
    assert ("emergency_stop",) in api.calls and "emergency stop" in d.fault


def test_xarm_connection_and_controller_errors_at_start():
    k = ArmKinematics.xarm6()
    with pytest.raises(XArmError, match="no xArm controller answers at 10.0.0.9"):
        XArmDriver(
            "10.0.0.9", k, 3.14, 100, FakeClock(), api_factory=lambda ip: FakeXArmAPI(ip, connected=False)
        ).connect()
    with pytest.raises(XArmError, match="C31"):
        XArmDriver(
            "10.0.0.9", k, 3.14, 100, FakeClock(), api_factory=lambda ip: FakeXArmAPI(ip, error_code=31)
        ).connect()
    with pytest.raises(XArmError, match="arm.ip is empty"):
        XArmDriver("", k, 3.14, 100, FakeClock())


def test_xarm_gripper_and_vacuum_map_to_sdk_calls(xarm):
    d, api, _ = xarm
    g = XArmGripper(d)
    g.connect()
    assert ("set_gripper_enable", True) in api.calls
    g.send_q([1.0])
    assert api.calls[-1] == ("set_gripper_position", 0)  # closed
    g.send_q([0.25])
    assert api.calls[-1] == ("set_gripper_position", 638)
    assert g.read_q()[0] == pytest.approx(1 - 638 / 850)
    v = XArmVacuum(d)
    v.send_q([0.9])
    v.send_q([0.8])  # no repeat while on
    assert [c for c in api.calls if c[0] == "set_vacuum_gripper"] == [("set_vacuum_gripper", True)]
    v.close()
    assert api.calls[-1] == ("set_vacuum_gripper", False)  # never left on


# ------------------------------------------------------------------ pedal (evdev)

import os  # noqa: E402
from types import SimpleNamespace  # noqa: E402

from collect.devices.pedal import EvdevPedal, PedalDeviceError, find_evdev_device  # noqa: E402


class FakeInputDevice:
    """An evdev.InputDevice stand-in: a pipe's read end as its fd, events queued by the test."""

    def __init__(self, path="/dev/input/event7", name="PCsensor FootSwitch", vendor=0x0C45, product=0x7403):
        self.path, self.name = path, name
        self.info = SimpleNamespace(vendor=vendor, product=product)
        self.fd, self._w = os.pipe()
        self.pending = []
        self.grabbed = False

    def grab(self):
        self.grabbed = True

    def ungrab(self):
        self.grabbed = False

    def push(self, code, value):
        import evdev

        self.pending.append(SimpleNamespace(type=evdev.ecodes.EV_KEY, code=code, value=value))
        os.write(self._w, b"x")

    def read(self):
        os.read(self.fd, 4096)
        out, self.pending = self.pending, []
        return out

    def close(self):
        for fd in (self.fd, self._w):
            try:
                os.close(fd)
            except OSError:
                pass


def test_evdev_pedal_maps_keys_to_switches_ignores_repeats():
    import evdev

    dev = FakeInputDevice()
    pedal = EvdevPedal(dev, ("KEY_A", "KEY_B", "KEY_C"), FakeClock(), grab=True)
    try:
        assert dev.grabbed and "grabbed" in pedal.description and "/dev/input/event7" in pedal.description
        K = evdev.ecodes
        for code, value in (
            (K.KEY_A, 1),
            (K.KEY_A, 2),
            (K.KEY_A, 2),
            (K.KEY_A, 0),
            (K.KEY_B, 1),
            (K.KEY_B, 0),
            (K.KEY_Z, 1),
        ):
            dev.push(code, value)
        assert wait_until(lambda: pedal._q.qsize() >= 4)
        events = pedal.poll()
        assert [(e.switch, e.pressed) for e in events] == [(0, True), (0, False), (1, True), (1, False)]
    finally:
        pedal.close()
    assert not dev.grabbed
    with pytest.raises(PedalDeviceError, match="not an evdev key name"):
        EvdevPedal(FakeInputDevice(), ("KEY_NOPE",), FakeClock())


def test_evdev_device_lookup_by_vendor_product_and_clear_errors():
    devs = {
        "/dev/input/event3": FakeInputDevice("/dev/input/event3", "keyboard", 0x046D, 0xC31C),
        "/dev/input/event7": FakeInputDevice(),
    }
    fake_evdev = SimpleNamespace(list_devices=lambda: list(devs), InputDevice=lambda p: devs[p])
    assert find_evdev_device("0c45:7403", fake_evdev).path == "/dev/input/event7"
    with pytest.raises(PedalDeviceError, match="no input device 05f3:00ff; present: /dev/input/event3 046d:c31c"):
        find_evdev_device("05f3:00ff", fake_evdev)
    with pytest.raises(PedalDeviceError, match="expected a path or vendor:product"):
        find_evdev_device("pedal", fake_evdev)
    with pytest.raises(PedalDeviceError, match="cannot open pedal /dev/input/event99"):
        find_evdev_device("/dev/input/event99")


def _uinput_available():
    try:
        import evdev

        evdev.UInput().close()
        return True, ""
    except Exception as exc:
        return (
            False,
            f"no virtual input devices here ({type(exc).__name__}: {exc}); /dev/uinput needs the uinput module",
        )


@pytest.mark.skipif(not _uinput_available()[0], reason=_uinput_available()[1])
def test_evdev_pedal_on_a_virtual_input_device():
    import evdev

    K = evdev.ecodes
    ui = evdev.UInput({K.EV_KEY: [K.KEY_A, K.KEY_B, K.KEY_C]}, name="collect-test-pedal", vendor=0x1234, product=0x5678)
    try:
        time.sleep(0.3)
        pedal = EvdevPedal(find_evdev_device("1234:5678"), ("KEY_A", "KEY_B", "KEY_C"), FakeClock())
        try:
            ui.write(K.EV_KEY, K.KEY_B, 1)
            ui.write(K.EV_KEY, K.KEY_B, 0)
            ui.syn()
            assert wait_until(lambda: pedal._q.qsize() >= 2)
            assert [(e.switch, e.pressed) for e in pedal.poll()] == [(1, True), (1, False)]
        finally:
            pedal.close()
    finally:
        ui.close()


# ------------------------------------------------------------------ cameras

from collect.devices.camera import OpenCVCamera, RealSenseCamera  # noqa: E402
from collect.messages import CameraIntrinsics  # noqa: E402


def test_opencv_camera_reads_a_stream_with_intrinsics_from_a_file(tmp_path):
    import cv2

    from collect.rig import load_intrinsics

    video = tmp_path / "uvc.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 240))
    for k in range(5):
        w.write(np.full((240, 320, 3), 40 * k, np.uint8))
    w.release()
    (tmp_path / "K.json").write_text(
        '{"fx": 310.5, "fy": 311.0, "cx": 161.0, "cy": 119.5, "distortion": [0.1, 0, 0, 0, 0]}'
    )
    K = load_intrinsics(str(tmp_path / "K.json"), 320, 240)
    assert (K.fx, K.cy, K.distortion[0]) == (310.5, 119.5, 0.1)
    cam = OpenCVCamera("webcam", str(video), 320, 240, 10, K, FakeClock())
    try:
        f = cam.grab()
        assert f.color.shape == (240, 320, 3) and f.depth_m is None and f.jpeg[:2] == b"\xff\xd8"
        for _ in range(4):
            cam.grab()
        with pytest.raises(OSError, match="no frame"):
            cam.grab()  # the stream ended
    finally:
        cam.close()
    with pytest.raises(OSError, match="cannot open"):
        OpenCVCamera("webcam", str(tmp_path / "missing.avi"), 320, 240, 10, K, FakeClock())
    (tmp_path / "bad.json").write_text('{"fx": 1}')
    with pytest.raises(ValueError, match="expected JSON with fx, fy, cx, cy"):
        load_intrinsics(str(tmp_path / "bad.json"), 320, 240)


class FakeRealSense:
    """The pyrealsense2 surface the driver uses."""

    class _Intr:
        width, height, fx, fy, ppx, ppy, coeffs = 640, 480, 615.0, 615.5, 321.0, 239.0, [0.0] * 5

    def __init__(self, serials=("123456",)):
        self.serials = serials
        self.stream = SimpleNamespace(color="color", depth="depth")
        self.format = SimpleNamespace(rgb8="rgb8", z16="z16")
        self.camera_info = SimpleNamespace(serial_number="serial")
        self.enabled = []
        fake = self

        class Device:
            def __init__(self, s):
                self.s = s

            def get_info(self, _):
                return self.s

        class Context:
            def query_devices(self):
                return [Device(s) for s in fake.serials]

        class Config:
            def enable_device(self, s):
                fake.enabled.append(("device", s))

            def enable_stream(self, *a):
                fake.enabled.append(a)

        class Frame:
            def __init__(self, data):
                self.data = data

            def get_data(self):
                return self.data

            def __bool__(self):
                return True

        class Frames:
            def get_color_frame(self):
                return Frame(np.full((480, 640, 3), 7, np.uint8))

            def get_depth_frame(self):
                return Frame(np.full((480, 640), 1500, np.uint16))

        class Pipeline:
            def start(self, cfg):
                prof = SimpleNamespace(
                    as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: FakeRealSense._Intr())
                )
                dev = SimpleNamespace(first_depth_sensor=lambda: SimpleNamespace(get_depth_scale=lambda: 0.001))
                return SimpleNamespace(get_stream=lambda s: prof, get_device=lambda: dev)

            def wait_for_frames(self, timeout):
                return Frames()

            def stop(self):
                fake.stopped = True

        self.context, self.config, self.pipeline = Context, Config, Pipeline
        self.align = lambda stream: SimpleNamespace(process=lambda frames: frames)


def test_realsense_by_serial_color_aligned_depth_and_intrinsics():
    rs = FakeRealSense()
    cam = RealSenseCamera("top", "123456", 640, 480, 30, FakeClock(), rs=rs)
    assert ("device", "123456") in rs.enabled and ("color", 640, 480, "rgb8", 30) in rs.enabled
    assert cam.intrinsics == CameraIntrinsics(640, 480, 615.0, 615.5, 321.0, 239.0, (0.0,) * 5)
    f = cam.grab()
    assert f.color.shape == (480, 640, 3) and f.depth_m.dtype == np.float32 and f.depth_m[0, 0] == pytest.approx(1.5)
    cam.close()
    assert rs.stopped
    with pytest.raises(OSError, match="no RealSense with serial 999 .connected: 123456"):
        RealSenseCamera("top", "999", 640, 480, 30, FakeClock(), rs=rs)
