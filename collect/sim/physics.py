"""The sim rig's physics world (MuJoCo): the arm and end effector servoed by position actuators,
the task's objects as free bodies with mass and friction, gravity and contact.

The model is generated at start-up from the project's own models (the xArm6 and LEAP URDFs that
pinocchio loads, with the same collision primitives; the gripper's fingers and the vacuum cup are
built here) and the task's scene. Nothing attaches an object to the hand: no weld, no equality
constraint; objects move only through contact (the vacuum cup's pull is MuJoCo's adhesion
actuator, a normal force at the cup's contacts).

Time: the world advances in fixed ``TIMESTEP_S`` steps to the rig clock's time whenever it is
read or commanded (``advance``), under a lock, so the control loop, the cameras and the log all
see one world. Given the same commands at the same clock times, the same steps run: a run driven
by a fake clock is deterministic.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from collect.robots.leap import leap_right_urdf
from collect.robots.models import XARM6_FLANGE, xarm6_urdf
from collect.sim.objects import BALL_MASS_KG, BALL_RADIUS_M, container_radius, object_primitives, quat_yaw

TIMESTEP_S = 0.002
# The arm's servo: stiff and damped like an industrial joint controller (state lags the command by a
# few control cycles); its links are gravity-compensated, as the controller does.
ARM_KP, ARM_KV, ARM_ARMATURE = 4000.0, 120.0, 0.2
ARM_EFFORT = (50.0, 50.0, 32.0, 32.0, 32.0, 20.0)  # N m, the xArm6's joint torque limits
# The LEAP hand's servos (current-based position mode): torque-limited like its Dynamixels.
HAND_KP, HAND_KV, HAND_ARMATURE, HAND_TORQUE = 4.0, 0.12, 0.002, 0.95
GRIPPER_TRAVEL_M, GRIPPER_KP, GRIPPER_FORCE = 0.042, 800.0, 40.0
VACUUM_FORCE = 30.0  # N of pull at the cup's contacts when on
FRICTION = (1.2, 0.01, 0.0002)  # sliding, torsional, rolling
TABLE_THICKNESS_M = 0.2  # thick: a small fast ball cannot tunnel through in a step


def _robot_urdf_for_mujoco(urdf: str) -> str:
    """A URDF MuJoCo can compile as a subtree: its links kept as bodies (not fused), visuals dropped."""
    head, _, rest = urdf.partition(">\n")  # after the <robot ...> line
    if "<robot" not in head:  # the XML declaration came first
        decl, _, rest2 = rest.partition(">\n")
        head, rest = head + ">\n" + decl, rest2
    return (
        f'{head}>\n  <mujoco><compiler fusestatic="false" discardvisual="true" balanceinertia="true"/></mujoco>\n{rest}'
    )


@dataclass(frozen=True)
class Placed:
    """A scene object where this episode puts it: position (m, its centre) and yaw (deg) on the table."""

    name: str
    position_m: tuple[float, float, float]
    yaw_deg: float = 0.0


def nominal(ob) -> Placed:
    """Where the task file puts an object."""
    return Placed(ob.name, tuple(ob.position_m), ob.yaw_deg)


def _add_object(world, ob, placed: Placed, top: float, mujoco):
    """A scene object as a body of primitives: free (with its mass) or fixed to the table."""
    kinds = {
        "box": mujoco.mjtGeom.mjGEOM_BOX,
        "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
        "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
        "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    }
    z = top if ob.shape == "area" else placed.position_m[2] - ob.size_m[2] / 2  # positions are in the base frame
    body = world.add_body(
        name=ob.name, pos=[placed.position_m[0], placed.position_m[1], z], quat=list(quat_yaw(placed.yaw_deg))
    )
    if ob.mass_kg > 0:
        body.add_freejoint(name=f"{ob.name}_free")
    rgba = [c / 255.0 for c in ob.color] + [1.0]
    prims = object_primitives(ob)
    for k, pr in enumerate(prims):
        g = body.add_geom(
            type=kinds[pr.kind],
            size=list(pr.size) + [0.0] * (3 - len(pr.size)),
            pos=list(pr.pos),
            quat=list(pr.quat),
            rgba=rgba,
            friction=list(FRICTION),
            condim=4,
            name=f"{ob.name}_{pr.role or 'part'}{k}",
        )
        if not pr.collide:
            g.contype = g.conaffinity = 0
    if ob.mass_kg > 0:  # the given mass, spread as the geoms' volumes spread it
        solid = [g for g, pr in zip(body.geoms, prims) if pr.collide]
        volume = sum(_volume(g, mujoco) for g in solid)
        for g in solid:
            g.density = ob.mass_kg / volume
    return body


def _volume(g, mujoco) -> float:
    s = g.size
    if g.type == mujoco.mjtGeom.mjGEOM_BOX:
        return 8 * s[0] * s[1] * s[2]
    if g.type == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return np.pi * s[0] ** 2 * 2 * s[1]
    if g.type == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return np.pi * s[0] ** 2 * 2 * s[1] + 4 / 3 * np.pi * s[0] ** 3
    return 4 / 3 * np.pi * s[0] ** 3


def position_actuator(spec, joint: str, kp: float, kv: float, force: float | None = None) -> object:
    """A servo on ``joint``: MuJoCo's position actuator (ctrl is the target angle or slide)."""
    import mujoco

    a = spec.add_actuator(name=f"act_{joint}", target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
    a.set_to_position(kp=kp, kv=kv)
    if force is not None:
        a.forcelimited, a.forcerange = True, [-force, force]
    return a


def build_spec(rig_cfg, objects, placed: dict[str, Placed], n_balls: int = 0, balls_in: str = "") -> object:
    """The world's MjSpec: table, robot (arm + end effector), objects at their placed poses."""
    import mujoco

    spec = mujoco.MjSpec()
    spec.option.timestep = TIMESTEP_S
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.option.noslip_iterations = 3
    spec.memory = 64 * 1024 * 1024  # contacts of a 16-joint hand of boxes in a grasp
    world = spec.worldbody
    x0, y0, x1, y1 = rig_cfg.table_xy_m
    top = rig_cfg.table_top_m
    table = world.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        name="table",
        size=[(x1 - x0) / 2, (y1 - y0) / 2, TABLE_THICKNESS_M / 2],
        pos=[(x0 + x1) / 2, (y0 + y1) / 2, top - TABLE_THICKNESS_M / 2],
        friction=list(FRICTION),
    )
    table.rgba = [0.59, 0.53, 0.43, 1.0]

    arm = mujoco.MjSpec.from_string(_robot_urdf_for_mujoco(xarm6_urdf()))
    base = world.add_frame()
    base.attach_body(arm.body("link_base"), "arm_", "")
    flange = spec.body(f"arm_{XARM6_FLANGE}")
    tool = flange.add_frame(pos=list(rig_cfg.arm.tool_offset_m))
    ee = rig_cfg.end_effector
    if ee.kind == "leap":
        hand = mujoco.MjSpec.from_string(_robot_urdf_for_mujoco(leap_right_urdf()))
        tool.attach_body(hand.body("base"), "hand_", "")
    else:
        _add_tool(spec, flange, ee, rig_cfg.arm.tool_offset_m)
    # The base is welded to the world, so MuJoCo's parent filter does not cover its first link.
    spec.add_exclude(bodyname1="arm_link_base", bodyname2="arm_link1")
    for b in spec.bodies:
        if b.name.startswith(("arm_", "hand_", "tool_")):
            b.gravcomp = 1.0  # the servos hold the robot up, as its controllers do
    for g in spec.geoms:
        if g.parent.name.startswith(("hand_", "tool_")):
            g.friction, g.condim = list(FRICTION), 4
    for j in list(spec.joints):
        if j.name.startswith("arm_"):
            j.armature, j.damping = ARM_ARMATURE, [1.0, 0.0, 0.0]
            position_actuator(spec, j.name, ARM_KP, ARM_KV, ARM_EFFORT[int(j.name[-1]) - 1])
        elif j.name.startswith("hand_"):
            j.armature, j.damping = HAND_ARMATURE, [0.01, 0.0, 0.0]
            position_actuator(spec, j.name, HAND_KP, HAND_KV, HAND_TORQUE)

    for ob in objects:
        _add_object(world, ob, placed.get(ob.name) or nominal(ob), top, mujoco)
    if n_balls:
        host = next(o for o in objects if o.name == balls_in)
        hp = placed.get(host.name) or nominal(host)
        r_out, wall = container_radius(host)
        r_in = r_out - wall - BALL_RADIUS_M
        for k in range(n_balls):
            a, rr = 2.399963 * k, r_in * 0.8 * np.sqrt((k + 0.5) / n_balls)  # a sunflower inside the host
            b = world.add_body(
                name=f"ball{k}",
                pos=[
                    hp.position_m[0] + rr * np.cos(a),
                    hp.position_m[1] + rr * np.sin(a),
                    top + wall + BALL_RADIUS_M + 0.001 + 2.2 * BALL_RADIUS_M * (k // 6),
                ],
            )
            b.add_freejoint(name=f"ball{k}_free")
            b.add_geom(
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[BALL_RADIUS_M, 0, 0],
                rgba=[0.9, 0.3, 0.2, 1.0],
                mass=BALL_MASS_KG,
                friction=[0.6, 0.005, 0.0001],
                condim=3,
                name=f"ball{k}_geom",
            )
    return spec


def _add_tool(spec, flange, ee, tool_offset) -> None:
    """The 1-DoF tools: a parallel gripper (two slide fingers) or a vacuum cup (adhesion)."""
    import mujoco

    sx, sy, sz = ee.collision_box_m
    body = flange.add_body(name="tool_body", pos=list(tool_offset))
    body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx / 2, sy / 2, sz / 4], pos=[0, 0, sz / 4], rgba=[0.3, 0.3, 0.3, 1]
    )
    if ee.kind == "gripper":
        for side, s in (("left", 1.0), ("right", -1.0)):
            f = body.add_body(name=f"tool_finger_{side}", pos=[0, s * GRIPPER_TRAVEL_M, sz / 2 + 0.03])
            f.add_joint(
                name=f"tool_slide_{side}",
                type=mujoco.mjtJoint.mjJNT_SLIDE,
                axis=[0, -s, 0],
                range=[0, GRIPPER_TRAVEL_M - 0.004],
                armature=0.01,
                damping=[5.0, 0.0, 0.0],
            )
            f.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.012, 0.006, 0.03], rgba=[0.2, 0.2, 0.2, 1])
            position_actuator(spec, f"tool_slide_{side}", GRIPPER_KP, 40.0, GRIPPER_FORCE)
    else:
        cup = body.add_body(name="tool_cup", pos=[0, 0, sz / 2 + 0.005])
        cup.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.02, 0.005, 0],
            rgba=[0.1, 0.1, 0.1, 1],
            friction=[1.5, 0.02, 0.001],
            condim=4,
        )
        a = spec.add_actuator(name="act_tool_vacuum", target="tool_cup", trntype=mujoco.mjtTrn.mjTRN_BODY)
        a.set_to_adhesion(gain=VACUUM_FORCE)
        a.ctrllimited, a.ctrlrange = True, [0.0, 1.0]


class PhysicsWorld:
    """The world, stepped to the rig clock on demand; thread-safe."""

    def __init__(
        self, rig_cfg, objects, clock, placed: dict[str, Placed] | None = None, n_balls: int = 0, balls_in: str = ""
    ):
        import mujoco

        self.mujoco = mujoco
        self.rig_cfg, self.objects, self.clock = rig_cfg, tuple(objects), clock
        self.n_balls, self.balls_in = n_balls, balls_in
        self._lock = threading.RLock()
        self._build(placed or {})

    def _build(self, placed: dict[str, Placed]) -> None:
        mujoco = self.mujoco
        self.placed = dict(placed)
        self.model = build_spec(self.rig_cfg, self.objects, self.placed, self.n_balls, self.balls_in).compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        aid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)  # noqa: E731
        self.arm_qadr = np.array([m.jnt_qposadr[jid(f"arm_joint{i}")] for i in range(1, 7)])
        self.arm_act = np.array([aid(f"act_arm_joint{i}") for i in range(1, 7)])
        kind = self.rig_cfg.end_effector.kind
        if kind == "leap":
            self.ee_qadr = np.array([m.jnt_qposadr[jid(f"hand_{i}")] for i in range(16)])
            self.ee_act = np.array([aid(f"act_hand_{i}") for i in range(16)])
        elif kind == "gripper":
            self.ee_qadr = np.array([m.jnt_qposadr[jid(f"tool_slide_{s}")] for s in ("left", "right")])
            self.ee_act = np.array([aid(f"act_tool_slide_{s}") for s in ("left", "right")])
        else:
            self.ee_qadr = np.zeros(0, int)
            self.ee_act = np.array([aid("act_tool_vacuum")])
        self.body_ids = {ob.name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, ob.name) for ob in self.objects}
        self.body_ids.update(
            {f"ball{k}": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"ball{k}") for k in range(self.n_balls)}
        )
        self._t_ns = self.clock.now_ns()
        self.steps = 0

    # -- time ----------------------------------------------------------------------------------
    def advance(self, now_ns: int | None = None) -> None:
        """Step to the clock's time (whole steps; the remainder waits for the next call)."""
        with self._lock:
            now = self.clock.now_ns() if now_ns is None else now_ns
            n = int((now - self._t_ns) // int(TIMESTEP_S * 1e9))
            if n <= 0:
                return
            n = min(n, 2000)  # after a long pause (a debugger, a stall) do not replay minutes of physics
            for _ in range(n):
                self.mujoco.mj_step(self.model, self.data)
            self.steps += n
            self._t_ns = now - (now - self._t_ns) % int(TIMESTEP_S * 1e9) if n < 2000 else now

    def reset(self, arm_q, ee_q, placed: dict[str, Placed] | None = None) -> None:
        """A new episode: the robot at ``arm_q`` / ``ee_q`` at rest, the objects where ``placed`` puts them."""
        with self._lock:
            if placed is not None and placed != self.placed:
                self._build(placed)
            else:
                self.mujoco.mj_resetData(self.model, self.data)
                self._t_ns = self.clock.now_ns()
            self.data.qpos[self.arm_qadr] = arm_q
            self.data.ctrl[self.arm_act] = arm_q
            self._set_ee(ee_q, teleport=True)
            self.mujoco.mj_forward(self.model, self.data)
            # Let the objects settle on the table before the episode's clock starts.
            for _ in range(int(0.3 / TIMESTEP_S)):
                self.mujoco.mj_step(self.model, self.data)
            self._t_ns = self.clock.now_ns()

    # -- the robot -------------------------------------------------------------------------------
    def _set_ee(self, q, teleport: bool = False) -> None:
        q = np.asarray(q, float)
        kind = self.rig_cfg.end_effector.kind
        if kind == "leap":
            self.data.ctrl[self.ee_act] = q
            if teleport:
                self.data.qpos[self.ee_qadr] = q
        elif kind == "gripper":  # q 0 open .. 1 closed: each finger's slide
            s = float(np.clip(q[0], 0.0, 1.0)) * (GRIPPER_TRAVEL_M - 0.004)
            self.data.ctrl[self.ee_act] = s
            if teleport:
                self.data.qpos[self.ee_qadr] = s
        else:
            self.data.ctrl[self.ee_act] = 1.0 if q[0] >= 0.5 else 0.0

    def command(self, arm_q=None, ee_q=None) -> None:
        with self._lock:
            self.advance()
            if arm_q is not None:
                self.data.ctrl[self.arm_act] = arm_q
            if ee_q is not None:
                self._set_ee(ee_q)

    def arm_q(self) -> np.ndarray:
        with self._lock:
            self.advance()
            return self.data.qpos[self.arm_qadr].copy()

    def ee_q(self) -> np.ndarray:
        with self._lock:
            self.advance()
            kind = self.rig_cfg.end_effector.kind
            if kind == "leap":
                return self.data.qpos[self.ee_qadr].copy()
            if kind == "gripper":
                return np.array([float(np.mean(self.data.qpos[self.ee_qadr])) / (GRIPPER_TRAVEL_M - 0.004)])
            return np.array([float(self.data.ctrl[self.ee_act[0]])])

    # -- the objects -----------------------------------------------------------------------------
    def poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Each object's (and ball's) body position and quaternion (w, x, y, z) in the base frame."""
        with self._lock:
            self.advance()
            d = self.data
            return {n: (d.xpos[i].copy(), d.xquat[i].copy()) for n, i in self.body_ids.items()}

    def object_matrices(self) -> dict[str, np.ndarray]:
        """The moving objects' frames as 4x4 matrices (what the cameras draw)."""
        from scipy.spatial.transform import Rotation

        out = {}
        for name, (pos, quat) in self.poses().items():
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(quat[[1, 2, 3, 0]]).as_matrix()
            T[:3, 3] = pos
            out[name] = T
        return out

    def contacts(self) -> set[tuple[str, str]]:
        """Pairs of bodies in contact now (sorted names; the table is 'world', the robot's parts
        'arm' / 'hand' / 'tool')."""
        m, d = self.model, self.data

        def owner(geom_id: int) -> str:
            name = m.body(m.geom_bodyid[geom_id]).name
            for prefix in ("arm_", "hand_", "tool_"):
                if name.startswith(prefix):
                    return prefix[:-1]
            return name or "world"

        with self._lock:
            out = set()
            for k in range(d.ncon):
                c = d.contact[k]
                a, b = owner(c.geom1), owner(c.geom2)
                if a != b:
                    out.add(tuple(sorted((a, b))))
            return out

    def close(self) -> None:
        pass
