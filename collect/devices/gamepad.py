"""A USB gamepad on the host, read with evdev (``[body] source = "gamepad"``).

Its sticks, triggers and buttons are mapped onto the browser Gamepad API's "standard" layout, so
that the evdev pad and the viewer page's pad drive the robot the same way (collect/devices/
virtual_wrist.py ``pad_axes``); the configured buttons are pedal switches. A pad held still sends
no events, so the reader sends its state 50 times a second while the device is there; an unplugged
pad stops that, and the loop holds on the stall.
"""

from __future__ import annotations

import select
import threading

from collect.devices.pedal import QueuedPedal
from collect.devices.streams import PacketError
from collect.devices.virtual_input import VirtualWristSource
from collect.devices.virtual_wrist import pad_axes
from collect.messages import PedalEvent

HEARTBEAT_S = 0.02
# evdev codes -> the standard layout's indices (Linux's xpad / hid-generic names).
STICKS = {"ABS_X": 0, "ABS_Y": 1, "ABS_RX": 2, "ABS_RY": 3}
TRIGGERS = {"ABS_Z": 6, "ABS_RZ": 7}
BUTTONS = {
    "BTN_SOUTH": 0,
    "BTN_EAST": 1,
    "BTN_WEST": 2,
    "BTN_NORTH": 3,
    "BTN_TL": 4,
    "BTN_TR": 5,
    "BTN_TL2": 6,
    "BTN_TR2": 7,
    "BTN_SELECT": 8,
    "BTN_START": 9,
    "BTN_THUMBL": 10,
    "BTN_THUMBR": 11,
}


class PadState:
    """The pad's axes (-1..1) and buttons (0..1) in the standard layout, from evdev events."""

    def __init__(self, evdev, absinfo: dict):
        ec = evdev.ecodes
        self.ev_abs, self.ev_key, self.ev_syn = ec.EV_ABS, ec.EV_KEY, ec.EV_SYN
        self.sticks = {ec.ecodes[n]: i for n, i in STICKS.items()}
        self.triggers = {ec.ecodes[n]: i for n, i in TRIGGERS.items()}
        self.buttons_of = {ec.ecodes[n]: i for n, i in BUTTONS.items() if n in ec.ecodes}
        self.hat_x, self.hat_y = ec.ecodes["ABS_HAT0X"], ec.ecodes["ABS_HAT0Y"]
        self.absinfo = absinfo  # code -> (min, max)
        self.axes = [0.0] * 4
        self.buttons = [0.0] * 16

    def _unit(self, code: int, value: int) -> float:
        lo, hi = self.absinfo.get(code, (-32768, 32767))
        if hi <= lo:
            raise PacketError(f"out of range: axis {code} has min {lo} >= max {hi}")
        return (value - lo) / (hi - lo)

    def apply(self, e) -> bool:
        """One event; True at the end of a report (SYN_REPORT)."""
        if e.type == self.ev_syn:
            return e.code == 0
        if e.type == self.ev_abs:
            if e.code in self.sticks:
                self.axes[self.sticks[e.code]] = max(-1.0, min(1.0, 2.0 * self._unit(e.code, e.value) - 1.0))
            elif e.code in self.triggers:
                self.buttons[self.triggers[e.code]] = max(0.0, min(1.0, self._unit(e.code, e.value)))
            elif e.code == self.hat_x:
                self.buttons[14], self.buttons[15] = float(e.value < 0), float(e.value > 0)
            elif e.code == self.hat_y:
                self.buttons[12], self.buttons[13] = float(e.value < 0), float(e.value > 0)
        elif e.type == self.ev_key and e.code in self.buttons_of and e.value in (0, 1):
            self.buttons[self.buttons_of[e.code]] = float(e.value)
        return False

    def message(self) -> dict:
        return {"kind": "pad", "axes": list(self.axes), "buttons": list(self.buttons)}


class EvdevGamepad(VirtualWristSource):
    """A gamepad read with evdev; ``pedal`` carries its pedal buttons to the rig's merged pedal."""

    kinds = ("pad",)
    raw_topic = "/input/gamepad"

    def __init__(self, device, clock, cfg, mapper, tool_rotation, stall_timeout_ms: float = 100.0, evdev_module=None):
        evdev = evdev_module
        if evdev is None:
            import evdev
        super().__init__(clock, cfg, mapper, tool_rotation, stall_timeout_ms)
        self.dev = device
        caps = device.capabilities(absinfo=True).get(evdev.ecodes.EV_ABS, [])
        absinfo = {code: (info.min, info.max) for code, info in caps}
        self.state = PadState(evdev, absinfo)
        self.description = f"evdev gamepad {device.path} ({device.name})"
        self.pedal = QueuedPedal()
        self.pedal.description = f"gamepad buttons {list(cfg.pad_pedal_buttons)}"
        self._pressed = [False] * len(cfg.pad_pedal_buttons)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="evdev-gamepad", daemon=True)
        self._thread.start()

    def _apply(self, kind: str, msg: dict, t_ns: int) -> None:
        self.move, self.turn, closure = pad_axes(msg["axes"], msg["buttons"], self.cfg.dead_zone)
        self.grip_rate = 0.0
        self.wrist.closure = closure

    def _pedal_buttons(self) -> None:
        for switch, button in enumerate(self.cfg.pad_pedal_buttons):
            down = self.state.buttons[button] > 0.5
            if down != self._pressed[switch]:
                self._pressed[switch] = down
                self.pedal._q.put(PedalEvent(self.clock.now_ns(), switch, down))

    def _run(self) -> None:
        import time

        last_feed = 0.0
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self.dev.fd], [], [], HEARTBEAT_S)
                events = list(self.dev.read()) if r else []
            except BlockingIOError:
                events = []
            except OSError as exc:  # unplugged: no more heartbeats, the loop sees a stall
                self.stats.disconnected(f"gamepad gone: {exc.strerror or exc}")
                return
            for e in events:
                try:
                    self.state.apply(e)
                except PacketError as exc:
                    self.stats.reject(str(exc))
            self._pedal_buttons()
            now = time.monotonic()
            if now - last_feed < HEARTBEAT_S / 2:  # a moving stick reports ~250 times a second
                continue
            last_feed = now
            try:
                self.feed(self.state.message())
            except PacketError:
                pass  # counted by feed

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        try:
            self.dev.close()
        except OSError:
            pass
