"""Each task's success, computed from the physics world (object poses and contacts), the way
robosuite's ``_check_success`` and LeRobot's gym environments' ``is_success`` are: a predicate on
the world state, held for ``hold_s`` so that a pass-through does not count.

The predicates (``[success] kind`` in a task file):
- ``hang``: the rack's hook passes through the mug's handle loop, and the mug touches neither the
  table nor the hand;
- ``pick_place``: the object's centre is within the target's footprint, it rests on the table (or
  in the target) and the hand has let go;
- ``pour``: at least ``min_balls`` balls lie inside the target container;
- ``box_rotation``: the box is turned by at least ``min_turn_deg`` about the vertical from where it
  started, upright (``max_tilt_deg``), on the table and released;
- ``cup_stacking``: the object cup rests inside the target cup, upright and released.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from collect.sim.objects import HOOK_HALF_LENGTH_M, container_radius, handle_geometry

ROBOT = ("hand", "tool", "arm")


def _R(quat_wxyz) -> np.ndarray:
    w, x, y, z = quat_wxyz
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def _touches(contacts: set, name: str, others) -> bool:
    return any(name in pair and (pair[0] in others or pair[1] in others) for pair in contacts)


def tilt_deg(quat_wxyz) -> float:
    """The angle between an object's z axis and the vertical."""
    return float(np.degrees(np.arccos(np.clip(_R(quat_wxyz)[2, 2], -1.0, 1.0))))


def yaw_turn_deg(q_now, q_start) -> float:
    """How far an object turned about the vertical (its x axis in the horizontal plane), 0..180."""
    a, b = _R(q_now)[:, 0], _R(q_start)[:, 0]
    ang = np.degrees(np.arctan2(a[1], a[0]) - np.arctan2(b[1], b[0]))
    return float(abs((ang + 180.0) % 360.0 - 180.0))


def hook_through_handle(mug, mug_pos, mug_quat, rack, rack_pos, rack_quat) -> bool:
    """Whether the rack's hook segment crosses the plane of the mug's handle loop inside the loop."""
    from collect.sim.objects import object_primitives

    hook = next(p for p in object_primitives(rack) if p.role == "hook")
    Rr = _R(rack_quat)
    axis = _R(hook.quat) @ np.array([0.0, 0.0, 1.0])  # the capsule's axis in the rack's frame
    c = np.asarray(hook.pos)
    ends = [rack_pos + Rr @ (c + s * HOOK_HALF_LENGTH_M * axis) for s in (-1.0, 1.0)]
    Rm = _R(mug_quat)
    a, b = (Rm.T @ (e - mug_pos) for e in ends)  # the hook's ends in the mug's frame
    if a[1] * b[1] > 0:  # both on one side of the loop's plane (y = 0 in the mug's frame)
        return False
    u = a[1] / (a[1] - b[1]) if a[1] != b[1] else 0.5
    x, z = a[0] + u * (b[0] - a[0]), a[2] + u * (b[2] - a[2])
    r, _ = container_radius(mug)
    t, reach, span = handle_geometry(mug)
    h = mug.size_m[2] / 2
    return r < x < r + reach - t / 2 and h - span / 2 + t / 2 < z < h + span / 2 - t / 2


@dataclass
class TaskMonitor:
    """The task's predicate over an episode: ``update`` each cycle; ``first_ns`` is when it first
    held for ``hold_s`` (None if it never did)."""

    task: object
    world: object
    start: dict = field(default_factory=dict)
    since_ns: int | None = None
    first_ns: int | None = None
    value: bool = False
    detail: str = ""

    def __post_init__(self):
        self.cfg = self.task.success
        self.objects = {o.name: o for o in self.task.scene}

    def reset(self) -> None:
        """The episode starts: remember where the objects are."""
        self.start = self.world.poses()
        self.since_ns = self.first_ns = None
        self.value, self.detail = False, ""

    def check(self, poses: dict, contacts: set) -> tuple[bool, str]:
        cfg, kind = self.cfg, self.cfg.kind
        name, target = cfg.object, cfg.target
        pos, quat = poses[name]
        ob = self.objects[name]
        released = not _touches(contacts, name, ROBOT)
        if kind == "hang":
            rack = self.objects[target]
            through = hook_through_handle(
                ob, pos, quat, rack, *poses.get(target, (np.asarray(rack.position_m), np.array([1.0, 0, 0, 0])))
            )
            on_table = _touches(contacts, name, ("world",))
            ok = through and not on_table and released
            return ok, f"hook through handle {through}, on table {on_table}, released {released}"
        if kind == "pick_place":
            tgt = self.objects[target]
            tpos = poses[target][0] if target in poses else np.asarray(tgt.position_m)
            inside = bool(np.all(np.abs(pos[:2] - tpos[:2]) <= np.asarray(tgt.size_m[:2]) / 2))
            resting = _touches(contacts, name, ("world", target))  # on the table (or in a bin), not held
            ok = inside and resting and released
            return ok, f"inside {inside}, resting {resting}, released {released}"
        if kind == "pour":
            tgt = self.objects[target]
            tpos = poses[target][0] if target in poses else np.asarray(tgt.position_m) - [0, 0, tgt.size_m[2] / 2]
            r, wall = container_radius(tgt)
            n = 0
            for k in range(self.task.balls):
                bp = poses[f"ball{k}"][0]
                if np.hypot(*(bp[:2] - tpos[:2])) < r - wall and tpos[2] < bp[2] < tpos[2] + tgt.size_m[2]:
                    n += 1
            return n >= cfg.min_balls, f"{n} of {self.task.balls} balls in {target}"
        if kind == "box_rotation":
            turn = yaw_turn_deg(quat, self.start[name][1]) if name in self.start else 0.0
            tilt = tilt_deg(quat)
            on_table = _touches(contacts, name, ("world",))
            ok = turn >= cfg.min_turn_deg and tilt <= cfg.max_tilt_deg and on_table and released
            return ok, f"turned {turn:.0f} deg, tilt {tilt:.0f} deg, on table {on_table}, released {released}"
        if kind == "cup_stacking":
            tgt = self.objects[target]
            tpos = poses[target][0]
            r, wall = container_radius(tgt)
            inside = bool(np.hypot(*(pos[:2] - tpos[:2])) < r - wall)
            seated = tpos[2] < pos[2] < tpos[2] + tgt.size_m[2]
            tilt = tilt_deg(quat)
            ok = inside and seated and tilt <= cfg.max_tilt_deg and released
            return ok, f"inside {inside}, seated {seated}, tilt {tilt:.0f} deg, released {released}"
        return False, "no predicate"

    def update(self, now_ns: int) -> bool:
        """The predicate now; True once it has held for ``hold_s`` (and from then on until it breaks)."""
        ok, self.detail = self.check(self.world.poses(), self.world.contacts())
        if not ok:
            self.since_ns = None
        elif self.since_ns is None:
            self.since_ns = now_ns
        held = ok and now_ns - self.since_ns >= self.cfg.hold_s * 1e9
        if held and self.first_ns is None:
            self.first_ns = self.since_ns
        self.value = held
        return held
