"""Small interfaces every arm and end-effector driver implements, real or simulated.

Modelled on LeRobot's Robot base and GELLO's Protocols: ``send`` returns the command actually
sent (after the driver's own clipping), ``read`` returns the measured state. The safety filter
in collect/teleop/safety.py runs before ``send``; drivers clip again to their own limits.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Arm(Protocol):
    joint_names: tuple[str, ...]
    fault: str  # non-empty once the driver gave up (controller error, e-stop, lost link): the loop aborts
    error_code: int | None  # the controller's code for the fault, where it has one

    def connect(self) -> None: ...

    def read_q(self) -> np.ndarray: ...

    def send_q(self, q: np.ndarray) -> np.ndarray: ...

    def hold(self) -> None:
        """Stop where the arm is (stall, error, preview)."""

    def close(self) -> None: ...


@runtime_checkable
class EndEffector(Protocol):
    kind: str
    dof: int
    fault: str  # as the arm's: non-empty once the driver gave up (a bus that stopped answering)
    error_code: int | None

    def connect(self) -> None: ...

    def read_q(self) -> np.ndarray: ...

    def send_q(self, q: np.ndarray) -> np.ndarray: ...

    def hold(self) -> None:
        """Keep the last command (stall, error, abort); a vacuum keeps its suction."""

    def close(self) -> None: ...
