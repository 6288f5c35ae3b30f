"""`collect record`, and what is done with one episode file: inspect, recover, discard."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.live import Live
from rich.table import Table
from rich.text import Text

from collect.cli.common import app, console, fail
from collect.config import ConfigError, load_rig, load_task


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
    task: str = typer.Option(
        ..., "--task", help="A shipped task (hang, pick_place, pour, box_rotation, cup_stacking) or a task TOML file."
    ),
    out: Path | None = typer.Option(None, "--out", help="Output root (default: the rig's, datasets/)."),
    episodes: int = typer.Option(1, "--episodes", min=1, help="Episodes to keep in this run."),
    operator: str = typer.Option("op", "--operator", help="Operator id (no names: study privacy)."),
    condition: str = typer.Option("preview", "--condition", help="preview | no-preview"),
    rig: Path | None = typer.Option(None, "--rig", help="Rig TOML (default: the simulated rig)."),
    session: str | None = typer.Option(None, "--session", help="Append to this session instead of a new one."),
    speed: float = typer.Option(1.0, "--speed", help="Sim clock speed factor (tests: e.g. 10)."),
    viewer: bool | None = typer.Option(
        None, "--viewer/--no-viewer", help="Serve the viewer page (default: rig config)."
    ),
    viewer_port: int | None = typer.Option(None, "--viewer-port", help="Viewer port (0: any free one)."),
) -> None:
    """Record episodes of a task on a rig (default: the simulated rig, no hardware)."""
    if condition not in ("preview", "no-preview"):
        fail(f"--condition {condition!r}: expected 'preview' or 'no-preview'")
    if not speed > 0 or speed > 100:
        fail(f"--speed {speed}: expected a factor in (0, 100]")
    if not all(c.isalnum() or c in "_-" for c in operator):
        fail(f"--operator {operator!r}: expected letters, digits, '_' or '-'")
    try:
        rig_cfg = load_rig(rig)
    except ConfigError as exc:
        fail(str(exc))
    if rig_cfg.preview.enabled or any(c.kind == "sim" for c in rig_cfg.cameras):
        from collect.sim import zygote

        zygote.prestart()  # the render stack imports while the rest of the rig does
    from collect.clock import make_clock
    from collect.episode.manager import EpisodeManager, OutputError, Session, check_free_space
    from collect.rig import build_rig

    try:
        task_cfg = load_task(task)
        if speed != 1.0 and rig_cfg.arm.kind != "sim":
            fail("--speed works on the simulated rig only")
        web = sorted({rig_cfg.body.source, rig_cfg.hand_input.source} & {"web", "webxr"})
        if web and not (rig_cfg.preview.viewer if viewer is None else viewer):
            fail(f"input source {'/'.join(web)} comes from the viewer page: record with the viewer on")
        clock = make_clock(speed)
        out_root = out if out is not None else Path(rig_cfg.output_root)
        check_free_space(out_root, rig_cfg, task_cfg)  # before anything is created
        sess = Session.open(out_root, session, operator, condition, rig_cfg)
        the_rig = build_rig(rig_cfg, task_cfg, clock, operator=operator, with_preview=True)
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
        the_rig.start_preview(
            status,
            lambda m: console.print(f"  {m}", highlight=False),
            viewer,
            viewer_port,
            {"/questionnaire": submit_questionnaire},
            {"/questionnaire": QUESTIONNAIRE_PAGE},
        )
    except OSError as exc:
        the_rig.close()
        fail(f"viewer: cannot listen on {rig_cfg.preview.host}:{viewer_port or rig_cfg.preview.port} ({exc})")
    console.print(f"[bold]collect record[/] task [cyan]{task_cfg.name}[/] ({task_cfg.instruction})")
    console.print(f"  session {sess.root}  operator {operator}  condition {condition}  rig {rig_cfg.name}")
    console.print(f"  pedal: {the_rig.pedal.description}")
    console.print(
        f"  body: {the_rig.body.description}; glove: {the_rig.hand.description}; "
        + (
            f"grasp map: {rig_cfg.virtual_input.grasp_map}"
            if rig_cfg.hand_input.source in ("web", "webxr", "gamepad") and the_rig.adapter.kind == "leap"
            else f"glove map: {the_rig.glove_map}"
        ),
        highlight=False,
    )
    if the_rig.hand_collision:
        console.print(f"  hand self-collision: {the_rig.hand_collision}", highlight=False)
    if the_rig.viewer is not None:
        console.print(
            f"  viewer: {the_rig.viewer.url}  (views, mode, timer; pedal buttons and keys)",
            highlight=False,
            soft_wrap=True,
        )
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
                    highlight=False,
                )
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
def inspect(path: Path = typer.Argument(..., help="An episode .mcap file.")) -> None:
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
    console.print(f"  task {t.get('name')}: {t.get('instruction')}  episode {e.get('index')}  pedal: {e.get('pedal')}")
    if "recovery" in md:
        console.print(
            f"  [yellow]recovered[/] from {md['recovery'].get('source')} ({md['recovery'].get('messages')} messages)"
        )
    t0 = ep.start_ns if ep.start_ns is not None else (ep.segments[0]["start_ns"] if ep.segments else 0)
    table = Table(title="segments", show_edge=False)
    for col in ("#", "kind", "start s", "end s", "length s", "dataset"):
        table.add_column(col)
    for seg in ep.segments:
        table.add_row(
            str(seg["index"]),
            seg["kind"],
            f"{(seg['start_ns'] - t0) / 1e9:.2f}",
            f"{(seg['end_ns'] - t0) / 1e9:.2f}",
            f"{(seg['end_ns'] - seg['start_ns']) / 1e9:.2f}",
            "[red]excluded[/]"
            if seg["excluded"]
            else "[green]included[/]" + (" (truncated)" if seg.get("truncated") else ""),
        )
    console.print(table)
    o = ep.outcome

    def secs(key):
        v = o.get(key)
        return f"{v:.2f} s" if isinstance(v, (int, float)) else "-"

    console.print(
        f"  outcome [bold]{o.get('outcome', '?')}[/] ({o.get('reason', '')}); "
        f"wall {secs('wall_time_s')}, included {secs('included_time_s')}"
    )
    if o.get("sim_success") is not None:  # the physics sim rig's own verdict, beside the mark
        when = o.get("sim_success_t_s")
        agree = (o.get("outcome") == "success") == bool(o.get("sim_success"))
        console.print(
            f"  sim world ({o.get('sim_task')}): [bold]{'success' if o['sim_success'] else 'failure'}[/]"
            + (f" from {when:.2f} s" if when is not None else "")
            + (
                f" (it held from {o['sim_first_held_t_s']:.2f} s, then broke)"
                if not o["sim_success"] and o.get("sim_first_held_t_s") is not None
                else ""
            )
            + ("" if agree else " [yellow](disagrees with the mark)[/]"),
            highlight=False,
        )
        console.print(Text(f"    at the end: {o.get('sim_detail', '')}"))
    sim = md.get("episode", {}).get("sim")
    if sim:
        console.print(
            Text(
                f"  start drawn from seed {sim.get('seed')}: "
                + ", ".join(f"{n} at ({v[0]:.3f}, {v[1]:.3f}) yaw {v[3]:.0f}" for n, v in sim["placed"].items())
            )
        )
    loop = md.get("loop", {})
    if loop:
        console.print(
            f"  loop {loop.get('rate_hz', 0):.1f} Hz over {loop.get('cycles')} cycles; period error "
            f"p50 {loop.get('period_err_p50_ms', 0):.3f} ms, p99 {loop.get('period_err_p99_ms', 0):.3f} ms; "
            f"missed {loop.get('missed_cycles')}; dropped frames {loop.get('dropped_frames')}; "
            f"stalls {loop.get('stall_events')}; IK failures {loop.get('ik_failures')}"
        )
    for name, d in (loop.get("inputs") or {}).items():  # each input stream's health over the episode
        why = ", ".join(f"{k} {n}" for k, n in d.get("malformed_by_reason", {}).items())
        line = Text(
            f"  input {name} ({d.get('source', '?')}): {d.get('packets', 0)} packets, {d.get('frames', 0)} frames "
            f"({d.get('frames_used', 0)} used), "
        )
        line.append(
            f"{d.get('malformed', 0)} malformed" + (f" ({why})" if why else ""),
            style="yellow" if d.get("malformed") else "",
        )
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
def recover(path: Path = typer.Argument(..., help="An episode .mcap file cut off by a crash.")) -> None:
    """Rebuild a readable episode file from what a crashed recorder left (original kept)."""
    from collect.episode.manager import MANIFEST
    from collect.episode.reader import EpisodeFileError
    from collect.episode.reader import recover as do_recover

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

        from collect.episode.manager import atomic_write_json

        data = json.loads(manifest.read_text())
        rel = str(path.resolve().relative_to(manifest.parent))
        for e in data.get("episodes", []):
            if e.get("file") == rel:
                e.update(status="recovered", outcome=e.get("outcome", "incomplete"), recovered_messages=rec.messages)
        atomic_write_json(manifest, data)


@app.command()
def discard(
    path: Path = typer.Argument(..., help="An episode .mcap file of a session."),
    reason: str = typer.Option("discarded by the operator", "--reason"),
) -> None:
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
