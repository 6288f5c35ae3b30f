"""Benchmark: MCAP sessions -> LeRobot v3.0, and how soon an episode is exportable.

Records a session on the default sim rig (2 cameras at 640x480, 15 fps; real time), then exports
it through lerobot's writer, timing it: seconds of recorded episode per second of export
(``realtime_factor``, the lerobot import excluded and shown apart). Baseline in the same run:
lerobot's default path, frames written as PNG files and encoded at save time (ours streams frames
to the encoder threads, in h264 by default; the libsvtav1 streaming export is shown too).
``ready_after_episode_s``: from the end of an episode (its outcome) to
its file being complete on disk (summary written, fsynced), from the session manifest; the
export reads it then. Last line: one JSON object with realtime_factor, speedup_vs_lerobot_default
(lerobot's default path's time / ours, same run), lerobot_default_realtime_factor, ready_after_episode_s.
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
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "collect",
                "record",
                "--task",
                task,
                "--episodes",
                str(episodes),
                "--out",
                str(tmp / "rec"),
                "--session",
                "bench",
                "--no-viewer",
            ],
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:
            raise SystemExit(f"recording failed:\n{r.stdout}\n{r.stderr}")
        session = tmp / "rec" / "bench"
        print(f"recorded {episodes} x {task} on the sim rig in {time.perf_counter() - t:.0f} s")
    manifest = json.loads((session / "session.json").read_text())
    ready = [
        (e["closed_wall_ns"] - e["finished_wall_ns"]) / 1e9
        for e in manifest["episodes"]
        if "closed_wall_ns" in e and "finished_wall_ns" in e
    ]

    t = time.perf_counter()
    # One-time imports of a command (lerobot, PyAV, OpenCV, pandas, pyarrow, the MCAP reader, the
    # session and export modules), timed apart.
    import av  # noqa: F401
    import cv2  # noqa: F401
    import foxglove_schemas_protobuf.CompressedImage_pb2  # noqa: F401
    import lerobot.datasets.compute_stats  # noqa: F401
    import lerobot.datasets.lerobot_dataset  # noqa: F401
    import mcap.reader  # noqa: F401
    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401

    import collect.episode.manager  # noqa: F401
    import collect.export.video  # noqa: F401

    import_s = time.perf_counter() - t
    from collect.export.lerobot_export import export_lerobot

    results = {}
    runs = (
        ("ours: h264 ultrafast (default)", True, "h264", True, None),
        ("ours: h264 superfast (--video-preset)", True, "h264", True, "superfast"),
        ("ours: libsvtav1 preset 12 (--vcodec)", True, "libsvtav1", True, None),
        ("lerobot's streaming encoder, h264 (its preset: medium)", True, "h264", False, None),
        ("lerobot's streaming encoder, libsvtav1", True, "libsvtav1", False, None),
        ("baseline: lerobot default (PNG files, libsvtav1 at save)", False, "libsvtav1", False, None),
    )
    # The default runs first and again last; its figure is the mean of both (the first export in a
    # process is slower, and the machine's load drifts over the run).
    order = list(runs) + [runs[0]]
    for k, (name, streaming, vcodec, fast, preset) in enumerate(order):
        t = time.perf_counter()
        rep = export_lerobot(
            [session],
            tmp / f"ds-{k}",
            overwrite=True,
            streaming=streaming,
            vcodec=vcodec,
            fast_encoder=fast,
            video_preset=preset,
        )
        dt = time.perf_counter() - t
        video_mb = sum(f.stat().st_size for f in (tmp / f"ds-{k}" / "videos").rglob("*.mp4")) / 1e6
        if name in results:
            print(f"{name}: {results[name][0]:.2f} s first, {dt:.2f} s last")
            dt = (results[name][0] + dt) / 2
        results[name] = (dt, rep, video_mb)
    ours_dt, rep, _ = results[runs[0][0]]
    base_dt = results[runs[-1][0]][0]
    info_features = json.loads((tmp / "ds-0" / "meta" / "info.json").read_text())["features"]
    print(
        f"export benchmark: {len([c for c in rep.episodes if c.included])} episodes, {rep.recorded_s:.1f} s recorded, "
        f"{rep.included_s:.1f} s included, {rep.frames} frames at {rep.fps} fps, "
        f"{sum(k.startswith('observation.images') for k in info_features)} cameras"
    )
    print(f"{'path':<60}{'export s':>10}{'x real time':>13}{'vs ours':>9}{'video MB':>10}")
    for name, (dt, _, mb) in results.items():
        print(f"{name:<60}{dt:>10.2f}{rep.recorded_s / dt:>13.2f}{dt / ours_dt:>9.2f}{mb:>10.1f}")
    print(f"ratio baseline / ours: {base_dt / ours_dt:.2f}; one-time imports (once per command): {import_s:.1f} s")
    print(f"episode end -> file complete: {', '.join(f'{r * 1000:.0f} ms' for r in ready)}")
    figures = {
        "realtime_factor": round(rep.recorded_s / ours_dt, 3),
        "speedup_vs_lerobot_default": round(base_dt / ours_dt, 2),
        "lerobot_default_realtime_factor": round(rep.recorded_s / base_dt, 3),
        "ready_after_episode_s": round(max(ready), 4) if ready else None,
    }
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
