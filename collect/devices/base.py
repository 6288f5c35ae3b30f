"""Operator input sources: the interfaces every suit and glove driver implements.

A source delivers its newest frame through ``latest()`` (None before the first one) and never
blocks: real drivers receive on their own thread, the sim twins compute the frame for the rig
clock. The loop treats a frame older than the configured stall timeout as a stalled stream and
holds the robot. Rebocap (24 SMPL joints + root, 60 fps), VMC over OSC, UDCAP UDP JSON (28 values
per hand) and replay sources fit these as they are (docs/architecture.md, the input streams).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from collect.devices.streams import StreamStats
from collect.messages import BodyFrame, GloveFrame


@runtime_checkable
class BodySource(Protocol):
    description: str
    stats: StreamStats  # packets, frames, malformed by reason, disconnects: the episode's input health

    def latest(self) -> BodyFrame | None: ...

    def restart(self, t0_ns: int) -> None:
        """The episode starts at t0_ns (a replay plays from its beginning; a live stream ignores it)."""

    def close(self) -> None: ...


@runtime_checkable
class HandSource(Protocol):
    description: str
    stats: StreamStats

    def latest(self) -> GloveFrame | None: ...

    def restart(self, t0_ns: int) -> None: ...

    def close(self) -> None: ...
