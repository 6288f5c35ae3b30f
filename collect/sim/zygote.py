"""The render zygote: a fresh interpreter with the render stack imported (pyrender, OpenGL,
trimesh, collect.sim.scene) that forks each render process on request (a sim camera's world, the
preview's robot). The children skip those imports, about 1.3 s of CPU each and four of them at
every start-up; ``prestart`` starts it before the rest of the rig is even imported.

The zygote runs no threads and opens no GL context, so forking it is safe; the process that asks
for children runs threads and is never forked itself. Its children are reaped by the kernel
(SIGCHLD ignored); they and the zygote exit when the asking process is gone (their sockets close).
"""

from __future__ import annotations

import os
import threading

ENV_OFF = "COLLECT_RENDER_ZYGOTE"  # "0": every render process is a fresh interpreter of its own


def usable() -> bool:
    import socket

    return hasattr(os, "fork") and hasattr(socket, "send_fds") and os.environ.get(ENV_OFF) != "0"


def prestart() -> None:
    """Start this process's zygote now, so that its imports overlap the caller's start-up."""
    if usable():
        RenderZygote.get()


def wait_gone(pid: int, timeout_s: float) -> None:
    """Wait for a zygote's child to exit, killing it after ``timeout_s``."""
    import signal
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.01)
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


class RenderZygote:
    """One per process (a forked copy of the process gets its own)."""

    _lock = threading.Lock()
    _instance: RenderZygote | None = None

    @classmethod
    def get(cls) -> RenderZygote:
        with cls._lock:
            z = cls._instance
            if z is None or z.proc.poll() is not None or z.owner != os.getpid():
                z = cls._instance = cls()
            return z

    def __init__(self):
        import socket
        import subprocess
        import sys

        self.owner = os.getpid()
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "collect.sim.zygote", str(theirs.fileno())], pass_fds=[theirs.fileno()]
        )
        theirs.close()
        self.sock = mine
        self._send_lock = threading.Lock()

    def spawn(self, child_end) -> None:
        """Fork a render process that serves ``child_end`` (one end of a socket pair). Returns at
        once: the child sends its pid first, then what a render process sends."""
        import socket

        with self._send_lock:
            socket.send_fds(self.sock, [b"s"], [child_end.fileno()])


def _main(fd: int) -> None:
    import signal
    import socket

    sock = socket.socket(fileno=fd)
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the kernel reaps the children
    from collect.preview.render import gl_setup
    from collect.sim import scene

    gl_setup()
    import pyrender  # noqa: F401  (what every child would import again)
    import trimesh  # noqa: F401

    while True:
        try:
            msg, fds, _flags, _addr = socket.recv_fds(sock, 16, 1)
        except OSError:
            return
        if not msg:  # the asking process is gone
            return
        if os.fork() == 0:
            code = 0
            try:
                sock.close()
                signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                scene._render_child(fds[0])
            except BaseException:
                code = 1
            finally:
                os._exit(code)
        for f in fds:
            os.close(f)


if __name__ == "__main__":
    import sys

    _main(int(sys.argv[1]))
