"""Benchmark: MCAP sessions -> LeRobot v3.0, and how soon an episode is exportable.

Records a session on the default sim rig (2 cameras at 640x480, 15 fps; real time), then exports
it through lerobot's writer, timing it: seconds of recorded episode per second of export
(``realtime_factor``, the lerobot import excluded and shown apart). Baseline in the same run:
lerobot's default path, frames written as PNG files and encoded at save time (ours streams frames
to the encoder threads). ``ready_after_episode_s``: from the end of an episode (its outcome) to
its file being complete on disk (summary written, fsynced), from the session manifest; the
export reads it then. Last line: one JSON object with realtime_factor, ready_after_episode_s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main(episodes: int = 2, task: str = "hang", session: Path | None = None) -> dict:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    tmp = Path(tempfile.mkdtemp(prefix="collect-bench-export-"))
    if session is None:
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "collect", "record", "--task", task, "--episodes", str(episodes),
                            "--out", str(tmp / "rec"), "--session", "bench", "--no-viewer"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"recording failed:\n{r.stdout}\n{r.stderr}")
        session = tmp / "rec" / "bench"
        print(f"recorded {episodes} x {task} on the sim rig in {time.perf_counter() - t:.0f} s")
    manifest = json.loads((session / "session.json").read_text())
    ready = [(e["closed_wall_ns"] - e["finished_wall_ns"]) / 1e9 for e in manifest["episodes"]
             if "closed_wall_ns" in e and "finished_wall_ns" in e]

    t = time.perf_counter()
    import lerobot.datasets.lerobot_dataset  # noqa: F401  (one-time import, timed apart)

    import_s = time.perf_counter() - t
    from collect.export.lerobot_export import export_lerobot

    results = {}
    for name, streaming in (("ours: frames streamed to the encoders", True),
                            ("baseline: lerobot default (PNG files, encode at save)", False)):
        t = time.perf_counter()
        rep = export_lerobot([session], tmp / f"ds-{int(streaming)}", overwrite=True, streaming=streaming)
        dt = time.perf_counter() - t
        results[name] = (dt, rep)
    ours_dt, rep = results["ours: frames streamed to the encoders"]
    base_dt, _ = results["baseline: lerobot default (PNG files, encode at save)"]
    print(f"export benchmark: {len([c for c in rep.episodes if c.included])} episodes, {rep.recorded_s:.1f} s recorded, "
          f"{rep.included_s:.1f} s included, {rep.frames} frames at {rep.fps} fps, "
          f"{len([k for k in json.loads((tmp / 'ds-1' / 'meta' / 'info.json').read_text())['features'] if k.startswith('observation.images')])} cameras")
    print(f"{'path':<56}{'export s':>10}{'x real time':>13}")
    for name, (dt, _) in results.items():
        print(f"{name:<56}{dt:>10.2f}{rep.recorded_s / dt:>13.2f}")
    print(f"ratio baseline / ours: {base_dt / ours_dt:.2f}; lerobot import (once per command): {import_s:.1f} s")
    print(f"episode end -> file complete: {', '.join(f'{r * 1000:.0f} ms' for r in ready)}")
    figures = {"realtime_factor": round(rep.recorded_s / ours_dt, 3),
               "ready_after_episode_s": round(max(ready), 4) if ready else None}
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
