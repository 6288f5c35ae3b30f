#!/usr/bin/env python
"""A synthetic user study on the physics sim rig: operators x conditions x tasks, recorded for real.

Each operator gets a skill factor (their motion takes that much longer) and an error in judging
where objects are without the preview (the rig's ``[sim] operator_error_no_preview_m``: it grows
with the operator's index); every episode is recorded with `collect record` on the simulated rig
(small cameras, sim clock sped up), its objects' start drawn per episode, and its outcome is what
the physics world shows at the end (the scripted operator marks what it sees: nothing is scripted
to fail). Then each session gets its questionnaire and a practice time. The whole path (record ->
export -> stats) can then be shown end to end:

    .venv/bin/python tools/make_study_fixture.py --out /tmp/study
    .venv/bin/collect export --format lerobot --out /tmp/study-lerobot /tmp/study/*/
    .venv/bin/collect stats /tmp/study/*/ --out /tmp/study-report

Options: --operators 3 --tasks hang,pick_place --episodes 2 --speed 10 --seed 0.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SMALL_RIG = ROOT / "tests" / "data" / "small_cameras.toml"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)


def task_variant(task_name: str, slow: float, folder: Path) -> Path:
    """The task with its operator script slowed by ``slow`` (everything else as shipped)."""
    data = tomllib.loads((ROOT / "collect" / "tasks" / f"{task_name}.toml").read_text())
    op = data["operator"]
    for kf in op["keyframes"]:
        kf["t"] = round(kf["t"] * slow, 3)
    for p in op.get("pedal", []):
        p["t"] = round(p["t"] * slow, 3)
    data["task"]["time_limit_s"] = max(data["task"]["time_limit_s"], 2 * op["keyframes"][-1]["t"])
    lines = ["[task]"] + [f"{k} = {_toml_value(v)}" for k, v in data["task"].items()]
    for ob in data.get("scene", []):
        lines += ["[[scene]]"] + [f"{k} = {_toml_value(v)}" for k, v in ob.items()]
    if "success" in data:
        lines += ["[success]"] + [f"{k} = {_toml_value(v)}" for k, v in data["success"].items()]
    lines += [
        "[operator]",
        "keyframes = " + _toml_value(op["keyframes"]),
        "pedal = " + _toml_value(op.get("pedal", [])),
    ]
    path = folder / f"{task_name}-{slow:.2f}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def operator_rig(error_m: float, seed: int, folder: Path) -> Path:
    """The small-camera sim rig with this operator's no-preview error and the study's seed."""
    text = SMALL_RIG.read_text() + f"\n[sim]\nseed = {seed}\noperator_error_no_preview_m = {error_m}\n"
    path = folder / f"rig-{error_m:.4f}.toml"
    path.write_text(text)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--operators", type=int, default=3)
    ap.add_argument("--tasks", default="hang,pick_place")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from collect.episode.manager import Session
    from collect.episode.questionnaire import ITEM_KEYS, record_practice, record_questionnaire

    rng = np.random.default_rng(args.seed)
    tasks = args.tasks.split(",")
    tmp = Path(tempfile.mkdtemp(prefix="collect-fixture-"))
    for k in range(args.operators):
        op = f"u{k + 1:02d}"
        skill = 1.0 + 0.15 * k  # later operators are slower
        rig = operator_rig(round(0.008 + 0.004 * k, 4), args.seed, tmp)  # and misjudge more without the preview
        for condition in ("preview", "no-preview"):
            session = f"{op}_{condition}"
            slow = skill * (1.0 if condition == "preview" else 1.2)  # without the preview they go slower
            for task in tasks:
                # One `collect record` per task and session: its episodes share one start-up.
                variant = task_variant(task, slow, tmp)
                cmd = [
                    sys.executable,
                    "-m",
                    "collect",
                    "record",
                    "--task",
                    str(variant),
                    "--out",
                    str(args.out),
                    "--session",
                    session,
                    "--operator",
                    op,
                    "--condition",
                    condition,
                    "--rig",
                    str(rig),
                    "--speed",
                    str(args.speed),
                    "--episodes",
                    str(args.episodes),
                    "--no-viewer",
                ]
                r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
                if r.returncode != 0:
                    sys.exit(f"recording failed: {' '.join(cmd)}\n{r.stdout}\n{r.stderr}")
                eps = json.loads((args.out / session / "session.json").read_text())["episodes"]
                for e, ep in enumerate(eps[-args.episodes :]):
                    print(f"{session}: {task} episode {e}: {ep.get('outcome')} (x{slow:.2f})", flush=True)
            s = Session.load(args.out / session)
            base = np.array([2, 2, 1, 2, 4]) if condition == "preview" else np.array([3, 3, 2, 3, 3])
            answers = np.clip(base + rng.integers(-1, 2, 5), 1, 5)
            record_questionnaire(s, dict(zip(ITEM_KEYS, map(int, answers))), "+".join(tasks), via="fixture")
            record_practice(s, op, condition, float(round(120 + 60 * k + (30 if condition == "no-preview" else 0), 1)))
    print(
        f"study fixture in {args.out}: {args.operators} operators x 2 conditions x {len(tasks)} tasks x "
        f"{args.episodes} episodes"
    )


if __name__ == "__main__":
    main()
