"""The `collect` command line. Thin: parse, load config, build, run.

Every expected failure (bad config, unknown task, unwritable folder, unreadable file) is one line
on stderr and exit code 2; no traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table
from rich.text import Text

from collect.config import ConfigError, known_tasks, load_rig, load_task

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_show_locals=False,
                  help="Teleoperation data collection with a virtual-robot preview.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks (each ends with one JSON line).")
app.add_typer(bench_app, name="bench")
calibrate_app = typer.Typer(no_args_is_help=True, help="Calibrations (the glove, per operator).")
app.add_typer(calibrate_app, name="calibrate")
console = Console()
err_console = Console(stderr=True)


def fail(message: str, code: int = 2):
    from rich.markup import escape

    # Escaped: a message quotes paths and commands (`pkg[extra]`, `[1, 2]`), which rich would read as markup.
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


class StatusLine:
    """The live status line: task, episode, mode, elapsed, loop rate."""

    def __init__(self, status: dict, speed: float):
        self.status, self.speed = status, speed

    def __rich__(self):
        s = self.status
        mode = s.get("mode", "-")
        color = {"TELEOP": "green", "PREVIEW": "cyan", "ALIGN": "yellow"}.get(mode, "white")
        t = Text()
        t.append(f"{s.get('task', '-')}  ep {s.get('episode', '-')}  ")
        t.append(f"{mode:<7}", style=f"bold {color}")
        t.append(f"  {s.get('elapsed_s', 0.0):6.1f} s  loop {s.get('rate_hz', 0.0):6.1f} Hz")
        if self.speed != 1.0:
            t.append(f" (x{self.speed:g})")
        if s.get("dropped"):
            t.append(f"  dropped frames {s['dropped']}", style="yellow")
        if s.get("stalled"):
            t.append("  INPUT STALLED: robot holds", style="bold red")
        if s.get("inputs"):
            t.append(f"  {s['inputs']}", style="yellow")
        if s.get("message"):
            t.append(f"  {s['message']}", style="red")
        return t


@app.command()
def record(
    task: str = typer.Option(..., "--task", help="Task name (tasks/<name>.toml) or a task TOML file."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output root (default: the rig's, datasets/)."),
    episodes: int = typer.Option(1, "--episodes", min=1, help="Episodes to keep in this run."),
    operator: str = typer.Option("op", "--operator", help="Operator id (no names: study privacy)."),
    condition: str = typer.Option("preview", "--condition", help="preview | no-preview"),
    rig: Optional[Path] = typer.Option(None, "--rig", help="Rig TOML (default: the simulated rig)."),
    session: Optional[str] = typer.Option(None, "--session", help="Append to this session instead of a new one."),
    speed: float = typer.Option(1.0, "--speed", help="Sim clock speed factor (tests: e.g. 10)."),
    viewer: Optional[bool] = typer.Option(None, "--viewer/--no-viewer", help="Serve the viewer page (default: rig config)."),
    viewer_port: Optional[int] = typer.Option(None, "--viewer-port", help="Viewer port (0: any free one)."),
):
    """Record episodes of a task on a rig (default: the simulated rig, no hardware)."""
    from collect.clock import make_clock
    from collect.episode.manager import EpisodeManager, OutputError, Session, check_free_space
    from collect.rig import build_rig

    if condition not in ("preview", "no-preview"):
        fail(f"--condition {condition!r}: expected 'preview' or 'no-preview'")
    if not speed > 0 or speed > 100:
        fail(f"--speed {speed}: expected a factor in (0, 100]")
    if not all(c.isalnum() or c in "_-" for c in operator):
        fail(f"--operator {operator!r}: expected letters, digits, '_' or '-'")
    try:
        rig_cfg = load_rig(rig)
        task_cfg = load_task(task)
        if speed != 1.0 and rig_cfg.arm.kind != "sim":
            fail("--speed works on the simulated rig only")
        clock = make_clock(speed)
        out_root = out if out is not None else Path(rig_cfg.output_root)
        check_free_space(out_root, rig_cfg, task_cfg)  # before anything is created
        sess = Session.open(out_root, session, operator, condition, rig_cfg)
        the_rig = build_rig(rig_cfg, task_cfg, clock, operator=operator)
    except (ConfigError, OutputError) as exc:
        fail(str(exc))
    status: dict = {}
    from collect.episode.questionnaire import AnswerError, record_questionnaire
    from collect.preview.viewer import QUESTIONNAIRE_PAGE

    def submit_questionnaire(body):  # the viewer page's questionnaire, stored in this session
        try:
            record_questionnaire(sess, body.get("answers", {}), task_cfg.name, via="viewer page")
        except AnswerError as exc:
            return 400, {"error": str(exc)}
        return 200, {"ok": True}

    try:
        the_rig.start_preview(status, lambda m: console.print(f"  {m}", highlight=False), viewer, viewer_port,
                              {"/questionnaire": submit_questionnaire}, {"/questionnaire": QUESTIONNAIRE_PAGE})
    except OSError as exc:
        the_rig.close()
        fail(f"viewer: cannot listen on {rig_cfg.preview.host}:{viewer_port or rig_cfg.preview.port} ({exc})")
    console.print(f"[bold]collect record[/] task [cyan]{task_cfg.name}[/] ({task_cfg.instruction})")
    console.print(f"  session {sess.root}  operator {operator}  condition {condition}  rig {rig_cfg.name}")
    console.print(f"  pedal: {the_rig.pedal.description}")
    console.print(f"  body: {the_rig.body.description}; glove: {the_rig.hand.description}; "
                  f"glove map: {the_rig.glove_map}", highlight=False)
    if the_rig.hand_collision:
        console.print(f"  hand self-collision: {the_rig.hand_collision}", highlight=False)
    if the_rig.viewer is not None:
        console.print(f"  viewer: {the_rig.viewer.url}  (views, mode, timer; pedal buttons and keys)",
                      highlight=False, soft_wrap=True)
    mgr = EpisodeManager(sess, the_rig, task_cfg, condition, status)
    # The control loop shares the interpreter with cameras, the log writer and the planner: a 1 ms
    # switch interval (default 5 ms) lets it take the GIL back within a millisecond when it wakes.
    sys.setswitchinterval(0.001)
    kept = 0
    the_rig.start_cameras()
    try:
        with Live(StatusLine(status, speed), console=console, refresh_per_second=4, transient=True):
            while kept < episodes:
                try:
                    result, path, summary = mgr.record_one()
                except OutputError as exc:
                    fail(str(exc))
                style = {"success": "green", "failure": "red"}.get(result.outcome, "yellow")
                console.print(
                    f"  episode {path.name}: [{style}]{result.outcome}[/] ({result.reason}); "
                    f"wall {result.wall_s:.1f} s, included {result.included_s:.1f} s, "
                    f"{len(result.segments)} segments; loop {summary['rate_hz']:.1f} Hz, "
                    f"missed {summary['missed_cycles']}, dropped frames {summary['dropped_frames']}",
                    highlight=False)
                if result.outcome == "discarded":
                    console.print("  take discarded (kept aside); re-recording the same episode number")
                    continue
                kept += 1
                if result.outcome == "stopped":
                    break
    finally:
        the_rig.close()
    console.print(f"[bold]done[/]: {kept} episode(s) in {sess.root}")


@app.command()
def inspect(path: Path = typer.Argument(..., help="An episode .mcap file.")):
    """Print an episode's metadata, segments, outcome, loop figures and message counts."""
    from collect.episode.reader import EpisodeFileError, check_segments, read_episode

    try:
        ep = read_episode(path)
    except EpisodeFileError as exc:
        fail(str(exc))
    md = ep.metadata
    e, s, t = md.get("episode", {}), md.get("session", {}), md.get("task", {})
    console.print(f"[bold]{path}[/]")
    console.print(f"  session {s.get('session')}  operator {s.get('operator')}  condition {s.get('condition')}")
    console.print(f"  task {t.get('name')}: {t.get('instruction')}  episode {e.get('index')}  "
                  f"pedal: {e.get('pedal')}")
    if "recovery" in md:
        console.print(f"  [yellow]recovered[/] from {md['recovery'].get('source')} "
                      f"({md['recovery'].get('messages')} messages)")
    t0 = ep.start_ns if ep.start_ns is not None else (ep.segments[0]["start_ns"] if ep.segments else 0)
    table = Table(title="segments", show_edge=False)
    for col in ("#", "kind", "start s", "end s", "length s", "dataset"):
        table.add_column(col)
    for seg in ep.segments:
        table.add_row(str(seg["index"]), seg["kind"], f"{(seg['start_ns'] - t0) / 1e9:.2f}",
                      f"{(seg['end_ns'] - t0) / 1e9:.2f}", f"{(seg['end_ns'] - seg['start_ns']) / 1e9:.2f}",
                      "[red]excluded[/]" if seg["excluded"] else "[green]included[/]"
                      + (" (truncated)" if seg.get("truncated") else ""))
    console.print(table)
    o = ep.outcome
    def secs(key):
        v = o.get(key)
        return f"{v:.2f} s" if isinstance(v, (int, float)) else "-"

    console.print(f"  outcome [bold]{o.get('outcome', '?')}[/] ({o.get('reason', '')}); "
                  f"wall {secs('wall_time_s')}, included {secs('included_time_s')}")
    loop = md.get("loop", {})
    if loop:
        console.print(f"  loop {loop.get('rate_hz', 0):.1f} Hz over {loop.get('cycles')} cycles; period error "
                      f"p50 {loop.get('period_err_p50_ms', 0):.3f} ms, p99 {loop.get('period_err_p99_ms', 0):.3f} ms; "
                      f"missed {loop.get('missed_cycles')}; dropped frames {loop.get('dropped_frames')}; "
                      f"stalls {loop.get('stall_events')}; IK failures {loop.get('ik_failures')}")
    for name, d in (loop.get("inputs") or {}).items():  # each input stream's health over the episode
        why = ", ".join(f"{k} {n}" for k, n in d.get("malformed_by_reason", {}).items())
        line = Text(f"  input {name} ({d.get('source', '?')}): {d.get('packets', 0)} packets, {d.get('frames', 0)} frames "
                    f"({d.get('frames_used', 0)} used), ")
        line.append(f"{d.get('malformed', 0)} malformed" + (f" ({why})" if why else ""),
                    style="yellow" if d.get("malformed") else "")
        line.append(f", {d.get('stalls', 0)} stalls, {d.get('disconnects', 0)} disconnects")
        if d.get("last_error"):
            line.append(f"; last error: {d['last_error']}")
        console.print(line, soft_wrap=True)
    problems = check_segments(ep)
    if problems:
        console.print(f"  [yellow]segment check:[/] {'; '.join(problems)}")
    counts = Table(title="messages per topic", show_edge=False)
    counts.add_column("topic")
    counts.add_column("count", justify="right")
    for topic, n in sorted(ep.counts.items()):
        counts.add_row(topic, str(n))
    console.print(counts)


@app.command()
def recover(path: Path = typer.Argument(..., help="An episode .mcap file cut off by a crash.")):
    """Rebuild a readable episode file from what a crashed recorder left (original kept)."""
    from collect.episode.manager import MANIFEST
    from collect.episode.reader import EpisodeFileError, recover as do_recover

    try:
        rec = do_recover(path)
    except EpisodeFileError as exc:
        fail(str(exc))
    console.print(f"recovered {rec.messages} messages into {rec.path} (original kept as {rec.crashed_copy.name})")
    if rec.closed_segment:
        console.print(f"  closed the open {rec.closed_segment['kind']} segment at the last message (truncated)")
    # Tell the session manifest, when the file sits in a session folder.
    manifest = path.resolve().parent.parent / MANIFEST
    if manifest.exists():
        import json

        from collect.episode.manager import _atomic_write_json

        data = json.loads(manifest.read_text())
        rel = str(path.resolve().relative_to(manifest.parent))
        for e in data.get("episodes", []):
            if e.get("file") == rel:
                e.update(status="recovered", outcome=e.get("outcome", "incomplete"),
                         recovered_messages=rec.messages)
        _atomic_write_json(manifest, data)


@app.command()
def discard(path: Path = typer.Argument(..., help="An episode .mcap file of a session."),
            reason: str = typer.Option("discarded by the operator", "--reason")):
    """Set an episode aside (renamed, never deleted); its number is recorded again next time."""
    import json

    from collect.episode.manager import EPISODE_RE, MANIFEST, OutputError, Session

    m = EPISODE_RE.match(path.name)
    manifest = path.resolve().parent.parent / MANIFEST
    if not m or not path.exists() or not manifest.exists():
        fail(f"{path}: expected an episode file <session>/<task>/episode_NNN.mcap")
    sess = Session(manifest.parent, json.loads(manifest.read_text()))
    try:
        target = sess.discard(path.parent.name, int(m.group(1)), reason)
    except OutputError as exc:
        fail(str(exc))
    console.print(f"discarded: {path} -> {target.name}")


@calibrate_app.command("glove")
def calibrate_glove(
    operator: str = typer.Option(..., "--operator", help="Operator id; the calibration is saved for them."),
    rig: Optional[Path] = typer.Option(None, "--rig", help="Rig TOML (default: the simulated rig)."),
    seconds: float = typer.Option(8.0, "--seconds", min=1.0, help="How long to record the hand's range."),
    speed: float = typer.Option(1.0, "--speed", help="Sim clock speed factor (sim rig only)."),
):
    """Open and close the hand (and spread the fingers) for a few seconds: sets the glove map's
    scale and bias so that the glove's min/max meet each robot joint's min/max, per operator."""
    from rich.progress import Progress

    from collect.clock import make_clock
    from collect.rig import _hand_source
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
        fail(f"{rig_cfg.source_file}: end_effector.kind = {rig_cfg.end_effector.kind!r}: glove calibration "
             "maps a glove to the LEAP hand's joints (a gripper or vacuum uses one value with fixed thresholds)")
    clock = make_clock(speed)
    hand = HandModel.project_right(with_collision=False)
    try:
        base = JointMap.load(rig_cfg.end_effector.glove_map, hand.lower, hand.upper)
        source = (CalibrationGloveSource(clock) if rig_cfg.hand_input.source == "scripted"
                  else _hand_source(rig_cfg, clock, None))
    except (ValueError, OSError, RuntimeError) as exc:
        fail(str(exc))
    path = operator_map_path(rig_cfg.calibration_root, operator, rig_cfg.end_effector.glove_map)
    console.print(f"glove calibration for [bold]{operator}[/] from {source.description}: "
                  f"open and close the hand, spread the fingers, for {seconds:g} s")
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
    rig: Optional[Path] = typer.Option(None, "--rig", help="Rig TOML (default: the simulated rig)."),
    camera: Optional[list[str]] = typer.Option(None, "--camera", help="Only these cameras (repeat the option)."),
    poses: Optional[int] = typer.Option(None, "--poses", min=4, help="Robot poses per fixed camera (default: config)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Calibration file (default: <calibration_root>/<rig>/cameras.json)."),
    yes: bool = typer.Option(False, "--yes", help="Do not wait for Enter before the robot moves (real rigs)."),
    report: Optional[Path] = typer.Option(None, "--report", help="Also write the figures as JSON (sim: errors against the truth, IoU)."),
):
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
    console.print(f"camera calibration, rig [bold]{rig_cfg.name}[/]: tag36h11 id {cc.ee_tag_id} on the end effector, "
                  f"id {cc.table_tag_id} on the table, black square {cc.tag_size_m * 1000:g} mm")
    if rig_cfg.arm.kind != "sim" and not yes:
        console.print("The robot will move through calibration poses near its home. Keep the area clear; "
                      "press Enter to start (Ctrl+C to cancel).")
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
            figures["cameras"][name] = {"method": c.method, "views": c.views, "reprojection_rms_px": c.reprojection_rms_px}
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
                figures["table_tag_err"] = pose_error(np.asarray(cal.T_base_table_tag) @ np.diag([-1.0, 1.0, -1.0, 1.0]),
                                                      the_rig.world.T_base_table_tag())
            console.print("  sim closure, preview vs real robot silhouette IoU (worst of 5 poses): "
                          + ", ".join(f"{k} {v:.3f}" for k, v in ious.items()), highlight=False)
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
    size_mm: Optional[float] = typer.Option(None, "--size-mm", help="Black square edge (default: the rig's tag_size_m)."),
    rig: Optional[Path] = typer.Option(None, "--rig", help="Rig TOML (for the default size)."),
    out: Path = typer.Option(Path("tag36h11.svg"), "--out", help="SVG (A4, print at 100%) or PNG file."),
):
    """Write a printable tag36h11 tag at its true size (SVG), or a PNG image of it."""
    import cv2

    from collect.preview.tags import tag_image, tag_svg

    try:
        cc = load_rig(rig).calibration
        size = size_mm if size_mm is not None else (cc.table_tag_size_m if tag_id == cc.table_tag_id else cc.tag_size_m) * 1000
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


@app.command()
def questionnaire(
    session: Path = typer.Option(..., "--session", help="The session folder (datasets/<session>)."),
    task: Optional[str] = typer.Option(None, "--task", help="Task the answers are about (default: the session's)."),
    answers: Optional[str] = typer.Option(None, "--answers", help="Five answers 1-5, comma separated (no prompt)."),
    web: bool = typer.Option(False, "--web", help="Ask on a web page (e.g. a headset) instead of the terminal."),
    port: int = typer.Option(8766, "--port", help="Web page port (--web; 0: any free one)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Web page address (--web)."),
):
    """After each condition: the five workload items (1-5), stored in the session."""
    from collect.episode.manager import OutputError, Session
    from collect.episode.questionnaire import ITEM_KEYS, AnswerError, ask_in_terminal, record_questionnaire

    try:
        sess = Session.load(session)
    except OutputError as exc:
        fail(str(exc))
    m = sess.manifest
    console.print(f"questionnaire: operator [bold]{m['operator']}[/], condition [bold]{m['condition']}[/], session {sess.name}")
    try:
        if answers is not None:
            vals = [a.strip() for a in answers.split(",")]
            if len(vals) != len(ITEM_KEYS):
                fail(f"--answers {answers!r}: expected {len(ITEM_KEYS)} values ({', '.join(ITEM_KEYS)})")
            entry = record_questionnaire(sess, dict(zip(ITEM_KEYS, vals)), task, via="command line")
        elif web:
            import threading

            from collect.preview.viewer import QUESTIONNAIRE_PAGE, Viewer

            done = threading.Event()
            saved = {}

            def submit(body):
                try:
                    saved["entry"] = record_questionnaire(sess, body.get("answers", {}), task, via="web page")
                except AnswerError as exc:
                    return 400, {"error": str(exc)}
                done.set()
                return 200, {"ok": True}

            v = Viewer({}, None, None, host, port, extra_routes={"/questionnaire": submit},
                       pages={"/": QUESTIONNAIRE_PAGE, "/questionnaire": QUESTIONNAIRE_PAGE}).start()
            console.print(f"open {v.url} to answer (Ctrl+C to cancel)", highlight=False)
            try:
                while not done.wait(0.5):
                    pass
            finally:
                v.close()
            entry = saved["entry"]
        else:
            if not sys.stdin.isatty():
                fail("stdin is not a terminal: pass --answers 1,2,3,4,5 or use --web")
            entry = record_questionnaire(sess, ask_in_terminal(console), task, via="terminal")
    except (AnswerError, OutputError) as exc:
        fail(str(exc))
    console.print(f"saved in {sess.root / 'session.json'}: " + ", ".join(f"{k} {v}" for k, v in entry["answers"].items()))


@app.command()
def practice(
    action: str = typer.Argument(..., help="start | stop"),
    operator: str = typer.Option(..., "--operator"),
    modality: str = typer.Option(..., "--modality", help="preview | no-preview | other"),
    session: Path = typer.Option(..., "--session", help="The session folder the practice belongs to."),
):
    """Practice time until the operator is ready, per modality: start, then stop."""
    from collect.episode.manager import OutputError, Session
    from collect.episode.questionnaire import practice_start, practice_stop

    if action not in ("start", "stop"):
        fail(f"{action!r}: expected start or stop")
    try:
        sess = Session.load(session)
        if action == "start":
            practice_start(sess, operator, modality)
            console.print(f"practice of {operator} with {modality}: started (run `collect practice stop` when ready)")
        else:
            e = practice_stop(sess, operator, modality)
            console.print(f"practice of {operator} with {modality}: {e['seconds']:.1f} s")
    except OutputError as exc:
        fail(str(exc))


@app.command("export")
def export_cmd(
    sessions: list[Path] = typer.Argument(..., help="Session folders (datasets/<session>)."),
    fmt: str = typer.Option("lerobot", "--format", help="lerobot (v3.0)"),
    out: Path = typer.Option(..., "--out", help="Dataset folder to create."),
    repo_id: Optional[str] = typer.Option(None, "--repo-id", help="Dataset id (default: local/<out name>)."),
    fps: Optional[int] = typer.Option(None, "--fps", help="Dataset fps (default: the cameras' fps)."),
    only_success: bool = typer.Option(False, "--only-success", help="Only successful episodes."),
    condition: Optional[list[str]] = typer.Option(None, "--condition", help="Only this condition (repeatable)."),
    operator: Optional[list[str]] = typer.Option(None, "--operator", help="Only these operators (repeatable)."),
    task: Optional[list[str]] = typer.Option(None, "--task", help="Only these tasks (repeatable)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out if it exists."),
    vcodec: str = typer.Option("h264", "--vcodec",
                               help="lerobot's video codec: h264 (fast), libsvtav1 (lerobot's default, smaller files), hevc."),
    video_preset: Optional[str] = typer.Option(None, "--video-preset",
                                               help="Encoder speed preset: x264 names (default ultrafast; superfast: 17% smaller files, slower) or 0-13 for libsvtav1 (default 12)."),
):
    """Sessions -> a LeRobot v3.0 dataset of the included segments, with success labels and timings."""
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from collect.export.lerobot_export import ExportError, export_lerobot

    if fmt != "lerobot":
        fail(f"--format {fmt!r}: expected 'lerobot'")
    if fps is not None and not 1 <= fps <= 120:
        fail(f"--fps {fps}: expected 1..120")
    t0 = time.perf_counter()
    try:
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      console=console, transient=True) as progress:
            rep = export_lerobot(sessions, out, fps, repo_id, only_success, condition, operator, task, overwrite,
                                 progress, vcodec=vcodec, video_preset=video_preset)
    except ExportError as exc:
        fail(str(exc))
    dt = time.perf_counter() - t0
    table = Table(title=f"export to {out} ({rep.fps} fps)")
    for col in ("session", "episode", "operator", "condition", "outcome", "frames", "included / why not"):
        table.add_column(col)
    for c in rep.episodes:
        table.add_row(c.session, c.path.name, c.operator, c.condition, c.outcome or "-", str(c.frames) if c.included else "-",
                      "[green]included[/]" if c.included else f"[yellow]{c.reason}[/]")
    console.print(table)
    n_in = sum(c.included for c in rep.episodes)
    console.print(f"{n_in} of {len(rep.episodes)} episodes, {rep.frames} frames, {rep.included_s:.1f} s included "
                  f"of {rep.recorded_s:.1f} s recorded, in {dt:.1f} s; report: {out}/meta/collect_export.json")


@app.command()
def stats(
    sessions: list[Path] = typer.Argument(..., help="Session folders (datasets/<session>)."),
    out: Path = typer.Option(Path("reports/study"), "--out", help="Report folder (index.md, CSV, LaTeX, PNG)."),
    min_pairs: int = typer.Option(5, "--min-pairs", min=2, help="Operators with both conditions needed for a paired test."),
):
    """Study statistics from the logs: success, time, workload, practice, paired tests."""
    from collect.episode.manager import OutputError
    from collect.study.stats import report

    try:
        summary = report(sessions, out, min_pairs)
    except OutputError as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"{out}: {exc.strerror or exc}")
    console.print((out / "index.md").read_text(), highlight=False, markup=False)
    console.print(f"[bold]report[/]: {out}/index.md ({len(summary['files'])} files)")


@app.command()
def doctor(
    rig: Optional[Path] = typer.Option(None, "--rig", help="Rig TOML (default: the simulated rig)."),
    listen: float = typer.Option(1.0, "--listen", help="Seconds to listen on each input stream's port."),
):
    """What the rig config expects against what is connected: arm, hand, cameras, pedal, streams."""
    from collect.doctor import FAIL, OK, run_checks

    try:
        rig_cfg = load_rig(rig)
    except ConfigError as exc:
        fail(str(exc))
    checks = run_checks(rig_cfg, listen)
    table = Table(title=f"collect doctor: rig {rig_cfg.name} ({rig_cfg.source_file})")
    for col in ("item", "expected", "verdict", "detail"):
        table.add_column(col, overflow="fold")
    style = {OK: "green", FAIL: "red"}
    for c in checks:
        table.add_row(c.item, c.expected, f"[{style.get(c.verdict, 'yellow')}]{c.verdict}[/]", c.detail)
    console.print(table)
    failed = [c for c in checks if c.verdict == FAIL]
    console.print(f"[bold]{'ready' if not failed else f'{len(failed)} problem(s)'}[/]: "
                  f"{sum(c.verdict == OK for c in checks)} ok, {sum(c.verdict == 'warn' for c in checks)} warn, "
                  f"{len(failed)} fail")
    raise typer.Exit(1 if failed else 0)


train_app = typer.Typer(no_args_is_help=True, help="Self-collision networks (CPN + CCN) for the hand.")
app.add_typer(train_app, name="train-collision")


def _generate(out: Path, uniform: int, boundary: int, glove: int, seed: int, urdf: Optional[Path], distance: bool,
              group_boundary: int, jitters: tuple[float, ...], boundary_groups: tuple[int, ...] = ()):
    from rich.progress import Progress

    from collect.train.collision_data import generate

    total = uniform + glove + 2 * (boundary + group_boundary)
    with Progress(console=console, transient=True) as progress:
        bar = progress.add_task(f"exact labels ({uniform} uniform, {boundary} boundary, {glove} glove, "
                                f"{group_boundary} group boundary)", total=total)
        ds = generate(uniform, boundary, glove, seed=seed, urdf_path=str(urdf) if urdf else None,
                      with_distance=distance, boundary_sigma=jitters, n_group_boundary=group_boundary,
                      boundary_groups=boundary_groups or None, progress=lambda n: progress.advance(bar, n))
    out.parent.mkdir(parents=True, exist_ok=True)
    ds.save(out)
    console.print(f"{len(ds.q)} samples -> {out}; collide: {ds.any.mean():.3f} "
                  f"(uniform {ds.any[ds.kind == 0].mean() if uniform else float('nan'):.3f}, "
                  f"boundary {ds.any[ds.kind == 1].mean() if boundary else float('nan'):.3f}, "
                  f"glove {ds.any[ds.kind == 2].mean() if glove else float('nan'):.3f}, "
                  f"group boundary {ds.any[ds.kind == 3].mean() if group_boundary else float('nan'):.3f})")
    return ds


@train_app.command("generate")
def train_generate(out: Path = typer.Option(Path("datasets/collision/train.npz"), "--out"),
                   uniform: int = typer.Option(60000, "--uniform"), boundary: int = typer.Option(160000, "--boundary"),
                   glove: int = typer.Option(60000, "--glove"),
                   group_boundary: int = typer.Option(300000, "--group-boundary",
                                                      help="Samples near one pair group's boundary at a time."),
                   seed: int = typer.Option(0, "--seed"),
                   boundary_group: Optional[list[int]] = typer.Option(
                       None, "--boundary-group",
                       help="Draw the group-boundary samples near this group only (repeat for several; numbered "
                            "as `train` logs them, 'CPN group N/10'); default: every group in turn."),
                   jitter: Optional[list[float]] = typer.Option(
                       None, "--jitter",
                       help="The jitter (rad, normal) around boundary points; repeat to split the boundary samples "
                            "over several (default: the recipe's 0.02, 0.05 and 0.1). Small ones put the samples closer to "
                            "contact, where the CPN errs most."),
                   urdf: Optional[Path] = typer.Option(None, "--urdf", help="Another hand URDF (default: the project's LEAP)."),
                   distance: bool = typer.Option(
                       True, "--distance/--no-distance",
                       help="Also the signed distances, exact within 10 mm of contact, for the CPN's distance term "
                            "(the default 580k samples took 3.3 min on 2 cores with them).")):
    """Exact self-collision labels (pinocchio + coal) for uniform, near-boundary, glove-like and
    per-group near-boundary hands."""
    from collect.train.collision_data import RECIPE_JITTERS

    jitters = tuple(jitter) if jitter else RECIPE_JITTERS
    if any(not (j > 0) for j in jitters):
        fail(f"--jitter must be > 0 rad, got {', '.join(map(str, jitters))}")
    groups = tuple(g - 1 for g in boundary_group or ())
    if groups:
        from collect.robots.leap import HandModel
        from collect.teleop.collision.structure import pair_groups
        from collect.train.collision_data import hand_links

        hand = HandModel.project_right() if urdf is None else HandModel.from_urdf_file(str(urdf), with_collision=True)
        n_groups = len(pair_groups(hand, hand_links(hand))[0])
        if any(not 0 <= g < n_groups for g in groups):
            fail(f"--boundary-group must be 1..{n_groups} (this hand's pair groups), got "
                 f"{', '.join(map(str, boundary_group))}")
        if group_boundary == 0:
            fail("--boundary-group needs group-boundary samples (--group-boundary > 0)")
    _generate(out, uniform, boundary, glove, seed, urdf, distance, group_boundary, jitters, groups)


def _load_cpn(path: Path, hand, links):
    """The CPN of a weights file written by `train-collision train`, its record for the manifest,
    and the file as read ({"payload", "manifest", "path"}: what ``train_all``'s ``kept_ccn`` takes)."""
    import json

    import torch

    from collect.teleop.collision.runtime import hand_mismatch
    from collect.train.grouped_mlp import cpn_from_payload

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        meta = payload["meta"]
        manifest = json.loads(path.with_suffix(".json").read_text())
    except Exception as exc:
        fail(f"{path}: not a collision weights file with its manifest ({type(exc).__name__}: {exc})")
    if hand_mismatch(manifest, meta, hand, links) is not None:
        fail(f"{path}: its CPN was trained for another hand model")
    cpn = cpn_from_payload(payload)
    return (cpn, {**manifest["cpn"], "from": str(path), "from_train_digest": manifest.get("train_digest")},
            {"payload": payload, "manifest": manifest, "path": path})


@train_app.command("train")
def train_train(data: list[Path] = typer.Option(
                    [Path("datasets/collision/train.npz")], "--data",
                    help="Training data (repeat the option to train on several files joined, e.g. more made with "
                         "another --seed)."),
                out: Optional[Path] = typer.Option(None, "--out", help="Weights file (default: the shipped one)."),
                urdf: Optional[Path] = typer.Option(None, "--urdf"),
                cpn_epochs: int = typer.Option(20, "--cpn-epochs", help="Epochs of each one-finger group's CPN."),
                cpn_pair_epochs: int = typer.Option(60, "--cpn-pair-epochs", help="Epochs of each two-finger group's CPN."),
                ccn_epochs: int = typer.Option(60, "--ccn-epochs"),
                ccn_lr: float = typer.Option(3e-3, "--ccn-lr", help="The CCN's peak learning rate (one-cycle)."),
                beta: Optional[list[float]] = typer.Option(
                    None, "--beta", help="The CCN grid's betas (alpha 1; repeat the option; default 0.003, 0.01)."),
                hidden: int = typer.Option(128, "--hidden", help="Hidden width of each pair group's MLP."),
                cpn_group_hidden: Optional[list[str]] = typer.Option(
                    None, "--cpn-group-hidden",
                    help="GROUP=WIDTH: that CPN group's MLP (1-based, as `train` logs them; a twin's too) at its own "
                         "width instead of --hidden (repeat for several). With --cpn-from, name the group with "
                         "--cpn-group too; with --cpn-warm a wider MLP starts as the kept one widened."),
                ccn_hidden: int = typer.Option(64, "--ccn-hidden", help="The CCN's width."),
                layers: int = typer.Option(3, "--layers"),
                cpn_members: int = typer.Option(
                    1, "--cpn-members",
                    help="MLPs per two-finger CPN group, trained apart, logits averaged (2: ~15% fewer errors in "
                         "the two groups measured, twice those groups' training time; at 128 wide, twice the "
                         "runtime's CPN call; the whole recipe at --hidden 96: ~5% fewer, no better than one 128-wide MLP)."),
                distance_weight: float = typer.Option(
                    0.3, "--distance-weight",
                    help="Also fit each group's logit to its signed distance near the boundary (needs generate "
                         "--distance; 0: labels only)."),
                ccn_cpn_inputs: float = typer.Option(
                    10.0, "--ccn-cpn-inputs",
                    help="The CCN also reads its groups' CPN logits, clipped to +- this (0: q alone)."),
                ccn_penalty: str = typer.Option("hinge", "--ccn-penalty",
                                                help="The CCN's CPN penalty: hinge or softplus (of the logit + margin)."),
                ccn_margin: float = typer.Option(1.2, "--ccn-margin", help="Logits added to the CPN's before the penalty."),
                ccn_target_margin: float = typer.Option(
                    0.0, "--ccn-target-margin",
                    help="mm: the CCN's MSE pulls toward the exact nearest configuration this far from contact "
                         "(SLSQP on coal's distances, ~20-40 ms a training row on one core) instead of "
                         "toward its input (0: the paper's loss; 1 mm measured 1.94x the optimal projection "
                         "against its 1.84x, see README)."),
                ccn_samples: int = typer.Option(
                    300000, "--ccn-samples", help="Colliding and near-boundary training rows the CCN learns from."),
                ccn_targets_file: Optional[Path] = typer.Option(
                    None, "--ccn-targets",
                    help="With --ccn-target-margin: keep the CCN's targets in this file, and read them from it "
                         "when it was made from the same rows and margin."),
                cpn_far_keep: float = typer.Option(
                    0.1, "--cpn-far-keep",
                    help="Each CPN group trains on its samples within 10 mm of its own boundary and this share of "
                         "the others, weighted up (1: every sample; data without distances: every sample)."),
                cpn_twins: bool = typer.Option(
                    True, "--cpn-twins/--no-cpn-twins",
                    help="Twin pair groups (the same geometry on other joints: LEAP's middle-ring and index-middle) "
                         "share one CPN MLP, fitted on both groups' samples."),
                seed: int = typer.Option(0, "--seed"),
                threads: int = typer.Option(1, "--threads", help="torch's CPU threads (these small matmuls run slower on 2)."),
                workers: Optional[int] = typer.Option(
                    None, "--workers", help="Processes that train the CPN's groups and the CCN grid's points side "
                                            "by side (default: one per core; the weights are the same)."),
                cpn_from: Optional[Path] = typer.Option(
                    None, "--cpn-from", help="Keep the CPN of this weights file; train the CCN only (with "
                                             "--cpn-members: train the further members only; with --cpn-group: "
                                             "train those groups again)."),
                cpn_group: Optional[list[int]] = typer.Option(
                    None, "--cpn-group",
                    help="With --cpn-from: train this CPN group again on the data and keep the file's others "
                         "(repeat for several; numbered as `train` logs them, 'CPN group N/10'; a group and its "
                         "twin are one MLP). For data made near some groups (generate --boundary-group)."),
                cpn_warm: bool = typer.Option(
                    False, "--cpn-warm/--cpn-fresh",
                    help="With --cpn-group: those groups' MLPs start from --cpn-from's and go on fitting on the data "
                         "(fresh data continues their fit; use a lower --cpn-lr), instead of a fresh start."),
                cpn_lr: float = typer.Option(1e-2, "--cpn-lr", help="The CPN's peak learning rate (one-cycle)."),
                ccn_warm: bool = typer.Option(
                    False, "--ccn-warm/--ccn-fresh",
                    help="With --cpn-from: the CCN starts from that file's (same --ccn-hidden and --ccn-cpn-inputs) "
                         "and goes on fitting under this run's loss and data (use a lower --ccn-lr), instead of a "
                         "fresh start."),
                keep_ccn: bool = typer.Option(
                    False, "--keep-ccn",
                    help="With --cpn-group or --cpn-members: train no CCN; save the new CPN with --cpn-from's CCN "
                         "(a stage: then train its CCN with --cpn-from the stage's file), so that a CPN step "
                         "skips the CCN grid (~20 min) that the next step would replace.")):
    """Train the CPN (BCE) and the CCN (alpha * MSE + beta * CPN, grid over alpha/beta); write the
    weights and their manifest (model hash, data seed, metrics)."""
    from collect.robots.leap import HandModel
    from collect.train.collision_data import Dataset, generate
    from collect.train.collision_train import CCN_PENALTIES, DEFAULT_WEIGHTS, TrainConfig, train_all

    if beta and any(not (b > 0) for b in beta):
        fail(f"--beta: each beta must be > 0, got {beta}")
    if not (ccn_lr > 0):
        fail(f"--ccn-lr must be > 0, got {ccn_lr}")
    if threads < 1:
        fail(f"--threads must be >= 1, got {threads}")
    if workers is not None and workers < 1:
        fail(f"--workers must be >= 1, got {workers}")
    if cpn_members < 1:
        fail(f"--cpn-members must be >= 1, got {cpn_members}")
    if not (0 < cpn_far_keep <= 1):
        fail(f"--cpn-far-keep must be in (0, 1], got {cpn_far_keep}")
    if not (ccn_cpn_inputs >= 0):
        fail(f"--ccn-cpn-inputs must be >= 0, got {ccn_cpn_inputs}")
    if ccn_penalty not in CCN_PENALTIES:
        fail(f"--ccn-penalty must be {' or '.join(CCN_PENALTIES)}, got {ccn_penalty!r}")
    if not (ccn_margin >= 0):
        fail(f"--ccn-margin must be >= 0, got {ccn_margin}")
    if not (distance_weight >= 0):
        fail(f"--distance-weight must be >= 0, got {distance_weight}")
    if not (ccn_target_margin >= 0):
        fail(f"--ccn-target-margin must be >= 0 mm, got {ccn_target_margin}")
    if ccn_samples < 1:
        fail(f"--ccn-samples must be >= 1, got {ccn_samples}")
    if ccn_targets_file is not None and not ccn_target_margin:
        fail("--ccn-targets keeps the targets of --ccn-target-margin: give the margin too")
    if urdf is not None and out is None:
        fail("--urdf needs --out: the shipped weights belong to the project's LEAP model")
    if cpn_group and cpn_from is None:
        fail("--cpn-group retrains groups of a trained CPN: name it with --cpn-from")
    if cpn_warm and not cpn_group:
        fail("--cpn-warm goes on fitting the groups named by --cpn-group: name them")
    if not (cpn_lr > 0):
        fail(f"--cpn-lr must be > 0, got {cpn_lr}")
    if keep_ccn and not (cpn_from is not None and (cpn_group or cpn_members > 1)):
        fail("--keep-ccn keeps --cpn-from's CCN beside CPN groups or members trained here: give --cpn-from "
             "with --cpn-group (or --cpn-members)")
    if ccn_warm and (cpn_from is None or keep_ccn):
        fail("--ccn-warm goes on fitting --cpn-from's CCN: give --cpn-from, and not --keep-ccn (which trains no CCN)")
    group_hidden = []
    for item in cpn_group_hidden or ():
        g, sep, h = item.partition("=")
        if not sep or not g.strip().isdigit() or not h.strip().isdigit() or int(h) < 1:
            fail(f"--cpn-group-hidden {item!r}: give GROUP=WIDTH, e.g. --cpn-group-hidden 5=256")
        group_hidden.append((int(g) - 1, int(h)))
    if len({g for g, _ in group_hidden}) != len(group_hidden):
        fail("--cpn-group-hidden names a group twice")
    if group_hidden and cpn_from is not None and not {g + 1 for g, _ in group_hidden} <= set(cpn_group or ()):
        fail("--cpn-group-hidden with --cpn-from: the groups made wider are trained again; name them with --cpn-group")
    trains_cpn = cpn_from is None or cpn_members > 1 or bool(cpn_group)  # what the data must hold depends on it
    parts = []
    for path in data:
        if not path.exists():
            fail(f"{path}: no training data; run: collect train-collision generate --out {path}")
        try:
            part = Dataset.load(path, link_distance=False)  # training reads the groups' distances, not these
        except Exception as exc:
            fail(f"{path}: not a collision dataset ({type(exc).__name__}: {exc})")
        if part.group_labels is None and trains_cpn:
            fail(f"{path}: no per-group labels (made by an older generator); run: collect train-collision generate "
                 f"--out {path}")
        if distance_weight > 0 and part.group_distance is None and trains_cpn:
            fail(f"{path}: no per-group distances for the CPN's distance term; run: collect train-collision generate "
                 f"--distance --out {path} (or train with --distance-weight 0)")
        parts.append(part)
    try:
        ds = Dataset.join(parts, consume=True)  # the parts' arrays let go as they are joined
        del parts, part
    except ValueError as exc:
        fail(f"{' + '.join(map(str, data))}: {exc}")
    if ds.sources:
        for src, path in zip(ds.sources, data):
            src["path"] = str(path)
        console.print(f"training data: {len(ds.q)} samples from {len(data)} files")
    data = data[0] if len(data) == 1 else " + ".join(map(str, data))  # for the messages below
    hand = HandModel.project_right() if urdf is None else HandModel.from_urdf_file(str(urdf), with_collision=True)
    cpn, cpn_record, cpn_file = _load_cpn(cpn_from, hand, ds.links) if cpn_from is not None else (None, None, None)
    if cpn_group or group_hidden:
        from collect.teleop.collision.structure import pair_groups
        from collect.train.collision_data import hand_links

        n_groups = len(pair_groups(hand, hand_links(hand))[0])
        if any(not 1 <= g + 1 <= n_groups for g, _ in group_hidden):
            fail(f"--cpn-group-hidden: the groups are 1..{n_groups} (this hand's pair groups), got "
                 f"{', '.join(str(g + 1) for g, _ in group_hidden)}")
    if cpn_group:
        if any(not 1 <= g <= n_groups for g in cpn_group):
            fail(f"--cpn-group must be 1..{n_groups} (this hand's pair groups), got {', '.join(map(str, cpn_group))}")
        if cpn_members < int(cpn_record.get("cpn_members", 1)):
            fail(f"{cpn_from} has {cpn_record.get('cpn_members')} members per two-finger group: give --cpn-members "
                 f"{cpn_record.get('cpn_members')} to retrain its groups")
    console.print("validation sets: fresh near-boundary and uniform samples")
    u = str(urdf) if urdf else None
    val = {"boundary": generate(0, 4000, 0, seed=seed + 101, urdf_path=u),
           "uniform": generate(4000, 0, 0, seed=seed + 102, urdf_path=u),
           "glove": generate(0, 0, 4000, seed=seed + 103, urdf_path=u)}
    cfg = TrainConfig(hidden=hidden, layers=layers, cpn_members=cpn_members, cpn_epochs=cpn_epochs, cpn_pair_epochs=cpn_pair_epochs,
                      ccn_epochs=ccn_epochs, ccn_lr=ccn_lr, seed=seed, threads=threads,
                      ccn_hidden=ccn_hidden, distance_weight=distance_weight, ccn_cpn_inputs=ccn_cpn_inputs or None,
                      ccn_penalty=ccn_penalty, ccn_margin_logit=ccn_margin, workers=workers, cpn_far_keep=cpn_far_keep,
                      cpn_twins=cpn_twins, cpn_retrain=tuple(sorted({g - 1 for g in cpn_group or ()})),
                      ccn_target_margin_mm=ccn_target_margin or None, ccn_samples=ccn_samples, cpn_warm=cpn_warm, ccn_warm=ccn_warm,
                      cpn_lr=cpn_lr, cpn_group_hidden=tuple(sorted(group_hidden)))
    if beta:
        cfg.grid = tuple((1.0, float(b)) for b in beta)
    target = out or DEFAULT_WEIGHTS
    if cpn is not None:
        cfg.hidden, cfg.layers = cpn_record["hidden"], cpn_record["layers"]
    try:
        manifest = train_all(ds, val, hand, cfg, target, show=True, log=console.print, cpn=cpn, cpn_record=cpn_record,
                             urdf_path=u, ccn_targets_cache=ccn_targets_file, kept_ccn=cpn_file if keep_ccn else None,
                             ccn_init=cpn_file if ccn_warm else None)
    except ValueError as exc:
        fail(f"{data}: {exc}")
    m = manifest["metrics"]
    console.print(f"saved {target} and {target.with_suffix('.json')}"
                  + (f" (the CCN is {cpn_from}'s: train it again with --cpn-from {target})" if keep_ccn else ""))
    console.print(f"CPN balanced accuracy: boundary {m['cpn_boundary']['balanced_accuracy']:.4f}, "
                  f"uniform {m['cpn_uniform']['balanced_accuracy']:.4f}; CCN collision-free "
                  f"{m['ccn']['collision_free_frac']:.4f}, mean deviation {m['ccn']['mean_deviation_rad']:.4f} rad")


@train_app.command("merge")
def train_merge(into: Path = typer.Option(..., "--into", help="The weights file whose CCN and other CPN groups are kept."),
                take: list[str] = typer.Option(
                    ..., "--take", help="GROUP=FILE: pair group GROUP's CPN MLPs (1-based, as `train` logs them) from "
                                        "FILE, a `train --cpn-from INTO --cpn-group GROUP --keep-ccn` output; repeat."),
                out: Path = typer.Option(..., "--out"),
                urdf: Optional[Path] = typer.Option(None, "--urdf"),
                seed: int = typer.Option(0, "--seed", help="Seed of the validation sets the manifest's metrics are on.")):
    """Merge CPN groups retrained side by side (one `train --cpn-group` process each) into one
    weights file, with its manifest and metrics."""
    from collect.robots.leap import HandModel
    from collect.teleop.collision.nets import CollisionNets
    from collect.train.collision_data import generate, hand_links
    from collect.train.collision_train import _write_weights, evaluate, merge_cpn_groups

    hand = HandModel.project_right() if urdf is None else HandModel.from_urdf_file(str(urdf), with_collision=True)
    links = hand_links(hand)
    for path in [into] + [Path(t.partition("=")[2]) for t in take]:
        if not path.exists():
            fail(f"{path}: no such weights file")
    _, _, base = _load_cpn(into, hand, links)
    takes = []
    for t in take:
        group, sep, path = t.partition("=")
        if not sep or not group.strip().isdigit():
            fail(f"--take {t!r}: give GROUP=FILE, e.g. --take 5=datasets/collision/g5.pt")
        takes.append((int(group), _load_cpn(Path(path), hand, links)[2]))
    try:
        payload, manifest = merge_cpn_groups(base, takes)
    except ValueError as exc:
        fail(str(exc))
    u = str(urdf) if urdf else None
    val = {"boundary": generate(0, 4000, 0, seed=seed + 101, urdf_path=u),
           "uniform": generate(4000, 0, 0, seed=seed + 102, urdf_path=u),
           "glove": generate(0, 0, 4000, seed=seed + 103, urdf_path=u)}
    manifest["metrics"] = evaluate(CollisionNets(payload), hand, val)
    _write_weights(payload, manifest, out)
    m = manifest["metrics"]
    console.print(f"saved {out} and {out.with_suffix('.json')}: groups "
                  f"{', '.join(str(g) for g, _ in takes)} from {', '.join(str(d['path']) for _, d in takes)}")
    console.print(f"CPN balanced accuracy: boundary {m['cpn_boundary']['balanced_accuracy']:.4f}, "
                  f"uniform {m['cpn_uniform']['balanced_accuracy']:.4f}; CCN collision-free "
                  f"{m['ccn']['collision_free_frac']:.4f}, mean deviation {m['ccn']['mean_deviation_rad']:.4f} rad")


@bench_app.command("retarget")
def bench_retarget():
    """Ours vs dex-retargeting (vector, DexPilot): latency and self-collision of the output."""
    import importlib.util

    from collect.bench.retarget import ROBOTS, main as bench_main

    if importlib.util.find_spec("dex_retargeting") is None:
        # The baseline alone: reinstalling the project (`-e ".[bench]"`) would put back pyrender's
        # PyOpenGL 3.1.0 pin, which breaks offscreen rendering (scripts/setup.sh installs 3.1.10).
        fail('the baseline is not installed: .venv/bin/pip install -c requirements/constraints.txt "dex-retargeting==0.5.0"')
    if not (ROBOTS / "leap_hand" / "leap_hand_right.urdf").exists():
        fail(f"{ROBOTS}/leap_hand/leap_hand_right.urdf: dex-retargeting loads the vendor URDF from ../shared/robots")
    bench_main()


@bench_app.command("cpn-precision")
def bench_cpn_precision(weights: Optional[Path] = typer.Option(None, "--weights", help="CPN/CCN weights file (default: the shipped one).")):
    """The CPN's weights rounded to fp16 / bf16 / int8: decisions flipped, accuracy; batch-1 kernel times."""
    from collect.bench.cpn_precision import DEFAULT_WEIGHTS, main as bench_main

    path = weights or DEFAULT_WEIGHTS
    if not Path(path).is_file():
        fail(f"{path}: no such weights file")
    bench_main(Path(path))


@bench_app.command("labels")
def bench_labels(n: int = typer.Option(600, "--n", help="Hands labelled by both labellers."),
                 generate_n: int = typer.Option(20000, "--generate", help="Samples generate() makes for its throughput.")):
    """Collision data: the broad-phase labeller against every pair's narrow phase, and generate's throughput."""
    from collect.bench.labels import main as bench_main

    bench_main(n, generate_n)


@bench_app.command("preview")
def bench_preview(frames: int = typer.Option(60, "--frames", help="Composited frames to time.")):
    """Preview: calibration error, overlay IoU, render + composite of 2 views at 640x480 on the CPU."""
    from collect.bench.preview import main as bench_main

    bench_main(frames)


@bench_app.command("export")
def bench_export(episodes: int = typer.Option(2, "--episodes"), task: str = typer.Option("hang", "--task"),
                 session: Optional[Path] = typer.Option(None, "--session", help="Export this session instead of recording one.")):
    """Export to LeRobot: seconds recorded per second exported; episode end -> exportable."""
    from collect.bench.export import main as bench_main

    bench_main(episodes, task, session)


@bench_app.command("align")
def bench_align(n: int = typer.Option(200, "--n", help="Random start/goal pairs.")):
    """Align planner: planning + simplification + timing p50/p99, success, path ratio."""
    from collect.bench.align import main as bench_main

    bench_main(n)


@bench_app.command("loop")
def bench_loop(seconds: float = typer.Option(60.0, "--seconds"),
               out: Optional[Path] = typer.Option(None, "--out", help="Where the benchmark session goes (default: a temp folder)."),
               task: str = typer.Option("hang", "--task")):
    """60 s of recording on the sim rig: rate, period error, MCAP bytes/s, dropped frames."""
    from collect.bench.loop import main as bench_main

    bench_main(seconds=seconds, out=out, task=task)


@bench_app.command("teleop")
def bench_teleop(frames: int = typer.Option(1500, "--frames", help="Frames per task.")):
    """Per-frame cost of body FK + wrist map + IK and of glove map + safety, on one core."""
    from collect.bench.teleop import main as bench_main

    bench_main(frames)


def main():
    try:
        app()
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)


if __name__ == "__main__":
    main()
