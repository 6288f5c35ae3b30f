"""Simulated twins of the arm and the end effector.

``PhysicsArm`` / ``PhysicsEndEffector`` (the default sim rig): the joints of the MuJoCo world
(collect/sim/physics.py), servoed by its position actuators, so the measured state lags the
command as a real servo's does. ``SimArm`` / ``SimEndEffector`` (``[sim] physics = false``):
kinematic joints that follow the newest command under per-joint velocity limits. Both run on the
rig clock, so a ``--speed`` run moves the same as a real-time one."""

from __future__ import annotations

import threading

import numpy as np


class SimJoints:
    def __init__(self, names, q0, lower, upper, velocity_limit, clock):
        self.joint_names = tuple(names)
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self._q = np.clip(np.asarray(q0, float).copy(), self.lower, self.upper)
        self._target = self._q.copy()
        self._vmax = np.broadcast_to(np.asarray(velocity_limit, float), self._q.shape).copy()
        self._clock = clock
        self._t = clock.now_ns()
        self._lock = threading.Lock()  # cameras read q from their own threads
        self.commands_received = 0
        self.fault, self.error_code = "", None  # a simulated joint never faults

    def _advance(self):
        now = self._clock.now_ns()
        dt = max(0.0, (now - self._t) / 1e9)
        self._t = now
        step = np.clip(self._target - self._q, -self._vmax * dt, self._vmax * dt)
        self._q = self._q + step

    def connect(self) -> None:
        pass

    def read_q(self) -> np.ndarray:
        with self._lock:
            self._advance()
            return self._q.copy()

    def send_q(self, q) -> np.ndarray:
        q = np.clip(np.asarray(q, float), self.lower, self.upper)
        with self._lock:
            self._advance()
            self._target = q.copy()
            self.commands_received += 1
        return q

    def hold(self) -> None:
        with self._lock:
            self._advance()
            self._target = self._q.copy()

    def teleport(self, q) -> None:
        """Reset the simulated joints (episode reset on the sim rig)."""
        with self._lock:
            self._q = np.clip(np.asarray(q, float), self.lower, self.upper)
            self._target = self._q.copy()
            self._t = self._clock.now_ns()

    def close(self) -> None:
        pass


class SimArm(SimJoints):
    pass


class SimEndEffector(SimJoints):
    def __init__(self, kind, dof, q0, lower, upper, velocity_limit, clock):
        super().__init__([str(i) for i in range(dof)], q0, lower, upper, velocity_limit, clock)
        self.kind, self.dof = kind, dof


class PhysicsArm:
    """The arm of the physics world: commands set its servos' targets, reads are the simulated joints."""

    def __init__(self, world, names, lower, upper):
        self.world, self.joint_names = world, tuple(names)
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.commands_received = 0
        self.fault, self.error_code = "", None

    def connect(self) -> None:
        pass

    def read_q(self) -> np.ndarray:
        return self.world.arm_q()

    def send_q(self, q) -> np.ndarray:
        q = np.clip(np.asarray(q, float), self.lower, self.upper)
        self.world.command(arm_q=q)
        self.commands_received += 1
        return q

    def hold(self) -> None:
        self.world.command(arm_q=self.world.arm_q())

    def close(self) -> None:
        pass


class PhysicsEndEffector:
    """The hand, gripper or vacuum cup of the physics world (q as the adapters give it)."""

    def __init__(self, world, kind: str, dof: int, lower, upper):
        self.world, self.kind, self.dof = world, kind, dof
        self.joint_names = tuple(str(i) for i in range(dof))
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.commands_received = 0
        self.fault, self.error_code = "", None
        self._last = np.zeros(dof)

    def connect(self) -> None:
        pass

    def read_q(self) -> np.ndarray:
        return self.world.ee_q()

    def send_q(self, q) -> np.ndarray:
        q = np.clip(np.asarray(q, float).reshape(self.dof), self.lower, self.upper)
        self.world.command(ee_q=q)
        self._last = q
        self.commands_received += 1
        return q

    def hold(self) -> None:
        if self.kind == "leap":  # the fingers stay where they are (a vacuum keeps its suction)
            self.world.command(ee_q=self.world.ee_q())

    def close(self) -> None:
        pass
