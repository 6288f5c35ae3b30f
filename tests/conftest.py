import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"
SHORT_TASK = DATA / "short.toml"
SMALL_RIG = DATA / "small_cameras.toml"


def run_cli(*args, timeout=300, **kw):
    """Run `collect ...` as a user would, in a subprocess."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "collect", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=env, **kw)


def wait_until(pred, timeout=3.0) -> bool:
    """Poll a condition that another thread (or process) makes true; False on timeout."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return False


class FakeClock:
    """A clock the test advances by hand."""

    speed = 1.0

    def __init__(self, t0_ns: int = 1_000_000_000):
        self.t = t0_ns

    def now_ns(self) -> int:
        return self.t

    def advance(self, dt_ns: int) -> None:
        self.t += int(dt_ns)

    def sleep_until(self, t_ns: int) -> None:
        self.t = max(self.t, t_ns)


@pytest.fixture
def fake_clock():
    return FakeClock()
