"""The pedal state machine: TELEOP, PREVIEW, ALIGN.

- TELEOP + press   -> PREVIEW: the real robot holds, targets go to the virtual robot only.
- PREVIEW + release -> ALIGN: the last preview target is the goal; the robot moves there.
- ALIGN + arrival  -> TELEOP: the wrist mapping re-anchors, the robot follows the operator again.
- ALIGN + press    -> PREVIEW: the align is abandoned where the robot is; a new preview starts.
- ALIGN + failure  -> PREVIEW: (planning failed) no motion, the operator previews again.
In the no-preview condition a press changes nothing: the robot always follows the operator.
Every other (mode, event) pair is a no-op, so no event sequence reaches an undefined state.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Mode(enum.StrEnum):
    TELEOP = "TELEOP"
    PREVIEW = "PREVIEW"
    ALIGN = "ALIGN"


# Segment kinds, as logged. Preview segments are excluded from datasets.
SEGMENT_KIND = {Mode.TELEOP: "continuous", Mode.PREVIEW: "preview", Mode.ALIGN: "aligned"}


@dataclass(frozen=True)
class Transition:
    t_ns: int
    src: Mode
    dst: Mode
    reason: str


class ModeMachine:
    def __init__(self, preview_enabled: bool, mode: Mode = Mode.TELEOP):
        self.preview_enabled = preview_enabled
        self.mode = mode
        self.pedal_down = False

    def _go(self, t_ns: int, dst: Mode, reason: str) -> Transition:
        tr = Transition(t_ns, self.mode, dst, reason)
        self.mode = dst
        return tr

    def pedal(self, pressed: bool, t_ns: int) -> Transition | None:
        was_down, self.pedal_down = self.pedal_down, pressed
        if pressed == was_down or not self.preview_enabled:
            return None
        if pressed and self.mode in (Mode.TELEOP, Mode.ALIGN):
            return self._go(t_ns, Mode.PREVIEW, "pedal pressed")
        if not pressed and self.mode is Mode.PREVIEW:
            return self._go(t_ns, Mode.ALIGN, "pedal released")
        return None

    def align_arrived(self, t_ns: int) -> Transition | None:
        if self.mode is Mode.ALIGN:
            return self._go(t_ns, Mode.TELEOP, "align arrived")
        return None

    def align_failed(self, t_ns: int, why: str) -> Transition | None:
        if self.mode is Mode.ALIGN:
            return self._go(t_ns, Mode.PREVIEW, f"align failed: {why}")
        return None
