"""The teleop step: body frame -> wrist pose -> arm IK, glove frame -> end-effector joints.

Pure apart from the IK warm start and the wrist anchor; no robot is touched here. The caller
(the episode loop) decides where the targets go: the real robot (TELEOP), the virtual one
(PREVIEW), or nowhere (ALIGN).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from collect.messages import BodyFrame, GloveFrame
from collect.teleop.ik import DlsIk
from collect.teleop.skeleton import Skeleton
from collect.teleop.wrist import WristMapper


@dataclass
class Targets:
    arm_q: np.ndarray
    ee_q: np.ndarray
    ee_pos: np.ndarray
    ee_rot: np.ndarray
    wrist_pos: np.ndarray
    ik_ok: bool
    ik_err_m: float


class TeleopPipeline:
    def __init__(self, skeleton: Skeleton, mapper: WristMapper, kin, adapter, side: str = "right", corrector=None):
        self.skeleton, self.mapper, self.kin, self.adapter = skeleton, mapper, kin, adapter
        # CPN -> CCN on the mapped hand q (the exact check comes later): called per frame, forget() per episode
        self.corrector = corrector
        self.ik = DlsIk(kin)
        self.wrist_joint = f"{side}_wrist"
        self.ik_failures = 0
        self.last_ee_q = adapter.open_q.copy()

    def reset(self) -> None:
        """A new episode: the wrist's anchors and the hand corrector's memory of the last frame's
        correction go (the pipeline lives across episodes)."""
        self.mapper.reset()
        if self.corrector is not None:
            self.corrector.forget()

    def wrist_pose(self, body: BodyFrame) -> tuple[np.ndarray, np.ndarray]:
        if body.wrist is not None:  # a tracked wrist (keys, gamepad, VR controller)
            return body.wrist[:3, 3], body.wrist[:3, :3]
        return self.skeleton.joint_pose(body.local_rotvec, body.root_trans, self.wrist_joint)

    def anchor(self, body: BodyFrame, arm_q: np.ndarray) -> None:
        """p_w(0) <- the operator's wrist now, p_e(0) <- the robot's tool now."""
        p_w, _ = self.wrist_pose(body)
        p_e, _ = self.kin.fk(arm_q)
        self.mapper.anchor(p_w, p_e)

    def step(self, body: BodyFrame, glove: GloveFrame | None, q_seed: np.ndarray) -> Targets:
        p_w, R_w = self.wrist_pose(body)
        p_e, R_e = self.mapper.map(p_w, R_w, body.t_ns)
        q, ok, err = self.ik.solve(p_e, R_e, q_seed)
        if not ok:
            # Unreachable: keep the last safe q instead of jumping to a partial solution.
            self.ik_failures += 1
            q = np.asarray(q_seed, float).copy()
        if glove is not None:
            if glove.closure is not None:
                q_hand = self.adapter.from_closure(glove.closure)
            else:
                q_hand = self.adapter(glove.values_deg)
            self.last_ee_q = self.corrector(q_hand) if self.corrector is not None else q_hand
        return Targets(q, self.last_ee_q.copy(), p_e, R_e, p_w, ok, err)
