"""Preview: tags, calibration (on rendered images), renderer, compositor with depth, service, viewer."""

import datetime as dt
import json
import re

import numpy as np
import pytest
from conftest import ROOT, in_own_process
from scipy.spatial.transform import Rotation

from collect.config import load_rig, load_task
from collect.messages import CameraFrame, CameraIntrinsics
from collect.preview.calibration import (
    CalibrationError,
    RigCalibration,
    calibration_path,
    camera_entry,
    inv,
    new_calibration,
    pose_error,
    solve_eye_to_hand,
)
from collect.preview.composite import composite, iou, layout, visible_mask
from collect.preview.render import RobotRenderer, robot_geometry
from collect.preview.tags import TagDetector, tag_image, tag_svg
from collect.sim.scene import SimWorld, intrinsics_of, look_at


def _random_pose(rng, spread=0.3):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:3, 3] = rng.normal(0, spread, 3)
    return T


def test_eye_to_hand_solver_recovers_synthetic_truth():
    rng = np.random.default_rng(3)
    T_base_cam, T_tool_tag = _random_pose(rng, 1.0), _random_pose(rng, 0.1)
    tools = [_random_pose(rng) for _ in range(8)]
    tags = [inv(T_base_cam) @ Tb @ T_tool_tag for Tb in tools]
    est_cam, est_tag = solve_eye_to_hand(tools, tags)
    assert pose_error(est_cam, T_base_cam)[0] < 1e-6 and pose_error(est_cam, T_base_cam)[1] < 1e-6
    assert pose_error(est_tag, T_tool_tag)[0] < 1e-6
    with pytest.raises(CalibrationError, match="at least 3"):
        solve_eye_to_hand(tools[:2], tags[:2])


def test_printable_tag_has_its_true_size():
    svg = tag_svg(7, 80.0)
    assert 'width="210.0mm"' in svg and "id 7" in svg
    rects = [tuple(map(float, m)) for m in re.findall(r'<rect x="([\d.]+)" y="([\d.]+)" width="([\d.]+)"', svg)]
    xs = [x for x, _, _ in rects] + [x + w for x, _, w in rects]
    assert max(xs) - min(xs) == pytest.approx(80.0)  # the black square's edge
    with pytest.raises(ValueError, match="not in tag36h11"):
        tag_image(10_000)


def _world():
    rig = load_rig()
    return rig, SimWorld(robot_geometry(rig), load_task("hang").scene, rig.calibration)


@in_own_process
def test_tag_on_the_table_is_detected_with_its_pose():
    rig, w = _world()
    cam = rig.cameras[0]
    K, T = intrinsics_of(cam), look_at(cam.position_m, cam.look_at_m)
    img = w.render("t", T, K, np.asarray(rig.arm.home_q), np.zeros(16)).color
    cc = rig.calibration
    dets = {
        d.tag_id: d for d in TagDetector(cc.tag_size_m, sizes={cc.table_tag_id: cc.table_tag_size_m}).detect(img, K)
    }
    assert rig.calibration.table_tag_id in dets and rig.calibration.ee_tag_id not in dets  # no bracket mounted
    T_true = (
        inv(T) @ w.T_base_table_tag() @ np.diag([-1.0, 1.0, -1.0, 1.0])
    )  # pupil: our quad turned about y, z into the tag
    e_t, e_r = pose_error(dets[rig.calibration.table_tag_id].T_camera_tag, T_true)
    assert e_t < 3.0 and e_r < 1.0


@in_own_process
def test_depth_occlusion_real_object_in_front_hides_the_robot():
    rig, w = _world()
    cam = rig.cameras[1]
    K, T = intrinsics_of(cam), look_at(cam.position_m, cam.look_at_m)
    q = np.asarray(rig.arm.home_q)
    virtual = RobotRenderer(w.geometry, K.width, K.height)
    try:
        r = virtual.render(q, np.zeros(16), T, K)
    finally:
        virtual.close()
    robot = r.mask
    assert robot.mean() > 0.01
    d_robot = float(np.median(r.depth[robot]))
    ys, xs = np.nonzero(robot)
    box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), (xs.min() + xs.max()) // 2))  # left half of the robot
    img = np.full((K.height, K.width, 3), 90, np.uint8)
    for offset, hidden in ((-0.3, True), (+0.3, False)):  # a wall 30 cm nearer / farther than the robot
        depth = np.zeros((K.height, K.width), np.float32)
        depth[box] = d_robot + offset
        shown = visible_mask(r, depth)
        in_box = np.zeros_like(robot)
        in_box[box] = True
        assert (shown & in_box).any() != hidden
        assert (shown & robot & ~in_box).sum() == (robot & ~in_box).sum()  # elsewhere untouched
        out = composite(img, r, depth)
        changed = np.any(out != img, axis=2)
        assert changed[box].any() != hidden
    # No depth reading (0) never hides: a hole is not an object.
    assert visible_mask(r, np.zeros((K.height, K.width), np.float32)).sum() == robot.sum()
    with pytest.raises(ValueError, match="not aligned"):
        visible_mask(r, np.zeros((10, 10), np.float32))


@in_own_process
def test_sim_world_depth_hides_the_virtual_robot_behind_a_real_box():
    rig = load_rig()
    from collect.config import SceneObject

    cam = rig.cameras[1]
    K, T = intrinsics_of(cam), look_at(cam.position_m, cam.look_at_m)
    q = np.asarray(rig.arm.home_q)
    geom = robot_geometry(rig)
    virtual = RobotRenderer(geom, K.width, K.height)
    tool, _ = geom.kin.fk(q)
    cam_pos = np.asarray(cam.position_m)
    in_front = tuple(tool + 0.35 * (cam_pos - tool))  # a box on the ray from the camera to the hand
    behind = tuple(tool - 0.35 * (cam_pos - tool))
    try:
        r = virtual.render(q, np.zeros(16), T, K)
        for where, hidden in ((in_front, True), (behind, False)):
            w = SimWorld(geom, (SceneObject("box", (0.12, 0.12, 0.12), where),), rig.calibration)
            try:
                real = w.render("x", T, K, q + 0.3, np.zeros(16))  # the real robot elsewhere
            finally:
                w.close()
            shown = visible_mask(r, real.depth)
            assert (shown.sum() < 0.9 * r.mask.sum()) == hidden
    finally:
        virtual.close()


@pytest.mark.slow
def test_calibration_on_rendered_images_recovers_camera_poses_and_the_overlay_fits(tmp_path):
    # As a user runs it, in its own process: several GL-rendering rigs in one test process once
    # corrupted its heap.
    from conftest import run_cli

    out, rep = tmp_path / "sim" / "cameras.json", tmp_path / "report.json"
    r = run_cli("calibrate", "cameras", "--out", out, "--report", rep, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    figures = json.loads(rep.read_text())
    for name in ("top_down", "third_person"):
        c = figures["cameras"][name]
        assert c["method"] == "eye_to_hand" and c["views"] == 12
        assert c["trans_err_mm"] < 5.0 and c["rot_err_deg"] < 0.3, c  # millimetres, tenths of a degree
        assert c["reprojection_rms_px"] < 2.0 and c["overlay_iou_min"] > 0.95, c
    back = RigCalibration.load(out)
    assert set(back.cameras) == {"top_down", "third_person"}
    K = CameraIntrinsics(640, 480, 600.0, 600.0, 320.0, 240.0)
    assert back.warnings("sim", {"top_down": K, "third_person": K}, 30.0) == []


def test_calibration_file_warns_when_old_or_mismatched_and_refuses_garbage(tmp_path):
    K = CameraIntrinsics(640, 480, 600, 600, 320, 240)
    cal = new_calibration("sim", 0.08)
    cal.cameras["top"] = camera_entry("top", K, np.eye(4), "eye_to_hand", 0.3, 12)
    path = cal.save(calibration_path(tmp_path, "sim"))
    back = RigCalibration.load(path)
    assert back.warnings("sim", {"top": K}, 30.0) == []
    later = dt.datetime.now(dt.UTC) + dt.timedelta(days=45)
    w = back.warnings("lab", {"top": CameraIntrinsics(1280, 720, 900, 900, 640, 360), "side": K}, 30.0, now=later)
    text = " | ".join(w)
    assert "days old" in text and "rig 'sim', not 'lab'" in text
    assert "calibrated at 640x480, runs at 1280x720" in text and "'side' has no calibration" in text
    bad = tmp_path / "bad.json"
    for content in (
        "{not json",
        json.dumps({"rig": "x"}),
        json.dumps(
            {
                **json.loads(path.read_text()),
                "cameras": {"top": {**json.loads(path.read_text())["cameras"]["top"], "T_base_camera": [1, 2]}},
            }
        ),
    ):
        bad.write_text(content)
        with pytest.raises(CalibrationError, match="not a camera calibration file"):
            RigCalibration.load(bad)


def test_layout_puts_views_side_by_side_with_a_header():
    a = np.full((120, 160, 3), 10, np.uint8)
    b = np.full((240, 320, 3), 200, np.uint8)
    out = layout([("a", a), ("b", b)], header="PREVIEW")
    assert out.shape == (36 + 120, 320, 3)
    assert out[100, 80].tolist() == [10, 10, 10] and out[100, 240].tolist() == [200, 200, 200]
    assert iou(np.ones((4, 4), bool), np.zeros((4, 4), bool)) == 0.0


class _Cam:
    def __init__(self, name, K):
        self.name, self.intrinsics, self.frames, self.latest = name, K, 0, None

    def push(self, n):
        self.frames += n
        self.latest = CameraFrame(
            self.frames, self.name, color=np.zeros((self.intrinsics.height, self.intrinsics.width, 3), np.uint8)
        )


@in_own_process
def test_preview_service_counts_camera_frames_it_never_composited():
    from collect.preview.service import PreviewService, ViewPose

    rig, w = _world()
    K = CameraIntrinsics(160, 120, 150, 150, 80, 60)
    cam = _Cam("c", K)
    T = look_at((1.2, 0, 0.8), (0.3, 0, 0.1))
    pv = PreviewService(w.geometry, [cam], {"c": ViewPose(T, K, "sim truth")}, rig.preview, {})
    pv.show("PREVIEW", rig.arm.home_q, np.zeros(16))
    cam.push(1)
    pv.step()
    cam.push(3)  # three frames arrived while the service composited one
    jpg = pv.step()
    assert pv.stats.dropped_frames == 2 and pv.stats.composited == 2
    assert jpg[:2] == b"\xff\xd8" and pv.stats.render_ms
    pv.show("TELEOP", rig.arm.home_q, np.zeros(16))  # no virtual robot outside PREVIEW / ALIGN
    n = len(pv.stats.render_ms)
    pv.step()
    assert len(pv.stats.render_ms) == n
    for r in pv._renderers.values():
        r.close()


VENDOR_LEAP = (
    __import__("pathlib").Path(__file__).resolve().parents[2]
    / "shared"
    / "robots"
    / "leap_hand"
    / "leap_hand_right.urdf"
)


@pytest.mark.slow
@pytest.mark.skipif(not VENDOR_LEAP.exists(), reason="../shared/robots (vendor LEAP URDF) not on this machine")
@in_own_process
def test_a_user_urdf_renders_with_its_own_meshes():
    from collect.preview.render import RobotGeometry
    from collect.robots.leap import HandModel
    from collect.robots.models import ArmKinematics

    hand = HandModel.from_urdf_file(str(VENDOR_LEAP))
    g = RobotGeometry(ArmKinematics.xarm6(), hand, hand_urdf_path=str(VENDOR_LEAP))
    ours = RobotGeometry(ArmKinematics.xarm6(), HandModel.project_right())
    assert sum(len(p.mesh.faces) for p in g.parts) > 10 * sum(len(p.mesh.faces) for p in ours.parts)
    K = CameraIntrinsics(320, 240, 300, 300, 160, 120)
    T = look_at((0.8, -0.4, 0.5), (0.35, 0.0, 0.2))
    q = np.array([0.0, -0.3255, -0.5602, 0.0, 0.8857, 0.0])
    masks = []
    for geom in (g, ours):
        r = RobotRenderer(geom, K.width, K.height)
        try:
            masks.append(r.render(q, np.zeros(16), T, K).mask)
        finally:
            r.close()
    assert masks[0].mean() > 0.02 and iou(masks[0], masks[1]) > 0.6  # the same robot, drawn two ways


def test_align_path_is_drawn_into_the_view():
    from collect.preview.service import draw_path

    K = CameraIntrinsics(160, 120, 150, 150, 80, 60)
    T = look_at((0.4, 0.0, 1.2), (0.4, 0.0, 0.0))  # looking straight down at the path
    path = np.array([[0.3, -0.1, 0.2], [0.4, 0.0, 0.25], [0.5, 0.1, 0.2]])
    img = np.zeros((120, 160, 3), np.uint8)
    out = draw_path(img, path, T, K)
    changed = np.any(out != img, axis=2)
    assert changed.sum() > 50 and changed[55:65, 75:85].any()  # through the middle of the view
    behind = draw_path(img, path + np.array([0, 0, 2.0]), T, K)  # behind the camera: nothing drawn
    assert np.array_equal(behind, img)


@pytest.mark.slow
def test_floating_camera_is_placed_from_the_table_tag(tmp_path):
    from conftest import run_cli

    rig = tmp_path / "floating.toml"
    rig.write_text(
        (ROOT / "collect" / "rigs" / "sim.toml")
        .read_text()
        .replace("poses = 12", 'poses = 8\nfloating_cameras = ["third_person"]')
    )
    rep = tmp_path / "report.json"
    r = run_cli("calibrate", "cameras", "--rig", rig, "--out", tmp_path / "c.json", "--report", rep, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    f = json.loads(rep.read_text())
    assert f["cameras"]["top_down"]["method"] == "eye_to_hand" and f["cameras"]["third_person"]["method"] == "floating"
    e_t, e_r = f["table_tag_err"]
    assert e_t < 5.0 and e_r < 1.0, (e_t, e_r)  # the fixed camera placed the table tag
    c = f["cameras"]["third_person"]
    assert c["trans_err_mm"] < 10.0 and c["rot_err_deg"] < 0.5, c  # one 15 cm tag, 1.3 m away, at a slant


def test_render_processes_come_from_the_zygote_and_go_when_their_process_is_killed():
    """Render children are forked by the zygote (no fresh interpreter each); a recorder killed with
    SIGKILL leaves neither the zygote nor a child behind."""
    import os
    import signal
    import subprocess
    import sys
    import time

    code = (
        "import sys; from collect.config import load_rig; from collect.sim.scene import RobotRenderProcess; "
        "from collect.sim import zygote; p = RobotRenderProcess(load_rig(), 64, 48, (1, 0, 0)); p.wait_ready(); "
        "print(zygote.RenderZygote.get().proc.pid, p.proc.pid, flush=True); sys.stdin.read()"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        zygote_pid, child_pid = map(int, proc.stdout.readline().split())
        with open(f"/proc/{child_pid}/stat") as fh:
            assert int(fh.read().rsplit(")", 1)[1].split()[1]) == zygote_pid  # its parent is the zygote
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    deadline = time.monotonic() + 10
    alive = {zygote_pid, child_pid}
    while alive and time.monotonic() < deadline:
        alive = {p for p in alive if os.path.exists(f"/proc/{p}") and _state(p) != "Z"}
        time.sleep(0.05)
    assert not alive, f"left behind: {alive}"


def _state(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return "gone"
