"""Benchmark: the physics sim rig. Physics step cost, the headless real-time factor (physics and
the control loop, no cameras), each task's success rate with the scripted operator over 20 seeds
(preview and no-preview conditions), determinism (the same seed and inputs, the same final object
poses), and a cycle's cost with physics inside the recording loop.

Headless episodes run the real control loop (teleop pipeline, safety chain, modes, align planner)
on a manual clock advanced one control period per cycle, as fast as the machine allows; the
scripted operator drives them and the task's success predicate judges them.

Last line: one JSON object with ``physics_step_us_p50``, ``realtime_factor_headless``,
``cycle_ms_p99``, ``success_frac_<task>``, ``success_frac_no_preview_<task>``, ``deterministic``.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np

from collect.config import known_tasks, load_rig, load_task


class SteppedClock:
    """A rig clock that moves only when told (one control period per cycle): headless runs go as
    fast as the work allows and give the same steps every time."""

    speed = 1.0

    def __init__(self, t0_ns: int = 1_000_000_000):
        self.t = t0_ns

    def now_ns(self) -> int:
        return self.t

    def advance(self, dt_ns: int) -> None:
        self.t += int(dt_ns)

    def sleep_until(self, t_ns: int) -> None:
        self.t = max(self.t, t_ns)


class _DiscardLog:
    dropped_images = 0
    error = error_ns = None

    def log_time(self, t_ns):
        return t_ns

    def write(self, *a):
        pass

    write_proto = write_image = metadata = write


def headless_rig(task_name: str, rig_cfg=None, clock=None) -> tuple:
    """The sim rig without cameras, viewer or terminal keys, on a stepped clock."""
    from collect.rig import build_rig

    cfg = rig_cfg or load_rig()
    cfg = dataclasses.replace(cfg, cameras=(), preview=dataclasses.replace(cfg.preview, viewer=False, enabled=False))
    task = load_task(task_name)
    clock = clock or SteppedClock()
    return build_rig(cfg, task, clock, keyboard=False), task, clock


def run_episode(rig, task, clock, seed: int, condition: str = "preview", cycle_times: list | None = None) -> dict:
    """One scripted episode to its end (the pedal's mark or the time limit), headless."""
    from collect.episode.loop import EpisodeLoop

    sim = rig.reset_episode(seed, condition)
    loop = EpisodeLoop(rig, rig.new_pipeline(), task, condition, _DiscardLog(), synchronous_planning=True)
    period = int(1e9 / rig.cfg.control_rate_hz)
    loop.begin(clock.now_ns())
    result = None
    while result is None:
        clock.advance(period)
        t0 = time.perf_counter()
        result = loop.step(clock.now_ns())
        if cycle_times is not None:
            cycle_times.append(time.perf_counter() - t0)
    # Let the world settle after the mark (a released object falls, a hung mug swings) and judge it.
    for _ in range(int(rig.task.success.hold_s * 1e9 / period) + 50):
        clock.advance(period)
        rig.monitor.update(clock.now_ns())
    final = {n: (p.round(5).tolist(), q.round(5).tolist()) for n, (p, q) in rig.physics.poses().items()}
    mon = rig.monitor
    return {
        "seed": seed,
        "outcome": result.outcome,
        "sim_success": bool(mon.value),  # the world as the episode leaves it, settled
        "detail": mon.detail,
        "final": final,
        "placed": sim.get("placed"),
        "sim_s": (clock.now_ns() - loop.start_ns) / 1e9,
    }


def task_success(task_name: str, seeds, condition: str = "preview", rig_cfg=None, verbose: bool = False) -> list[dict]:
    rig, task, clock = headless_rig(task_name, rig_cfg)
    out = []
    try:
        for s in seeds:
            r = run_episode(rig, task, clock, s, condition)
            out.append(r)
            if verbose:
                print(f"  {task_name} seed {s}: sim_success {r['sim_success']} ({r['detail']})", flush=True)
    finally:
        rig.close()
    return out


class _TimedSteps:
    """The mujoco module with ``mj_step`` timed (the bench's view of the physics inside the loop)."""

    def __init__(self, module, out: list):
        self.module, self.out = module, out

    def __getattr__(self, name):
        return getattr(self.module, name)

    def mj_step(self, model, data):
        t = time.perf_counter()
        self.module.mj_step(model, data)
        self.out.append((time.perf_counter() - t) * 1e6)


def _success_job(args) -> list[dict]:
    name, condition, seeds = args
    return task_success(name, range(seeds), condition)


def main(seeds: int = 20, tasks: list[str] | None = None, jobs_n: int | None = None) -> dict:
    tasks = tasks or known_tasks()
    figures: dict = {}
    # Physics step cost and the headless real-time factor, on the first task.
    rig, task, clock = headless_rig(tasks[0])
    try:
        run_episode(rig, task, clock, 0, "preview")  # warm-up: first-call costs are not the figures
        step_us: list[float] = []
        rig.physics.mujoco = _TimedSteps(rig.physics.mujoco, step_us)  # every step of the episode, timed
        t0 = time.perf_counter()
        cycles: list[float] = []
        r = run_episode(rig, task, clock, 1, "preview", cycles)
        wall = time.perf_counter() - t0
        rig.physics.mujoco = rig.physics.mujoco.module
        figures["physics_step_us_p50"] = round(float(np.median(step_us)), 1)
        # Rig time the control loop covered per wall second of its cycles (physics inside them).
        period_s = 1.0 / rig.cfg.control_rate_hz
        figures["realtime_factor_headless"] = round(len(cycles) * period_s / float(np.sum(cycles)), 2)
        figures["cycle_ms_p99"] = round(float(np.percentile(cycles, 99)) * 1e3, 3)
        print(
            f"sim benchmark: {tasks[0]}: {r['sim_s']:.1f} s simulated in {wall:.1f} s ({len(step_us)} physics "
            f"steps, p50 {figures['physics_step_us_p50']} us, p99 {np.percentile(step_us, 99):.1f} us); "
            f"a control cycle with physics p50 {np.median(cycles) * 1e3:.2f} ms, p99 {figures['cycle_ms_p99']} ms; "
            f"real-time factor {figures['realtime_factor_headless']}"
        )
        a = run_episode(rig, task, clock, 7)
        b = run_episode(rig, task, clock, 7)
        figures["deterministic"] = a["final"] == b["final"] and a["placed"] == b["placed"]
    finally:
        rig.close()
    # The success rates: one job per task and condition, over worker processes (each its own rig).
    import os
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    jobs = [(name, cond) for name in tasks for cond in ("preview", "no-preview")]
    workers = max(1, min(jobs_n or os.cpu_count() or 1, len(jobs)))
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        done = dict(zip(jobs, pool.map(_success_job, [(n, c, seeds) for n, c in jobs])))
    print(f"{'task':<14}{'preview':>10}{'no-preview':>12}  failed seeds (preview | no-preview)")
    for name in tasks:
        pre, nop = done[(name, "preview")], done[(name, "no-preview")]
        figures[f"success_frac_{name}"] = round(float(np.mean([r["sim_success"] for r in pre])), 3)
        figures[f"success_frac_no_preview_{name}"] = round(float(np.mean([r["sim_success"] for r in nop])), 3)
        failed = [[r["seed"] for r in rs if not r["sim_success"]] for rs in (pre, nop)]
        print(
            f"{name:<14}{figures[f'success_frac_{name}']:>10.2f}{figures[f'success_frac_no_preview_{name}']:>12.2f}"
            f"  {failed[0]} | {failed[1]}"
        )
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
