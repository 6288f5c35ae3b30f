"""Driving the sim rig from the viewer page in a real headless Chromium: key events move the tool
target by the configured speed along the view, the log's /input/web and /robot/command follow,
holding the preview key gives a preview segment and releasing it aligns; a scripted gamepad in the
page drives it the same way; the WebXR code path loads; a closed tab is a stall the robot holds on.
The key-to-command latency is printed (the closing note's figure)."""

import json
import os
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
from cdp import Browser, find_browser
from conftest import DATA, ROOT
from mcap.reader import make_reader
from test_viewer import _wait_for_url

from collect.config import load_rig
from collect.devices.virtual_wrist import view_axes
from collect.episode.reader import read_episode
from collect.robots.models import ArmKinematics
from collect.sim.scene import look_at

pytestmark = pytest.mark.slow
RIG = DATA / "web_drive.toml"
FAKE_PAD = """(() => {
  const b = Array.from({length: 16}, () => ({value: 0, pressed: false}));
  window.__pad = {connected: true, axes: [0.9, 0, 0, 0], buttons: b};  // left stick right
  navigator.getGamepads = () => [window.__pad];
  return true;
})()"""


def _messages(mcap, topic):
    with open(mcap, "rb") as fh:
        return [(m.log_time, json.loads(m.data)) for _, _, m in make_reader(fh).iter_messages(topics=[topic])]


def test_keys_and_a_gamepad_on_the_viewer_page_drive_the_robot(tmp_path):
    path = find_browser()
    if path is None:
        pytest.skip("no Chromium on this machine (scripts/setup.sh installs chromium-headless-shell)")
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    cmd = [sys.executable, "-m", "collect", "record", "--task", DATA / "web_task.toml", "--rig", RIG]
    proc = subprocess.Popen(
        [*cmd, "--out", tmp_path, "--viewer-port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
        env=env,
    )
    browser = None
    try:
        url, token = _wait_for_url(proc)
        browser = Browser(path)
        browser.open(f"{url}?token={token}")
        mode = "document.getElementById('mode').textContent"
        browser.wait_for(f"{mode} === 'TELEOP' && !document.getElementById('drive').hidden", 60)
        browser.wait_for("document.getElementById('drive-readout').textContent.startsWith('target')", 20)
        assert browser.eval("typeof window.collectXR.message") == "function"  # the XR path loaded
        xr = browser.eval(
            "JSON.stringify(collectXR.message({position: {x: 1, y: 2, z: 3}, "
            "orientation: {x: 0, y: 0, z: 0, w: 1}}, 0.5))"
        )
        assert json.loads(xr) == {"kind": "xr", "pos": [1, 2, 3], "quat": [0, 0, 0, 1], "trigger": 0.5}
        time.sleep(1.0)
        # Ten presses of the forward arrow, 0.3 s each: the latency sample, and 0.3 m forward in all.
        for _ in range(10):
            browser.key("keyDown", "ArrowUp")
            time.sleep(0.3)
            browser.key("keyUp", "ArrowUp")
            time.sleep(0.4)
        # Preview: hold space, move right meanwhile, release: the robot aligns to where the preview went.
        browser.key("keyDown", " ")
        browser.wait_for(f"{mode} === 'PREVIEW'", 20)
        browser.key("keyDown", "ArrowRight")
        time.sleep(1.0)
        browser.key("keyUp", "ArrowRight")
        time.sleep(0.3)
        browser.key("keyUp", " ")
        browser.wait_for(f"{mode} === 'TELEOP'", 30)
        time.sleep(0.5)
        # A scripted gamepad (the Gamepad API hook): its left stick moves the tool right.
        assert browser.eval(FAKE_PAD) is True
        time.sleep(1.0)
        browser.eval("navigator.getGamepads = () => []; true")
        time.sleep(0.5)
        # The tab goes away: no more messages, the loop stalls and the robot holds.
        errors = [e for e in browser.events if e.get("method") == "Runtime.exceptionThrown"]
        assert not errors, errors  # the page's keys, pad and XR code ran without a JS error
        browser.close_page()
        time.sleep(1.5)
        mark = urllib.request.Request(
            url + "pedal",
            method="POST",
            headers={"Content-Type": "application/json", "X-Collect-Token": token},
            data=json.dumps({"switch": 1, "pressed": True}).encode(),
        )
        assert urllib.request.urlopen(mark, timeout=10).status == 200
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
    assert "preview" in kinds and "aligned" in kinds, kinds
    assert kinds.index("aligned") == kinds.index("preview") + 1
    raw = _messages(mcap, "/input/web")
    assert {m["kind"] for _, m in raw} >= {"keys", "gamepad"}
    assert any("ArrowUp" in m.get("held", []) for _, m in raw)
    # The commands moved the tool forward along the view by 10 x 0.3 s x 0.1 m/s (give or take the
    # key's reach of the server in each press), then right during the preview and with the pad.
    cfg = load_rig(RIG)
    kin = ArmKinematics.from_config(cfg.arm.model, cfg.arm.tool_offset_m)
    axes = view_axes(look_at((1.4, -0.9, 0.8), (0.35, 0.0, 0.15)))
    cmds = _messages(mcap, "/robot/command")
    tool = np.array([kin.fk(np.asarray(c["arm_q"]))[0] for _, c in cmds])
    t_cmd = np.array([t for t, _ in cmds]) / 1e6  # ms, wall clock
    first_up = min(m["key_t_ms"] for _, m in raw if "ArrowUp" in m.get("held", []))
    first_right = min(m["key_t_ms"] for _, m in raw if "ArrowRight" in m.get("held", []))
    before, after_up = tool[t_cmd < first_up][-1], tool[t_cmd < first_right][-1]
    forward = (after_up - before) @ axes[:, 1]
    assert 0.24 < forward < 0.36, forward
    assert abs((after_up - before) @ axes[:, 0]) < 0.02 and abs((after_up - before) @ axes[:, 2]) < 0.02
    right = (tool[-1] - after_up) @ axes[:, 0]
    assert right > 0.1 + 0.03, right  # 1 s of arrow (aligned to) plus ~1 s of the pad's stick
    # Latency: each ArrowUp key event (the page's time) to the first command that moved after it.
    presses = sorted({m["key_t_ms"] for _, m in raw if m.get("held") == ["ArrowUp"]})
    lat = []
    moved = np.r_[False, np.linalg.norm(np.diff(tool, axis=0), axis=1) > 1e-6]
    for k in presses:
        later = np.nonzero((t_cmd >= k) & moved)[0]
        if len(later):
            lat.append(t_cmd[later[0]] - k)
    assert len(lat) >= 8, lat
    print(
        f"key event -> first /robot/command that moves: p50 {np.percentile(lat, 50):.1f} ms, "
        f"p99 {np.percentile(lat, 99):.1f} ms over {len(lat)} presses"
    )
    assert np.percentile(lat, 50) < 150
    # The closed tab: a stall event, and the robot held (nothing moved after it).
    stalls = [t for t, e in _messages(mcap, "/episode/events") if e.get("event") == "stall"]
    assert stalls, ep.events
    held = [s["arm_q"] for t, s in _messages(mcap, "/robot/state") if t > max(stalls) + 100e6]
    assert len(held) > 50 and np.ptp(np.asarray(held), axis=0).max() < 2e-3
    assert not [t for t in t_cmd if t > max(stalls) / 1e6]  # no command sent while stalled
    assert ep.outcome["outcome"] == "success"
    health = [s for s in ep.loop_stats if s.get("final")][-1]["inputs"]["body"]
    assert health["source"].startswith("viewer page") and health["stalls"] >= 1, health


def test_a_person_at_the_keys_does_pick_place_in_the_physics_world(tmp_path):
    """The page's key messages, as a person would send them, pick the block and place it: the
    world's predicate holds at the end (start poses fixed, so that the key timings are known)."""
    from scipy.spatial.transform import Rotation

    task = (ROOT / "collect" / "tasks" / "pick_place.toml").read_text()
    task = task.replace("randomize_xy_m = [0.03, 0.03]", "randomize_xy_m = [0.0, 0.0]")
    (tmp_path / "pick.toml").write_text(task.replace("randomize_yaw_deg = 10", "randomize_yaw_deg = 0"))
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    cmd = [sys.executable, "-m", "collect", "record", "--task", tmp_path / "pick.toml", "--rig", RIG]
    proc = subprocess.Popen(
        [*cmd, "--out", tmp_path / "out", "--viewer-port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
        env=env,
    )
    cfg = load_rig(RIG)
    kin = ArmKinematics.from_config(cfg.arm.model, cfg.arm.tool_offset_m)
    _, R_home = kin.fk(np.asarray(cfg.arm.home_q))
    A = view_axes(look_at((1.4, -0.9, 0.8), (0.35, 0.0, 0.15)))  # [virtual_input] view = "third_person"
    try:
        url, token = _wait_for_url(proc)

        def post(path, body):
            req = urllib.request.Request(
                url + path,
                method="POST",
                headers={"Content-Type": "application/json", "X-Collect-Token": token},
                data=json.dumps(body).encode(),
            )
            return json.loads(urllib.request.urlopen(req, timeout=10).read())

        def hold(keys, seconds):
            t = time.monotonic()
            while time.monotonic() - t < seconds:
                out = post("input", {"kind": "keys", "held": keys})
                time.sleep(0.02)
            return out

        state = {"target": np.zeros(3), "rot": R_home}

        def send(keys):
            out = post("input", {"kind": "keys", "held": keys})
            state["target"] = np.asarray(out["target_m"])
            state["rot"] = Rotation.from_rotvec(out["tool_rotvec"]).as_matrix()
            time.sleep(0.02)
            return out

        def move(d_base):
            """As a person watching the page's readout: each axis of the view in turn, the key
            held until the target is there (within 2 mm)."""
            goal = state["target"] + np.asarray(d_base, float)
            for axis, (pos, neg) in enumerate((("ArrowRight", "ArrowLeft"), ("ArrowUp", "ArrowDown"), ("e", "d"))):
                deadline = time.monotonic() + 10
                while abs(err := A[:, axis] @ (goal - state["target"])) > 0.002 and time.monotonic() < deadline:
                    send([pos if err > 0 else neg])
                send([])
            return hold([], 0.3)

        hold([], 1.0)
        move([0, 0, 0.08])
        # Palm down, fingers forward: about the view's right, forward and up in turn, each key held
        # until the tool's rotation about that axis is there (within 1.5 deg).
        R_grasp = Rotation.from_euler("xyz", [0, 90, 0], degrees=True).as_matrix()
        for k, (pos, neg) in enumerate((("i", "k"), ("o", "u"), ("j", "l"))):
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                # The rotation still to do, as the same right / forward / up angles, this axis first.
                left = Rotation.from_matrix(A.T @ R_grasp @ state["rot"].T @ A).as_euler("xyz", degrees=True)
                if abs(left[k]) <= 1.5:
                    break
                send([pos if left[k] > 0 else neg])
            send([])
        assert np.degrees(np.linalg.norm(Rotation.from_matrix(R_grasp @ state["rot"].T).as_rotvec())) < 5
        move([0.013, 0.095, -0.13])  # over the block (the scripted operator's grasp point)
        move([0, 0, -0.12])
        assert hold(["g"], 0.8)["closure"] == 1.0
        hold([], 1.0)
        move([0, 0, 0.12])
        move([0.054, -0.259, 0])  # over the target area
        move([0, 0, -0.118])
        assert hold(["h"], 0.8)["closure"] == 0.0
        move([0, 0, 0.138])
        hold([], 2.0)
        post("pedal", {"switch": 1, "pressed": True})
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out
    (mcap,) = list((tmp_path / "out").glob("*/pick_place/episode_000.mcap"))
    ep = read_episode(mcap)
    assert ep.outcome["sim_success"] is True, ep.outcome
