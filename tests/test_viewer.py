"""The viewer page in a real headless Chromium: it loads, shows a frame, and its pedal buttons
change the mode that the recorded MCAP shows."""

import json
import os
import re
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest
from mcap.reader import make_reader

from cdp import Browser, find_browser
from collect.episode.reader import read_episode
from conftest import DATA, ROOT

pytestmark = pytest.mark.slow


def _wait_for_url(proc, timeout_s=120):
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        m = re.search(r"viewer: (http://127\.0\.0\.1:\d+/)", line)
        if m:
            return m.group(1)
    raise AssertionError("no viewer URL in the output:\n" + "".join(seen))


def test_viewer_page_buttons_drive_the_pedal(tmp_path):
    path = find_browser()
    if path is None:
        pytest.skip("no Chromium on this machine (scripts/setup.sh installs chromium-headless-shell)")
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    proc = subprocess.Popen([sys.executable, "-m", "collect", "record", "--task", DATA / "web_task.toml",
                             "--rig", DATA / "web_pedal.toml", "--out", tmp_path, "--viewer-port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env)
    browser = None
    try:
        url = _wait_for_url(proc)
        state = json.loads(urllib.request.urlopen(url + "state", timeout=10).read())
        assert "mode" in state or "preview" in state
        browser = Browser(path)
        browser.open(url)
        browser.wait_for("document.getElementById('views') && document.getElementById('views').naturalWidth > 0", 60)
        assert browser.eval("document.getElementById('views').naturalWidth") == 640  # two 320 px views
        mode = "document.getElementById('mode').textContent"
        browser.wait_for(f"{mode} === 'TELEOP'", 60)
        x, y = browser.center_of("preview")
        browser.mouse("mouseMoved", x, y)
        browser.mouse("mousePressed", x, y)
        browser.wait_for(f"{mode} === 'PREVIEW'", 20)
        time.sleep(1.0)
        browser.mouse("mouseReleased", x, y)
        browser.wait_for(f"{mode} === 'TELEOP'", 30)  # aligned, then teleop again
        # The questionnaire on the viewer page: an answer outside 1-5 is refused, a full one stored.
        bad = urllib.request.Request(url + "questionnaire", method="POST", headers={"Content-Type": "application/json"},
                                     data=json.dumps({"answers": {"mental_demand": 7}}).encode())
        try:
            urllib.request.urlopen(bad, timeout=10)
            raise AssertionError("a bad questionnaire was accepted")
        except urllib.error.HTTPError as e:
            assert e.code == 400
        good = dict(zip(["mental_demand", "physical_demand", "frustration", "effort", "perceived_success"], [2, 3, 1, 2, 5]))
        ok = urllib.request.Request(url + "questionnaire", method="POST", headers={"Content-Type": "application/json"},
                                    data=json.dumps({"answers": good}).encode())
        assert urllib.request.urlopen(ok, timeout=10).status == 200
        x, y = browser.center_of("success")
        browser.mouse("mouseMoved", x, y)
        browser.mouse("mousePressed", x, y)
        browser.mouse("mouseReleased", x, y)
        out, _ = proc.communicate(timeout=60)
    finally:
        if browser is not None:
            browser.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out
    (mcap,) = list(tmp_path.glob("*/web/episode_000.mcap"))
    ep = read_episode(mcap)
    kinds = [s["kind"] for s in ep.segments]
    assert kinds[:3] == ["continuous", "preview", "aligned"], kinds
    assert ep.outcome["outcome"] == "success" and "switch 1" in ep.outcome["reason"]
    with open(mcap, "rb") as fh:
        pedal = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=["/input/pedal"])]
    assert [(p["switch"], p["pressed"]) for p in pedal][:2] == [(0, True), (0, False)]
    assert any(m["mode"] == "PREVIEW" for m in ep.modes), ep.modes
    assert ep.metadata["loop"]["preview"]["composited"] > 0
    (manifest,) = list(tmp_path.glob("*/session.json"))
    q = json.loads(manifest.read_text())["questionnaires"]
    assert len(q) == 1 and q[0]["answers"]["perceived_success"] == 5 and q[0]["via"] == "viewer page"
