"""The task objects' shapes as primitives, for the physics world and the cameras alike.

Each scene object is a set of primitives in its own frame (origin at the centre of its footprint,
on the table; z up): a box, a cylinder, a sphere, a container (a base and a ring of wall boxes,
open at the top, so that balls or a cup can sit inside), a mug or a pitcher (a container with a
handle a hook fits through), a rack (a post with a hook), or a flat target area (no collision).
Sizes are MuJoCo's (half extents, radius and half length).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WALLS = 12  # wall boxes of a container: its rim is a 12-gon
HOOK_RADIUS_M, HOOK_HALF_LENGTH_M = 0.006, 0.07
BALL_RADIUS_M, BALL_MASS_KG = 0.009, 0.01


@dataclass(frozen=True)
class Primitive:
    kind: str  # box | cylinder | sphere | capsule
    size: tuple[float, ...]  # MuJoCo's: half extents (box), radius + half length (cylinder, capsule), radius
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # w, x, y, z
    collide: bool = True
    role: str = ""  # "handle", "hook", "base": what a success predicate looks for


def quat_yaw(yaw_deg: float) -> tuple[float, float, float, float]:
    h = np.radians(yaw_deg) / 2
    return (float(np.cos(h)), 0.0, 0.0, float(np.sin(h)))


def container_radius(ob) -> tuple[float, float]:
    """A container's outer radius and wall thickness."""
    r = ob.size_m[0] / 2
    return r, max(0.004, 0.08 * ob.size_m[0])


def handle_geometry(ob) -> tuple[float, float, float]:
    """A mug's or pitcher's handle: (bar thickness, reach from the wall, span between its bars)."""
    return 0.008, 0.035, 0.6 * ob.size_m[2]


def object_primitives(ob) -> list[Primitive]:
    sx, sy, sz = ob.size_m
    shape = ob.shape
    if shape == "box":
        return [Primitive("box", (sx / 2, sy / 2, sz / 2), (0.0, 0.0, sz / 2))]
    if shape == "cylinder":
        return [Primitive("cylinder", (sx / 2, sz / 2), (0.0, 0.0, sz / 2))]
    if shape == "sphere":
        return [Primitive("sphere", (sx / 2,), (0.0, 0.0, sx / 2))]
    if shape == "area":
        return [Primitive("box", (sx / 2, sy / 2, 0.0005), (0.0, 0.0, 0.0005), collide=False)]
    if shape == "rack":  # the hook points toward -x (toward the robot), three quarters up the post
        hook_quat = (float(np.cos(np.pi / 4)), 0.0, float(np.sin(np.pi / 4)), 0.0)  # capsule axis along x
        return [
            Primitive("box", (sx / 2, sy / 2, sz / 2), (0.0, 0.0, sz / 2)),
            Primitive(
                "capsule",
                (HOOK_RADIUS_M, HOOK_HALF_LENGTH_M),
                (-sx / 2 - HOOK_HALF_LENGTH_M, 0.0, 0.75 * sz),
                hook_quat,
                role="hook",
            ),
        ]
    if shape in ("cup", "bowl", "pitcher", "mug"):
        r, wall = container_radius(ob)
        # The walls stand on the base: upright, only the base touches the table (fewer contacts to solve).
        parts = [Primitive("cylinder", (r, wall / 2), (0.0, 0.0, wall / 2), role="base")]
        half_w = r * np.tan(np.pi / WALLS) + 0.001
        for k in range(WALLS):
            a = 2 * np.pi * k / WALLS
            parts.append(
                Primitive(
                    "box",
                    (wall / 2, half_w, (sz - wall) / 2),
                    ((r - wall / 2) * np.cos(a), (r - wall / 2) * np.sin(a), (sz + wall) / 2),
                    quat_yaw(np.degrees(a)),
                )
            )
        if shape in ("mug", "pitcher"):  # a C of three bars on +x: a loop that a hook fits through
            t, reach, span = handle_geometry(ob)
            parts += [
                Primitive("box", (reach / 2, t / 2, t / 2), (r + reach / 2, 0.0, sz / 2 + span / 2), role="handle"),
                Primitive("box", (reach / 2, t / 2, t / 2), (r + reach / 2, 0.0, sz / 2 - span / 2), role="handle"),
                Primitive("box", (t / 2, t / 2, span / 2 + t / 2), (r + reach, 0.0, sz / 2), role="handle"),
            ]
        return parts
    raise ValueError(f"scene object {ob.name}: unknown shape {shape!r}")


def primitive_mesh(p: Primitive) -> object:
    """A trimesh of one primitive in its object's frame (the cameras draw these)."""
    import trimesh
    from scipy.spatial.transform import Rotation

    if p.kind == "box":
        m = trimesh.creation.box(extents=2 * np.asarray(p.size[:3]))
    elif p.kind == "cylinder":
        m = trimesh.creation.cylinder(radius=p.size[0], height=2 * p.size[1], sections=24)
    elif p.kind == "capsule":
        m = trimesh.creation.capsule(radius=p.size[0], height=2 * p.size[1], count=[12, 12])
    else:
        m = trimesh.creation.icosphere(subdivisions=2, radius=p.size[0])
    T = np.eye(4)
    w, x, y, z = p.quat
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = p.pos
    m.apply_transform(T)
    return m


def object_mesh(ob) -> object:
    """The whole object as one mesh in its frame."""
    import trimesh

    return trimesh.util.concatenate([primitive_mesh(p) for p in object_primitives(ob)])


def ball_mesh() -> object:
    import trimesh

    return trimesh.creation.icosphere(subdivisions=2, radius=BALL_RADIUS_M)
