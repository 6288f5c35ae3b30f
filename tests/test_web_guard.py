"""The viewer's and the questionnaire page's HTTP guard, on a real server and real sockets: the
token, the Host and Origin checks, JSON-only small bodies and the pedal's rate limit."""

import http.client
import json

import pytest
from conftest import FakeClock

from collect.preview.viewer import MAX_BODY_BYTES, PEDAL_BURST, RateLimiter, Viewer, WebPedal


@pytest.fixture
def viewer():
    pedal = WebPedal(FakeClock())
    v = Viewer(
        {"mode": "TELEOP", "task": "hang", "big": object()},
        None,
        pedal,
        "127.0.0.1",
        0,
        extra_routes={"/questionnaire": lambda body: (200, {"ok": True, "got": body})},
    ).start()
    try:
        yield v
    finally:
        v.close()


def request(v, method, path, body=None, headers=None, host=None):
    """One request with exactly these headers (http.client adds Host unless given)."""
    conn = http.client.HTTPConnection(v.host, v.port, timeout=5)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        conn.putheader("Host", host if host is not None else f"{v.host}:{v.port}")
        for k, val in (headers or {}).items():
            conn.putheader(k, val)
        data = body.encode() if isinstance(body, str) else body
        if data is not None:
            conn.putheader("Content-Length", str(len(data)))
        conn.endheaders(data)
        r = conn.getresponse()
        return r.status, r.read(), dict(r.getheaders())
    finally:
        conn.close()


def authed(v, extra=None):
    return {"X-Collect-Token": v.token, **(extra or {})}


JSON = {"Content-Type": "application/json"}
PRESS = json.dumps({"switch": 0, "pressed": True})


def test_the_token_opens_every_route_but_the_bare_page(viewer):
    v = viewer
    assert v.url == f"http://127.0.0.1:{v.port}/?token={v.token}" and len(v.token) >= 32
    code, page, headers = request(v, "GET", "/")  # the bare page: open, holds no data
    assert code == 200 and b'id="preview"' in page and b"X-Collect-Token" in page
    assert headers["X-Frame-Options"] == "DENY" and "frame-ancestors 'none'" in headers["Content-Security-Policy"]
    for path in ("/state", "/frame.jpg", "/stream.mjpg", "/questionnaire", "/nope", "/?token=wrong"):
        assert request(v, "GET", path)[0] == 403, path
        assert request(v, "GET", path, headers={"X-Collect-Token": v.token[:-1] + "x"})[0] == 403, path
    code, body, _ = request(v, "GET", "/state", headers=authed(v))
    assert code == 200 and json.loads(body) == {"mode": "TELEOP", "task": "hang"}
    assert request(v, "GET", f"/state?token={v.token}")[0] == 200  # the <img> way: in the query
    assert request(v, "GET", "/frame.jpg", headers=authed(v))[0] == 503  # no preview: an answer, not a hang
    assert request(v, "GET", "/stream.mjpg", headers=authed(v))[0] == 503


def test_pedal_posts_need_token_json_own_host_and_origin(viewer):
    v, pedal = viewer, viewer.pedal
    own = f"http://127.0.0.1:{v.port}"
    refused = [
        ({}, JSON, None),  # no token
        ({"X-Collect-Token": "guess"}, JSON, None),
        (authed(v), {"Content-Type": "text/plain"}, None),  # what a no-cors fetch can send
        (authed(v), {"Content-Type": "application/x-www-form-urlencoded"}, None),
        (authed(v), {}, None),
        (authed(v, {"Origin": "http://127.0.0.1:9999"}), JSON, None),  # another local port
        (authed(v, {"Origin": "http://evil.example"}), JSON, None),
        (authed(v, {"Origin": "null"}), JSON, None),  # a sandboxed frame or a file:// page
        (authed(v, {"Sec-Fetch-Site": "same-site"}), JSON, None),
        (authed(v, {"Sec-Fetch-Site": "cross-site"}), JSON, None),
        (authed(v), JSON, f"evil.example:{v.port}"),  # DNS rebinding: the name is not this server's
        (authed(v), JSON, "127.0.0.1:1"),  # another port
        (authed(v), JSON, ""),
    ]
    for extra, ctype, host in refused:
        code, body, _ = request(v, "POST", "/pedal", PRESS, {**extra, **ctype}, host=host)
        assert code in (403, 415), (extra, ctype, host, code, body)
        assert code == (
            415
            if (
                "X-Collect-Token" in extra
                and extra["X-Collect-Token"] == v.token
                and "Origin" not in extra
                and "Sec-Fetch-Site" not in extra
                and host is None
            )
            else 403
        ), (extra, ctype, host, code)
    assert pedal.poll() == []  # nothing reached the loop
    assert v.guard.refused["token"] == 2 and v.guard.refused["host"] == 3 and v.guard.refused["content type"] == 3

    ok = authed(v, {**JSON, "Origin": own})
    assert request(v, "POST", "/pedal", PRESS, ok)[0] == 200
    assert (
        request(v, "POST", "/pedal", '{"switch": 0, "pressed": false}', authed(v, JSON), host=f"localhost:{v.port}")[0]
        == 200
    )
    assert [(e.switch, e.pressed) for e in pedal.poll()] == [(0, True), (0, False)]
    for bad in ("{oops", '{"switch": 9, "pressed": true}', '{"switch": "0", "pressed": true}', "[1, 2]"):
        assert request(v, "POST", "/pedal", bad, authed(v, JSON))[0] == 400, bad
    assert pedal.poll() == []


def test_bodies_are_small_and_sized(viewer):
    v = viewer
    big = json.dumps({"answers": "x" * MAX_BODY_BYTES})
    assert request(v, "POST", "/questionnaire", big, authed(v, JSON))[0] == 413
    code, body, _ = request(v, "POST", "/questionnaire", '{"answers": {}}', authed(v, JSON))
    assert code == 200 and json.loads(body)["got"] == {"answers": {}}
    # No Content-Length (a chunked body): refused without reading it.
    conn = http.client.HTTPConnection(v.host, v.port, timeout=5)
    conn.request("POST", "/questionnaire", body=iter([b'{"a": 1}']), headers=authed(v, JSON), encode_chunked=True)
    assert conn.getresponse().status == 411
    conn.close()


def test_pedal_rate_limit_per_client(viewer):
    v = viewer
    codes = [
        request(v, "POST", "/pedal", json.dumps({"switch": 0, "pressed": i % 2 == 0}), authed(v, JSON))[0]
        for i in range(PEDAL_BURST + 10)
    ]
    assert codes[:PEDAL_BURST] == [200] * PEDAL_BURST and 429 in codes[PEDAL_BURST:]
    assert len(v.pedal.poll()) == codes.count(200) < len(codes)  # the refused ones never reached the loop


def test_rate_limiter_refills():
    r = RateLimiter(burst=3, per_s=2.0)
    assert [r.allow("a", 0.0) for _ in range(4)] == [True, True, True, False]
    assert r.allow("b", 0.0)  # per client
    assert not r.allow("a", 0.2) and r.allow("a", 0.5)  # 0.5 s at 2/s: one more


def test_a_fixed_token_from_the_rig_is_used_and_never_logged(tmp_path):
    import dataclasses

    from collect.config import ConfigError, load_rig, to_dict

    rig = tmp_path / "rig.toml"
    base = (__import__("conftest").ROOT / "collect" / "rigs" / "sim.toml").read_text()
    rig.write_text(base.replace("port = 8765", 'port = 8765\ntoken = "headset-bookmark-0123456789"'))
    cfg = load_rig(rig)
    assert cfg.preview.token == "headset-bookmark-0123456789"
    assert "headset-bookmark" not in json.dumps(to_dict(cfg)) and to_dict(cfg)["preview"]["token"] == "<redacted>"
    assert (
        to_dict(dataclasses.replace(cfg, preview=dataclasses.replace(cfg.preview, token="")))["preview"]["token"] == ""
    )
    v = Viewer({}, None, None, "127.0.0.1", 0, token=cfg.preview.token).start()
    try:
        assert v.url.endswith("?token=headset-bookmark-0123456789")
        assert request(v, "GET", "/state", headers={"X-Collect-Token": cfg.preview.token})[0] == 200
    finally:
        v.close()
    for weak in ('"short"', '"has spaces in it, sixteen+"'):
        rig.write_text(base.replace("port = 8765", f"port = 8765\ntoken = {weak}"))
        with pytest.raises(ConfigError, match="preview.token"):
            load_rig(rig)


def test_wildcard_bind_accepts_this_machines_names_only():
    from collect.preview.viewer import WebGuard

    g = WebGuard("t" * 32, "0.0.0.0", 8765)
    assert g.host_ok("localhost:8765") and g.host_ok("127.0.0.1:8765")
    assert not g.host_ok("evil.example:8765") and not g.host_ok("localhost:8766") and not g.host_ok(None)
    g = WebGuard("t" * 32, "192.168.1.20", 80)
    assert g.host_ok("192.168.1.20") and g.host_ok("192.168.1.20:80") and not g.host_ok("192.168.1.21")


def test_questionnaire_web_page_is_guarded_too(tmp_path):
    """`collect questionnaire --web` as a user runs it: the printed URL carries the token; without it,
    or from another origin, nothing is stored."""
    import re
    import subprocess
    import sys
    import time

    from conftest import ROOT

    from collect.config import load_rig
    from collect.episode.manager import Session

    Session.open(tmp_path, "s1", "u01", "preview", load_rig())
    env = {**__import__("os").environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "250"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "collect", "questionnaire", "--session", str(tmp_path / "s1"), "--web", "--port", "0"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        line = ""
        deadline = time.monotonic() + 60
        while "token=" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
        m = re.search(r"http://127\.0\.0\.1:(\d+)/\?token=([A-Za-z0-9_-]+)", line)
        assert m, line
        port, token = int(m.group(1)), m.group(2)

        class V:
            host = "127.0.0.1"

        V.port = port
        answers = json.dumps(
            {
                "answers": dict(
                    zip(
                        ["mental_demand", "physical_demand", "frustration", "effort", "perceived_success"],
                        [2, 2, 2, 2, 4],
                    )
                )
            }
        )
        assert request(V, "GET", "/")[0] == 200  # the page itself
        assert request(V, "POST", "/questionnaire", answers, {"Content-Type": "application/json"})[0] == 403
        assert (
            request(V, "POST", "/questionnaire", answers, {"Content-Type": "text/plain", "X-Collect-Token": token})[0]
            == 415
        )
        assert (
            request(
                V,
                "POST",
                "/questionnaire",
                answers,
                {"Content-Type": "application/json", "X-Collect-Token": token, "Origin": "http://evil.example"},
            )[0]
            == 403
        )
        assert "questionnaires" not in json.loads((tmp_path / "s1" / "session.json").read_text())
        assert (
            request(
                V, "POST", "/questionnaire", answers, {"Content-Type": "application/json", "X-Collect-Token": token}
            )[0]
            == 200
        )
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    (q,) = json.loads((tmp_path / "s1" / "session.json").read_text())["questionnaires"]
    assert q["answers"]["perceived_success"] == 4 and q["via"] == "web page"


@pytest.mark.slow
def test_a_fixed_token_reaches_the_printed_url_but_not_the_files(tmp_path):
    from conftest import SHORT_TASK, SMALL_RIG, run_cli

    token = "bookmark-token-for-the-headset-42"
    rig = tmp_path / "rig.toml"
    rig.write_text(SMALL_RIG.read_text() + f'\n[preview]\nport = 0\ntoken = "{token}"\n')
    r = run_cli("record", "--task", SHORT_TASK, "--rig", rig, "--out", tmp_path / "out", "--speed", "5", timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"?token={token}" in r.stdout
    files = [p for p in (tmp_path / "out").rglob("*") if p.is_file()]
    assert any(p.suffix == ".mcap" for p in files) and any(p.name == "session.json" for p in files)
    for p in files:
        assert token.encode() not in p.read_bytes(), p
