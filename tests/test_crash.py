"""Crash safety: kill -9 the recorder mid-episode, recover the file, lose at most ~1 s."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import ROOT, SMALL_RIG, run_cli
from mcap.reader import make_reader

from collect.episode.reader import EpisodeFileError, read_episode

pytestmark = pytest.mark.slow


def test_kill_9_then_recover(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "collect",
        "record",
        "--task",
        "tests/data/short.toml",
        "--episodes",
        "3",
        "--out",
        str(tmp_path),
        "--session",
        "crash",
        "--rig",
        str(SMALL_RIG),
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    folder = tmp_path / "crash" / "short"
    target = folder / "episode_001.mcap"
    deadline = time.time() + 120
    while not target.exists() and time.time() < deadline:
        time.sleep(0.05)
    assert target.exists(), "the recorder never started episode 1"
    time.sleep(2.5)  # well into the episode (preview at 0.8 s, align after 1.6 s)
    kill_wall_ns = time.time_ns()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()

    with pytest.raises(EpisodeFileError, match="collect recover"):
        read_episode(target)
    r = run_cli("inspect", target)
    assert r.returncode == 2 and "collect recover" in r.stderr and "Traceback" not in r.stderr

    r = run_cli("recover", target)
    assert r.returncode == 0, r.stderr
    assert (folder / "episode_001.mcap.crashed").exists()  # the original is kept
    ep = read_episode(target)
    assert ep.outcome["outcome"] == "incomplete"
    with open(target, "rb") as fh:
        messages = [(ch.topic, m.log_time) for _, ch, m in make_reader(fh).iter_messages()]
    last = max(t for _, t in messages)
    assert kill_wall_ns - last < 1.2e9, f"lost {(kill_wall_ns - last) / 1e9:.2f} s"
    # The robot's state stream is kept up to the last flush: judged by its timestamps, not by a
    # message count, since the recorder's rate is this VM's pace (100 Hz here, 20-60 Hz under
    # steal, where a count of > 100 in 2.5 s failed with the file intact).
    states = sorted(t for topic, t in messages if topic == "/robot/state")
    assert ep.counts["/robot/state"] == len(states) >= 10
    assert states[-1] - states[0] > 1.0e9, f"robot states span {(states[-1] - states[0]) / 1e9:.2f} s"
    # No hole in what was recovered: a chunk lost in the middle would leave one as long as the
    # log's flush interval (0.5 s).
    gap = np.max(np.diff(states))
    assert gap < 0.3e9, f"a {gap / 1e9:.2f} s hole in the recovered robot states"
    # Segments still cover the episode: the open one was closed at the last message.
    assert ep.segments and ep.segments[-1].get("truncated")
    for a, b in zip(ep.segments, ep.segments[1:]):
        assert a["end_ns"] == b["start_ns"]
    # The earlier episode is untouched and complete.
    ep0 = read_episode(folder / "episode_000.mcap")
    assert ep0.outcome["outcome"] == "success"
    manifest = json.loads((tmp_path / "crash" / "session.json").read_text())
    assert [e["status"] for e in manifest["episodes"]] == ["recorded", "recovered"]
    # A second recover refuses: the file is complete now.
    r = run_cli("recover", target)
    assert r.returncode == 2 and "nothing to recover" in r.stderr
