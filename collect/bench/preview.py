"""Benchmark: the preview on the CPU. Render + composite of 2 views at 640x480 (the sim rig's
cameras), the calibration's error against the sim's true camera poses, and the overlay IoU.

Steps, all on the default sim rig:
1. `collect calibrate cameras`' procedure on rendered images (eye-to-hand, 12 poses per camera):
   translation / rotation error of each camera pose against the truth (worst camera reported);
2. sim closure: the virtual robot drawn with the calibrated poses against the real robot's
   silhouette drawn with the true poses, IoU at home and 4 random poses (worst view and pose);
3. the preview service composing both views from the cameras' newest frames (color + depth),
   the virtual robot at a moving q, N frames: frames per second, render ms per view, composite ms.
Baselines in the same run: the robot as one pyrender node per part (pyrender's usual use; our
renderer moves one merged mesh), and a full-frame float alpha blend (ours: uint16 in the robot's
bounding box). Last line: one JSON object with fps_2views_640x480, render_ms_per_view,
composite_ms, calib_trans_err_mm, calib_rot_err_deg, overlay_iou_min, and the ratios against the
baselines render_speedup_vs_node_per_part, composite_speedup_vs_float.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np


def _float_blend(img, rendered, opacity=0.55, tint=(60, 200, 255)):
    a = (rendered.depth > 0)[..., None] * opacity
    return (img * (1 - a) + np.asarray(tint, float) * a).astype(np.uint8)


def main(frames: int = 60, seed: int = 0) -> dict:
    from collect.clock import RealClock
    from collect.config import load_rig, load_task
    from collect.preview.calibrate import CameraCalibrationRun, sample_arm_qs, sim_overlay_iou
    from collect.preview.calibration import pose_error
    from collect.preview.composite import composite
    from collect.preview.render import ViewRenderer
    from collect.preview.service import PreviewService, ViewPose
    from collect.rig import build_rig

    cfg = load_rig()
    rig = build_rig(cfg, dataclasses.replace(load_task("hang"), scene=()), RealClock(), keyboard=False)
    try:
        t0 = time.perf_counter()
        cal = CameraCalibrationRun(rig, log=lambda m: None, seed=seed).run()
        calib_s = time.perf_counter() - t0
        errs = {c.name: pose_error(cal.cameras[c.name].pose, c.T_base_camera) for c in rig.cameras}
        ious = sim_overlay_iou(rig, cal, sample_arm_qs(rig, 5, seed + 1))

        for cam in rig.cameras:
            cam.grab()  # each camera's newest frame, color + aligned depth
        frames_now = {c.name: c.latest for c in rig.cameras}
        poses = {c.name: ViewPose(cal.cameras[c.name].pose, c.intrinsics, "calibration") for c in rig.cameras}
        pv = PreviewService(rig.geometry, rig.cameras, poses, cfg.preview, {"task": "hang", "episode": 0})
        home = np.asarray(cfg.arm.home_q)
        rng = np.random.default_rng(seed)
        qs = [home + 0.3 * np.sin(np.arange(6) + k / 10.0) for k in range(frames)]
        pv.compose(frames_now, ("PREVIEW", home, np.zeros(16)))  # warm: GL contexts, shaders
        pv.stats.render_ms.clear()
        pv.stats.composite_ms.clear()
        t0 = time.perf_counter()
        for q in qs:
            pv.compose(frames_now, ("PREVIEW", q, rng.uniform(0, 0.5, 16)))
        total_s = time.perf_counter() - t0
        fps = frames / total_s
        render_ms = float(np.median(pv.stats.render_ms))
        comp_ms = float(np.median(pv.stats.composite_ms))

        # Baselines: a pyrender node per part; a full-frame float blend.
        K = rig.cameras[0].intrinsics
        T = poses[rig.cameras[0].name].T_base_camera
        per_node = ViewRenderer(K.width, K.height)
        nodes = [per_node.add_static(p.mesh, color=(0.35, 0.8, 1.0)) for p in rig.geometry.parts]
        per_node.set_camera(T, K)
        times = []
        for q in qs[:20]:
            t = time.perf_counter()
            for node, P in zip(nodes, rig.geometry.poses(q, np.zeros(16))):
                per_node.scene.set_pose(node, P)
            r = per_node.render()
            times.append(time.perf_counter() - t)
        per_node.close()
        base_render = float(np.median(times)) * 1e3
        img = frames_now[rig.cameras[0].name].color
        times, times_ours = [], []
        for _ in range(20):
            t = time.perf_counter()
            _float_blend(img, r)
            times.append(time.perf_counter() - t)
            t = time.perf_counter()
            composite(img, r, frames_now[rig.cameras[0].name].depth_m)
            times_ours.append(time.perf_counter() - t)
        base_comp = float(np.median(times)) * 1e3
        ours_comp_same = float(np.median(times_ours)) * 1e3
        for rr in pv._renderers.values():
            rr.close()
    finally:
        rig.close()

    worst_t = max(e[0] for e in errs.values())
    worst_r = max(e[1] for e in errs.values())
    figures = {
        "fps_2views_640x480": round(fps, 2),
        "render_ms_per_view": round(render_ms, 2),
        "composite_ms": round(comp_ms, 3),
        "calib_trans_err_mm": round(worst_t, 3),
        "calib_rot_err_deg": round(worst_r, 4),
        "overlay_iou_min": round(min(ious.values()), 4),
        # against the same run's baselines (a node per mesh part; float compositing of the full frame)
        "render_speedup_vs_node_per_part": round(base_render / render_ms, 2),
        "composite_speedup_vs_float": round(base_comp / ours_comp_same, 2),
    }
    print(
        f"preview benchmark: sim rig, {len(rig.cameras)} views at {K.width}x{K.height}, {frames} frames, CPU (OSMesa)"
    )
    print(f"calibration on rendered images ({calib_s:.1f} s, 12 poses per camera):")
    for name, (et, er) in errs.items():
        c = cal.cameras[name]
        print(
            f"  {name:<14} {c.method:<12} reprojection {c.reprojection_rms_px:5.2f} px   "
            f"error {et:6.2f} mm {er:6.3f} deg"
            f"   overlay IoU (worst of 5 poses) {ious[name]:.4f}"
        )
    print(f"{'stage':<44}{'ours ms':>10}{'baseline ms':>13}{'ratio':>8}")
    print(
        f"{'render one view (merged mesh | node per part)':<44}{render_ms:>10.2f}{base_render:>13.2f}"
        f"{base_render / render_ms:>8.2f}"
    )
    print(
        f"{'composite one view (uint16 bbox | float full)':<44}{ours_comp_same:>10.2f}{base_comp:>13.2f}"
        f"{base_comp / ours_comp_same:>8.2f}"
    )
    print(f"2 views rendered + composited + laid out: {fps:.1f} frames/s ({1000 / fps:.1f} ms per frame)")
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
