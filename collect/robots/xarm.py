"""The UFactory xArm6 through xarm-python-sdk (`xarm.wrapper.XArmAPI`), xarm6.md.

Start: the API object is made with ``do_not_open=True`` so that the error / state / connection
callbacks are registered before it connects; then motion enable, servo mode 1, state 0.
Streaming (teleop and the align planner's trajectories alike, sampled at the control rate):
``set_servo_angle_j`` in radians, never faster than 250 Hz (the controller drops faster commands),
each command clipped to the joint limits and to one control period of the velocity limit, and
shortened so that the tool moves at most 10 mm per command (servo mode's rule).
The SDK call runs in a sender thread that always takes the newest command: the known occasional
~190 ms block of ``set_servo_angle_j`` (SDK issue 154) delays that thread, never the control loop;
such blocks are counted. An error from the controller (callback or return code) stops streaming,
sets ``fault`` with the code's meaning (the loop ends the episode as aborted and logs it) and
needs ``recover()``: clean_error, clean_warn, motion_enable, mode 1, state 0.
"""

from __future__ import annotations

import threading
import time

import numpy as np

# Controller error codes (xarm6.md), for the log and the status line.
ERROR_MEANINGS = {
    1: "emergency stop (button)",
    2: "emergency stop (IO)",
    3: "emergency stop (three-state switch)",
    10: "servo error",
    11: "servo error (joint 1)",
    12: "servo error (joint 2)",
    13: "servo error (joint 3)",
    14: "servo error (joint 4)",
    15: "servo error (joint 5)",
    16: "servo error (joint 6)",
    17: "servo error (joint 7)",
    22: "self-collision",
    23: "joint limit",
    24: "speed limit",
    31: "collision (abnormal current)",
    35: "safety boundary",
    40: "no IK solution",
}
RETURN_CODES = {
    -9: "emergency stop",
    -7: "joint limit",
    -6: "Cartesian limit",
    1: "uncleared error",
    2: "uncleared warning",
    9: "not ready",
}
SERVO_MODE = 1
MAX_SERVO_HZ = 250.0
MAX_STEP_M = 0.010
SLOW_CALL_S = 0.05


def error_meaning(code: int) -> str:
    return ERROR_MEANINGS.get(int(code), "see the xArm manual")


class XArmError(RuntimeError):
    pass


def _default_api(ip: str):
    from xarm.wrapper import XArmAPI

    return XArmAPI(ip, do_not_open=True, is_radian=True)


class XArmDriver:
    def __init__(
        self,
        ip: str,
        kin,
        velocity_limit: float,
        rate_hz: float,
        clock,
        api_factory=None,
        max_step_m: float = MAX_STEP_M,
    ):
        if not ip:
            raise XArmError("arm.ip is empty: the xArm driver needs the controller's address")
        self.ip, self.kin, self.clock = ip, kin, clock
        self.joint_names = kin.joint_names
        self.lower, self.upper = np.asarray(kin.lower, float), np.asarray(kin.upper, float)
        self.rate_hz = min(float(rate_hz), MAX_SERVO_HZ)
        self.min_period_ns = int(1e9 / MAX_SERVO_HZ)
        self.max_dq = velocity_limit / self.rate_hz
        self.max_step_m = max_step_m
        self.api_factory = api_factory or _default_api
        self.api = None
        self.fault = ""
        self.error_code = 0
        self.warn_code = 0
        self.slow_calls = 0
        self.sent = 0
        self.skipped_rate = 0
        self._last_cmd: np.ndarray | None = None
        self._last_send_ns: int | None = None
        self._q = None
        self._slot: np.ndarray | None = None
        self._slot_event = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._sender: threading.Thread | None = None
        self.description = f"xArm at {ip}"

    # -- SDK callbacks (SDK threads)
    def _on_error_warn(self, item: dict) -> None:
        code, warn = int(item.get("error_code", 0) or 0), int(item.get("warn_code", 0) or 0)
        self.warn_code = warn
        if code:
            self._set_fault(code, f"xArm error C{code}: {error_meaning(code)}")

    def _on_connect(self, item: dict) -> None:
        if not item.get("connected", True):
            self._set_fault(-1, "xArm connection lost")

    def _on_state(self, item: dict) -> None:
        self.state = item.get("state")

    def _set_fault(self, code: int, text: str) -> None:
        with self._lock:
            if not self.fault:
                self.fault, self.error_code = text, code
            self._slot = None

    def _call(self, what: str, fn, *args, **kw):
        code = fn(*args, **kw)
        code = code[0] if isinstance(code, (tuple, list)) else code
        if code not in (0, None):
            raise XArmError(f"{what} returned {code} ({RETURN_CODES.get(code, 'see the SDK docs')})")
        return code

    def connect(self) -> None:
        api = self.api = self.api_factory(self.ip)
        # Callbacks first: an error raised while connecting must not be missed.
        api.register_error_warn_changed_callback(self._on_error_warn)
        api.register_connect_changed_callback(self._on_connect)
        api.register_state_changed_callback(self._on_state)
        try:
            api.connect()
        except Exception as exc:  # the SDK raises a bare Exception('connect socket failed')
            raise XArmError(f"no xArm controller answers at {self.ip} ({exc})") from None
        if not getattr(api, "connected", False):
            raise XArmError(f"no xArm controller answers at {self.ip}")
        if getattr(api, "error_code", 0):
            code = api.error_code
            raise XArmError(
                f"the xArm reports error C{code} ({error_meaning(code)}): clear it on the "
                "controller (or `recover`) before a session"
            )
        self._start_streaming()
        code, q = api.get_servo_angle(is_radian=True)
        if code != 0:
            raise XArmError(f"get_servo_angle returned {code}")
        self._q = np.asarray(q[:6], float)
        self._last_cmd = self._q.copy()
        self._stop.clear()
        self._sender = threading.Thread(target=self._send_loop, name="xarm-sender", daemon=True)
        self._sender.start()

    def _start_streaming(self) -> None:
        api = self.api
        self._call("motion_enable", api.motion_enable, enable=True)
        self._call("set_mode", api.set_mode, SERVO_MODE)
        self._call("set_state", api.set_state, 0)

    # -- the control loop's side: never blocks on the SDK
    def read_q(self) -> np.ndarray:
        with self._lock:
            return self._q.copy()

    def _limit_cartesian_step(self, q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
        p0, _ = self.kin.fk(q_from)
        p1, _ = self.kin.fk(q_to)
        if np.linalg.norm(p1 - p0) <= self.max_step_m:
            return q_to
        lo, hi = 0.0, 1.0  # the longest step along the way whose tool motion is within the limit
        for _ in range(12):
            mid = (lo + hi) / 2
            p, _ = self.kin.fk(q_from + mid * (q_to - q_from))
            lo, hi = (mid, hi) if np.linalg.norm(p - p0) <= self.max_step_m else (lo, mid)
        return q_from + lo * (q_to - q_from)

    def send_q(self, q) -> np.ndarray:
        """Queue a servo command (clipped: limits, velocity, 10 mm); returns what will be sent."""
        with self._lock:
            if self.fault:
                return self._last_cmd.copy()
            now = self.clock.now_ns()
            if self._last_send_ns is not None and now - self._last_send_ns < self.min_period_ns:
                self.skipped_rate += 1  # above 250 Hz the controller would drop it anyway
                return self._last_cmd.copy()
            last = self._last_cmd
        q = np.clip(np.asarray(q, float), self.lower, self.upper)
        q = last + np.clip(q - last, -self.max_dq, self.max_dq)
        q = self._limit_cartesian_step(last, q)
        with self._lock:
            if self.fault:
                return self._last_cmd.copy()
            self._last_cmd, self._last_send_ns = q.copy(), now
            self._slot = q.copy()
        self._slot_event.set()
        return q

    def hold(self) -> None:
        with self._lock:
            self._slot = None  # servo mode holds the last command it received

    def _send_loop(self) -> None:
        while not self._stop.is_set():
            if not self._slot_event.wait(0.05):
                self._refresh_state()
                continue
            self._slot_event.clear()
            with self._lock:
                q, self._slot = self._slot, None
            if q is None:
                continue
            t0 = time.monotonic()
            try:
                code = self.api.set_servo_angle_j(q.tolist(), is_radian=True)
            except Exception as exc:  # the SDK raises on a dead socket
                self._set_fault(-1, f"xArm: set_servo_angle_j failed ({exc})")
                continue
            if time.monotonic() - t0 > SLOW_CALL_S:
                self.slow_calls += 1
            code = code[0] if isinstance(code, (tuple, list)) else code
            if code not in (0, None):
                self._set_fault(
                    int(code), f"xArm: set_servo_angle_j returned {code} ({RETURN_CODES.get(code, 'see the SDK docs')})"
                )
                continue
            self.sent += 1
            self._refresh_state()

    def _refresh_state(self) -> None:
        try:
            code, q = self.api.get_servo_angle(is_radian=True)
        except Exception:
            return
        if code == 0 and q is not None:
            with self._lock:
                self._q = np.asarray(q[:6], float)

    # -- safety
    def emergency_stop(self) -> None:
        self._set_fault(-9, "emergency stop (software)")
        if self.api is not None:
            self.api.emergency_stop()

    def recover(self) -> None:
        """The documented recovery after an error or an e-stop: clear, enable, servo mode, ready."""
        api = self.api
        self._call("clean_error", api.clean_error)
        self._call("clean_warn", api.clean_warn)
        self._start_streaming()
        with self._lock:
            self.fault, self.error_code = "", 0
            self._last_cmd = self._q.copy()
            self._last_send_ns = None

    def close(self) -> None:
        self._stop.set()
        self._slot_event.set()
        if self._sender is not None:
            self._sender.join(timeout=1.0)
        if self.api is not None:
            try:
                self.api.set_state(4)  # stop
            finally:
                self.api.disconnect()


class XArmGripper:
    """The xArm gripper (0 closed .. 850 open) as a 1-DoF end effector q in [0, 1] (1 = closed)."""

    kind, dof = "gripper", 1
    fault, error_code = "", None  # its faults are the arm controller's, reported by the arm

    def __init__(self, arm: XArmDriver, speed: int = 5000):
        self.arm, self.speed = arm, speed
        self._q = np.zeros(1)
        self.description = "xArm gripper"

    def connect(self) -> None:
        api = self.arm.api
        self.arm._call("set_gripper_enable", api.set_gripper_enable, True)
        self.arm._call("set_gripper_mode", api.set_gripper_mode, 0)

    def send_q(self, q) -> np.ndarray:
        q = np.clip(np.asarray(q, float).reshape(1), 0.0, 1.0)
        if self.arm.fault:
            return self._q.copy()
        pos = int(round(850 * (1.0 - q[0])))
        self.arm.api.set_gripper_position(pos, wait=False, speed=self.speed)
        self._q = q
        return q

    def hold(self) -> None:
        pass  # the gripper stops at the last commanded opening; nothing new is sent

    def read_q(self) -> np.ndarray:
        code, pos = self.arm.api.get_gripper_position()
        if code == 0 and pos is not None:
            self._q = np.array([np.clip(1.0 - float(pos) / 850.0, 0.0, 1.0)])
        return self._q.copy()

    def close(self) -> None:
        pass


class XArmVacuum:
    """The xArm vacuum gripper: q >= 0.5 turns suction on."""

    kind, dof = "vacuum", 1
    fault, error_code = "", None  # its faults are the arm controller's, reported by the arm

    def __init__(self, arm: XArmDriver):
        self.arm = arm
        self._on = False
        self.description = "xArm vacuum gripper"

    def connect(self) -> None:
        pass

    def send_q(self, q) -> np.ndarray:
        on = bool(np.asarray(q, float).reshape(-1)[0] >= 0.5)
        if on != self._on and not self.arm.fault:
            self.arm.api.set_vacuum_gripper(on)
            self._on = on
        return np.array([1.0 if self._on else 0.0])

    def hold(self) -> None:
        pass  # suction stays as it is: turning it off would drop what the cup holds

    def read_q(self) -> np.ndarray:
        return np.array([1.0 if self._on else 0.0])

    def close(self) -> None:
        if self._on and self.arm.api is not None:
            self.arm.api.set_vacuum_gripper(False)  # never leave suction on
