"""Offscreen rendering of the robot (and, for the sim rig, its world) with pyrender.

Headless GL: OSMesa by default (faster than EGL/llvmpipe on CPU-only machines);
``PYOPENGL_PLATFORM=egl`` selects EGL where a GPU driver exists. Two traps of pyrender 0.1.45 are
handled once in :func:`gl_setup`: numpy 2 removed ``np.infty``, and on OSMesa pyrender believes
there is no framebuffer support and silently drops the RGBA flag.

The robot's meshes come from its pinocchio geometry models: the project's primitives (cylinders,
spheres, boxes) or a user URDF's meshes, posed by FK at the q to show. One :class:`ViewRenderer`
per camera (its own GL context and an ``IntrinsicsCamera`` matching that camera); a renderer is
used from one thread at a time.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_GL_LOCK = threading.Lock()
_GL_READY = False

# OpenCV camera (x right, y down, z forward) -> OpenGL camera (x right, y up, z backward).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def gl_setup() -> None:
    global _GL_READY
    with _GL_LOCK:
        if _GL_READY:
            return
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        # llvmpipe rasterises in the calling thread: each view already has its own, and more threads contend.
        os.environ.setdefault("LP_NUM_THREADS", "0")
        if not hasattr(np, "infty"):
            np.infty = np.inf  # pyrender 0.1.45 still uses it (shadows, scene bounds)
        if os.environ["PYOPENGL_PLATFORM"] == "osmesa":
            import types

            import pyrender.platforms.osmesa as osm
            import pyrender.shader_program as sp

            osm.OSMesaPlatform.supports_framebuffers = lambda self: True
            # PyOpenGL's OSMesa context handle is a fresh pointer object on every call, so
            # pyrender's shader cache (keyed by it) missed every time and recompiled the shaders
            # for every mesh of every frame (about 6 ms per mesh). Each renderer has its own cache
            # (one context), so the key needs no context at all: pyrender's module alone gets a
            # constant, and PyOpenGL's own per-context bookkeeping is left as it is.
            sp.OpenGL = types.SimpleNamespace(contextdata=types.SimpleNamespace(getContext=lambda: 0))
        # pyrender draws into a 4x multisampled framebuffer and resolves it on every read; on a
        # software rasteriser that resolve costs more than drawing the robot. COLLECT_GL_SAMPLES sets the
        # sample count (0: no antialiasing, the default here; the overlay is blended anyway).
        import pyrender.renderer as pr

        samples = int(os.environ.get("COLLECT_GL_SAMPLES", "0"))
        storage = pr.glRenderbufferStorageMultisample
        pr.glRenderbufferStorageMultisample = lambda target, _n, fmt, w, h: storage(target, samples, fmt, w, h)
        _GL_READY = True


def shape_mesh(geom_obj, sections: int = 20) -> object:
    """A trimesh for one pinocchio GeometryObject: coal primitives, or the mesh file it names."""
    import coal
    import trimesh

    g = geom_obj.geometry
    if isinstance(g, coal.Box):
        return trimesh.creation.box(extents=2.0 * np.asarray(g.halfSide))
    if isinstance(g, coal.Cylinder):
        return trimesh.creation.cylinder(radius=g.radius, height=2.0 * g.halfLength, sections=sections)
    if isinstance(g, coal.Sphere):
        return trimesh.creation.icosphere(subdivisions=2, radius=g.radius)
    if isinstance(g, coal.Capsule):
        return trimesh.creation.capsule(height=2.0 * g.halfLength, radius=g.radius, count=[sections, sections])
    path = getattr(geom_obj, "meshPath", "")
    if path and os.path.exists(path):
        mesh = trimesh.load(path, force="mesh")
        mesh.apply_scale(np.asarray(geom_obj.meshScale))
        return mesh
    raise ValueError(f"cannot render geometry {geom_obj.name!r} ({type(g).__name__})")


@dataclass
class Part:
    """One rigid piece of the robot: which model moves it, through which joint, where."""

    owner: str  # "arm" | "hand"
    joint: int  # pinocchio joint id in the owner's model (0 = fixed to the owner's root)
    placement: np.ndarray  # 4x4, in the joint's frame
    mesh: object  # trimesh.Trimesh


class RobotGeometry:
    """The robot's parts and their poses in the base frame for given (arm q, end-effector q).

    The hand (or gripper box) is mounted on the arm's tool frame.
    """

    def __init__(
        self,
        kin,
        hand_model=None,
        tool_box_m=(0.10, 0.10, 0.08),
        arm_urdf: str | None = None,
        geometry_type: str = "collision",
        hand_urdf_path: str | None = None,
    ):
        import pinocchio as pin

        from collect.robots.models import XARM6_FLANGE, xarm6_urdf

        self.kin, self.hand = kin, hand_model
        self.arm_data = kin.model.createData()
        gtype = pin.GeometryType.VISUAL if geometry_type == "visual" else pin.GeometryType.COLLISION
        self.arm_geom = pin.buildGeomFromUrdfString(kin.model, arm_urdf or xarm6_urdf(), gtype)
        self.parts: list[Part] = []
        for g in self.arm_geom.geometryObjects:
            self.parts.append(Part("arm", g.parentJoint, g.placement.homogeneous, shape_mesh(g)))
        self.hand_geom = None
        if hand_model is not None:
            self.hand_data = hand_model.model.createData()
            self.hand_geom = hand_model.geom_model
            if hand_urdf_path is not None:  # a user URDF: draw its visual meshes
                self.hand_geom = pin.buildGeomFromUrdf(
                    hand_model.model,
                    str(hand_urdf_path),
                    pin.GeometryType.VISUAL,
                    package_dirs=[str(Path(hand_urdf_path).parent)],
                )
            for g in self.hand_geom.geometryObjects:
                self.parts.append(Part("hand", g.parentJoint, g.placement.homogeneous, shape_mesh(g)))
        else:  # a gripper or vacuum tool: its bounding box below the flange
            import trimesh

            sx, sy, sz = tool_box_m
            T = np.eye(4)
            T[2, 3] = sz / 2
            flange_joint = kin.model.frames[kin.model.getFrameId(XARM6_FLANGE)].parentJoint
            self.parts.append(Part("arm", flange_joint, T, trimesh.creation.box(extents=(sx, sy, sz))))

    def poses(self, arm_q, ee_q=None) -> list[np.ndarray]:
        import pinocchio as pin

        kin = self.kin
        pin.forwardKinematics(kin.model, self.arm_data, np.asarray(arm_q, float))
        pin.updateFramePlacement(kin.model, self.arm_data, kin.ee_frame_id)
        arm_joint = [m.homogeneous for m in self.arm_data.oMi]
        T_tool = self.arm_data.oMf[kin.ee_frame_id].homogeneous
        hand_joint = None
        if self.hand is not None:
            q = self.hand.to_pin(np.asarray(ee_q if ee_q is not None else np.zeros(16), float))
            pin.forwardKinematics(self.hand.model, self.hand_data, q)
            hand_joint = [T_tool @ m.homogeneous for m in self.hand_data.oMi]
        out = []
        for p in self.parts:
            base = arm_joint[p.joint] if p.owner == "arm" else hand_joint[p.joint]
            out.append(base @ p.placement)
        return out


@dataclass
class Rendered:
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 where nothing was drawn

    @property
    def mask(self) -> np.ndarray:
        return self.depth > 0


def textured_quad(image_rgb: np.ndarray, size_m: float) -> object:
    """A square of side ``size_m`` in its xy plane (normal +z) showing ``image_rgb``; image up = +y."""
    import trimesh
    from PIL import Image

    h = size_m / 2
    verts = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image_rgb))
    return trimesh.Trimesh(verts, faces, visual=visual, process=False)


class PosedMesh:
    """Many rigid parts drawn as ONE mesh whose vertices are moved on the CPU each frame.

    pyrender costs about 0.4 ms of Python per mesh node and frame; a robot of 77 primitives as 77
    nodes took 48 ms a view, as one node it takes a few ms more than an empty scene. The parts are
    kept as flat-shaded triangle soups; each frame their vertices and normals are transformed by
    the parts' poses and written into the mesh's vertex buffer in place.
    """

    def __init__(self, meshes: list, color):
        import pyrender

        pos, nrm, part = [], [], []
        for k, m in enumerate(meshes):
            tri = np.asarray(m.vertices, float)[np.asarray(m.faces)]  # (F, 3, 3)
            fn = np.asarray(m.face_normals, float)
            pos.append(tri.reshape(-1, 3))
            nrm.append(np.repeat(fn, 3, axis=0))
            part.append(np.full(3 * len(fn), k))
        self.local_pos, self.local_nrm = np.concatenate(pos), np.concatenate(nrm)
        self.part = np.concatenate(part)
        self.n_parts = len(meshes)
        mat = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=list(color) + [1.0] * (4 - len(color)), metallicFactor=0.1, roughnessFactor=0.7
        )
        self.primitive = pyrender.Primitive(
            positions=self.local_pos.astype(np.float32), normals=self.local_nrm.astype(np.float32), material=mat, mode=4
        )
        self.mesh = pyrender.Mesh([self.primitive])

    def vertices(self, poses) -> tuple[np.ndarray, np.ndarray]:
        P = np.asarray(poses, float)
        R, t = P[self.part, :3, :3], P[self.part, :3, 3]
        return (np.einsum("nij,nj->ni", R, self.local_pos) + t, np.einsum("nij,nj->ni", R, self.local_nrm))

    def upload(self, poses) -> None:
        """Move the parts. The GL context must be current (ViewRenderer.render makes it so)."""
        from OpenGL.GL import GL_ARRAY_BUFFER, glBindBuffer, glBufferSubData

        pos, nrm = self.vertices(poses)
        prim = self.primitive
        if prim._vaid is None:  # not uploaded yet: pyrender uploads these on the first draw
            prim.positions, prim.normals = pos.astype(np.float32), nrm.astype(np.float32)
            return
        data = np.ascontiguousarray(np.hstack((pos, nrm)), dtype=np.float32)
        glBindBuffer(GL_ARRAY_BUFFER, prim._buffers[0])
        glBufferSubData(GL_ARRAY_BUFFER, 0, data.nbytes, data)


class ViewRenderer:
    """One camera's offscreen renderer: static meshes, posed meshes, a headlight, an intrinsics camera."""

    def __init__(self, width: int, height: int, ambient: float = 0.45):
        gl_setup()
        import pyrender

        self.width, self.height = width, height
        self.scene = pyrender.Scene(ambient_light=np.full(3, ambient), bg_color=np.zeros(4))
        self.light = self.scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=2.5), pose=np.eye(4))
        self.cam_node = None
        self._K = None
        self.renderer = pyrender.OffscreenRenderer(width, height)

    def add_static(self, mesh, pose=None, color=None) -> object:
        """A trimesh that does not move; ``color`` None keeps its own (texture) material."""
        import pyrender

        if color is None:
            pm = pyrender.Mesh.from_trimesh(mesh)
        else:
            mat = pyrender.MetallicRoughnessMaterial(
                baseColorFactor=list(color) + [1.0] * (4 - len(color)), metallicFactor=0.0, roughnessFactor=0.9
            )
            pm = pyrender.Mesh.from_trimesh(mesh, material=mat)
        return self.scene.add(pm, pose=np.eye(4) if pose is None else pose)

    def add_posed(self, meshes: list, color) -> PosedMesh:
        pm = PosedMesh(meshes, color)
        self.scene.add(pm.mesh, pose=np.eye(4))
        return pm

    def set_camera(self, T_base_camera: np.ndarray, K) -> None:
        import pyrender

        key = (K.fx, K.fy, K.cx, K.cy)
        if self.cam_node is None or key != self._K:
            if self.cam_node is not None:
                self.scene.remove_node(self.cam_node)
            cam = pyrender.IntrinsicsCamera(K.fx, K.fy, K.cx, K.cy, znear=0.05, zfar=20.0)
            self.cam_node = self.scene.add(cam, pose=np.eye(4))
            self._K = key
        pose = np.asarray(T_base_camera, float) @ CV_TO_GL
        self.scene.set_pose(self.cam_node, pose)
        self.scene.set_pose(self.light, pose)  # a headlight: every visible face is lit

    def render(self, updates=(), depth_only: bool = False) -> Rendered:
        """Draw. ``updates``: (PosedMesh, poses) pairs to apply first."""
        import pyrender

        self.renderer._platform.make_current()
        for pm, poses in updates:
            pm.upload(poses)
        if depth_only:
            depth = self.renderer.render(self.scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
            return Rendered(np.zeros((self.height, self.width, 3), np.uint8), depth.astype(np.float32, copy=False))
        color, depth = self.renderer.render(self.scene, flags=pyrender.RenderFlags.NONE)
        return Rendered(np.ascontiguousarray(color[:, :, :3]), depth.astype(np.float32, copy=False))

    def close(self) -> None:
        try:
            self.renderer.delete()
        except Exception:
            pass


class RobotRenderer:
    """The robot alone (the preview's virtual robot), from one camera."""

    def __init__(self, geometry: RobotGeometry, width: int, height: int, color=(0.35, 0.8, 1.0)):
        self.geometry = geometry
        self.view = ViewRenderer(width, height)
        self.robot = self.view.add_posed([p.mesh for p in geometry.parts], color)

    def render(self, arm_q, ee_q, T_base_camera: np.ndarray, K) -> Rendered:
        self.view.set_camera(T_base_camera, K)
        return self.view.render([(self.robot, self.geometry.poses(arm_q, ee_q))])

    def close(self) -> None:
        self.view.close()


def robot_geometry(cfg) -> RobotGeometry:
    """The robot's meshes (arm + hand or tool box) for a rig config, as the preview and the sim cameras draw it."""
    from collect.robots.leap import PROJECT_MODEL, HandModel
    from collect.robots.models import ArmKinematics

    kin = ArmKinematics.from_config(cfg.arm.model, cfg.arm.tool_offset_m)
    hand, hand_urdf = None, None
    if cfg.end_effector.kind == "leap":
        hand = HandModel.load(cfg.end_effector.model)
        hand_urdf = None if cfg.end_effector.model == PROJECT_MODEL else cfg.end_effector.model
    return RobotGeometry(kin, hand, cfg.end_effector.collision_box_m, hand_urdf_path=hand_urdf)
