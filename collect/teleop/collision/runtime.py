"""The hand's collision-avoiding retargeting step: glove map -> CPN -> (predicted colliding) CCN.

This shapes the target; the exact check comes after the joint filter, in the safety chain
(``HoldIfUnsafe`` with the hand model's coal check and a bisection fallback), so that what is sent
is always a configuration the exact check accepts, within the velocity limits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from collect.teleop.collision.nets import CollisionNets

# The shipped weights for the project's LEAP model, written by `collect train-collision train`.
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "leap_right.pt"


class CollisionCorrector:
    def __init__(self, nets: CollisionNets):
        self.nets = nets
        self.predicted = 0
        self.calls = 0

    @classmethod
    def load(cls, path: str | Path) -> "CollisionCorrector":
        return cls(CollisionNets.load(path))

    def __call__(self, q: np.ndarray) -> np.ndarray:
        self.calls += 1
        if not self.nets.predicts_collision(q):
            return q
        self.predicted += 1
        return self.nets.correct(q)
