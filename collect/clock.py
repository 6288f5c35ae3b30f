"""Rig clocks. Everything on a rig (loop, sim devices, cameras, log) reads the same clock.

``RealClock`` is the monotonic clock. ``ScaledClock`` runs ``speed`` times faster than real time so
that a 30 s scripted sim episode can be recorded in 3 s by a test; every timestamp it gives is in
rig time, so the recording is the same episode as at speed 1 (same durations, same cycle count),
only the wall time to make it differs. A loop that cannot keep up at that speed misses cycles, and
the log says so.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    speed: float  # rig seconds per wall second (1 but in sim tests)

    def now_ns(self) -> int: ...

    def sleep_until(self, t_ns: int) -> None: ...


class RealClock:
    speed = 1.0

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, t_ns: int) -> None:
        dt = (t_ns - time.monotonic_ns()) / 1e9
        if dt > 0:
            time.sleep(dt)


class ScaledClock:
    def __init__(self, speed: float):
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.speed = float(speed)
        self._mono0 = time.monotonic_ns()

    def now_ns(self) -> int:
        return self._mono0 + int((time.monotonic_ns() - self._mono0) * self.speed)

    def sleep_until(self, t_ns: int) -> None:
        dt = (t_ns - self.now_ns()) / 1e9 / self.speed
        if dt > 0:
            time.sleep(dt)


def make_clock(speed: float) -> Clock:
    return RealClock() if speed == 1.0 else ScaledClock(speed)


def wall_ns() -> int:
    return time.time_ns()
