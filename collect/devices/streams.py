"""Shared machinery of the network input sources: a UDP listener thread, the newest-frame slot and
the counters every source keeps (frames, malformed packets, last error)."""

from __future__ import annotations

import socket
import threading
from dataclasses import dataclass, field


class PacketError(ValueError):
    """A packet that cannot be used: it is counted, logged and dropped, never passed on."""


COUNTERS = ("packets", "frames", "malformed", "disconnects")


@dataclass
class StreamStats:
    """An input source's health: what arrived, what was refused and why, and connection drops.
    Written by the source's receiver thread, read by the control loop (plain ints and dicts)."""

    packets: int = 0
    frames: int = 0
    malformed: int = 0
    disconnects: int = 0
    last_error: str = ""
    errors: dict = field(default_factory=dict)  # malformed packets by reason

    def reject(self, why: str) -> None:
        """A packet that cannot be used; ``why`` starts with its reason ("out of range: ...")."""
        self.malformed += 1
        self.last_error = why
        key = why.split(":")[0]
        self.errors[key] = self.errors.get(key, 0) + 1

    def disconnected(self, why: str) -> None:
        self.disconnects += 1
        self.last_error = why

    def snapshot(self) -> dict:
        return {**{k: getattr(self, k) for k in COUNTERS}, "errors": dict(self.errors), "last_error": self.last_error}

    def since(self, before: dict) -> dict:
        """The counters since ``before`` (a snapshot), with the newest error."""
        now = self.snapshot()
        out = {k: now[k] - before.get(k, 0) for k in COUNTERS}
        errors = {k: n - before.get("errors", {}).get(k, 0) for k, n in now["errors"].items()}
        out["malformed_by_reason"] = {k: n for k, n in errors.items() if n > 0}
        out["last_error"] = (
            now["last_error"]
            if now["last_error"] != before.get("last_error", "") or (out["malformed"] or out["disconnects"])
            else ""
        )
        return out


class LatestSlot:
    """The newest frame, written by a receiver thread and read by the control loop."""

    def __init__(self):
        self._lock = threading.Lock()
        self._value = None

    def put(self, value) -> None:
        with self._lock:
            self._value = value

    def get(self) -> object:
        with self._lock:
            return self._value


class UdpListener:
    """Receives datagrams on (address, port) in a daemon thread and hands each to ``handle``.

    Binds to 127.0.0.1 unless the config names another address; port 0 picks a free port (tests).
    ``handle`` raising PacketError counts a malformed packet; any other exception is counted too,
    so that no packet can stop the receiver.
    """

    def __init__(self, address: str, port: int, handle, stats: StreamStats, name: str, bufsize: int = 65535):
        self.stats, self.handle, self.bufsize = stats, handle, bufsize
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((address, port))
        except OSError as exc:
            self.sock.close()
            raise OSError(f"{name}: cannot listen on {address}:{port}: {exc.strerror or exc}") from None
        self.sock.settimeout(0.2)
        self.address, self.port = self.sock.getsockname()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(self.bufsize)
            except TimeoutError:
                continue
            except OSError:
                break
            self.stats.packets += 1
            try:
                self.handle(data)
            except PacketError as exc:
                self.stats.reject(str(exc))
            except Exception as exc:  # a decoder bug must not kill the receiver
                self.stats.reject(f"decoder error: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        self.sock.close()


class UdpFrameSource:
    """A source fed by datagrams: subclasses turn one datagram into a frame (``make_frame``; None
    when the datagram carries nothing new, PacketError when it is bad); this keeps the newest frame,
    its sequence number and the counters."""

    name = "udp"

    def __init__(self, clock, address: str, port: int):
        self.clock = clock
        self.stats = StreamStats()
        self._slot = LatestSlot()
        self._seq = 0
        self._listener = UdpListener(address, port, self._handle, self.stats, self.name)
        self.address, self.port = self._listener.address, self._listener.port

    def make_frame(self, data: bytes, t_ns: int, seq: int) -> object:
        raise NotImplementedError

    def _handle(self, data: bytes) -> None:
        frame = self.make_frame(data, self.clock.now_ns(), self._seq + 1)
        if frame is not None:
            self._seq += 1
            self.stats.frames += 1
            self._slot.put(frame)

    def latest(self) -> object:
        return self._slot.get()

    def restart(self, t0_ns: int) -> None:
        pass  # a live stream has no start of its own

    def close(self) -> None:
        self._listener.close()
