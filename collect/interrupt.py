"""SIGTERM and SIGHUP (a `kill`, a service stop, a closed terminal) end a recording the way Ctrl+C
does: the control loop catches them as a ``KeyboardInterrupt``, the robot holds and the episode's
file is finished with the reason, instead of the process dying with a half-written file."""

from __future__ import annotations

import os
import signal
import threading


class Terminated(KeyboardInterrupt):
    """Raised in the main thread on SIGTERM or SIGHUP; its text is the signal's name."""


def install() -> None:
    """Route SIGTERM and SIGHUP to ``Terminated`` in this process (main thread only). A forked
    child that inherits the handler dies of the signal as it would have without it."""
    if threading.current_thread() is not threading.main_thread():
        return
    owner = os.getpid()

    def _raise(signum, _frame):
        if os.getpid() != owner:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        raise Terminated(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _raise)
