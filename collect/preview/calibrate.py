"""The camera calibration procedure on a rig (`collect calibrate cameras`).

1. Fixed cameras, eye-to-hand: the robot shows the end-effector tag to the camera from N poses
   (aimed at the camera's rough position from the config, varied in tilt and spin so the hand-eye
   problem is well posed); each pose that the detector accepts is kept with the arm's measured q.
2. The table tag's base pose, from the calibrated fixed cameras that see it.
3. Floating cameras: their pose from the table tag.
Then the file is written and the reprojection error of every camera is reported.

The arm is moved through the align planner's checked trajectories (a real arm), or placed directly
(the sim rig's arm, to keep the command fast).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from collect.preview.calibration import (
    CalibrationError,
    RigCalibration,
    camera_entry,
    floating_camera_pose,
    inv,
    mean_pose,
    new_calibration,
    refine_eye_to_hand,
    reprojection_rms,
    solve_eye_to_hand,
    tool_tag_pose,
)
from collect.preview.tags import TagDetector
from collect.teleop.ik import DlsIk


def _T(pos, rot) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, pos
    return T


class ArmMover:
    def __init__(self, rig):
        self.rig = rig

    def move_to(self, q) -> np.ndarray:
        from collect.preview.align import JointInterpolationPlanner

        rig = self.rig
        q = np.asarray(q, float)
        if hasattr(rig.arm, "teleport"):  # the sim arm: place it (and let the cameras see it there)
            rig.arm.teleport(q)
            return rig.arm.read_q()
        cfg = rig.cfg
        planner = rig.planner or JointInterpolationPlanner(
            cfg.arm.velocity_limit_rad_s, cfg.arm.acceleration_limit_rad_s2, 1.0, rig.kin.lower, rig.kin.upper
        )
        ee = rig.ee.read_q()
        traj = planner.plan(rig.arm.read_q(), q, ee, ee)
        clock, dt_ns = rig.clock, int(1e9 / cfg.control_rate_hz)
        t0 = clock.now_ns()
        t = t0
        while True:
            s = (t - t0) / 1e9
            arm_q, _ = traj.sample(min(s, traj.duration_s))
            rig.arm.send_q(arm_q)
            if s >= traj.duration_s:
                break
            t += dt_ns
            clock.sleep_until(t)
        clock.sleep_until(t + int(0.5e9))  # settle before the picture
        return rig.arm.read_q()


class CameraCalibrationRun:
    def __init__(self, rig, log=print, seed: int = 0):
        self.rig, self.log = rig, log
        self.cal_cfg = rig.cfg.calibration
        self.detector = TagDetector(
            self.cal_cfg.tag_size_m, sizes={self.cal_cfg.table_tag_id: self.cal_cfg.table_tag_size_m}
        )
        self.mover = ArmMover(rig)
        self.rng = np.random.default_rng(seed)
        self.ik = DlsIk(rig.kin, max_iters=100)
        from collect.robots.models import ArmCollision

        self.collision = ArmCollision(
            rig.kin, rig.cfg.end_effector.collision_box_m, rig.cfg.table_top_m, rig.cfg.table_xy_m
        )
        cfg_cams = {c.name: c for c in rig.cfg.cameras}
        self.cam_cfg = cfg_cams
        self.T_tool_tag_guess = tool_tag_pose(self.cal_cfg)
        self.samples: dict[str, list] = {}

    def _detect(self, cam, tag_id):
        frame = cam.grab()
        for d in self.detector.detect(frame.color, cam.intrinsics):
            if d.tag_id == tag_id:
                return d
        return None

    def _pose_goals(self, cam_position):
        """Tool poses that turn the tag toward the camera: random points in the workspace, the tag's
        normal at the camera, tilted up to 25 deg and spun up to 60 deg."""
        lo, hi = np.array([0.25, -0.25, 0.18]), np.array([0.5, 0.25, 0.42])
        while True:
            p = self.rng.uniform(lo, hi)
            n = np.asarray(cam_position, float) - p
            n /= np.linalg.norm(n)
            # The tag's +z (our quad's normal) points at the camera.
            tilt = Rotation.from_rotvec(self.rng.normal(0, 1, 3) * np.radians(12)).as_matrix()
            z = tilt @ n
            x = np.cross(np.array([0.0, 0.0, 1.0]), z)
            if np.linalg.norm(x) < 1e-3:
                x = np.array([1.0, 0.0, 0.0])
            x /= np.linalg.norm(x)
            R = np.column_stack([x, np.cross(z, x), z])
            R = R @ Rotation.from_euler("z", self.rng.uniform(-60, 60), degrees=True).as_matrix()
            yield _T(p, R) @ inv(self.T_tool_tag_guess)

    def fixed_camera(self, cam, n_poses: int) -> tuple:
        """Eye-to-hand calibration of one camera; returns (T_base_camera, T_tool_tag, samples)."""
        cfg = self.cam_cfg.get(cam.name)
        cam_pos = cfg.position_m if cfg is not None else (1.2, 0.0, 0.8)
        home = np.asarray(self.rig.cfg.arm.home_q, float)
        tool_poses, tag_poses, dets = [], [], []
        attempts = 0
        for T_goal in self._pose_goals(cam_pos):
            attempts += 1
            if len(tool_poses) >= n_poses or attempts > 30 * n_poses:
                break
            q, ok, _ = self.ik.solve(T_goal[:3, 3], T_goal[:3, :3], home)
            if not ok or self.collision.in_collision(q):
                continue
            q_meas = self.mover.move_to(q)
            d = self._detect(cam, self.cal_cfg.ee_tag_id)
            if d is None or d.margin < 20:
                continue
            pos, rot = self.rig.kin.fk(q_meas)
            tool_poses.append(_T(pos, rot))
            tag_poses.append(d.T_camera_tag)
            dets.append(d)
        if len(tool_poses) < max(4, n_poses // 2):
            raise CalibrationError(
                f"camera {cam.name!r}: the tag was seen in only {len(tool_poses)} of "
                f"{attempts} poses (need {max(4, n_poses // 2)}); is it mounted and in view?"
            )
        T_base_camera, T_tool_tag = solve_eye_to_hand(tool_poses, tag_poses)
        T_base_camera, T_tool_tag = refine_eye_to_hand(cam.intrinsics, tool_poses, dets, T_base_camera, T_tool_tag)
        rms = reprojection_rms(cam.intrinsics, T_base_camera, [Tb @ T_tool_tag for Tb in tool_poses], dets)
        return T_base_camera, T_tool_tag, len(tool_poses), rms

    def run(self, cameras=None, n_poses: int | None = None) -> RigCalibration:
        rig = self.rig
        n_poses = n_poses or self.cal_cfg.poses
        cal = new_calibration(rig.cfg.name, self.cal_cfg.tag_size_m)
        cams = [c for c in rig.cameras if cameras is None or c.name in cameras]
        floating = set(self.cal_cfg.floating_cameras)
        fixed = [c for c in cams if c.name not in floating]
        if not fixed and floating:
            raise CalibrationError("floating cameras need at least one fixed camera to place the table tag")
        world = getattr(rig, "world", None)
        if world is not None:
            world.ee_tag_mounted = True
        tool_tags = []
        try:
            for cam in fixed:
                self.log(f"camera {cam.name}: eye-to-hand: {n_poses} robot poses with tag {self.cal_cfg.ee_tag_id} ...")
                T, T_tool_tag, views, rms = self.fixed_camera(cam, n_poses)
                cal.cameras[cam.name] = camera_entry(cam.name, cam.intrinsics, T, "eye_to_hand", rms, views)
                tool_tags.append(T_tool_tag)
                self.log(f"camera {cam.name}: {views} views, reprojection {rms:.2f} px")
        finally:
            if world is not None:
                world.ee_tag_mounted = False
            self.mover.move_to(rig.cfg.arm.home_q)
        if tool_tags:
            cal.T_tool_tag = np.round(mean_pose(tool_tags), 9).tolist()
        # The table tag, seen from the fixed cameras at home.
        table = []
        for cam in fixed:
            d = self._detect(cam, self.cal_cfg.table_tag_id)
            if d is not None:
                table.append(cal.cameras[cam.name].pose @ d.T_camera_tag)
        if table:
            cal.T_base_table_tag = np.round(mean_pose(table), 9).tolist()
        for cam in cams:
            if cam.name not in floating:
                continue
            if cal.T_base_table_tag is None:
                raise CalibrationError(
                    f"camera {cam.name!r} is floating but no fixed camera saw table tag {self.cal_cfg.table_tag_id}"
                )
            d = self._detect(cam, self.cal_cfg.table_tag_id)
            if d is None:
                raise CalibrationError(f"camera {cam.name!r}: table tag {self.cal_cfg.table_tag_id} not in view")
            T_tag = np.asarray(cal.T_base_table_tag)
            T = floating_camera_pose(T_tag, d.T_camera_tag)
            rms = reprojection_rms(cam.intrinsics, T, [T_tag], [d])
            cal.cameras[cam.name] = camera_entry(cam.name, cam.intrinsics, T, "floating", rms, 1)
            self.log(f"camera {cam.name}: floating, from the table tag: reprojection {rms:.2f} px")
        return cal


def sim_overlay_iou(rig, cal: RigCalibration, arm_qs, ee_q=None) -> dict[str, float]:
    """Sim closure: the preview's virtual robot, drawn with the calibrated camera poses, against the
    'real' robot's silhouette drawn with the true poses, at the same q. The worst IoU per view."""
    from collect.preview.composite import iou
    from collect.sim.scene import RobotRenderProcess

    ee_q = rig.ee.read_q() if ee_q is None else ee_q
    out = {}
    for cam in rig.cameras:
        c = cal.cameras.get(cam.name)
        if c is None or cam.T_base_camera is None:
            continue
        K = cam.intrinsics
        r = RobotRenderProcess(rig.cfg, K.width, K.height, (0.35, 0.8, 1.0))  # GL out of this process
        try:
            vals = [
                iou(r.render(q, ee_q, c.pose, K).mask, r.render(q, ee_q, cam.T_base_camera, K).mask) for q in arm_qs
            ]
        finally:
            r.close()
        out[cam.name] = min(vals)
    return out


def sample_arm_qs(rig, n: int, seed: int = 1) -> list[np.ndarray]:
    """Home plus random collision-free arm configurations near it (the overlay check's poses)."""
    from collect.robots.models import ArmCollision

    rng = np.random.default_rng(seed)
    home = np.asarray(rig.cfg.arm.home_q, float)
    col = ArmCollision(rig.kin, rig.cfg.end_effector.collision_box_m, rig.cfg.table_top_m, rig.cfg.table_xy_m)
    qs = [home]
    while len(qs) < n:
        q = np.clip(home + rng.uniform(-0.5, 0.5, home.shape), rig.kin.lower, rig.kin.upper)
        if not col.in_collision(q):
            qs.append(q)
    return qs
