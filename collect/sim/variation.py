"""Each episode's start: the objects' poses drawn from the task's ranges, seeded, so that two
episodes of a session start apart and the same seed starts the same way."""

from __future__ import annotations

import hashlib

import numpy as np

from collect.sim.physics import Placed, nominal


def episode_seed(base: int, session: str, task: str, index: int) -> int:
    """A seed from the rig's base seed, the session, the task and the episode's index (stable
    across runs and machines, unlike Python's hash)."""
    digest = hashlib.sha256(f"{base}/{session}/{task}/{index}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def draw_placements(objects, seed: int) -> dict[str, Placed]:
    """Every object's start pose: nominal plus a uniform draw within its ranges."""
    rng = np.random.default_rng(seed)
    out = {}
    for ob in objects:
        p = nominal(ob)
        dx, dy = (rng.uniform(-r, r) if r > 0 else 0.0 for r in ob.randomize_xy_m)
        dyaw = rng.uniform(-ob.randomize_yaw_deg, ob.randomize_yaw_deg) if ob.randomize_yaw_deg > 0 else 0.0
        out[ob.name] = Placed(ob.name, (p.position_m[0] + dx, p.position_m[1] + dy, p.position_m[2]), p.yaw_deg + dyaw)
    return out


def object_offsets(objects, placed: dict[str, Placed]) -> dict[str, np.ndarray]:
    """Each object's drawn displacement from its nominal pose (what relative keyframes add)."""
    out = {}
    for ob in objects:
        if ob.name in placed:
            out[ob.name] = np.asarray(placed[ob.name].position_m) - np.asarray(ob.position_m)
    return out


def operator_errors(objects, seed: int, sigma_m: float) -> dict[str, np.ndarray]:
    """The scripted operator's misjudgement of where each object is this episode (m): normal, ``sigma_m``
    across the table and half that in height (the table is a reference). Its own random stream: the
    same seed places the objects the same way whatever the error."""
    rng = np.random.default_rng([seed, 1])
    scale = np.array([sigma_m, sigma_m, sigma_m / 2])
    return {ob.name: rng.normal(0.0, 1.0, 3) * scale if sigma_m > 0 else np.zeros(3) for ob in objects}
