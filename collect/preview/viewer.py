"""The viewer: a local web page with the composited views live, the mode, task, episode, timer and
outcome, and on-page pedal buttons and keys (a session without a pedal, or over SSH, still works).

Plain HTML + JS served by the standard library's threaded HTTP server: no build step, and a VR
headset's browser can open it. It binds to 127.0.0.1 unless the rig config names another address
(the headset case: the LAN address, on purpose). Routes:
  GET  /            the page (the one route open without the token)
  GET  /stream.mjpg the composited frames (multipart JPEG)
  GET  /frame.jpg   the newest composited frame
  GET  /state       JSON: mode, task, episode, elapsed, outcome, loop and preview figures
  POST /pedal       JSON {"switch": 0..4, "pressed": true|false}: the page's pedal

The page moves a robot and shows a lab's cameras, so it is guarded the way Jupyter guards its
server (``WebGuard``): a per-run token in the printed URL, sent by the page on every request; the
Host header must name this server (DNS rebinding), an Origin header must be this server's own
origin, POST bodies are small JSON only, and the pedal route is rate-limited per client.
"""

from __future__ import annotations

import hmac
import json
import secrets
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from collect.devices.pedal import DISCARD, FAILURE, PREVIEW, STOP, SUCCESS, QueuedPedal
from collect.messages import PedalEvent

PAGE = Path(__file__).resolve().parent / "static" / "viewer.html"
QUESTIONNAIRE_PAGE = Path(__file__).resolve().parent / "static" / "questionnaire.html"
SWITCHES = {PREVIEW, SUCCESS, FAILURE, DISCARD, STOP}
TOKEN_HEADER = "X-Collect-Token"
MAX_BODY_BYTES = 4096
DRAIN_BYTES = 65536  # a larger body is not read at all: the connection is closed
# A pedal press and release is 2 events; a triple tap 6 in about a second. 30 in a burst, 15/s after.
PEDAL_BURST, PEDAL_PER_S = 30, 15.0
SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": "frame-ancestors 'none'",
    "Referrer-Policy": "no-referrer",
}


def new_token() -> str:
    return secrets.token_urlsafe(24)


class RateLimiter:
    """A token bucket per client address."""

    def __init__(self, burst: int, per_s: float):
        self.burst, self.per_s = burst, per_s
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def allow(self, client: str, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        with self._lock:
            level, last = self._buckets.get(client, (float(self.burst), now))
            level = min(float(self.burst), level + (now - last) * self.per_s)
            ok = level >= 1.0
            self._buckets[client] = (level - 1.0 if ok else level, now)
            return ok


def _local_names(host: str) -> set[str]:
    """The host names a browser may put in the Host header to reach a server bound to ``host``."""
    names = {host.lower(), "localhost"}
    if host in ("0.0.0.0", "::", ""):  # every interface: this machine's own names and addresses
        names |= {"127.0.0.1", socket.gethostname().lower(), socket.getfqdn().lower()}
        try:
            names |= {info[4][0] for info in socket.getaddrinfo(socket.gethostname(), None)}
        except OSError:
            pass
    return names


class WebGuard:
    """Decides whether a request may reach a route; ``None`` means yes, else (code, reason)."""

    def __init__(self, token: str, host: str, port: int):
        self.token, self.port = token, port
        self.hosts = _local_names(host)
        self.pedal_limit = RateLimiter(PEDAL_BURST, PEDAL_PER_S)
        self.refused: dict[str, int] = {}

    def _refuse(self, code: int, reason: str) -> tuple[int, str]:
        key = reason.split(":")[0]
        self.refused[key] = self.refused.get(key, 0) + 1
        return code, reason

    def host_ok(self, value: str | None) -> bool:
        if not value:
            return False
        try:
            parts = urlsplit("//" + value)
            name, port = (parts.hostname or "").lower(), parts.port
        except ValueError:
            return False
        return name in self.hosts and (port or 80) == self.port

    def token_ok(self, headers, query: dict) -> bool:
        given = headers.get(TOKEN_HEADER) or (query.get("token") or [""])[0]
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())

    def check(self, method: str, path: str, query: dict, headers) -> tuple[int, str] | None:
        host = headers.get("Host")
        if not self.host_ok(host):
            return self._refuse(403, f"host: {host!r} is not this server")
        origin = headers.get("Origin")
        if origin is not None and origin != f"http://{host}":
            return self._refuse(403, f"origin: {origin!r} is not this server's own")
        site = headers.get("Sec-Fetch-Site")
        if site is not None and site not in ("same-origin", "none"):
            return self._refuse(403, f"cross-site: a {site} request")
        if method == "GET" and path == "/" and "token" not in query and TOKEN_HEADER not in headers:
            return None  # the bare page: it holds no data and asks for the printed URL
        if not self.token_ok(headers, query):
            return self._refuse(403, "token: missing or wrong (open the URL printed at start-up)")
        if method == "POST":
            ctype = (headers.get("Content-Type") or "").split(";")[0].strip().lower()
            if ctype != "application/json":
                return self._refuse(415, f"content type: {ctype or 'none'} (expected application/json)")
        return None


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


class ViewerRequestHandler(BaseHTTPRequestHandler):
    """One request to the viewer; ``server.viewer`` is the Viewer it serves."""

    @property
    def viewer(self) -> Viewer:
        return self.server.viewer

    protocol_version = "HTTP/1.1"
    timeout = 15  # an idle or trickling connection gives its thread back

    def log_message(self, *args) -> None:  # the terminal belongs to the status line
        pass

    def _send(self, code: int, body: bytes, ctype: str):
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        for k, v in SECURITY_HEADERS.items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _error(self, code: int, message: str):
        self._send(code, json.dumps({"error": message}).encode(), "application/json")

    def _guarded(self, method: str) -> tuple[str, dict] | None:
        parts = urlsplit(self.path)
        query = parse_qs(parts.query)
        refusal = self.viewer.guard.check(method, parts.path, query, self.headers)
        if refusal is not None:
            if method == "POST":
                self.close_connection = True  # its body is not read
            self._error(*refusal)
            return None
        return parts.path, query

    def do_GET(self) -> None:
        got = self._guarded("GET")
        if got is None:
            return
        path = got[0]
        if path == "/state":
            self._send(200, json.dumps(self.viewer.state(), default=str).encode(), "application/json")
        elif path == "/frame.jpg":
            jpg = self.viewer.preview.latest_jpeg if self.viewer.preview is not None else None
            if jpg is None:
                self._send(503, b"no frame yet", "text/plain")
            else:
                self._send(200, jpg, "image/jpeg")
        elif path == "/stream.mjpg":
            self._stream()
        elif path in self.viewer.pages:
            self._send(200, Path(self.viewer.pages[path]).read_bytes(), "text/html; charset=utf-8")
        else:
            self._send(404, b"not found", "text/plain")

    def _stream(self):
        pv = self.viewer.preview
        if pv is None:
            self._send(503, b"no preview", "text/plain")
            return
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        for k, v in SECURITY_HEADERS.items():
            self.send_header(k, v)
        self.end_headers()
        seq = -1
        try:
            while not self.viewer.closed.is_set():
                with pv.new_frame:
                    pv.new_frame.wait_for(
                        lambda seq=seq: pv.latest_seq != seq or self.viewer.closed.is_set(), timeout=1.0
                    )
                    jpg, seq = pv.latest_jpeg, pv.latest_seq
                if jpg is None:
                    continue
                self.wfile.write(
                    b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                    + str(len(jpg)).encode()
                    + b"\r\n\r\n"
                    + jpg
                    + b"\r\n"
                )
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass
        self.close_connection = True

    def _drain_chunked(self) -> None:
        """Read a chunked body that is refused (up to DRAIN_BYTES), so the client sees the answer."""
        if "chunked" not in (self.headers.get("Transfer-Encoding") or "").lower():
            return
        seen = 0
        while seen < DRAIN_BYTES:
            line = self.rfile.readline(DRAIN_BYTES)
            seen += len(line)
            if not line or line.strip() == b"0":
                self.rfile.readline(DRAIN_BYTES)  # the blank line after the last chunk
                return
            try:
                n = int(line.split(b";")[0].strip(), 16)
            except ValueError:
                return
            self.rfile.read(n + 2)
            seen += n + 2

    def _body(self) -> dict | None:
        """The request's JSON object, or None after answering the error."""
        length = self.headers.get("Content-Length")
        if length is None or "Transfer-Encoding" in self.headers:
            self._drain_chunked()
            self.close_connection = True
            self._error(411, "a Content-Length is required")
            return None
        try:
            n = int(length)
        except ValueError:
            n = -1
        if not 0 <= n <= MAX_BODY_BYTES:
            if MAX_BODY_BYTES < n <= DRAIN_BYTES:  # read it, so that the client sees the answer
                self.rfile.read(n)
            self.close_connection = True
            self._error(413, f"body of {length} bytes: at most {MAX_BODY_BYTES}")
            return None
        raw = self.rfile.read(n)
        try:
            body = json.loads(raw or b"{}")
            if not isinstance(body, dict):
                raise ValueError("expected a JSON object")
        except ValueError as exc:
            self._error(400, f"bad JSON: {exc}")
            return None
        return body

    def do_POST(self) -> None:
        got = self._guarded("POST")
        if got is None:
            return
        path = got[0]
        if path == "/pedal" and not self.viewer.guard.pedal_limit.allow(self.client_address[0]):
            self.close_connection = True
            self._error(429, f"too many pedal events: at most {PEDAL_PER_S:g}/s after a burst of {PEDAL_BURST}")
            return
        body = self._body()
        if body is None:
            return
        if path == "/pedal":
            try:
                sw, pressed = body["switch"], body["pressed"]
                if not isinstance(sw, int) or isinstance(sw, bool) or not isinstance(pressed, bool):
                    raise ValueError('expected {"switch": int, "pressed": bool}')
                if self.viewer.pedal is None:
                    raise ValueError("this session has no web pedal")
                self.viewer.pedal.press(sw, pressed)
            except (KeyError, ValueError) as exc:
                self._error(400, str(exc))
                return
            self._send(200, b'{"ok": true}', "application/json")
        elif path in self.viewer.extra_routes:
            try:
                code, reply = self.viewer.extra_routes[path](body)
            except ValueError as exc:
                code, reply = 400, {"error": str(exc)}
            self._send(code, json.dumps(reply).encode(), "application/json")
        else:
            self._send(404, b"not found", "text/plain")

    def do_PUT(self) -> None:
        self._error(405, "method not allowed")

    do_DELETE = do_PATCH = do_PUT


class Viewer:
    """The viewer's HTTP server. ``token``: the page's access token (default: a new random one)."""

    def __init__(
        self,
        status: dict,
        preview=None,
        pedal: WebPedal | None = None,
        host: str = "127.0.0.1",
        port: int = 8765,
        extra_routes: dict | None = None,
        pages: dict | None = None,
        token: str | None = None,
    ):
        self.status, self.preview, self.pedal = status, preview, pedal
        self.extra_routes = extra_routes or {}  # POST path -> fn(body) -> (code, reply)
        self.pages = {"/": PAGE, **(pages or {})}  # GET path -> HTML file
        self.token = token or new_token()
        self.closed = threading.Event()
        self.server = ThreadingHTTPServer((host, port), ViewerRequestHandler)
        self.server.daemon_threads = True
        self.server.viewer = self
        self.host, self.port = self.server.server_address[:2]
        self.guard = WebGuard(self.token, self.host, self.port)
        self._thread = threading.Thread(target=self.server.serve_forever, name="viewer", daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    @property
    def url(self) -> str:
        """The URL to open: it carries the access token."""
        return f"{self.base_url}?token={self.token}"

    def state(self) -> dict:
        s = {k: v for k, v in self.status.items() if isinstance(v, (str, int, float, bool, type(None)))}
        if self.preview is not None:
            s["preview"] = self.preview.stats.summary()
        return s

    def start(self) -> Viewer:
        self._thread.start()
        return self

    def close(self) -> None:
        self.closed.set()
        if self.preview is not None:
            with self.preview.new_frame:
                self.preview.new_frame.notify_all()
        self.server.shutdown()
        self.server.server_close()


def start_viewer(
    status: dict,
    preview,
    clock,
    host: str,
    port: int,
    log=print,
    extra_routes=None,
    pages=None,
    token: str | None = None,
) -> tuple[Viewer, WebPedal]:
    """The viewer on host:port; a busy port falls back to a free one (and says so)."""
    pedal = WebPedal(clock)
    try:
        viewer = Viewer(status, preview, pedal, host, port, extra_routes, pages, token)
    except OSError as exc:
        if port == 0:
            raise
        viewer = Viewer(status, preview, pedal, host, 0, extra_routes, pages, token)
        log(f"note: port {port} is busy ({exc.strerror}); the viewer took port {viewer.port}")
    pedal.description = f"web page {viewer.base_url}"
    return viewer.start(), pedal
