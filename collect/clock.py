"""Rig clocks. Everything on a rig (loop, sim devices, cameras, log) reads the same clock.

``RealClock`` is the monotonic clock. ``ScaledClock`` runs ``speed`` times faster than real time so
that a 30 s scripted sim episode can be recorded in 3 s by a test; every timestamp it gives is in
rig time, so the recording is the same episode as at speed 1 (same durations, same cycle count),
only the wall time to make it differs. It runs in lockstep with the control loop: rig time never
gets more than the cycle the loop has released ahead of it (``release_until``), so where the machine
cannot keep up at that speed the world slows down instead of the loop missing cycles (a physics
world would otherwise see a controller that skips its commands, as no real rig does).
"""

from __future__ import annotations

import threading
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
        self._lock = threading.Lock()
        self._mono = time.monotonic_ns()
        self._rig = self._mono
        self._horizon: int | None = None  # rig time stops here until the loop releases more

    def now_ns(self) -> int:
        with self._lock:
            mono = time.monotonic_ns()
            t = self._rig + int((mono - self._mono) * self.speed)
            if self._horizon is not None and t > self._horizon:
                t = max(self._rig, self._horizon)
            self._rig, self._mono = t, mono
            return t

    def release_until(self, t_ns: int | None) -> None:
        """The control loop's pace: rig time may run to ``t_ns`` (None: freely, between episodes)."""
        self.now_ns()  # bank the time so far under the old horizon
        with self._lock:
            self._horizon = t_ns

    def sleep_until(self, t_ns: int) -> None:
        while True:
            dt = (t_ns - self.now_ns()) / 1e9 / self.speed
            if dt <= 0:
                return
            time.sleep(min(dt, 0.005) if self._horizon is not None else dt)


def make_clock(speed: float) -> Clock:
    return RealClock() if speed == 1.0 else ScaledClock(speed)


def wall_ns() -> int:
    return time.time_ns()
