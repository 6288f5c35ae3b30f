"""Foot pedal: the interface, the outcome gestures, and the scripted and terminal sources.

Switch ids: 0 = preview (hold), 1 = success, 2 = failure, 3 = discard last episode, 4 = stop.
A 3-switch pedal uses 0..2 directly; on a single pedal, a quick double tap of switch 0 marks
success and a triple tap marks failure. The terminal keys (space, s, f, x, q) emit the same
events, so a session without a pedal, or over SSH, can still mark and discard episodes.
The evdev driver arrives with the hardware issue behind the same ``Pedal`` interface.
"""

from __future__ import annotations

import os
import queue
import select
import sys
import threading
from dataclasses import dataclass
from typing import Protocol

from collect.messages import PedalEvent

PREVIEW, SUCCESS, FAILURE, DISCARD, STOP = 0, 1, 2, 3, 4


class Pedal(Protocol):
    description: str

    def poll(self) -> list[PedalEvent]: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class Mark:
    outcome: str  # "success" | "failure"
    t_ns: int  # when the operator started the gesture (the mark time)
    via: str


class OutcomeDecoder:
    """Turns pedal events into success / failure marks for the pedal's layout."""

    def __init__(self, layout: str, tap_max_s: float = 0.25, window_s: float = 0.6):
        self.layout = layout
        self.tap_max_ns = int(tap_max_s * 1e9)
        self.window_ns = int(window_s * 1e9)
        self._press_t: int | None = None
        self._taps: list[int] = []  # press times of the taps of the gesture in progress
        self._last_release: int | None = None

    def feed(self, ev: PedalEvent) -> Mark | None:
        if ev.switch in (SUCCESS, FAILURE) and ev.pressed:
            return Mark("success" if ev.switch == SUCCESS else "failure", ev.t_ns, f"switch {ev.switch}")
        if self.layout != "single" or ev.switch != PREVIEW:
            return None
        if ev.pressed:
            self._press_t = ev.t_ns
        elif self._press_t is not None:
            if ev.t_ns - self._press_t <= self.tap_max_ns:
                self._taps.append(self._press_t)
                self._last_release = ev.t_ns
            else:  # a hold (a preview), not a tap: any gesture in progress ends here
                self._taps.clear()
            self._press_t = None
        return None

    def tick(self, now_ns: int) -> Mark | None:
        """A gesture is complete once the window after its last tap has passed with no press."""
        if not self._taps or self._press_t is not None:
            return None
        if now_ns - self._last_release < self.window_ns:
            return None
        taps, self._taps = self._taps, []
        if len(taps) == 2:
            return Mark("success", taps[0], "double tap")
        if len(taps) >= 3:
            return Mark("failure", taps[0], f"{len(taps)} taps")
        return None  # a single tap is a (very short) preview, nothing more


class ScriptedPedal:
    """Plays the task's scripted pedal actions against the rig clock, in the rig's layout. A
    ``judge`` action marks what the operator sees: ``judge()`` (the physics world's task predicate)
    picks success or failure when it comes due; without a judge it marks success."""

    description = "scripted pedal (sim operator)"

    def __init__(self, actions, layout: str, clock, tap_s: float = 0.08, gap_s: float = 0.15, judge=None):
        self.clock, self.layout, self.judge = clock, layout, judge
        self.tap_s, self.gap_s = tap_s, gap_s
        self._actions = sorted(((a.t, a.action) for a in actions), key=lambda a: a[0])
        self.restart()

    def _events_of(self, t: float, action: str) -> list[tuple[float, int, bool]]:
        if action in ("press", "release"):
            return [(t, PREVIEW, action == "press")]
        if action == "judge":
            action = "success" if self.judge is None or self.judge() else "failure"
        if self.layout == "three_switch":
            sw = SUCCESS if action == "success" else FAILURE
            return [(t, sw, True), (t + self.tap_s, sw, False)]
        out = []
        for k in range(2 if action == "success" else 3):
            tk = t + k * (self.tap_s + self.gap_s)
            out += [(tk, PREVIEW, True), (tk + self.tap_s, PREVIEW, False)]
        return out

    def restart(self, t0_ns: int | None = None) -> None:
        self._t0 = self.clock.now_ns() if t0_ns is None else t0_ns
        self._next = 0
        self._pending: list[tuple[float, int, bool]] = []

    def poll(self) -> list[PedalEvent]:
        now_s = (self.clock.now_ns() - self._t0) / 1e9
        while self._next < len(self._actions) and self._actions[self._next][0] <= now_s:
            self._pending += self._events_of(*self._actions[self._next])  # a judge decides as it comes due
            self._next += 1
        self._pending.sort(key=lambda e: e[0])
        out = []
        while self._pending and self._t0 + int(self._pending[0][0] * 1e9) <= self.clock.now_ns():
            t, sw, pressed = self._pending.pop(0)
            out.append(PedalEvent(self._t0 + int(t * 1e9), sw, pressed))
        return out

    def close(self) -> None:
        pass


class QueuedPedal:
    """A pedal whose events arrive from another thread (keys, a web page, an input device) into
    a queue that ``poll`` drains."""

    def __init__(self):
        self._q: queue.SimpleQueue[PedalEvent] = queue.SimpleQueue()

    def poll(self) -> list[PedalEvent]:
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        pass


class TerminalKeys(QueuedPedal):
    """Terminal keys as a pedal: space toggles the preview switch, s / f mark success / failure,
    x discards the last episode, q stops the session. Only live when stdin is a terminal."""

    KEYS = {"s": SUCCESS, "f": FAILURE, "x": DISCARD, "q": STOP}

    def __init__(self, clock, stream=None):
        super().__init__()
        self.clock = clock
        self.stream = stream if stream is not None else sys.stdin
        self._down = False
        self._stop = threading.Event()
        self._old_attrs = None
        self.live = self._is_tty()
        self.description = (
            "terminal keys (space = preview, s/f = success/failure, x = discard, q = stop)"
            if self.live
            else "terminal keys: off (stdin is not a terminal)"
        )
        if self.live:
            self._enter_cbreak()
            threading.Thread(target=self._run, name="terminal-keys", daemon=True).start()

    def _is_tty(self) -> bool:
        try:
            return self.stream.isatty()
        except (AttributeError, ValueError):
            return False

    def _enter_cbreak(self):
        import termios
        import tty

        fd = self.stream.fileno()
        self._old_attrs = termios.tcgetattr(fd)
        tty.setcbreak(fd)

    def _run(self):
        fd = self.stream.fileno()
        while not self._stop.is_set():
            r, _, _ = select.select([fd], [], [], 0.1)
            if not r:
                continue
            ch = os.read(fd, 1).decode(errors="ignore").lower()
            self.feed_key(ch)

    def feed_key(self, ch: str) -> None:
        t = self.clock.now_ns()
        if ch == " ":
            self._down = not self._down
            self._q.put(PedalEvent(t, PREVIEW, self._down))
        elif ch in self.KEYS:
            sw = self.KEYS[ch]
            self._q.put(PedalEvent(t, sw, True))
            self._q.put(PedalEvent(t, sw, False))

    def close(self) -> None:
        self._stop.set()
        if self._old_attrs is not None:
            import termios

            termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self._old_attrs)
            self._old_attrs = None


class MergedPedal:
    """Several pedal paths at once (a pedal plus the terminal fallback)."""

    def __init__(self, *pedals):
        self.pedals = [p for p in pedals if p is not None]
        self.description = "; ".join(p.description for p in self.pedals)

    def poll(self) -> list[PedalEvent]:
        events = [e for p in self.pedals for e in p.poll()]
        return sorted(events, key=lambda e: e.t_ns)

    def close(self) -> None:
        for p in self.pedals:
            p.close()


class PedalDeviceError(RuntimeError):
    pass


def find_evdev_device(spec: str, evdev_module=None) -> object:
    """An input device by path (/dev/input/eventN) or by vendor:product in hex (0c45:7403)."""
    evdev = evdev_module
    if evdev is None:
        import evdev
    if not spec:
        raise PedalDeviceError("pedal.device is empty: give /dev/input/eventN or vendor:product (e.g. 0c45:7403)")
    if spec.startswith("/"):
        try:
            return evdev.InputDevice(spec)
        except (OSError, PermissionError) as exc:
            raise PedalDeviceError(
                f"cannot open pedal {spec}: {exc.strerror or exc} (input group or a udev rule?)"
            ) from None
    try:
        vendor, product = (int(x, 16) for x in spec.split(":"))
    except ValueError:
        raise PedalDeviceError(f"pedal.device {spec!r}: expected a path or vendor:product in hex") from None
    seen = []
    for path in evdev.list_devices():
        try:
            dev = evdev.InputDevice(path)
        except OSError:
            continue
        if dev.info.vendor == vendor and dev.info.product == product:
            return dev
        seen.append(f"{path} {dev.info.vendor:04x}:{dev.info.product:04x} {dev.name}")
        dev.close()
    raise PedalDeviceError(f"no input device {spec}; present: {', '.join(seen) or 'none readable'}")


class EvdevPedal(QueuedPedal):
    """A USB foot pedal read with evdev (it enumerates as a keyboard): each configured key is a
    switch (press / release; key repeats ignored). ``grab`` keeps its keys from other programs."""

    def __init__(self, device, keys: tuple[str, ...], clock, grab: bool = True, evdev_module=None):
        evdev = evdev_module
        if evdev is None:
            import evdev
        super().__init__()
        self.evdev, self.dev, self.clock = evdev, device, clock
        self.codes = {}
        for switch, name in enumerate(keys):
            code = evdev.ecodes.ecodes.get(name)
            if code is None:
                raise PedalDeviceError(f"pedal.keys: {name!r} is not an evdev key name (e.g. KEY_B)")
            self.codes[code] = switch
        self._stop = threading.Event()
        self.grabbed = False
        if grab:
            try:
                device.grab()
                self.grabbed = True
            except OSError:
                pass  # someone else holds it: still readable
        self.description = (
            f"evdev pedal {device.path} ({device.name}){', grabbed' if self.grabbed else ''}; keys {', '.join(keys)}"
        )
        self._thread = threading.Thread(target=self._run, name="evdev-pedal", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        ev_key = self.evdev.ecodes.EV_KEY
        while not self._stop.is_set():
            r, _, _ = select.select([self.dev.fd], [], [], 0.1)
            if not r:
                continue
            try:
                events = list(self.dev.read())
            except (OSError, BlockingIOError):
                continue
            for e in events:
                if e.type == ev_key and e.code in self.codes and e.value in (0, 1):  # 2 = auto-repeat
                    self._q.put(PedalEvent(self.clock.now_ns(), self.codes[e.code], e.value == 1))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        if self.grabbed:
            try:
                self.dev.ungrab()
            except OSError:
                pass
        self.dev.close()
