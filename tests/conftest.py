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
    return subprocess.run(
        [sys.executable, "-m", "collect", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env=env,
        **kw,
    )


def wait_until(pred, timeout=3.0) -> bool:
    """Poll a condition that another thread (or process) makes true; False on timeout."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return False


def in_own_process(test):
    """Run a test that renders with GL in this process in a fresh pytest process instead.

    In-process OSMesa together with toppra (which other tests run) corrupted the heap of a shared
    test process; alone in its own process the test is safe. The test
    takes no fixtures (they would be set up in the parent)."""
    import functools

    @functools.wraps(test)
    def run():
        if os.environ.get("COLLECT_TEST_CHILD") == test.__name__:
            return test()
        path = sys.modules[test.__module__].__file__
        env = {**os.environ, "COLLECT_TEST_CHILD": test.__name__}
        r = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"{path}::{test.__name__}"],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=ROOT,
            env=env,
        )
        assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]

    return run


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
