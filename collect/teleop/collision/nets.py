"""The collision prediction network (CPN) and correction network (CCN), and their batch-1 runtime.

CPN: q (16, normalised to [-1, 1] by the joint limits) -> per-link collision logits (17).
CCN: q -> q_hat = clip(q + residual(q)), trained to move colliding hands to the nearest
     collision-free one (L = alpha * MSE(q_hat, q) + beta * mean CPN(q_hat), CPN frozen).

Training uses torch; the control loop runs the same weights in numpy, which at batch 1 is several
times faster than a torch call (measured by the retarget benchmark).
"""

from __future__ import annotations

import numpy as np


def build_mlp(n_in: int, n_out: int, hidden: int, layers: int):
    import torch.nn as nn

    mods, d = [], n_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.SiLU()]
        d = hidden
    mods.append(nn.Linear(d, n_out))
    return nn.Sequential(*mods)


class Normaliser:
    def __init__(self, lower, upper):
        self.lower, self.upper = np.asarray(lower, np.float32), np.asarray(upper, np.float32)
        self.mid = (self.lower + self.upper) / 2
        self.half = (self.upper - self.lower) / 2

    def to_unit(self, q):
        return (q - self.mid) / self.half

    def from_unit(self, u):
        return u * self.half + self.mid


class NumpyMLP:
    """The torch MLP's weights, evaluated with numpy (SiLU hidden layers, linear output), in
    float32 as trained: at batch 1 that is 1.7x faster than float64 here (20 vs 34 us)."""

    def __init__(self, state_dict: dict):
        keys = sorted({k.rsplit(".", 1)[0] for k in state_dict}, key=lambda k: int(k))
        self.W = [np.ascontiguousarray(state_dict[f"{k}.weight"].T, dtype=np.float32) for k in keys]
        self.b = [np.asarray(state_dict[f"{k}.bias"], dtype=np.float32) for k in keys]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = np.asarray(x, np.float32)
        for W, b in zip(self.W[:-1], self.b[:-1]):
            h = h @ W + b
            h = h / (1.0 + np.exp(np.minimum(-h, 80.0)))  # SiLU (exp capped: no float32 overflow)
        return h @ self.W[-1] + self.b[-1]


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(np.minimum(-x, 80.0)))


class CollisionNets:
    """CPN + CCN at runtime (numpy), from a weights file written by the trainer."""

    def __init__(self, payload: dict):
        self.meta = payload["meta"]
        self.norm = Normaliser(self.meta["lower"], self.meta["upper"])
        self.cpn = NumpyMLP({k: v.numpy() for k, v in payload["cpn"].items()})
        self.ccn = NumpyMLP({k: v.numpy() for k, v in payload["ccn"].items()})
        self.threshold = float(self.meta.get("threshold", 0.5))
        self.max_steps = int(self.meta.get("ccn_steps", 1))
        self.links = list(self.meta["links"])

    @classmethod
    def load(cls, path) -> "CollisionNets":
        import torch

        return cls(torch.load(path, map_location="cpu", weights_only=True))

    def link_probabilities(self, q: np.ndarray) -> np.ndarray:
        return sigmoid(self.cpn(self.norm.to_unit(np.asarray(q, np.float32))))

    def predicts_collision(self, q: np.ndarray) -> bool:
        return bool(np.max(self.link_probabilities(q)) > self.threshold)

    def correct(self, q: np.ndarray, max_steps: int | None = None) -> np.ndarray:
        """CCN, applied again (up to ``max_steps`` in all) while the CPN still predicts a collision:
        each step is a small learned move toward free space, so a few of them approach the nearest
        free configuration instead of one large jump."""
        steps = self.max_steps if max_steps is None else max_steps
        u = self.norm.to_unit(np.asarray(q, np.float32))
        for k in range(steps):
            u = np.clip(u + self.ccn(u), -1.0, 1.0)
            if k + 1 < steps and np.max(sigmoid(self.cpn(u))) <= self.threshold:
                break
        return self.norm.from_unit(u).astype(np.float64)
