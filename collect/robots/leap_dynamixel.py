"""The LEAP hand over its Dynamixel bus (dynamixel-sdk, protocol 2.0), leap_hand.md.

Start-up per motor: torque off, return delay 0, operating mode 5 (current-based position), the
P / I / D gains and the goal current from the config, torque on. Then one GroupSyncWrite of the 16
goal positions per command and one GroupSyncRead of present current + velocity + position
(address 126, 10 bytes) per state read. Joint order is by name (motor id = URDF joint name
'0'..'15'); the hardware angle is the URDF angle + pi (pi = flat).

A communication error (timeout, bad CRC, a motor's error bit) is retried up to ``retries`` times;
after that the driver stops writing (the motors hold their last goal under torque), keeps the
last good state, and raises ``fault`` so the episode is marked; it never sends a half-written or
guessed command.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from collect.robots.models import LEAP_LOWER, LEAP_UPPER

ADDR_RETURN_DELAY, ADDR_OPERATING_MODE, ADDR_TORQUE = 9, 11, 64
ADDR_D, ADDR_I, ADDR_P = 80, 82, 84
ADDR_GOAL_CURRENT, ADDR_GOAL_POSITION = 102, 116
ADDR_PRESENT_CURRENT, ADDR_PRESENT_VELOCITY, ADDR_PRESENT_POSITION = 126, 128, 132
CURRENT_BASED_POSITION = 5
TICKS_PER_RAD = 4096 / (2 * math.pi)
VELOCITY_UNIT_RAD_S = 0.229 * 2 * math.pi / 60  # 0.229 rpm
SIDE_MOTORS = (0, 4, 8)


class DynamixelError(RuntimeError):
    pass


def to_ticks(q_urdf: np.ndarray) -> np.ndarray:
    return np.clip(np.round((np.asarray(q_urdf, float) + math.pi) * TICKS_PER_RAD), 0, 4095).astype(np.int64)


def from_ticks(ticks: np.ndarray) -> np.ndarray:
    return np.asarray(ticks, float) / TICKS_PER_RAD - math.pi


class LeapDynamixel:
    kind, dof = "leap", 16

    def __init__(
        self,
        port: str,
        baudrate: int = 4_000_000,
        kp: int = 600,
        kp_side: int = 450,
        kd: int = 200,
        kd_side: int = 150,
        ki: int = 0,
        current_limit_ma: float = 350.0,
        retries: int = 3,
        lower=LEAP_LOWER,
        upper=LEAP_UPPER,
        sdk=None,
    ):
        import dynamixel_sdk

        self.sdk = sdk or dynamixel_sdk
        self.port_name, self.baudrate = port, baudrate
        self.gains = (kp, kp_side, kd, kd_side, ki)
        self.current_limit_ma = current_limit_ma
        self.retries = retries
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.ids = list(range(16))
        self.fault = ""  # non-empty: the driver gave up; the episode is marked and the hand holds
        self.error_code: int | None = None  # Dynamixel reports no controller code: the fault's text says why
        self.comm_errors = 0
        self.current_ma = np.zeros(16)
        self.velocity = np.zeros(16)
        self._q = None
        self._lock = threading.Lock()
        self.description = f"LEAP hand on {port} ({baudrate} baud)"

    # -- bus primitives, with bounded retries
    def _check(self, what: str, result, error=0) -> bool:
        sdk = self.sdk
        if result == sdk.COMM_SUCCESS and not error:
            return True
        self.comm_errors += 1
        self.last_error = (
            f"{what}: {self.packet.getTxRxResult(result)}"
            if result != sdk.COMM_SUCCESS
            else f"{what}: motor error {self.packet.getRxPacketError(error)}"
        )
        return False

    def _retried(self, what: str, transfer) -> bool:
        """``transfer()`` -> (comm result, error byte), tried up to ``retries`` more times."""
        return any(self._check(what, *transfer()) for _ in range(self.retries + 1))

    def _write(self, size: int, dxl_id: int, addr: int, value: int) -> None:
        fn = {1: self.packet.write1ByteTxRx, 2: self.packet.write2ByteTxRx, 4: self.packet.write4ByteTxRx}[size]
        if not self._retried(f"motor {dxl_id} write {addr}", lambda: fn(self.port, dxl_id, addr, int(value))):
            raise DynamixelError(self.last_error)

    def _ping(self, dxl_id: int) -> bool:
        # One lost or corrupt reply on a noisy bus must not fail start-up: pings retry like reads.
        return self._retried(f"motor {dxl_id} ping", lambda: (self.packet.ping(self.port, dxl_id)[1], 0))

    def connect(self) -> None:
        sdk = self.sdk
        self.port = sdk.PortHandler(self.port_name)
        try:
            opened = self.port.openPort()
        except Exception as exc:  # serial.SerialException for a missing device
            raise DynamixelError(f"cannot open {self.port_name}: {exc}") from None
        if not opened or not self.port.setBaudRate(self.baudrate):
            raise DynamixelError(f"cannot open {self.port_name} at {self.baudrate} baud")
        self.packet = sdk.PacketHandler(2.0)
        missing = [i for i in self.ids if not self._ping(i)]
        if missing:
            self.port.closePort()
            raise DynamixelError(
                f"{self.port_name}: no reply from motor(s) {missing} (power, cabling, ids, baud rate?)"
            )
        kp, kp_side, kd, kd_side, ki = self.gains
        for i in self.ids:
            side = i in SIDE_MOTORS
            self._write(1, i, ADDR_TORQUE, 0)  # the mode can only change with torque off
            self._write(1, i, ADDR_RETURN_DELAY, 0)
            self._write(1, i, ADDR_OPERATING_MODE, CURRENT_BASED_POSITION)
            self._write(2, i, ADDR_P, kp_side if side else kp)
            self._write(2, i, ADDR_I, ki)
            self._write(2, i, ADDR_D, kd_side if side else kd)
            self._write(2, i, ADDR_GOAL_CURRENT, int(round(self.current_limit_ma)))
            self._write(1, i, ADDR_TORQUE, 1)
        self.sync_write = sdk.GroupSyncWrite(self.port, self.packet, ADDR_GOAL_POSITION, 4)
        self.sync_read = sdk.GroupSyncRead(self.port, self.packet, ADDR_PRESENT_CURRENT, 10)
        for i in self.ids:
            self.sync_read.addParam(i)
        self._q = self._read_bus()
        if self._q is None:
            raise DynamixelError(f"{self.port_name}: the first state read failed ({self.last_error})")

    def _read_bus(self) -> np.ndarray | None:
        for _ in range(self.retries + 1):
            result = self.sync_read.txRxPacket()
            if not self._check("sync read", result):
                continue
            if not all(self.sync_read.isAvailable(i, ADDR_PRESENT_CURRENT, 10) for i in self.ids):
                self.comm_errors += 1
                self.last_error = "sync read: incomplete reply"
                continue
            pos = np.array([self.sync_read.getData(i, ADDR_PRESENT_POSITION, 4) for i in self.ids], np.int64)
            vel = np.array([self.sync_read.getData(i, ADDR_PRESENT_VELOCITY, 4) for i in self.ids], np.int64)
            cur = np.array([self.sync_read.getData(i, ADDR_PRESENT_CURRENT, 2) for i in self.ids], np.int64)
            pos = np.where(pos >= 1 << 31, pos - (1 << 32), pos)  # signed 32 bit
            vel = np.where(vel >= 1 << 31, vel - (1 << 32), vel)
            cur = np.where(cur >= 1 << 15, cur - (1 << 16), cur)
            self.velocity = vel * VELOCITY_UNIT_RAD_S
            self.current_ma = cur.astype(float)
            return from_ticks(pos)
        return None

    def read_q(self) -> np.ndarray:
        with self._lock:
            if not self.fault:
                q = self._read_bus()
                if q is None:
                    self.fault = f"LEAP hand: {self.last_error} after {self.retries} retries; holding"
                else:
                    self._q = q
            return self._q.copy()

    def send_q(self, q) -> np.ndarray:
        """Goal positions for all 16 motors in one sync write (clipped to the joint limits)."""
        q = np.clip(np.asarray(q, float), self.lower, self.upper)
        with self._lock:
            if self.fault:
                return self._q.copy()  # gave up: the motors hold their last goal
            ticks = to_ticks(q)
            self.sync_write.clearParam()
            for i, t in zip(self.ids, ticks):
                self.sync_write.addParam(i, int(t).to_bytes(4, "little"))
            if self._retried("sync write", lambda: (self.sync_write.txPacket(), 0)):
                return from_ticks(ticks)
            self.fault = f"LEAP hand: {self.last_error} after {self.retries} retries; holding"
            return self._q.copy()

    def hold(self) -> None:
        pass  # current-based position mode holds the last goal

    def close(self) -> None:
        port = getattr(self, "port", None)
        if port is not None:
            try:
                for i in self.ids:
                    self.packet.write1ByteTxRx(port, i, ADDR_TORQUE, 0)
            finally:
                port.closePort()
