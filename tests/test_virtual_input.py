"""Keys, gamepads and VR controllers as input sources: what they ask of the tool, how the pipeline
maps it, and every bad message refused and counted (no browser here; test_viewer_drive.py has it)."""

import os
import time

import numpy as np
import pytest
from conftest import FakeClock, wait_until
from scipy.spatial.transform import Rotation
from test_drivers import _uinput_available

from collect.config import VirtualInputConfig, load_rig
from collect.devices.streams import PacketError
from collect.devices.virtual_input import WebInput, WebXRInput
from collect.devices.virtual_wrist import dead_zone, key_axes, pad_axes, view_axes, xr_to_smplx
from collect.robots.models import LEAP_LOWER, LEAP_UPPER, ArmKinematics
from collect.sim.scene import look_at
from collect.teleop.hand import GripperAdapter, LeapAdapter, VacuumAdapter, load_grasp_synergy
from collect.teleop.pipeline import TeleopPipeline
from collect.teleop.skeleton import Skeleton
from collect.teleop.wrist import WristMapper

RIG = load_rig()
KIN = ArmKinematics.from_config(RIG.arm.model, RIG.arm.tool_offset_m)
HOME = np.asarray(RIG.arm.home_q, float)
MS = 1_000_000


def _pipeline():
    from collect.teleop.hand import make_adapter

    adapter = make_adapter("leap", "udcap_leap_right", LEAP_LOWER, LEAP_UPPER)
    return TeleopPipeline(Skeleton(), WristMapper(RIG.mapping), KIN, adapter)


def _source(cls=WebInput, clock=None, **cfg):
    clock = clock or FakeClock()
    _, R_home = KIN.fk(HOME)
    src = cls(clock, VirtualInputConfig(**cfg), WristMapper(RIG.mapping), R_home, stall_timeout_ms=100)
    return src, clock


def _hold(src, clock, msg, seconds, every_ms=20):
    for _ in range(int(seconds * 1000 / every_ms)):
        src.feed(dict(msg))
        clock.advance(every_ms * MS)


def test_view_axes_are_horizontal_and_follow_the_camera():
    top = view_axes(look_at((0.45, 0.0, 1.5), (0.45, 0.0, 0.0)))
    side = view_axes(look_at((1.4, -0.9, 0.8), (0.35, 0.0, 0.15)))
    for A in (top, side):
        assert np.allclose(A.T @ A, np.eye(3), atol=1e-9) and np.allclose(A[:, 2], [0, 0, 1])
        assert abs(A[2, 0]) < 1e-9 and abs(A[2, 1]) < 1e-9  # right and forward lie on the table
    # The third-person camera looks from (1.4, -0.9) toward the robot: forward points back at it.
    fwd = side[:2, 1]
    to_robot = np.array([0.35 - 1.4, 0.0 + 0.9])
    assert np.dot(fwd, to_robot / np.linalg.norm(to_robot)) > 0.99
    assert np.allclose(view_axes(None), np.eye(3))


def test_keys_and_sticks_map_to_axes_with_dead_zones():
    move, turn, grip = key_axes(["ArrowUp", "PageDown", "j", "g", "NotAKey"])
    assert move.tolist() == [0, 1, -1] and turn.tolist() == [0, 1, 0] and grip == 1.0
    move, _, _ = key_axes(["ArrowUp", "ArrowDown"])  # opposite keys cancel
    assert move.tolist() == [0, 0, 0]
    assert dead_zone([0.1, -0.1, 0.56, -1.0], 0.12).tolist() == pytest.approx([0, 0, 0.5, -1.0])
    buttons = [0.0] * 16
    buttons[7] = 0.7  # right trigger
    buttons[5] = 1.0  # right bumper: roll
    move, turn, closure = pad_axes([0.5, -1.0, 0.05, 0.0], buttons, 0.12)
    assert move[0] == pytest.approx((0.5 - 0.12) / 0.88) and move[1] == 1.0 and move[2] == 0.0
    assert turn.tolist() == [0, 0, 1.0] and closure == 0.7


def test_a_held_key_moves_the_tool_by_the_configured_speed_along_the_view():
    src, clock = _source(speed_m_s=0.1)
    T_cam = look_at((1.4, -0.9, 0.8), (0.35, 0.0, 0.15))
    src.wrist.axes = view_axes(T_cam)
    pipe = _pipeline()
    _hold(src, clock, {"kind": "keys", "held": []}, 0.1)
    body, _ = src.frames()
    pipe.anchor(body, HOME)
    p0, _ = KIN.fk(HOME)
    _hold(src, clock, {"kind": "keys", "held": ["ArrowUp"]}, 1.0)
    body, _ = src.frames()
    tg = pipe.step(body, None, HOME)
    expected = p0 + 0.1 * view_axes(T_cam)[:, 1]
    assert np.linalg.norm(tg.ee_pos - expected) < 2e-3, (tg.ee_pos, expected)
    # Absolute orientation: the tool keeps the home orientation until a turn key is held.
    _, R_home = KIN.fk(HOME)
    assert np.allclose(tg.ee_rot, R_home, atol=1e-9)
    _hold(src, clock, {"kind": "keys", "held": ["j"]}, 1.0)  # yaw at 45 deg/s for 1 s
    tg = pipe.step(src.frames()[0], None, HOME)
    rotvec = Rotation.from_matrix(tg.ee_rot @ R_home.T).as_rotvec()
    assert np.degrees(np.linalg.norm(rotvec)) == pytest.approx(45.0, abs=1.5)
    assert abs(rotvec[2]) / np.linalg.norm(rotvec) > 0.999  # yaw: about the vertical
    # Speed keys: 1 = x0.3.
    before = src.wrist.dp.copy()
    _hold(src, clock, {"kind": "keys", "held": ["1", "ArrowRight"]}, 1.0)
    assert np.linalg.norm(src.wrist.dp - before) == pytest.approx(0.03, abs=2e-3)


def test_when_the_page_stops_sending_the_target_stops_and_the_frames_age_into_a_stall():
    src, clock = _source(speed_m_s=0.1)
    _hold(src, clock, {"kind": "keys", "held": ["ArrowUp"]}, 0.5)
    last = src.last_t_ns
    moved = src.wrist.dp.copy()
    clock.advance(2000 * MS)  # the tab was closed
    body, hand = src.frames()
    assert body.t_ns == hand.t_ns == last  # the loop sees a frame 2 s old: a stall, the robot holds
    assert np.linalg.norm(src.wrist.dp - moved) <= 0.1 * 0.08  # at most the hold after the last message


def test_every_bad_message_is_refused_counted_by_reason_and_moves_nothing():
    src, clock = _source()
    src.feed({"kind": "keys", "held": []})
    bad = [
        ({"kind": "gamepad", "axes": [float("nan"), 0.0], "buttons": []}, "not finite"),
        ({"kind": "gamepad", "axes": [3.0, 0.0], "buttons": []}, "out of range"),
        ({"kind": "gamepad", "axes": "left", "buttons": []}, "bad message"),
        ({"kind": "gamepad", "axes": [0.0, 0.0], "buttons": [True]}, "bad message"),
        ({"kind": "keys", "held": ["ArrowUp"] * 40}, "bad message"),
        ({"kind": "keys", "held": [7]}, "bad message"),
        ({"kind": "keys", "held": [], "speed": 9}, "out of range"),
        ({"kind": "wheel", "delta": float("inf")}, "not finite"),
        ({"kind": "xr", "pos": [0, 0, 0], "quat": [0, 0, 0, 1]}, "wrong source"),
        ({"kind": None}, "wrong source"),
        ("not a dict", "bad message"),
    ]
    for msg, reason in bad:
        clock.advance(20 * MS)
        dp, closure = src.wrist.dp.copy(), src.wrist.closure
        with pytest.raises(PacketError, match=reason):
            src.feed(msg)
        assert np.array_equal(src.wrist.dp, dp) and src.wrist.closure == closure
    assert src.stats.malformed == len(bad)
    assert src.stats.errors == {"not finite": 2, "out of range": 2, "bad message": 5, "wrong source": 2}
    # A flood: more than max_message_hz is refused as "rate".
    src2, clock2 = _source(max_message_hz=50)
    refused = 0
    for _ in range(200):  # 200 messages in 0.2 s
        clock2.advance(1 * MS)
        try:
            src2.feed({"kind": "keys", "held": []})
        except PacketError as exc:
            assert str(exc).startswith("rate")
            refused += 1
    assert refused > 150 and src2.stats.errors["rate"] == refused


def test_webxr_poses_convert_to_the_smplx_wrist_frame():
    # No rotation: WebXR x right, y up, z back -> SMPL-X x left, y up, z forward.
    T = xr_to_smplx([0.1, 1.2, -0.3], [0, 0, 0, 1])
    assert np.allclose(T[:3, 3], [-0.1, 1.2, 0.3]) and np.allclose(T[:3, :3], np.eye(3))
    # The controller turned 90 deg to the left (about WebXR's up): the same turn about SMPL-X's up.
    q = Rotation.from_euler("y", 90, degrees=True).as_quat()
    T = xr_to_smplx([0, 0, 0], q)
    assert np.allclose(T[:3, :3], Rotation.from_euler("y", 90, degrees=True).as_matrix(), atol=1e-12)
    # Its pointing direction (WebXR -z, ahead of the user) seen in SMPL-X: still "ahead, turned left".
    R_xr = Rotation.from_quat(q).as_matrix()
    ahead_xr = R_xr @ [0, 0, -1]  # (-1, 0, 0): the user's left in WebXR
    assert np.allclose(T[:3, :3] @ [0, 0, 1], np.diag([-1, 1, -1]) @ ahead_xr)  # SMPL-X +x: the body's left
    # The grip-to-wrist rotation is applied on the controller's side.
    T = xr_to_smplx([0, 0, 0], [0, 0, 0, 1], (0, 0, 30))
    assert np.allclose(T[:3, :3], Rotation.from_euler("z", 30, degrees=True).as_matrix())


def test_a_vr_controller_moves_the_tool_relatively_and_turns_it_absolutely_and_jumps_are_refused():
    src, clock = _source(WebXRInput)
    pipe = _pipeline()
    q0 = [0, 0, 0, 1]
    src.feed({"kind": "xr", "pos": [0.0, 1.2, -0.3], "quat": q0, "trigger": 0.0})
    pipe.anchor(src.frames()[0], HOME)
    p0, _ = KIN.fk(HOME)
    clock.advance(20 * MS)
    src.feed({"kind": "xr", "pos": [0.0, 1.2, -0.4], "quat": q0, "trigger": 0.8})  # 10 cm ahead
    body, hand = src.frames()
    tg = pipe.step(body, hand, HOME)
    mapper = WristMapper(RIG.mapping)
    expected = p0 + mapper.R_bh @ np.array([0, 0, 0.1])  # the operator's forward, in the robot's base
    assert np.allclose(tg.ee_pos, expected, atol=1e-9) and hand.closure == pytest.approx(0.8)
    assert np.allclose(tg.ee_rot, mapper.R_bh @ np.eye(3) @ mapper.R_wt, atol=1e-9)  # R_e = R_bh R_w R_wt
    clock.advance(20 * MS)
    with pytest.raises(PacketError, match="too fast"):
        src.feed({"kind": "xr", "pos": [0.6, 1.2, -0.4], "quat": q0})  # 60 cm in 20 ms: a tracking glitch
    with pytest.raises(PacketError, match="unit quaternion"):
        src.feed({"kind": "xr", "pos": [0.0, 1.2, -0.4], "quat": [0, 0, 0.5, 0.5]})
    assert np.allclose(src.frames()[0].wrist[:3, 3], [0.0, 1.2, 0.4])  # still the last good pose


def test_a_closure_drives_the_leap_hand_by_its_grasp_synergy_and_the_gripper_and_vacuum():
    from collect.sim.operator import glove_values

    leap = LeapAdapter("udcap_leap_right", LEAP_LOWER, LEAP_UPPER)
    assert np.allclose(leap.from_closure(0.0), leap.open_q)
    # The synergy's closed hand is the fist the scripted glove makes.
    assert np.allclose(leap.from_closure(1.0), leap(glove_values(1.0)), atol=1e-3)
    assert np.allclose(leap.from_closure(0.5), 0.5 * leap.from_closure(1.0), atol=1e-9)
    assert np.allclose(leap.from_closure(7.0), leap.from_closure(1.0))  # clipped
    assert GripperAdapter().from_closure(0.3).tolist() == [0.3]
    vac = VacuumAdapter()
    assert [vac.from_closure(c)[0] for c in (0.5, 0.7, 0.5, 0.3, 0.5)] == [0, 1, 1, 0, 0]  # hysteresis


def test_a_bad_grasp_map_fails_with_its_file(tmp_path):
    bad = tmp_path / "g.toml"
    bad.write_text("[[joint]]\nopen = 0\n")
    with pytest.raises(ValueError, match="16 \\[\\[joint\\]\\]"):
        load_grasp_synergy(str(bad), LEAP_LOWER, LEAP_UPPER)
    with pytest.raises(ValueError, match="grasp map not found"):
        load_grasp_synergy(str(tmp_path / "none.toml"), LEAP_LOWER, LEAP_UPPER)


# ------------------------------------------------------------------ the evdev gamepad


class _FakeDevice:
    """An evdev InputDevice over a pipe: select() wakes when the test queues events."""

    path, name = "/dev/input/event-test", "test pad"

    def __init__(self):
        import evdev

        self.r, self.w = os.pipe()
        self.fd = self.r
        self.queue, self.gone = [], False
        info = evdev.AbsInfo(0, -32768, 32767, 16, 128, 0)
        trig = evdev.AbsInfo(0, 0, 255, 0, 0, 0)
        K = evdev.ecodes
        self.caps = {K.EV_ABS: [(K.ABS_X, info), (K.ABS_Y, info), (K.ABS_RX, info), (K.ABS_RY, info), (K.ABS_RZ, trig)]}

    def capabilities(self, absinfo=True):
        return self.caps

    def push(self, *events):
        self.queue += events
        os.write(self.w, b"x")

    def read(self):
        if self.gone:
            raise OSError(19, "No such device")
        os.read(self.r, 4096)
        out, self.queue = self.queue, []
        return out

    def close(self):
        for fd in (self.r, self.w):
            try:
                os.close(fd)
            except OSError:
                pass


def test_the_evdev_gamepad_maps_sticks_trigger_and_pedal_button_and_an_unplugged_pad_stalls():
    import evdev

    from collect.devices.gamepad import EvdevGamepad

    K, E = evdev.ecodes, evdev.InputEvent
    clock = FakeClock()
    dev = _FakeDevice()
    _, R_home = KIN.fk(HOME)
    pad = EvdevGamepad(dev, clock, VirtualInputConfig(), WristMapper(RIG.mapping), R_home, 100)
    try:
        dev.push(
            E(0, 0, K.EV_ABS, K.ABS_Y, -32768),  # left stick full forward
            E(0, 0, K.EV_ABS, K.ABS_RZ, 255),  # right trigger full
            E(0, 0, K.EV_KEY, K.BTN_SOUTH, 1),  # A: the preview pedal
            E(0, 0, K.EV_SYN, 0, 0),
        )
        assert wait_until(lambda: pad.move[1] > 0.99 and pad.wrist.closure == 1.0, 3.0), (pad.move, pad.wrist.closure)
        assert wait_until(lambda: pad.pedal._q.qsize() >= 1, 3.0)
        assert [(e.switch, e.pressed) for e in pad.pedal.poll()] == [(0, True)]
        assert pad.state.axes[1] == -1.0 and pad.move[0] == 0.0
        n = pad.stats.frames
        assert wait_until(lambda: pad.stats.frames > n + 3, 3.0)  # heartbeats while the pad is there
        dev.gone = True
        dev.push()
        assert wait_until(lambda: pad.stats.disconnects == 1, 3.0)
        last = pad.last_t_ns
        clock.advance(500 * MS)
        time.sleep(0.1)
        assert pad.last_t_ns == last and pad.frames()[0].t_ns == last  # no new frames: the loop stalls
        assert "gamepad gone" in pad.stats.last_error
    finally:
        pad.close()


@pytest.mark.skipif(not _uinput_available()[0], reason=_uinput_available()[1])
def test_a_virtual_uinput_gamepad_drives_the_source():
    import evdev

    from collect.devices.gamepad import EvdevGamepad
    from collect.devices.pedal import find_evdev_device

    K = evdev.ecodes
    stick = evdev.AbsInfo(0, -32768, 32767, 16, 128, 0)
    caps = {K.EV_KEY: [K.BTN_SOUTH, K.BTN_START], K.EV_ABS: [(K.ABS_X, stick), (K.ABS_Y, stick)]}
    ui = evdev.UInput(caps, name="collect-test-pad", vendor=0x1234, product=0x5679)
    try:
        time.sleep(0.3)
        _, R_home = KIN.fk(HOME)
        pad = EvdevGamepad(
            find_evdev_device("1234:5679"), FakeClock(), VirtualInputConfig(), WristMapper(RIG.mapping), R_home
        )
        try:
            ui.write(K.EV_ABS, K.ABS_X, 32767)
            ui.write(K.EV_KEY, K.BTN_START, 1)
            ui.syn()
            assert wait_until(lambda: pad.move[0] > 0.99, 3.0)
            assert wait_until(lambda: pad.pedal._q.qsize() >= 1, 3.0)
            assert [(e.switch, e.pressed) for e in pad.pedal.poll()] == [(1, True)]  # Start: success
        finally:
            pad.close()
    finally:
        ui.close()


# ------------------------------------------------------------------ the rig and the record command


def test_a_gamepad_that_is_not_there_fails_at_start_naming_the_key(tmp_path):
    from collect.config import ConfigError, load_task
    from collect.rig import build_rig

    rig = tmp_path / "rig.toml"
    rig.write_text('[body]\nsource = "gamepad"\n[virtual_input]\ngamepad_device = "/dev/input/event99"\n')
    with pytest.raises(ConfigError, match="virtual_input.gamepad_device.*event99.*a readable gamepad"):
        build_rig(load_rig(rig), load_task("hang"), FakeClock(), keyboard=False)


def test_the_shipped_keyboard_rig_loads_and_record_needs_the_viewer_for_it():
    from conftest import run_cli

    cfg = load_rig("sim_keyboard")
    assert (cfg.body.source, cfg.hand_input.source, cfg.pedal.kind) == ("web", "web", "keyboard")
    r = run_cli("record", "--task", "pick_place", "--rig", "sim_keyboard", "--no-viewer")
    assert r.returncode != 0 and "comes from the viewer page: record with the viewer on" in r.stdout + r.stderr


def test_the_target_and_the_hand_closure_are_drawn_over_the_views():
    from collect.messages import CameraFrame, CameraIntrinsics
    from collect.preview.service import PreviewService, ViewPose
    from collect.preview.tags import project

    K = CameraIntrinsics(160, 120, 150, 150, 80, 60)
    T = look_at((1.2, 0, 0.8), (0.3, 0, 0.1))

    class Cam:
        name, intrinsics, frames = "c", K, 1
        latest = CameraFrame(1, "c", color=np.zeros((120, 160, 3), np.uint8))

    pv = PreviewService(None, [Cam], {"c": ViewPose(T, K, "sim truth")}, RIG.preview, {})
    target = np.array([0.4, 0.05, 0.2])
    pv.show_target(target, 0.5)
    img = pv.compose({"c": Cam.latest}, ("TELEOP", HOME, np.zeros(16)))
    from collect.preview.calibration import inv

    Tc = inv(T)
    u, v = np.round(project(K, np.eye(4), (Tc[:3, :3] @ target + Tc[:3, 3])[None])[0]).astype(int)
    header = img.shape[0] - 120  # the layout puts a header above the view
    patch = img[header + v - 3 : header + v + 4, u - 3 : u + 4]
    assert (patch[..., 1] > 200).any(), "no target cross at the projected point"
    bar = img[header + 120 - 17 : header + 120 - 9, 9:58]  # the closure bar, half full
    assert (bar[..., 1] > 200).mean() > 0.8 and (img[header + 120 - 15, 60:105, 1] < 200).all()


def test_the_input_route_sits_behind_the_viewers_token_and_origin_checks():
    import json
    import urllib.error
    import urllib.request

    from collect.preview.viewer import Viewer
    from collect.rig import Rig

    src, _ = _source()
    viewer = Viewer({}, None, None, "127.0.0.1", 0, {"/input": Rig._input_route({"web": src})}).start()
    try:

        def post(headers, body=b'{"kind": "keys", "held": ["ArrowUp"]}'):
            req = urllib.request.Request(viewer.base_url + "input", data=body, method="POST", headers=headers)
            try:
                return urllib.request.urlopen(req, timeout=5).status
            except urllib.error.HTTPError as e:
                return e.code

        js = {"Content-Type": "application/json"}
        token = {"X-Collect-Token": viewer.token}
        assert post(js) == 403  # no token
        assert post({**js, **token, "Origin": "http://evil.example"}) == 403
        assert post({"Content-Type": "text/plain", **token}) == 415
        assert src.stats.packets == 0  # none of them reached the source
        assert post({**js, **token}) == 200 and src.stats.frames == 1
        assert post({**js, **token}, json.dumps({"kind": "gamepad", "axes": [9, 9]}).encode()) == 400
        assert src.stats.errors == {"out of range": 1}
    finally:
        viewer.close()
