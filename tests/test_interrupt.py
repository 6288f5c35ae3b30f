"""Ctrl+C, SIGTERM and SIGHUP in the middle of a recording: the episode is finished as `stopped`
with the reason (segments closed, outcome written, no reserve file left), the session stops there,
and the file reads back whole."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from conftest import ROOT, SMALL_RIG

from collect.episode.reader import read_episode


@pytest.mark.parametrize(
    "sig, reason",
    [
        (signal.SIGINT, "interrupted (Ctrl+C)"),
        (signal.SIGTERM, "terminated (SIGTERM)"),
        (signal.SIGHUP, "terminated (SIGHUP)"),
    ],
)
def test_a_signal_mid_episode_finishes_the_episode_and_stops_the_session(tmp_path, sig, reason):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "collect", "record", "--task", "pick_place", "--episodes", "3", "--rig", SMALL_RIG,
         "--out", tmp_path, "--no-viewer"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        line = ""
        while time.monotonic() < deadline and not re.search(r"^\s*session ", line):
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "record ended before its session started"
        time.sleep(4.0)  # the episode runs
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out
    assert "done: 1 episode(s)" in out, out
    (folder,) = list(tmp_path.glob("*/pick_place"))
    assert sorted(p.name for p in folder.iterdir()) == ["episode_000.mcap"]  # no reserve, no second episode
    ep = read_episode(folder / "episode_000.mcap")
    assert ep.outcome["outcome"] == "stopped" and ep.outcome["reason"] == reason, ep.outcome
    assert ep.segments and all(s["end_ns"] >= s["start_ns"] for s in ep.segments)
    manifest = json.loads((folder.parent / "session.json").read_text())
    assert [e["outcome"] for e in manifest["episodes"]] == ["stopped"], manifest["episodes"]
