"""After recording: questionnaires, practice times, the LeRobot export and the study statistics."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.table import Table

from collect.cli.common import app, console, fail


def _camera_list(cameras: str | None) -> list[str] | None:
    """``--cameras``: None for every recorded view, [] for none, else the named views."""
    if cameras is None:
        return None
    if cameras.strip().lower() == "none":
        return []
    return [c.strip() for c in cameras.split(",") if c.strip()] or None


@app.command()
def questionnaire(
    session: Path = typer.Option(..., "--session", help="The session folder (datasets/<session>)."),
    task: str | None = typer.Option(None, "--task", help="Task the answers are about (default: the session's)."),
    answers: str | None = typer.Option(None, "--answers", help="Five answers 1-5, comma separated (no prompt)."),
    web: bool = typer.Option(False, "--web", help="Ask on a web page (e.g. a headset) instead of the terminal."),
    port: int = typer.Option(8766, "--port", help="Web page port (--web; 0: any free one)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Web page address (--web)."),
) -> None:
    """After each condition: the five workload items (1-5), stored in the session."""
    from collect.episode.manager import OutputError, Session
    from collect.episode.questionnaire import ITEM_KEYS, AnswerError, ask_in_terminal, record_questionnaire

    try:
        sess = Session.load(session)
    except OutputError as exc:
        fail(str(exc))
    m = sess.manifest
    console.print(
        f"questionnaire: operator [bold]{m['operator']}[/], condition [bold]{m['condition']}[/], session {sess.name}"
    )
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

            v = Viewer(
                {},
                None,
                None,
                host,
                port,
                extra_routes={"/questionnaire": submit},
                pages={"/": QUESTIONNAIRE_PAGE, "/questionnaire": QUESTIONNAIRE_PAGE},
            ).start()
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
    console.print(
        f"saved in {sess.root / 'session.json'}: " + ", ".join(f"{k} {v}" for k, v in entry["answers"].items())
    )


@app.command()
def practice(
    action: str = typer.Argument(..., help="start | stop"),
    operator: str = typer.Option(..., "--operator"),
    modality: str = typer.Option(..., "--modality", help="preview | no-preview | other"),
    session: Path = typer.Option(..., "--session", help="The session folder the practice belongs to."),
) -> None:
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
    sessions: list[Path] = typer.Argument(
        ..., help="Session folders (datasets/<session>), or a folder of them (datasets/: every session)."
    ),
    fmt: str = typer.Option("lerobot", "--format", help="lerobot (v3.0)"),
    out: Path = typer.Option(..., "--out", help="Dataset folder to create."),
    repo_id: str | None = typer.Option(None, "--repo-id", help="Dataset id (default: local/<out name>)."),
    fps: int | None = typer.Option(None, "--fps", help="Dataset fps (default: the cameras' fps)."),
    only_success: bool = typer.Option(False, "--only-success", help="Only successful episodes."),
    condition: list[str] | None = typer.Option(None, "--condition", help="Only this condition (repeatable)."),
    operator: list[str] | None = typer.Option(None, "--operator", help="Only these operators (repeatable)."),
    task: list[str] | None = typer.Option(None, "--task", help="Only these tasks (repeatable)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace --out if it exists."),
    vcodec: str = typer.Option(
        "h264",
        "--vcodec",
        help="lerobot's video codec: h264 (fast), libsvtav1 (lerobot's default, smaller files), hevc.",
    ),
    video_preset: str | None = typer.Option(
        None,
        "--video-preset",
        help="Encoder speed preset: x264 names (default ultrafast; slower presets give smaller files) "
        "or 0-13 for libsvtav1 (default 12).",
    ),
    with_sim_state: bool = typer.Option(
        False,
        "--with-sim-state",
        help="Also observation.environment_state: the physics sim rig's object poses (sim episodes only).",
    ),
    image_size: str | None = typer.Option(
        None, "--image-size", help="Resize every image to WxH (e.g. 128x96; policies train at 96-256 px)."
    ),
    cameras: str | None = typer.Option(
        None, "--cameras", help="Only these views, comma-separated (default: all; none: a state-only dataset)."
    ),
    action_space: str = typer.Option(
        "joint", "--action-space", help="joint (the commanded joints) or ee (tool position + 6D rotation, hand joints)."
    ),
) -> None:
    """Sessions -> a LeRobot v3.0 dataset of the included segments, with success labels and timings."""
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from collect.export.lerobot_export import ExportError, export_lerobot

    if fmt != "lerobot":
        fail(f"--format {fmt!r}: expected 'lerobot'")
    if fps is not None and not 1 <= fps <= 120:
        fail(f"--fps {fps}: expected 1..120")
    size = None
    if image_size is not None:
        try:
            w, h = (int(v) for v in image_size.lower().split("x"))
        except ValueError:
            fail(f"--image-size {image_size!r}: expected WxH, e.g. 128x96")
        if not (8 <= w <= 4096 and 8 <= h <= 4096):
            fail(f"--image-size {image_size!r}: expected 8..4096 pixels a side")
        size = (w, h)
    if action_space not in ("joint", "ee"):
        fail(f"--action-space {action_space!r}: expected 'joint' or 'ee'")
    t0 = time.perf_counter()
    try:
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            console=console,
            transient=True,
        ) as progress:
            rep = export_lerobot(
                sessions,
                out,
                fps,
                repo_id,
                only_success,
                condition,
                operator,
                task,
                overwrite,
                progress,
                vcodec=vcodec,
                video_preset=video_preset,
                with_sim_state=with_sim_state,
                image_size=size,
                cameras=_camera_list(cameras),
                action_space=action_space,
            )
    except ExportError as exc:
        fail(str(exc))
    dt = time.perf_counter() - t0
    table = Table(title=f"export to {out} ({rep.fps} fps)")
    for col in ("session", "episode", "operator", "condition", "outcome", "frames", "included / why not"):
        table.add_column(col)
    for c in rep.episodes:
        table.add_row(
            c.session,
            c.path.name,
            c.operator,
            c.condition,
            c.outcome or "-",
            str(c.frames) if c.included else "-",
            "[green]included[/]" if c.included else f"[yellow]{c.reason}[/]",
        )
    console.print(table)
    n_in = sum(c.included for c in rep.episodes)
    console.print(
        f"{n_in} of {len(rep.episodes)} episodes, {rep.frames} frames, {rep.included_s:.1f} s included "
        f"of {rep.recorded_s:.1f} s recorded, in {dt:.1f} s; report: {out}/meta/collect_export.json"
    )


@app.command()
def stats(
    sessions: list[Path] = typer.Argument(
        ..., help="Session folders (datasets/<session>), or a folder of them (datasets/: every session)."
    ),
    out: Path = typer.Option(Path("reports/study"), "--out", help="Report folder (index.md, CSV, LaTeX, PNG)."),
    min_pairs: int = typer.Option(
        5, "--min-pairs", min=2, help="Operators with both conditions needed for a paired test."
    ),
) -> None:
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
