"""Input sources without a suit or glove: the viewer page's keys, mouse wheel and gamepad, a VR
controller through WebXR, and (collect/devices/gamepad.py) a USB gamepad on the host.

Each gives the pipeline what a suit and glove give: a body frame (here carrying the wrist pose
directly) and a hand frame (a closure 0..1 instead of glove angles), timed by the newest message
that arrived, so that a closed tab or a silent device is a stall the loop holds on. Every message
is checked (numbers finite, in range, not too fast, not too many); a refused one is counted by
reason and never moves anything. The raw messages go to the episode log (``drain_raw``).
"""

from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np

from collect.devices.streams import PacketError, StreamStats
from collect.devices.virtual_wrist import SPEED_KEYS, VirtualWrist, key_axes, pad_axes, xr_to_smplx
from collect.messages import UDCAP_NUM_VALUES, BodyFrame, GloveFrame

HOLD_MS = 60.0
RAW_KEEP = 4096  # raw messages kept between two drains by the loop (about 40 s at 100/s)


def _numbers(name: str, value, n_max: int, lo: float, hi: float, n_min: int = 0) -> np.ndarray:
    if not isinstance(value, list) or not n_min <= len(value) <= n_max:
        raise PacketError(f"bad message: {name} = {value!r:.60}: expected a list of {n_min}..{n_max} numbers")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise PacketError(f"bad message: {name} = {value!r:.60}: expected numbers")
    a = np.asarray(value, float)
    if not np.all(np.isfinite(a)):
        raise PacketError(f"not finite: {name} = {value!r:.60}")
    if np.any(a < lo) or np.any(a > hi):
        raise PacketError(f"out of range: {name} = {value!r:.60}: expected {lo:g}..{hi:g}")
    return a


class _Bucket:
    """At most ``per_s`` messages a second after a burst of a quarter second's worth."""

    def __init__(self, per_s: float):
        self.per_s, self.burst = per_s, max(5.0, per_s / 4)
        self.level, self.last = self.burst, None

    def allow(self, now_s: float) -> bool:
        if self.last is not None:
            self.level = min(self.burst, self.level + (now_s - self.last) * self.per_s)
        self.last = now_s
        if self.level < 1.0:
            return False
        self.level -= 1.0
        return True


class VirtualWristSource:
    """The shared part: a virtual wrist and hand closure, driven by messages, read by the loop.

    ``body`` and ``hand`` are the BodySource and HandSource views the rig hands the loop."""

    kinds: tuple[str, ...] = ()
    raw_topic = "/input/virtual"
    name = "virtual"

    def __init__(self, clock, cfg, mapper, tool_rotation: np.ndarray, stall_timeout_ms: float = 100.0):
        self.clock, self.cfg = clock, cfg
        self.wrist = VirtualWrist(mapper, tool_rotation, cfg.reach_m)
        self.stats = StreamStats()
        # Velocities count for at most this long after their message: a few of the page's 20 ms
        # intervals, never beyond the stall timeout.
        self.hold_ns = int(min(stall_timeout_ms, HOLD_MS) * 1e6)
        self._lock = threading.Lock()
        self._raw: deque = deque(maxlen=RAW_KEEP)
        self._bucket = _Bucket(cfg.max_message_hz)
        self.move, self.turn, self.grip_rate = np.zeros(3), np.zeros(3), 0.0
        self.speed_level = 1
        self.last_t_ns: int | None = None  # the newest accepted message
        self._t_integrated: int | None = None
        self._xr_pose: np.ndarray | None = None  # the controller's wrist pose (XR), else None
        self._xr_t_ns: int | None = None
        self.seq = 0
        self.body = _BodyView(self)
        self.hand = _HandView(self)

    # The receiving side (HTTP threads, the evdev thread).
    def feed(self, msg: dict, t_ns: int | None = None) -> dict:
        """One message; returns what the page shows (the target), raises PacketError when refused."""
        t_ns = self.clock.now_ns() if t_ns is None else t_ns
        self.stats.packets += 1
        try:
            if not self._bucket.allow(t_ns / 1e9):
                raise PacketError(f"rate: over {self.cfg.max_message_hz:g} messages/s")
            if not isinstance(msg, dict):
                raise PacketError("bad message: expected a JSON object")
            kind = msg.get("kind")
            if kind not in self.kinds:
                raise PacketError(f"wrong source: kind {kind!r:.30}; this source takes {', '.join(self.kinds)}")
            with self._lock:
                self._advance(t_ns)
                self._apply(kind, msg, t_ns)
                self.last_t_ns = t_ns
                self.seq += 1
                self.stats.frames += 1
                self._raw.append((t_ns, {"t_ns": t_ns, **_loggable(msg)}))
                return self._reply()
        except PacketError as exc:
            self.stats.reject(str(exc))
            raise

    def _reply(self) -> dict:
        """What the page shows: the target's displacement (m, base frame), the tool's rotation
        (a rotation vector, base frame) and the hand's closure."""
        from scipy.spatial.transform import Rotation

        rotvec = Rotation.from_matrix(self.wrist.R_tool).as_rotvec()
        return {
            "ok": True,
            "target_m": [round(float(x), 4) for x in self.wrist.dp],
            "tool_rotvec": [round(float(x), 4) for x in rotvec],
            "closure": self.closure,
        }

    def _apply(self, kind: str, msg: dict, t_ns: int) -> None:
        raise NotImplementedError

    def _set_speed(self, msg: dict) -> None:
        level = msg.get("speed")
        if level is not None:
            if not isinstance(level, int) or isinstance(level, bool) or not 0 <= level < len(self.cfg.speed_levels):
                raise PacketError(f"out of range: speed = {level!r:.20}: expected 0..{len(self.cfg.speed_levels) - 1}")
            self.speed_level = level

    @property
    def closure(self) -> float:
        return round(float(self.wrist.closure), 4)

    # The loop's side.
    def _advance(self, now_ns: int) -> None:
        """Integrate the held velocities up to now, but never further than ``hold_ns`` past the newest
        message (a closed tab must not keep the target moving)."""
        if self._t_integrated is None or self.last_t_ns is None:
            self._t_integrated = now_ns
            return
        until = min(now_ns, self.last_t_ns + self.hold_ns)
        dt = (until - self._t_integrated) / 1e9
        if dt > 0:
            k = self.cfg.speed_levels[self.speed_level]
            self.wrist.integrate(
                self.move, self.turn, dt, k * self.cfg.speed_m_s, k * math.radians(self.cfg.rot_speed_deg_s)
            )
            self.wrist.closure = float(np.clip(self.wrist.closure + self.grip_rate * self.cfg.closure_per_s * dt, 0, 1))
        self._t_integrated = max(self._t_integrated, until)

    def frames(self) -> tuple[BodyFrame | None, GloveFrame | None]:
        with self._lock:
            if self.last_t_ns is None:
                return None, None
            self._advance(self.clock.now_ns())
            pose = self._xr_pose if self._xr_pose is not None else self.wrist.wrist_pose()
            t = self.last_t_ns
            body = BodyFrame(t, np.zeros((55, 3)), np.zeros(3), self.seq, wrist=pose)
            hand = GloveFrame(t, np.zeros(UDCAP_NUM_VALUES), "right", self.seq, closure=float(self.wrist.closure))
            return body, hand

    def drain_raw(self) -> list[tuple[int, dict]]:
        with self._lock:
            out = list(self._raw)
            self._raw.clear()
        return out

    def restart(self, t0_ns: int) -> None:
        """A new episode: the target back at the start, the hand open, nothing held."""
        with self._lock:
            self.wrist.reset()
            self.move, self.turn, self.grip_rate = np.zeros(3), np.zeros(3), 0.0
            self._t_integrated = None
            self._xr_pose = None

    def close(self) -> None:
        pass


def _loggable(msg: dict) -> dict:
    return {k: v for k, v in msg.items() if isinstance(v, (str, int, float, bool, list)) and k != "token"}


class _BodyView:
    def __init__(self, src: VirtualWristSource):
        self.src = src
        self.stats = src.stats
        self.raw_topic = src.raw_topic

    @property
    def description(self) -> str:
        return self.src.description

    def latest(self) -> BodyFrame | None:
        return self.src.frames()[0]

    def drain_raw(self):
        return self.src.drain_raw()

    def restart(self, t0_ns: int) -> None:
        self.src.restart(t0_ns)

    def close(self) -> None:
        self.src.close()


class _HandView(_BodyView):
    def __init__(self, src: VirtualWristSource):
        super().__init__(src)
        self.stats = StreamStats()  # the messages are counted once, on the body's side

    @property
    def description(self) -> str:
        return f"{self.src.description} (hand closure)"

    def latest(self) -> GloveFrame | None:
        return self.src.frames()[1]


class WebInput(VirtualWristSource):
    """The viewer page's keys, mouse wheel and gamepad (the browser's Gamepad API), as POST /input
    messages: ``{"kind": "keys", "held": [...], "speed": 0..2}``, ``{"kind": "gamepad", "axes":
    [...], "buttons": [...]}`` (button values 0..1, standard mapping), ``{"kind": "wheel", "delta":
    n}`` (closure steps). The page sends keys or pad state 50 times a second while open."""

    kinds = ("keys", "gamepad", "wheel")
    raw_topic = "/input/web"
    description = "viewer page keys / mouse / gamepad"

    def _apply(self, kind: str, msg: dict, t_ns: int) -> None:
        self._set_speed(msg)
        if kind == "keys":
            held = msg.get("held", [])
            names_ok = isinstance(held, list) and all(isinstance(k, str) and len(k) <= 16 for k in held)
            if not names_ok or len(held) > 16:
                raise PacketError(f"bad message: held = {held!r:.60}: expected up to 16 key names")
            for k in held:
                if k in SPEED_KEYS:
                    self.speed_level = SPEED_KEYS[k]
            self.move, self.turn, self.grip_rate = key_axes(held)
        elif kind == "gamepad":
            axes = _numbers("axes", msg.get("axes"), 8, -1.0001, 1.0001, 2)
            buttons = _numbers("buttons", msg.get("buttons", []), 24, 0.0, 1.0)
            self.move, self.turn, closure = pad_axes(axes, buttons, self.cfg.dead_zone)
            self.grip_rate = 0.0
            self.wrist.closure = closure
        else:
            delta = _numbers("delta", [msg.get("delta")], 1, -20.0, 20.0, 1)[0]
            self.wrist.closure = float(np.clip(self.wrist.closure + self.cfg.wheel_step * delta, 0.0, 1.0))


class WebXRInput(VirtualWristSource):
    """A VR controller through WebXR on the viewer page in a headset's browser: ``{"kind": "xr",
    "pos": [x, y, z], "quat": [x, y, z, w], "trigger": 0..1}`` per XR frame, the grip pose in the
    session's local reference space. The pose is the wrist pose (relative position, absolute
    orientation, as the suit's wrist); the trigger is the hand's closure."""

    kinds = ("xr",)
    raw_topic = "/input/webxr"
    description = "VR controller (WebXR on the viewer page)"

    def _apply(self, kind: str, msg: dict, t_ns: int) -> None:
        pos = _numbers("pos", msg.get("pos"), 3, -5.0, 5.0, 3)
        quat = _numbers("quat", msg.get("quat"), 4, -1.0001, 1.0001, 4)
        if abs(np.linalg.norm(quat) - 1.0) > 0.05:
            raise PacketError(f"out of range: quat = {msg.get('quat')!r:.60}: expected a unit quaternion")
        trigger = _numbers("trigger", [msg.get("trigger", 0.0)], 1, 0.0, 1.0, 1)[0]
        pose = xr_to_smplx(pos, quat, self.cfg.xr_grip_to_wrist_rpy_deg)
        if self._xr_pose is not None and self._xr_t_ns is not None and t_ns - self._xr_t_ns < 500_000_000:
            jump = float(np.linalg.norm(pose[:3, 3] - self._xr_pose[:3, 3]))
            if jump > self.cfg.xr_max_jump_m:
                raise PacketError(
                    f"too fast: the controller moved {jump:.2f} m in one message (at most {self.cfg.xr_max_jump_m:g})"
                )
        self._xr_pose, self._xr_t_ns = pose, t_ns
        self.wrist.closure = float(trigger)
