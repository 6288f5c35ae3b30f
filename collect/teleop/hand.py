"""Glove -> end-effector joint targets.

LEAP: per-joint linear map q_r[i] = s_i (q_g[k_i] - b_i) r_i, clipped to the joint's limits, with
k_i, s_i, b_i, r_i in one TOML file per glove-hand pair (collect/teleop/maps/). Gripper: one glove
value mapped linearly to the opening. Vacuum: the same value with a threshold and hysteresis.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

MAPS_DIR = Path(__file__).resolve().parent / "maps"


def read_map(name_or_path: str, what: str) -> tuple[Path, dict]:
    """A map file by name (collect/teleop/maps/NAME.toml) or path, parsed; ValueError naming it."""
    path = Path(name_or_path)
    if not path.suffix:
        path = MAPS_DIR / f"{name_or_path}.toml"
    try:
        return path, tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: {what} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: <syntax> = {exc}: expected valid TOML") from None


@dataclass
class JointMap:
    source: np.ndarray  # k_i: glove value index
    scale: np.ndarray  # s_i
    bias: np.ndarray  # b_i (deg)
    sign: np.ndarray  # r_i (+1 / -1)
    lower: np.ndarray
    upper: np.ndarray
    names: tuple[str, ...]

    @classmethod
    def load(cls, name_or_path: str, lower, upper) -> JointMap:
        path, data = read_map(name_or_path, "glove map")
        joints = data.get("joint")
        if not isinstance(joints, list) or len(joints) != len(lower):
            raise ValueError(
                f"{path}: joint = {len(joints) if isinstance(joints, list) else joints!r}:"
                f" expected {len(lower)} [[joint]] tables"
            )
        rows = []
        for i, j in enumerate(joints):
            try:
                k, s, b, r = int(j["glove"]), float(j["scale"]), float(j.get("bias", 0.0)), float(j.get("sign", 1.0))
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"{path}: joint[{i}] = {j!r}: expected glove (int), scale, bias, sign") from None
            if not 0 <= k < 28 or r not in (1.0, -1.0):
                raise ValueError(f"{path}: joint[{i}] = {j!r}: expected glove in 0..27 and sign +-1")
            rows.append((k, s, b, r, str(j.get("name", i))))
        k, s, b, r, names = zip(*rows)
        return cls(
            np.array(k),
            np.array(s),
            np.array(b),
            np.array(r),
            np.asarray(lower, float),
            np.asarray(upper, float),
            tuple(names),
        )

    def __call__(self, glove_deg: np.ndarray) -> np.ndarray:
        q = self.scale * (np.asarray(glove_deg, float)[self.source] - self.bias) * self.sign
        return np.clip(q, self.lower, self.upper)

    def calibrated(self, glove_min: np.ndarray, glove_max: np.ndarray, min_range_deg: float = 5.0) -> JointMap:
        """Range alignment: a map whose glove min/max (per used value) meet the joint min/max.

        With r = +1 the glove's min goes to the joint's min; with r = -1 to its max. A value that
        hardly moved during calibration (range < ``min_range_deg``) keeps its old scale and bias,
        and is reported, rather than being stretched into a hair trigger.
        """
        gmin = np.asarray(glove_min, float)[self.source]
        gmax = np.asarray(glove_max, float)[self.source]
        span = gmax - gmin
        ok = span >= min_range_deg
        s = np.where(ok, (self.upper - self.lower) / np.where(ok, span, 1.0), self.scale)
        b = np.where(self.sign > 0, gmin - self.lower / s, gmin + self.upper / s)
        b = np.where(ok, b, self.bias)
        return JointMap(self.source.copy(), s, b, self.sign.copy(), self.lower, self.upper, self.names), ~ok

    def to_toml(self, header: str = "") -> str:
        lines = [f"# {ln}" for ln in header.splitlines()] + [""]
        for i in range(len(self.source)):
            lines += [
                "[[joint]]",
                f"name = {json.dumps(self.names[i])}",
                f"glove = {int(self.source[i])}",
                f"scale = {float(self.scale[i])!r}",
                f"bias = {float(self.bias[i])!r}",
                f"sign = {int(self.sign[i])}",
                "",
            ]
        return "\n".join(lines)


class EndEffectorAdapter(Protocol):
    """Glove values (degrees) -> the end effector's joint targets, within its limits."""

    kind: str  # leap | gripper | vacuum
    dof: int
    lower: np.ndarray
    upper: np.ndarray
    open_q: np.ndarray  # the end effector open (episode start, reset)

    def __call__(self, glove_deg: np.ndarray) -> np.ndarray: ...

    def from_closure(self, closure: float) -> np.ndarray:
        """One closure value 0 (open) .. 1 (closed), from keys, a trigger or a VR controller."""


def load_grasp_synergy(name_or_path: str, lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """(open q, closed q) of a grasp synergy map (collect/teleop/maps/, [[joint]] open / closed, rad),
    each clipped to the joint limits."""
    path, data = read_map(name_or_path, "grasp map")
    joints = data.get("joint")
    if not isinstance(joints, list) or len(joints) != len(lower):
        raise ValueError(f"{path}: joint: expected {len(lower)} [[joint]] tables with open and closed (rad)")
    try:
        q = np.array([[float(j["open"]), float(j["closed"])] for j in joints])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: joint: expected open and closed (rad) in every [[joint]]") from None
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{path}: joint: open and closed must be finite")
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    return np.clip(q[:, 0], lo, hi), np.clip(q[:, 1], lo, hi)


class LeapAdapter:
    kind = "leap"
    dof = 16

    def __init__(self, glove_map: str, lower, upper, grasp_map: str = "leap_grasp"):
        self.map = JointMap.load(glove_map, lower, upper)
        self.lower, self.upper = self.map.lower, self.map.upper
        self.open_q = np.clip(np.zeros(16), self.lower, self.upper)
        self.grasp_open, self.grasp_closed = load_grasp_synergy(grasp_map, self.lower, self.upper)

    def __call__(self, glove_deg: np.ndarray) -> np.ndarray:
        return self.map(glove_deg)

    def from_closure(self, closure: float) -> np.ndarray:
        c = float(np.clip(closure, 0.0, 1.0))
        return self.grasp_open + c * (self.grasp_closed - self.grasp_open)


class GripperAdapter:
    """Opening 0 (open) .. 1 (closed) from one glove value (default: index MCP pitch)."""

    kind = "gripper"
    dof = 1

    def __init__(self, glove_index: int = 6, open_deg: float = 0.0, closed_deg: float = 80.0):
        self.glove_index, self.open_deg, self.closed_deg = glove_index, open_deg, closed_deg
        self.lower, self.upper = np.zeros(1), np.ones(1)
        self.open_q = np.zeros(1)

    def __call__(self, glove_deg: np.ndarray) -> np.ndarray:
        v = (glove_deg[self.glove_index] - self.open_deg) / (self.closed_deg - self.open_deg)
        return np.clip(np.array([v]), 0.0, 1.0)

    def from_closure(self, closure: float) -> np.ndarray:
        return np.clip(np.array([float(closure)]), 0.0, 1.0)


class VacuumAdapter:
    """On above ``on_deg``, off below ``off_deg``: the band between keeps the state (no chatter)."""

    kind = "vacuum"
    dof = 1

    def __init__(self, glove_index: int = 6, on_deg: float = 50.0, off_deg: float = 30.0):
        if off_deg >= on_deg:
            raise ValueError("vacuum hysteresis needs off_deg < on_deg")
        self.glove_index, self.on_deg, self.off_deg = glove_index, on_deg, off_deg
        self.state = False
        self.lower, self.upper = np.zeros(1), np.ones(1)
        self.open_q = np.zeros(1)

    def __call__(self, glove_deg: np.ndarray) -> np.ndarray:
        return self._switch(glove_deg[self.glove_index], self.on_deg, self.off_deg)

    def from_closure(self, closure: float) -> np.ndarray:
        """On above 0.6, off below 0.4 (the same hysteresis on the closure)."""
        return self._switch(float(closure), 0.6, 0.4)

    def _switch(self, v: float, on: float, off: float) -> np.ndarray:
        if self.state and v < off:
            self.state = False
        elif not self.state and v > on:
            self.state = True
        return np.array([1.0 if self.state else 0.0])


def make_adapter(
    kind: str, glove_map: str, hand_lower=None, hand_upper=None, grasp_map: str = "leap_grasp"
) -> EndEffectorAdapter:
    """The end-effector adapter for a rig; the hand's joint limits come from its robot model."""
    if kind == "leap":
        return LeapAdapter(glove_map, hand_lower, hand_upper, grasp_map)
    if kind == "gripper":
        return GripperAdapter()
    if kind == "vacuum":
        return VacuumAdapter()
    raise ValueError(f"unknown end effector kind {kind!r}")
