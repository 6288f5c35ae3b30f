"""Arm IK: damped least squares on the tool frame through pinocchio.

Takes any kinematics object with pinocchio ``model``, ``data``, ``ee_frame_id`` and joint limits
(collect.robots.models.ArmKinematics builds one from the project's xArm6 model or a user URDF), so
that teleop never imports a robot driver.
"""

from __future__ import annotations

import numpy as np


class DlsIk:
    """Damped least-squares IK on the tool frame, warm-started at the previous solution.

    Returns the solution and whether it met the tolerance; the caller keeps the last good q when
    it did not (an unreachable target must hold the arm, not make it jump).
    """

    def __init__(
        self,
        kin,
        damping: float = 1e-2,
        max_iters: int = 30,
        pos_tol: float = 1e-3,
        rot_tol: float = 1e-2,
        max_step: float = 0.2,
    ):
        self.kin, self.damping, self.max_iters = kin, damping, max_iters
        self.pos_tol, self.rot_tol, self.max_step = pos_tol, rot_tol, max_step

    def solve(self, position, rotation, q0) -> tuple[np.ndarray, bool, float]:
        import pinocchio as pin

        kin = self.kin
        target = pin.SE3(np.asarray(rotation, float), np.asarray(position, float))
        q = np.clip(np.asarray(q0, float).copy(), kin.lower, kin.upper)
        lam2 = self.damping**2
        err = np.inf
        for _ in range(self.max_iters):
            pin.framesForwardKinematics(kin.model, kin.data, q)
            current = kin.data.oMf[kin.ee_frame_id]
            # Error in the local world-aligned frame: position error in base coordinates.
            e6 = pin.log6(current.actInv(target)).vector
            pos_err = np.linalg.norm(target.translation - current.translation)
            rot_err = np.linalg.norm(e6[3:])
            err = pos_err
            if pos_err < self.pos_tol and rot_err < self.rot_tol:
                return q, True, err
            J = pin.computeFrameJacobian(kin.model, kin.data, q, kin.ee_frame_id, pin.LOCAL)
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e6)
            n = np.linalg.norm(dq)
            if n > self.max_step:
                dq *= self.max_step / n
            q = np.clip(q + dq, kin.lower, kin.upper)
        return q, False, err
