"""`collect bench ...`: the benchmarks, each ending with one JSON line."""

from __future__ import annotations

from pathlib import Path

import typer

from collect.cli.common import bench_app, fail


@bench_app.command("retarget")
def bench_retarget() -> None:
    """Ours vs dex-retargeting (vector, DexPilot): latency and self-collision of the output."""
    import importlib.util

    from collect.bench.retarget import ROBOTS
    from collect.bench.retarget import main as bench_main

    if importlib.util.find_spec("dex_retargeting") is None:
        # The baseline alone: reinstalling the project (`-e ".[bench]"`) would put back pyrender's
        # PyOpenGL 3.1.0 pin, which breaks offscreen rendering (scripts/setup.sh installs 3.1.10).
        fail(
            "the baseline is not installed: "
            '.venv/bin/pip install -c requirements/constraints.txt "dex-retargeting==0.5.0"'
        )
    if not (ROBOTS / "leap_hand" / "leap_hand_right.urdf").exists():
        fail(
            f"{ROBOTS}/leap_hand/leap_hand_right.urdf: dex-retargeting loads the vendor's LEAP URDF; set "
            "COLLECT_VENDOR_ROBOTS to a folder with leap_hand/leap_hand_right.urdf"
        )
    bench_main()


@bench_app.command("cpn-precision")
def bench_cpn_precision(
    weights: Path | None = typer.Option(None, "--weights", help="CPN/CCN weights file (default: the shipped one)."),
) -> None:
    """The CPN's weights rounded to fp16 / bf16 / int8: decisions flipped, accuracy; batch-1 kernel times."""
    from collect.bench.cpn_precision import DEFAULT_WEIGHTS
    from collect.bench.cpn_precision import main as bench_main

    path = weights or DEFAULT_WEIGHTS
    if not Path(path).is_file():
        fail(f"{path}: no such weights file")
    bench_main(Path(path))


@bench_app.command("labels")
def bench_labels(
    n: int = typer.Option(600, "--n", help="Hands labelled by both labellers."),
    generate_n: int = typer.Option(20000, "--generate", help="Samples generate() makes for its throughput."),
) -> None:
    """Collision data: the broad-phase labeller against every pair's narrow phase, and generate's throughput."""
    from collect.bench.labels import main as bench_main

    bench_main(n, generate_n)


@bench_app.command("preview")
def bench_preview(frames: int = typer.Option(60, "--frames", help="Composited frames to time.")) -> None:
    """Preview: calibration error, overlay IoU, render + composite of 2 views at 640x480 on the CPU."""
    from collect.bench.preview import main as bench_main

    bench_main(frames)


@bench_app.command("export")
def bench_export(
    episodes: int = typer.Option(2, "--episodes"),
    task: str = typer.Option("hang", "--task"),
    session: Path | None = typer.Option(None, "--session", help="Export this session instead of recording one."),
) -> None:
    """Export to LeRobot: seconds recorded per second exported; episode end -> exportable."""
    from collect.bench.export import main as bench_main

    bench_main(episodes, task, session)


@bench_app.command("align")
def bench_align(n: int = typer.Option(200, "--n", help="Random start/goal pairs.")) -> None:
    """Align planner: planning + simplification + timing p50/p99, success, path ratio."""
    from collect.bench.align import main as bench_main

    bench_main(n)


@bench_app.command("loop")
def bench_loop(
    seconds: float = typer.Option(60.0, "--seconds"),
    out: Path | None = typer.Option(None, "--out", help="Where the benchmark session goes (default: a temp folder)."),
    task: str = typer.Option("hang", "--task"),
) -> None:
    """60 s of recording on the sim rig: rate, period error, MCAP bytes/s, dropped frames."""
    from collect.bench.loop import main as bench_main

    bench_main(seconds=seconds, out=out, task=task)


@bench_app.command("teleop")
def bench_teleop(frames: int = typer.Option(1500, "--frames", help="Frames per task.")) -> None:
    """Per-frame cost of body FK + wrist map + IK and of glove map + safety, on one core."""
    from collect.bench.teleop import main as bench_main

    bench_main(frames)


@bench_app.command("sim")
def bench_sim(
    seeds: int = typer.Option(20, "--seeds", min=1, help="Scripted episodes per task and condition."),
    task: list[str] | None = typer.Option(None, "--task", help="Only these tasks (repeatable)."),
    jobs: int | None = typer.Option(None, "--jobs", min=1, help="Worker processes for the episodes (default: cores)."),
) -> None:
    """The physics sim rig: step cost, headless real-time factor, each task's success over seeds, determinism."""
    from collect.bench.sim import main as bench_main

    bench_main(seeds, task or None, jobs)
