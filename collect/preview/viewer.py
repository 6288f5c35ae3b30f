"""The viewer: a local web page with the composited views live, the mode, task, episode, timer and
outcome, and on-page pedal buttons and keys (a session without a pedal, or over SSH, still works).

Plain HTML + JS served by the standard library's threaded HTTP server: no build step, and a VR
headset's browser can open it. It binds to 127.0.0.1 unless the rig config names another address
(the headset case: the LAN address, on purpose). Routes:
  GET  /            the page
  GET  /stream.mjpg the composited frames (multipart JPEG)
  GET  /frame.jpg   the newest composited frame
  GET  /state       JSON: mode, task, episode, elapsed, outcome, loop and preview figures
  POST /pedal       JSON {"switch": 0..4, "pressed": true|false}: the page's pedal
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from collect.devices.pedal import DISCARD, FAILURE, PREVIEW, STOP, SUCCESS, QueuedPedal
from collect.messages import PedalEvent

PAGE = Path(__file__).resolve().parent / "static" / "viewer.html"
QUESTIONNAIRE_PAGE = Path(__file__).resolve().parent / "static" / "questionnaire.html"
SWITCHES = {PREVIEW, SUCCESS, FAILURE, DISCARD, STOP}


class WebPedal(QueuedPedal):
    """Pedal events from the viewer page, merged with the other pedal paths."""

    def __init__(self, clock, url: str = ""):
        super().__init__()
        self.clock = clock
        self.description = f"web page {url}" if url else "web page"
        self.received = 0

    def press(self, switch: int, pressed: bool) -> None:
        if switch not in SWITCHES:
            raise ValueError(f"switch {switch}: expected one of {sorted(SWITCHES)}")
        self.received += 1
        self._q.put(PedalEvent(self.clock.now_ns(), int(switch), bool(pressed)))


class Viewer:
    def __init__(self, status: dict, preview=None, pedal: WebPedal | None = None, host: str = "127.0.0.1",
                 port: int = 8765, extra_routes: dict | None = None, pages: dict | None = None):
        self.status, self.preview, self.pedal = status, preview, pedal
        self.extra_routes = extra_routes or {}  # POST path -> fn(body) -> (code, reply)
        self.pages = pages or {}  # GET path -> HTML file
        viewer = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # the terminal belongs to the status line
                pass

            def _send(self, code: int, body: bytes, ctype: str):
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):
                path = self.path.split("?", 1)[0]
                if path == "/":
                    self._send(200, PAGE.read_bytes(), "text/html; charset=utf-8")
                elif path == "/state":
                    self._send(200, json.dumps(viewer.state(), default=str).encode(), "application/json")
                elif path == "/frame.jpg":
                    jpg = viewer.preview.latest_jpeg if viewer.preview is not None else None
                    if jpg is None:
                        self._send(503, b"no frame yet", "text/plain")
                    else:
                        self._send(200, jpg, "image/jpeg")
                elif path == "/stream.mjpg":
                    self._stream()
                elif path in viewer.pages:
                    self._send(200, Path(viewer.pages[path]).read_bytes(), "text/html; charset=utf-8")
                else:
                    self._send(404, b"not found", "text/plain")

            def _stream(self):
                pv = viewer.preview
                if pv is None:
                    self._send(503, b"no preview", "text/plain")
                    return
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                seq = -1
                try:
                    while not viewer.closed.is_set():
                        with pv.new_frame:
                            pv.new_frame.wait_for(lambda: pv.latest_seq != seq or viewer.closed.is_set(), timeout=1.0)
                            jpg, seq = pv.latest_jpeg, pv.latest_seq
                        if jpg is None:
                            continue
                        self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                         + str(len(jpg)).encode() + b"\r\n\r\n" + jpg + b"\r\n")
                except (BrokenPipeError, ConnectionResetError):
                    pass
                self.close_connection = True

            def do_POST(self):
                path = self.path.split("?", 1)[0]
                n = int(self.headers.get("Content-Length", "0") or 0)
                if n > 65536:
                    self._send(413, b"too large", "text/plain")
                    return
                raw = self.rfile.read(n)
                try:
                    body = json.loads(raw or b"{}")
                    if not isinstance(body, dict):
                        raise ValueError("expected a JSON object")
                except ValueError as exc:
                    self._send(400, json.dumps({"error": f"bad JSON: {exc}"}).encode(), "application/json")
                    return
                if path == "/pedal":
                    try:
                        sw, pressed = body["switch"], body["pressed"]
                        if not isinstance(sw, int) or isinstance(sw, bool) or not isinstance(pressed, bool):
                            raise ValueError("expected {\"switch\": int, \"pressed\": bool}")
                        if viewer.pedal is None:
                            raise ValueError("this session has no web pedal")
                        viewer.pedal.press(sw, pressed)
                    except (KeyError, ValueError) as exc:
                        self._send(400, json.dumps({"error": str(exc)}).encode(), "application/json")
                        return
                    self._send(200, b'{"ok": true}', "application/json")
                elif path in viewer.extra_routes:
                    try:
                        code, reply = viewer.extra_routes[path](body)
                    except ValueError as exc:
                        code, reply = 400, {"error": str(exc)}
                    self._send(code, json.dumps(reply).encode(), "application/json")
                else:
                    self._send(404, b"not found", "text/plain")

        self.closed = threading.Event()
        self.server = ThreadingHTTPServer((host, port), Handler)
        self.server.daemon_threads = True
        self.host, self.port = self.server.server_address[:2]
        self._thread = threading.Thread(target=self.server.serve_forever, name="viewer", daemon=True)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def state(self) -> dict:
        s = {k: v for k, v in self.status.items() if isinstance(v, (str, int, float, bool, type(None)))}
        if self.preview is not None:
            s["preview"] = self.preview.stats.summary()
        return s

    def start(self) -> "Viewer":
        self._thread.start()
        return self

    def close(self) -> None:
        self.closed.set()
        if self.preview is not None:
            with self.preview.new_frame:
                self.preview.new_frame.notify_all()
        self.server.shutdown()
        self.server.server_close()


def start_viewer(status: dict, preview, clock, host: str, port: int, log=print, extra_routes=None, pages=None):
    """The viewer on host:port; a busy port falls back to a free one (and says so)."""
    pedal = WebPedal(clock)
    try:
        viewer = Viewer(status, preview, pedal, host, port, extra_routes, pages)
    except OSError as exc:
        if port == 0:
            raise
        viewer = Viewer(status, preview, pedal, host, 0, extra_routes, pages)
        log(f"note: port {port} is busy ({exc.strerror}); the viewer took port {viewer.port}")
    pedal.description = f"web page {viewer.url}"
    return viewer.start(), pedal
