"""The viewer page in a real headless Chromium: it loads, shows a frame, and its pedal buttons
change the mode that the recorded MCAP shows; a page from another local origin can neither press
the pedal nor see the cameras."""

import json
import os
import re
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from cdp import Browser, find_browser
from conftest import DATA, ROOT
from mcap.reader import make_reader

from collect.episode.reader import read_episode

pytestmark = pytest.mark.slow


def _wait_for_url(proc, timeout_s=120):
    """The printed viewer URL: (base URL, token)."""
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        m = re.search(r"viewer: (http://127\.0\.0\.1:\d+/)\?token=([A-Za-z0-9_-]+)", line)
        if m:
            return m.group(1), m.group(2)
    raise AssertionError("no viewer URL in the output:\n" + "".join(seen))


# What any web page open in the operator's browser can try against the viewer, without preflight.
EVIL_PAGE = """<!doctype html><html><body><iframe name="sink"></iframe><script>
const T = "%s";
const results = {};
window.results = results;
async function attack() {
  for (const [sw, pressed] of [[0, true], [0, false], [2, true], [2, false], [4, true]]) {
    try {
      await fetch(T + "pedal", {method: "POST", mode: "no-cors", headers: {"Content-Type": "text/plain"},
                                body: JSON.stringify({switch: sw, pressed: pressed})});
      results["nocors_" + sw + "_" + pressed] = "sent";
    } catch (e) { results["nocors_" + sw + "_" + pressed] = "error " + e; }
  }
  try { await fetch(T + "pedal", {method: "POST", headers: {"Content-Type": "application/json"},
                                  body: '{"switch": 1, "pressed": true}'}); results.cors_post = "answered"; }
  catch (e) { results.cors_post = "blocked"; }
  try { const r = await fetch(T + "state"); results.state = "read " + (await r.text()); }
  catch (e) { results.state = "blocked"; }
  const f = document.createElement("form");  // the classic CSRF: a form posted as text/plain
  f.method = "POST"; f.enctype = "text/plain"; f.action = T + "pedal"; f.target = "sink";
  const i = document.createElement("input");
  i.name = '{"switch": 2, "pressed": true, "x": "'; i.value = '"}'; f.appendChild(i);
  document.body.appendChild(f); f.submit();
  for (const path of ["stream.mjpg", "frame.jpg"]) {
    await new Promise((done) => {
      const img = new Image();
      img.onload = () => { results[path] = "loaded " + img.naturalWidth; done(); };
      img.onerror = () => { results[path] = "did not load"; done(); };
      setTimeout(() => { results[path] = results[path] || "pending"; done(); }, 5000);
      img.src = T + path;
      document.body.appendChild(img);
    });
  }
  await new Promise((r) => setTimeout(r, 500));
  window.done = true;
}
attack();
</script></body></html>"""


def _serve_evil_page(target: str):
    page = (EVIL_PAGE % target).encode()

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(page)))
            self.end_headers()
            self.wfile.write(page)

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def test_viewer_page_buttons_drive_the_pedal(tmp_path):
    path = find_browser()
    if path is None:
        pytest.skip("no Chromium on this machine (scripts/setup.sh installs chromium-headless-shell)")
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "collect",
            "record",
            "--task",
            DATA / "web_task.toml",
            "--rig",
            DATA / "web_pedal.toml",
            "--out",
            tmp_path,
            "--viewer-port",
            "0",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
        env=env,
    )
    browser = evil = None
    try:
        url, token = _wait_for_url(proc)
        auth = {"X-Collect-Token": token}
        state = json.loads(
            urllib.request.urlopen(urllib.request.Request(url + "state", headers=auth), timeout=10).read()
        )
        assert "mode" in state or "preview" in state
        browser = Browser(path)
        # First a page from another local port tries the pedal and the camera stream.
        evil = _serve_evil_page(url)
        browser.open(f"http://127.0.0.1:{evil.server_address[1]}/")
        browser.wait_for("window.done === true", 60)
        results = browser.eval("JSON.stringify(window.results)")
        print("cross-site page's results:", results)
        results = json.loads(results)
        assert results["stream.mjpg"] == "did not load" and results["frame.jpg"] == "did not load", results
        assert results["cors_post"] == "blocked" and results["state"] == "blocked", results
        # Then the page opened with the printed URL works.
        browser.open(f"{url}?token={token}")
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
        bad = urllib.request.Request(
            url + "questionnaire",
            method="POST",
            headers={"Content-Type": "application/json", **auth},
            data=json.dumps({"answers": {"mental_demand": 7}}).encode(),
        )
        try:
            urllib.request.urlopen(bad, timeout=10)
            raise AssertionError("a bad questionnaire was accepted")
        except urllib.error.HTTPError as e:
            assert e.code == 400
        good = dict(
            zip(["mental_demand", "physical_demand", "frustration", "effort", "perceived_success"], [2, 3, 1, 2, 5])
        )
        ok = urllib.request.Request(
            url + "questionnaire",
            method="POST",
            headers={"Content-Type": "application/json", **auth},
            data=json.dumps({"answers": good}).encode(),
        )
        assert urllib.request.urlopen(ok, timeout=10).status == 200
        x, y = browser.center_of("success")
        browser.mouse("mouseMoved", x, y)
        browser.mouse("mousePressed", x, y)
        browser.mouse("mouseReleased", x, y)
        out, _ = proc.communicate(timeout=60)
    finally:
        if browser is not None:
            browser.close()
        if evil is not None:
            evil.shutdown()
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
    # Only the viewer page's own presses: preview held and released, then success. The success
    # button's release may land before the episode closes (a race of a few ms), so it may follow.
    events = [(p["switch"], p["pressed"]) for p in pedal]
    if events[-1:] == [(1, False)]:
        events = events[:-1]
    assert events == [(0, True), (0, False), (1, True)], pedal
    assert any(m["mode"] == "PREVIEW" for m in ep.modes), ep.modes
    assert ep.metadata["loop"]["preview"]["composited"] > 0
    (manifest,) = list(tmp_path.glob("*/session.json"))
    q = json.loads(manifest.read_text())["questionnaires"]
    assert len(q) == 1 and q[0]["answers"]["perceived_success"] == 5 and q[0]["via"] == "viewer page"
