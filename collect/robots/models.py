"""Robot models written by the project from the vendors' published kinematics (UFactory's xArm6
user manual and URDF joint origins, the LEAP hand's), and loaded through pinocchio. Any user URDF
can replace them by config.

The xArm6 URDF here is generated from UFactory's joint origins and limits; links carry simple
capsule-like collision cylinders sized from the link lengths (enough for self-collision and
table checks; a vendor URDF with meshes can be given instead).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def exact_geometry_data(geom) -> object:
    """A ``pin.GeometryData`` for ``geom`` whose collision and distance answers depend on the
    configuration alone.

    By default coal starts each pair's GJK from where that pair's previous query ended (its cached
    guess). Over a long run of queries that history changes answers: checked pair by pair, a LEAP
    box pair 2.4 mm deep in contact was called free after 159 earlier near-boundary hands, and
    called colliding when asked first. Without the cache the same sequence agrees with a fresh
    query every time, at the same cost (31.6 us per broad-phase check of the hand either way), and
    the hand model's memo of its last free configuration is sound (bit-equal input, same answer)."""
    import warnings

    import pinocchio as pin

    data = pin.GeometryData(geom)
    with warnings.catch_warnings():  # coal marks the switch deprecated; it is still what decides
        warnings.simplefilter("ignore", DeprecationWarning)
        for request in list(data.collisionRequests) + list(data.distanceRequests):
            request.enable_cached_gjk_guess = False
    return data


# (xyz, rpy) of joints 1..6, xarm6.md
XARM6_JOINT_ORIGINS = (
    ((0.0, 0.0, 0.267), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (-1.5708, 0.0, 0.0)),
    ((0.0535, -0.2845, 0.0), (0.0, 0.0, 0.0)),
    ((0.0775, 0.3425, 0.0), (-1.5708, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (1.5708, 0.0, 0.0)),
    ((0.076, 0.097, 0.0), (-1.5708, 0.0, 0.0)),
)
TWO_PI = 2 * math.pi
XARM6_LOWER = (-TWO_PI, -2.059, -3.927, -TWO_PI, -1.69297, -TWO_PI)
XARM6_UPPER = (TWO_PI, 2.0944, 0.19198, TWO_PI, math.pi, TWO_PI)
XARM6_VELOCITY = 3.14  # rad/s, URDF
XARM6_ACCELERATION = 20.0  # rad/s^2
XARM6_JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 7))
XARM6_FLANGE = "link6"

# LEAP right hand, leap_hand.md. Index in this tuple = motor id = URDF joint name.
LEAP_LOWER = (-1.047, -0.314, -0.506, -0.366) * 3 + (-0.349, -0.47, -1.20, -1.34)
LEAP_UPPER = (1.047, 2.23, 1.885, 2.042) * 3 + (2.094, 2.443, 1.90, 1.88)
LEAP_VELOCITY = 8.48  # rad/s
LEAP_JOINT_NAMES = tuple(str(i) for i in range(16))


def xarm6_urdf() -> str:
    links = ["link_base"] + [f"link{i}" for i in range(1, 7)]
    parts = ['<?xml version="1.0"?>', '<robot name="xarm6_collect">']
    # Collision shapes: per link, a cylinder from its joint to the next joint's origin, or a sphere
    # at the joint when the next joint shares its origin; link6 gets the end effector's box.
    for i, name in enumerate(links):
        parts.append(f'  <link name="{name}">')
        parts.append(
            '    <inertial><mass value="1.0"/><origin xyz="0 0 0"/>'
            '<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>'
        )
        if i < len(XARM6_JOINT_ORIGINS):
            (x, y, z), _ = XARM6_JOINT_ORIGINS[i]
            length = math.sqrt(x * x + y * y + z * z)
            if length > 1e-6:
                # Cylinder along the segment to the next joint (rotate z onto it).
                d = np.array([x, y, z]) / length
                pitch = math.acos(max(-1.0, min(1.0, d[2])))
                yaw = math.atan2(d[1], d[0])
                # Stop 4 cm short of each joint: the housings there belong to the joints' links.
                parts.append(
                    f'    <collision><origin xyz="{x / 2} {y / 2} {z / 2}" rpy="0 {pitch} {yaw}"/>'
                    f'<geometry><cylinder radius="0.045" length="{max(0.01, length - 0.08)}"/></geometry></collision>'
                )
            else:  # joint housings whose next joint sits at the same origin (shoulder, wrist)
                parts.append(
                    '    <collision><origin xyz="0 0 0" rpy="0 0 0"/>'
                    '<geometry><sphere radius="0.055"/></geometry></collision>'
                )
        parts.append("  </link>")
    for i, ((xyz, rpy), lo, hi) in enumerate(zip(XARM6_JOINT_ORIGINS, XARM6_LOWER, XARM6_UPPER)):
        parts.append(
            f'  <joint name="joint{i + 1}" type="revolute"><parent link="{links[i]}"/>'
            f'<child link="{links[i + 1]}"/><origin xyz="{" ".join(map(str, xyz))}" '
            f'rpy="{" ".join(map(str, rpy))}"/><axis xyz="0 0 1"/>'
            f'<limit lower="{lo}" upper="{hi}" velocity="{XARM6_VELOCITY}" effort="50"/></joint>'
        )
    parts.append("</robot>")
    return "\n".join(parts)


@dataclass
class ArmKinematics:
    """Forward kinematics and Jacobians of an arm through pinocchio, joints ordered by name."""

    model: object
    data: object
    ee_frame_id: int
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    tool_offset: np.ndarray

    @classmethod
    def xarm6(cls, tool_offset=(0.0, 0.0, 0.0)) -> ArmKinematics:
        import pinocchio as pin

        model = pin.buildModelFromXML(xarm6_urdf())
        return cls._from_model(model, XARM6_FLANGE, XARM6_JOINT_NAMES, tool_offset)

    @classmethod
    def from_config(cls, model_name: str, tool_offset=(0.0, 0.0, 0.0)) -> ArmKinematics:
        if model_name == "xarm6":
            return cls.xarm6(tool_offset)
        import pinocchio as pin

        path = Path(model_name)
        if not path.exists():
            raise FileNotFoundError(f"arm model {model_name!r}: no such URDF file")
        model = pin.buildModelFromUrdf(str(path))
        names = tuple(n for n in model.names[1:])
        return cls._from_model(model, XARM6_FLANGE, names, tool_offset)

    @classmethod
    def _from_model(cls, model, ee_link, joint_names, tool_offset):
        import pinocchio as pin

        # Every joint of these models is 1-DoF revolute, so q index = joint index - 1.
        order = [model.getJointId(n) - 1 for n in joint_names]
        if order != list(range(len(joint_names))):
            raise ValueError(f"unexpected joint order {order} in arm model")
        parent_frame = model.getFrameId(ee_link)
        parent_joint = model.frames[parent_frame].parentJoint
        placement = model.frames[parent_frame].placement * pin.SE3(np.eye(3), np.asarray(tool_offset, float))
        ee = model.addFrame(pin.Frame("tool", parent_joint, parent_frame, placement, pin.FrameType.OP_FRAME))
        return cls(
            model,
            model.createData(),
            ee,
            tuple(joint_names),
            np.array(model.lowerPositionLimit),
            np.array(model.upperPositionLimit),
            np.asarray(tool_offset, float),
        )

    @property
    def nq(self) -> int:
        return self.model.nq

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool pose in the base frame as (position (3,), rotation (3, 3))."""
        import pinocchio as pin

        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        m = self.data.oMf[self.ee_frame_id]
        return m.translation.copy(), m.rotation.copy()

    def link_positions(self, q: np.ndarray) -> np.ndarray:
        """Origins of every joint plus the tool point, (n + 2, 3), for drawing."""
        import pinocchio as pin

        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        pts = [np.zeros(3)] + [self.data.oMi[j].translation.copy() for j in range(1, self.model.njoints)]
        pts.append(self.data.oMf[self.ee_frame_id].translation.copy())
        return np.array(pts)


class ArmCollision:
    """Exact collision checks of the arm (link cylinders + the end effector's box) against itself
    and the table, through pinocchio + coal. Pairs of adjacent links and pairs that can never touch
    (sampled once: tools/derive_xarm_disabled_pairs.py -> xarm6_disabled_pairs.py) are skipped."""

    def __init__(
        self,
        kin: ArmKinematics,
        tool_box_m=(0.10, 0.10, 0.08),
        table_top_m: float = 0.0,
        table_xy_m=(-0.3, -0.8, 1.0, 0.8),
        disabled=None,
        urdf: str | None = None,
    ):
        import coal
        import pinocchio as pin

        from collect.robots.xarm6_disabled_pairs import DISABLED

        self.kin = kin
        model = kin.model
        geom = pin.buildGeomFromUrdfString(model, urdf or xarm6_urdf(), pin.GeometryType.COLLISION)
        link6 = model.getFrameId(XARM6_FLANGE)
        sx, sy, sz = tool_box_m
        geom.addGeometryObject(
            pin.GeometryObject(
                "tool_box",
                model.frames[link6].parentJoint,
                link6,
                pin.SE3(np.eye(3), np.array([0.0, 0.0, sz / 2])),
                coal.Box(sx, sy, sz),
            )
        )
        x0, y0, x1, y1 = table_xy_m
        table_frame = model.getFrameId("universe")
        geom.addGeometryObject(
            pin.GeometryObject(
                "table",
                0,
                table_frame,
                pin.SE3(np.eye(3), np.array([(x0 + x1) / 2, (y0 + y1) / 2, table_top_m - 0.05])),
                coal.Box(x1 - x0, y1 - y0, 0.1),
            )
        )
        disabled = set(map(frozenset, DISABLED if disabled is None else disabled))
        objs = geom.geometryObjects
        link_of = [o.name.rsplit("_", 1)[0] if o.name not in ("tool_box", "table") else o.name for o in objs]
        link_of = [("link6" if n == "tool_box" else n) for n in link_of]
        self.names = [o.name for o in objs]
        for i in range(len(objs)):
            for j in range(i + 1, len(objs)):
                a, b = link_of[i], link_of[j]
                if a == b:
                    continue
                if "table" in (a, b):
                    other = b if a == "table" else a
                    if other in ("link_base", "link1"):  # the base stands on the table
                        continue
                    geom.addCollisionPair(pin.CollisionPair(i, j))
                    continue
                ji, jj = objs[i].parentJoint, objs[j].parentJoint
                if ji == jj or model.parents[ji] == jj or model.parents[jj] == ji:
                    continue
                if frozenset((a, b)) in disabled:
                    continue
                geom.addCollisionPair(pin.CollisionPair(i, j))
        self.geom, self.gdata = geom, exact_geometry_data(geom)
        self.data = model.createData()

    def colliding(self, q) -> list[tuple[str, str]]:
        import pinocchio as pin

        pin.computeCollisions(self.kin.model, self.data, self.geom, self.gdata, np.asarray(q, float), False)
        out = []
        for k, cp in enumerate(self.geom.collisionPairs):
            if self.gdata.collisionResults[k].isCollision():
                out.append((self.names[cp.first], self.names[cp.second]))
        return out

    def in_collision(self, q) -> bool:
        import pinocchio as pin

        return bool(pin.computeCollisions(self.kin.model, self.data, self.geom, self.gdata, np.asarray(q, float), True))

    def reason(self, q) -> str:
        pairs = self.colliding(q)
        if not pairs:
            return ""
        a, b = pairs[0]
        if "table" in (a, b):
            return f"{b if a == 'table' else a} inside the table"
        return f"self-collision {a} / {b}"
