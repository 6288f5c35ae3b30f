"""`collect calibrate`: the glove per operator, the cameras from AprilTags, printable tags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from collect.cli.common import calibrate_app, console, fail
from collect.config import ConfigError, known_tasks, load_rig, load_task


@calibrate_app.command("glove")
def calibrate_glove(
    operator: str = typer.Option(..., "--operator", help="Operator id; the calibration is saved for them."),
    rig: Path | None = typer.Option(None, "--rig", help="Rig TOML (default: the simulated rig)."),
    seconds: float = typer.Option(8.0, "--seconds", min=1.0, help="How long to record the hand's range."),
    speed: float = typer.Option(1.0, "--speed", help="Sim clock speed factor (sim rig only)."),
) -> None:
    """Open and close the hand (and spread the fingers) for a few seconds: sets the glove map's
    scale and bias so that the glove's min/max meet each robot joint's min/max, per operator."""
    from rich.progress import Progress

    from collect.clock import make_clock
    from collect.rig import hand_source
    from collect.robots.leap import HandModel
    from collect.sim.operator import CalibrationGloveSource
    from collect.teleop.calibrate import calibrate_and_save, collect_range, operator_map_path
    from collect.teleop.hand import JointMap

    if not all(c.isalnum() or c in "_-" for c in operator):
        fail(f"--operator {operator!r}: expected letters, digits, '_' or '-'")
    try:
        rig_cfg = load_rig(rig)
    except ConfigError as exc:
        fail(str(exc))
    if rig_cfg.end_effector.kind != "leap":
        fail(
            f"{rig_cfg.source_file}: end_effector.kind = {rig_cfg.end_effector.kind!r}: glove calibration "
            "maps a glove to the LEAP hand's joints (a gripper or vacuum uses one value with fixed thresholds)"
        )
    clock = make_clock(speed)
    hand = HandModel.project_right(with_collision=False)
    try:
        base = JointMap.load(rig_cfg.end_effector.glove_map, hand.lower, hand.upper)
        source = (
            CalibrationGloveSource(clock)
            if rig_cfg.hand_input.source == "scripted"
            else hand_source(rig_cfg, clock, None)
        )
    except (ValueError, OSError, RuntimeError) as exc:
        fail(str(exc))
    path = operator_map_path(rig_cfg.calibration_root, operator, rig_cfg.end_effector.glove_map)
    console.print(
        f"glove calibration for [bold]{operator}[/] from {source.description}: "
        f"open and close the hand, spread the fingers, for {seconds:g} s"
    )
    try:
        with Progress(console=console, transient=True) as progress:
            bar = progress.add_task("recording the hand's range", total=seconds)
            rng = collect_range(source, clock, seconds, lambda t: progress.update(bar, completed=t))
        new, flat = calibrate_and_save(base, rng, path, operator, source.description)
    except (RuntimeError, OSError) as exc:
        fail(str(exc))
    finally:
        source.close()
    console.print(f"saved {path} ({rng.frames} frames)")
    for i in np.flatnonzero(flat):
        console.print(f"  [yellow]joint {i}[/]: glove value {int(base.source[i])} barely moved; default kept")


@calibrate_app.command("cameras")
def calibrate_cameras(
    rig: Path | None = typer.Option(None, "--rig", help="Rig TOML (default: the simulated rig)."),
    camera: list[str] | None = typer.Option(None, "--camera", help="Only these cameras (repeat the option)."),
    poses: int | None = typer.Option(None, "--poses", min=4, help="Robot poses per fixed camera (default: config)."),
    out: Path | None = typer.Option(
        None, "--out", help="Calibration file (default: <calibration_root>/<rig>/cameras.json)."
    ),
    yes: bool = typer.Option(False, "--yes", help="Do not wait for Enter before the robot moves (real rigs)."),
    report: Path | None = typer.Option(
        None, "--report", help="Also write the figures as JSON (sim: errors against the truth, IoU)."
    ),
) -> None:
    """Find each camera's pose in the robot base frame from AprilTags: fixed cameras eye-to-hand
    (the end-effector tag over N robot poses), floating cameras from the table tag."""
    import dataclasses

    from collect.clock import make_clock
    from collect.preview.calibrate import CameraCalibrationRun, sample_arm_qs, sim_overlay_iou
    from collect.preview.calibration import CalibrationError, calibration_path, pose_error
    from collect.rig import build_rig

    try:
        rig_cfg = load_rig(rig)
        task_cfg = dataclasses.replace(load_task(known_tasks()[0]), scene=())  # a clear table
        the_rig = build_rig(rig_cfg, task_cfg, make_clock(1.0), keyboard=False)
    except ConfigError as exc:
        fail(str(exc))
    if not the_rig.cameras:
        the_rig.close()
        fail(f"{rig_cfg.source_file or 'rig'}: no [[cameras]] to calibrate")
    cc = rig_cfg.calibration
    console.print(
        f"camera calibration, rig [bold]{rig_cfg.name}[/]: tag36h11 id {cc.ee_tag_id} on the end effector, "
        f"id {cc.table_tag_id} on the table, black square {cc.tag_size_m * 1000:g} mm"
    )
    if rig_cfg.arm.kind != "sim" and not yes:
        console.print(
            "The robot will move through calibration poses near its home. Keep the area clear; "
            "press Enter to start (Ctrl+C to cancel)."
        )
        input()
    path = out or calibration_path(rig_cfg.calibration_root, rig_cfg.name)
    try:
        cal = CameraCalibrationRun(the_rig, lambda m: console.print(f"  {m}", highlight=False)).run(camera, poses)
        cal.save(path)
        table = Table(title=f"saved {path}")
        for col in ("camera", "method", "views", "reprojection px"):
            table.add_column(col)
        sim = the_rig.world is not None
        if sim:
            table.add_column("true error mm / deg")
        figures = {"file": str(path), "cameras": {}}
        for name, c in cal.cameras.items():
            row = [name, c.method, str(c.views), f"{c.reprojection_rms_px:.2f}"]
            figures["cameras"][name] = {
                "method": c.method,
                "views": c.views,
                "reprojection_rms_px": c.reprojection_rms_px,
            }
            if sim:
                cam = next(k for k in the_rig.cameras if k.name == name)
                e_t, e_r = pose_error(c.pose, cam.T_base_camera)
                row.append(f"{e_t:.2f} / {e_r:.3f}")
                figures["cameras"][name].update(trans_err_mm=e_t, rot_err_deg=e_r)
            table.add_row(*row)
        console.print(table)
        if sim:
            ious = sim_overlay_iou(the_rig, cal, sample_arm_qs(the_rig, 5))
            for k, v in ious.items():
                figures["cameras"][k]["overlay_iou_min"] = v
            if cal.T_base_table_tag is not None:
                import numpy as np

                # pupil's tag frame is our rendered quad turned about its y axis (z into the tag)
                figures["table_tag_err"] = pose_error(
                    np.asarray(cal.T_base_table_tag) @ np.diag([-1.0, 1.0, -1.0, 1.0]), the_rig.world.T_base_table_tag()
                )
            console.print(
                "  sim closure, preview vs real robot silhouette IoU (worst of 5 poses): "
                + ", ".join(f"{k} {v:.3f}" for k, v in ious.items()),
                highlight=False,
            )
        if report is not None:
            import json

            report.write_text(json.dumps(figures, indent=1))
    except (CalibrationError, OSError) as exc:
        fail(str(exc))
    finally:
        the_rig.close()


@calibrate_app.command("print-tag")
def calibrate_print_tag(
    tag_id: int = typer.Option(0, "--id", min=0, max=586, help="tag36h11 id."),
    size_mm: float | None = typer.Option(None, "--size-mm", help="Black square edge (default: the rig's tag_size_m)."),
    rig: Path | None = typer.Option(None, "--rig", help="Rig TOML (for the default size)."),
    out: Path = typer.Option(Path("tag36h11.svg"), "--out", help="SVG (A4, print at 100%) or PNG file."),
) -> None:
    """Write a printable tag36h11 tag at its true size (SVG), or a PNG image of it."""
    import cv2

    from collect.preview.tags import tag_image, tag_svg

    try:
        cc = load_rig(rig).calibration
        size = (
            size_mm
            if size_mm is not None
            else (cc.table_tag_size_m if tag_id == cc.table_tag_id else cc.tag_size_m) * 1000
        )
    except ConfigError as exc:
        fail(str(exc))
    if not 5 <= size <= 190:
        fail(f"--size-mm {size:g}: expected 5..190 mm (it must fit an A4 page)")
    try:
        if out.suffix.lower() == ".png":
            cv2.imwrite(str(out), tag_image(tag_id, cell_px=40))
        else:
            out.write_text(tag_svg(tag_id, size))
    except OSError as exc:
        fail(f"{out}: {exc.strerror}")
    console.print(f"wrote {out}: tag36h11 id {tag_id}, black square {size:g} mm. Check the printed size with a ruler.")
