"""`collect eval`: a policy trained with lerobot-train runs on a rig and its episodes are recorded."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import typer

from collect.cli.common import app, console, fail
from collect.config import ConfigError, load_rig, load_task


@app.command("eval")
def eval_cmd(
    policy: Path = typer.Option(..., "--policy", help="A lerobot-train output, checkpoint or pretrained_model folder."),
    task: str = typer.Option(..., "--task", help="A shipped task or a task TOML file."),
    episodes: int = typer.Option(1, "--episodes", min=1, help="Evaluation episodes."),
    rig: Path | None = typer.Option(None, "--rig", help="Rig TOML or shipped rig name (default: the simulated rig)."),
    out: Path | None = typer.Option(None, "--out", help="Output root (default: the rig's, datasets/)."),
    session: str | None = typer.Option(None, "--session", help="Append to this session instead of a new one."),
    speed: float = typer.Option(1.0, "--speed", help="Sim clock speed factor (sim rig only)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    operator: str = typer.Option("policy", "--operator", help="Who watches (takes over with the pedal)."),
    viewer: bool | None = typer.Option(None, "--viewer/--no-viewer", help="Serve the viewer page."),
    viewer_port: int | None = typer.Option(None, "--viewer-port", help="Viewer port (0: any free one)."),
    max_action_jump: float = typer.Option(
        0.6,
        "--max-action-jump",
        min=0.01,
        help="Refuse actions this far (rad) from the arm; 5 in a row abort.",
    ),
) -> None:
    """Run a trained policy on the rig at its dataset's fps, every action through the safety chain;
    each episode is recorded (condition `policy`), its outcome from the sim task's predicate (sim
    rig) or the pedal; pressing the pedal hands the robot to the operator (marked intervened)."""
    from collect.clock import make_clock
    from collect.episode.manager import EpisodeManager, OutputError, Session, check_free_space
    from collect.eval.policy import PolicyError, PolicyPipeline, PolicyRunner, load_policy
    from collect.rig import build_rig

    if device not in ("cpu", "cuda"):
        fail(f"--device {device!r}: expected 'cpu' or 'cuda'")
    if not 0 < speed <= 100:
        fail(f"--speed {speed}: expected a factor in (0, 100]")
    try:
        rig_cfg = load_rig(rig)
        task_cfg = load_task(task)
    except ConfigError as exc:
        fail(str(exc))
    if speed != 1.0 and rig_cfg.arm.kind != "sim":
        fail("--speed works on the simulated rig only")
    if rig_cfg.pedal.kind == "scripted":  # the task's pedal script is an operator's, not a policy's
        rig_cfg = dataclasses.replace(rig_cfg, pedal=dataclasses.replace(rig_cfg.pedal, kind="keyboard"))
    try:
        pol, pre, post, info = load_policy(policy, device)
    except PolicyError as exc:
        fail(str(exc))
    console.print(
        f"[bold]collect eval[/] policy {info.path} ({info.type}, config {info.config_hash}, "
        f"trained on {info.dataset.get('repo_id') or 'unknown'}); {info.fps} fps, action space {info.action_space}",
        highlight=False,
    )
    try:
        clock = make_clock(speed)
        out_root = out if out is not None else Path(rig_cfg.output_root)
        check_free_space(out_root, rig_cfg, task_cfg)
        sess = Session.open(out_root, session, operator, "policy", rig_cfg)
        the_rig = build_rig(rig_cfg, task_cfg, clock, operator=None, with_preview=True)
    except (ConfigError, OutputError) as exc:
        fail(str(exc))
    runner = None
    try:
        robot_type = f"{rig_cfg.arm.model}_{rig_cfg.end_effector.kind}"
        runner = PolicyRunner(pol, pre, post, info, task_cfg.instruction, robot_type, device)
        pipeline = PolicyPipeline(the_rig, runner, the_rig.new_pipeline(), max_jump_rad=max_action_jump)
        status: dict = {}
        the_rig.start_preview(status, lambda m: console.print(f"  {m}", highlight=False), viewer, viewer_port)
        if the_rig.viewer is not None:
            console.print(f"  viewer: {the_rig.viewer.url}", highlight=False, soft_wrap=True)
        console.print(f"  session {sess.root}; pedal (takes over): {the_rig.pedal.description}", highlight=False)
        mgr = EpisodeManager(
            sess,
            the_rig,
            task_cfg,
            "policy",
            status,
            pipeline=pipeline,
            episode_metadata={"policy": info.to_dict()},
            end_on_success=the_rig.monitor is not None,
        )
        sys.setswitchinterval(0.001)  # as record: the loop takes the GIL back within a millisecond
        the_rig.start_cameras()
        wins = 0
        for _ in range(episodes):
            result, path, _summary = mgr.record_one()
            ok = result.outcome == "success"
            wins += ok
            taken = " (intervened)" if pipeline.intervened else ""
            console.print(f"  episode {path.name}: {result.outcome}{taken} ({result.reason})", highlight=False)
            if result.outcome == "stopped":
                break
        console.print(f"[bold]done[/]: {wins} of {episodes} successful; episodes in {sess.root}")
    except PolicyError as exc:
        fail(str(exc))
    except OutputError as exc:
        fail(str(exc))
    finally:
        if runner is not None:
            runner.close()
        the_rig.close()
