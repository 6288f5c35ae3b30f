"""Benchmark: the recording loop on the sim rig, in real time.

Records one episode of ``seconds`` (the task's script with its success mark removed, so the time
limit ends it) with both sim cameras and the MCAP writer running, and, as the baseline measured in
the same run, the same control loop for a few seconds with no cameras and no disk (a log that
discards). Prints a table with ratios and, as its last line, one JSON object with ``rate_hz``,
``period_err_p50_ms``, ``period_err_p99_ms``, ``missed_cycles``, ``dropped_frames``,
``mcap_bytes_per_s``, ``machine_sleep_err_p99_ms`` (a bare sleep schedule, no work) and the ratios
``period_err_p99_vs_bare_sleep``, ``period_err_p99_vs_no_camera_loop``, ``rate_vs_nominal``.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

from collect.clock import RealClock
from collect.config import load_rig, load_task
from collect.episode.loop import EpisodeLoop, LoopTimer, run_fixed_rate
from collect.episode.manager import EpisodeManager, Session
from collect.rig import build_rig


class _NullLog:
    """Accepts everything and writes nothing: the no-disk baseline."""

    dropped_images = 0
    error = error_ns = None  # never fails

    def log_time(self, t_ns):
        return t_ns

    def write(self, *a):
        pass

    write_proto = write_image = metadata = write


def _task_without_mark(task_name: str, seconds: float):
    task = load_task(task_name)
    pedal = tuple(p for p in task.operator.pedal if p.action in ("press", "release"))
    op = dataclasses.replace(task.operator, pedal=pedal)
    return dataclasses.replace(task, operator=op, time_limit_s=seconds)


def baseline(task_name: str, seconds: float) -> dict:
    clock = RealClock()
    rig_cfg = dataclasses.replace(load_rig(), cameras=())
    task = _task_without_mark(task_name, seconds)
    rig = build_rig(rig_cfg, task, clock, keyboard=False)
    rig.reset_episode()
    loop = EpisodeLoop(rig, rig.new_pipeline(), task, "preview", _NullLog())
    timer = LoopTimer(int(1e9 / rig_cfg.control_rate_hz))
    run_fixed_rate(loop, clock, rig_cfg.control_rate_hz, timer)
    rig.close()
    return timer.summary()


def machine_sleep_floor(seconds: float = 5.0, period_s: float = 0.01) -> dict:
    """Lateness of a bare ``time.sleep`` schedule on this machine: the floor no loop goes below."""
    import time

    import numpy as np

    errs, t_next, end = [], time.monotonic(), time.monotonic() + seconds
    while t_next < end:
        t_next += period_s
        time.sleep(max(0.0, t_next - time.monotonic()))
        errs.append(time.monotonic() - t_next)
    e = np.asarray(errs) * 1e3
    return {"period_err_p50_ms": float(np.percentile(e, 50)), "period_err_p99_ms": float(np.percentile(e, 99))}


def main(seconds: float = 60.0, out: Path | None = None, task: str = "hang") -> dict:
    import sys

    sys.setswitchinterval(0.001)  # as `collect record` runs its loop
    out = Path(out or tempfile.mkdtemp(prefix="collect-bench-"))
    floor = machine_sleep_floor(min(5.0, seconds))
    base = baseline(task, min(10.0, seconds))
    clock = RealClock()
    rig_cfg = load_rig()
    task_cfg = _task_without_mark(task, seconds)
    session = Session.open(out, None, "bench", "preview", rig_cfg)
    rig = build_rig(rig_cfg, task_cfg, clock, keyboard=False, with_preview=True)
    status: dict = {}
    rig.start_preview(status, log=lambda m: None, viewer=False)  # the preview renders beside the loop, as in record
    rig.start_cameras()
    try:
        result, path, summary = EpisodeManager(session, rig, task_cfg, "preview", status).record_one()
    finally:
        rig.close()
    duration = (result.end_ns - result.start_ns) / 1e9
    size = path.stat().st_size
    figures = {
        "rate_hz": round(summary["rate_hz"], 3),
        "period_err_p50_ms": round(summary["period_err_p50_ms"], 4),
        "period_err_p99_ms": round(summary["period_err_p99_ms"], 4),
        "missed_cycles": int(summary["missed_cycles"]),
        "dropped_frames": int(summary["dropped_frames"]),
        "mcap_bytes_per_s": round(size / duration, 1),
    }
    nominal = rig_cfg.control_rate_hz
    print(
        f"loop benchmark: {duration:.1f} s recorded on the sim rig ({len(rig_cfg.cameras)} cameras "
        f"at {rig_cfg.cameras[0].width}x{rig_cfg.cameras[0].height}), file {path}"
    )
    print(f"{'figure':<22}{'recording':>12}{'baseline':>12}{'ratio':>8}   (baseline: same loop, no cameras, no disk)")
    for key in ("rate_hz", "period_err_p50_ms", "period_err_p99_ms", "missed_cycles"):
        b = base[key]
        r = figures[key] / b if b else float("nan")
        print(f"{key:<22}{figures[key]:>12.4g}{b:>12.4g}{r:>8.2f}")
    print(f"{'rate vs nominal':<22}{figures['rate_hz'] / nominal:>12.4f}{base['rate_hz'] / nominal:>12.4f}")
    print(f"{'dropped_frames':<22}{figures['dropped_frames']:>12d}   camera frames logged: {summary['camera_frames']}")
    if "preview" in summary:
        print(f"preview (2 views, in its own thread): {summary['preview']}")
    print(f"{'mcap_bytes_per_s':<22}{figures['mcap_bytes_per_s']:>12.0f}")
    print(
        f"machine floor (bare sleep schedule, no work): period error p50 {floor['period_err_p50_ms']:.3f} ms, "
        f"p99 {floor['period_err_p99_ms']:.3f} ms; recording p99 / floor p99 = "
        f"{figures['period_err_p99_ms'] / max(floor['period_err_p99_ms'], 1e-9):.2f}"
    )
    figures["machine_sleep_err_p99_ms"] = round(floor["period_err_p99_ms"], 4)
    # Ratios against the baselines of this run: absolute figures on a shared VM move 2x within an hour.
    figures["period_err_p99_vs_bare_sleep"] = round(
        figures["period_err_p99_ms"] / max(floor["period_err_p99_ms"], 1e-9), 3
    )
    figures["period_err_p99_vs_no_camera_loop"] = round(
        figures["period_err_p99_ms"] / max(base["period_err_p99_ms"], 1e-9), 3
    )
    figures["rate_vs_nominal"] = round(figures["rate_hz"] / nominal, 4)
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--task", default="hang")
    a = ap.parse_args()
    main(a.seconds, a.out, a.task)
