"""The simulated world seen by the sim cameras: the table, the task's objects, the robot and the
calibration AprilTags, rendered with pyrender (color + aligned depth, like a RealSense).

On the physics rig the objects that move (mass > 0, and the pour task's balls) are drawn each
frame where the physics world has them (``object_poses``); the scenery is drawn once per camera pose.

Each camera is placed by the rig config (a known pose, the ground truth that calibration is
checked against). The robot is drawn with the same meshes the preview uses, in grey; so with a
correct calibration the preview's virtual robot at the real robot's q lies exactly on it.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable

import numpy as np

from collect.config import CalibrationConfig, CameraConfig, SceneObject
from collect.messages import CameraIntrinsics
from collect.preview.calibration import tool_tag_pose
from collect.preview.render import Rendered, RobotGeometry, ViewRenderer, textured_quad
from collect.preview.tags import CELLS, tag_image
from collect.sim import zygote
from collect.sim.objects import ball_mesh, object_mesh

ROBOT_GREY = (0.78, 0.78, 0.80)
TABLE_COLOR = (0.59, 0.53, 0.43)


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_base_camera (4x4) for an OpenCV camera (z forward, x right, y down)."""
    p, t = np.asarray(position, float), np.asarray(target, float)
    z = t - p
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-6:  # looking straight down: pick the base x as image "up"
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, p
    return T


def intrinsics_of(cfg: CameraConfig) -> CameraIntrinsics:
    return CameraIntrinsics(
        cfg.width, cfg.height, cfg.fx * cfg.width / 640.0, cfg.fy * cfg.width / 640.0, cfg.width / 2.0, cfg.height / 2.0
    )


def rpy_matrix(rpy_deg) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()


class SimWorld:
    """The 'real' world of the sim rig, drawn in-process: one GL renderer per camera view.

    The rig does not use this directly in its camera threads: :class:`WorldProcesses` runs one
    of these per camera in a child process (see there why)."""

    def __init__(
        self,
        geometry: RobotGeometry,
        objects: tuple[SceneObject, ...],
        calib: CalibrationConfig,
        table_top_m: float = 0.0,
        table_xy_m=(-0.3, -0.8, 1.0, 0.8),
        robot_only_color=None,
        n_balls: int = 0,
    ):
        """``robot_only_color``: draw nothing but the robot, in that color (the preview's virtual
        robot, rendered out of the control process)."""
        self.robot_only_color = robot_only_color
        self.geometry, self.objects, self.n_balls = geometry, objects, n_balls
        self.calib = calib
        self.table_top_m, self.table_xy_m = table_top_m, table_xy_m
        self._views: dict[tuple, tuple] = {}

    # Where the tags are in truth (the calibration must find these on its own).
    def T_tool_ee_tag(self) -> np.ndarray:
        return tool_tag_pose(self.calib)

    def T_base_table_tag(self) -> np.ndarray:
        return table_tag_pose(self.calib, self.table_top_m)

    def _build_view(self, width: int, height: int):
        import trimesh

        view = ViewRenderer(width, height)
        if self.robot_only_color is not None:
            robot = view.add_posed([p.mesh for p in self.geometry.parts], self.robot_only_color)
            return {"view": view, "static": [], "robot": robot, "ee_tag": None, "background": None, "movers": {}}
        static = []
        x0, y0, x1, y1 = self.table_xy_m
        table = trimesh.creation.box(extents=(x1 - x0, y1 - y0, 0.04))
        T = np.eye(4)
        T[:3, 3] = ((x0 + x1) / 2, (y0 + y1) / 2, self.table_top_m - 0.02)
        static.append(view.add_static(table, T, TABLE_COLOR))
        movers = {}
        for ob in self.objects:
            node = view.add_static(object_mesh(ob), object_pose(ob), tuple(c / 255.0 for c in ob.color))
            if ob.mass_kg > 0:
                movers[ob.name] = node
            else:
                static.append(node)
        for k in range(self.n_balls):
            movers[f"ball{k}"] = view.add_static(ball_mesh(), np.eye(4), (0.9, 0.3, 0.2))
        cal = self.calib
        static.append(
            view.add_static(
                textured_quad(tag_image(cal.table_tag_id), cal.table_tag_size_m * CELLS / 8.0), self.T_base_table_tag()
            )
        )
        ee_tag = view.add_static(textured_quad(tag_image(cal.ee_tag_id), cal.tag_size_m * CELLS / 8.0))
        robot = view.add_posed([p.mesh for p in self.geometry.parts], ROBOT_GREY)
        return {"view": view, "static": static, "robot": robot, "ee_tag": ee_tag, "background": None, "movers": movers}

    @staticmethod
    def _show(nodes, visible: bool) -> None:
        for n in nodes:
            n.mesh.is_visible = visible

    def render(
        self,
        key,
        T_base_camera: np.ndarray,
        K: CameraIntrinsics,
        arm_q,
        ee_q,
        ee_tag_mounted: bool = False,
        object_poses: dict | None = None,
    ) -> Rendered:
        """The world from one camera. What never moves (table, objects, table tag) is drawn once per
        camera pose and kept; each frame draws the robot (and the tool's tag) alone and merges it
        in by depth, which halves the cost of a frame (the table fills most of the image)."""
        k = (key, K.width, K.height)
        e = self._views.get(k)
        if e is None:
            e = self._views[k] = self._build_view(K.width, K.height)
        view, robot, ee_tag = e["view"], e["robot"], e["ee_tag"]
        if self.robot_only_color is not None:
            view.set_camera(T_base_camera, K)
            return view.render([(robot, self.geometry.poses(arm_q, ee_q))])
        cam_key = (np.asarray(T_base_camera, float).tobytes(), K)
        movers = e["movers"]
        if e["background"] is None or e["background"][0] != cam_key:
            view.set_camera(T_base_camera, K)
            self._show(e["static"], True)
            self._show([ee_tag, *movers.values()], False)
            robot.mesh.is_visible = False
            e["background"] = (cam_key, view.render())
        bg = e["background"][1]
        self._show(e["static"], False)
        self._show(movers.values(), True)
        for name, T in (object_poses or {}).items():
            if name in movers:
                view.scene.set_pose(movers[name], T)
        robot.mesh.is_visible = True
        ee_tag.mesh.is_visible = ee_tag_mounted
        if ee_tag_mounted:
            pos, rot = self.geometry.kin.fk(arm_q)
            T_tool = np.eye(4)
            T_tool[:3, :3], T_tool[:3, 3] = rot, pos
            view.scene.set_pose(ee_tag, T_tool @ self.T_tool_ee_tag())
        view.set_camera(T_base_camera, K)
        fg = view.render([(robot, self.geometry.poses(arm_q, ee_q))])
        front = (fg.depth > 0) & ((bg.depth == 0) | (fg.depth < bg.depth))
        color, depth = bg.color.copy(), bg.depth.copy()
        color[front], depth[front] = fg.color[front], fg.depth[front]
        return Rendered(color, depth)

    def close(self) -> None:
        for e in self._views.values():
            e["view"].close()
        self._views.clear()


def object_pose(ob, placed=None) -> np.ndarray:
    """An object's frame (its footprint's centre on the table, z up) in the base frame."""
    p = placed.position_m if placed is not None else ob.position_m
    yaw = placed.yaw_deg if placed is not None else ob.yaw_deg
    T = np.eye(4)
    T[:3, :3] = rpy_matrix((0.0, 0.0, yaw))
    T[:3, 3] = (p[0], p[1], 0.0 if ob.shape == "area" else p[2] - ob.size_m[2] / 2)
    return T


def pose_matrix(pos, quat_wxyz) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    w, x, y, z = quat_wxyz
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = pos
    return T


def table_tag_pose(calib: CalibrationConfig, table_top_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rpy_matrix((0.0, 0.0, calib.sim_table_tag_yaw_deg))
    T[:3, 3] = (*calib.sim_table_tag_xy_m, table_top_m + 0.001)
    return T


def _attach(name: str):
    from multiprocessing import resource_tracker, shared_memory

    shm = shared_memory.SharedMemory(name=name)
    # Python 3.11 registers an attached segment with this process's resource tracker, which would
    # unlink it (and warn) when this process exits; the parent owns it.
    resource_tracker.unregister(shm._name, "shared_memory")
    return shm


def _serve_world(
    conn,
    rig_cfg,
    objects,
    width: int,
    height: int,
    color_name: str,
    depth_name: str,
    robot_only_color=None,
    n_balls: int = 0,
):
    """Child process: build the world, then render on request into the shared buffers."""
    from collect.preview.render import robot_geometry

    color_shm, depth_shm = _attach(color_name), _attach(depth_name)
    color = np.ndarray((height, width, 3), np.uint8, buffer=color_shm.buf)
    depth = np.ndarray((height, width), np.float32, buffer=depth_shm.buf)
    world = None
    try:
        world = SimWorld(
            robot_geometry(rig_cfg),
            objects,
            rig_cfg.calibration,
            rig_cfg.table_top_m,
            rig_cfg.table_xy_m,
            robot_only_color,
            n_balls,
        )
        conn.send("ready")
        while True:
            try:
                req = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                break
            if req is None:
                break
            T, K, arm_q, ee_q, mounted, poses = req
            try:
                out = world.render("view", T, K, arm_q, ee_q, mounted, poses)
                color[:] = out.color
                depth[:] = out.depth
                conn.send("ok")
            except Exception as exc:  # reported to the camera thread, which counts the frame lost
                conn.send(f"render failed: {type(exc).__name__}: {exc}")
    except Exception as exc:
        try:
            conn.send(f"world failed: {type(exc).__name__}: {exc}")
        except OSError:
            pass
    finally:
        if world is not None:
            world.close()
        del color, depth
        color_shm.close()
        depth_shm.close()


class WorldProcess:
    """One sim camera's view of the world, rendered in a child process.

    Why a process: OSMesa renders of one process do not run in parallel (two render threads gave
    the throughput of one, two processes twice that), and a camera's renders would otherwise take
    CPU from the control loop's process. So, like a real camera, each sim camera is its own device:
    the camera thread sends the robot's q and the camera pose, the child draws color + depth into
    shared memory, and the thread waits for it without holding the GIL.
    """

    def __init__(
        self,
        rig_cfg,
        objects,
        width: int,
        height: int,
        timeout_s: float = 60.0,
        robot_only_color=None,
        n_balls: int = 0,
    ):
        import socket
        import subprocess
        import sys
        from multiprocessing import shared_memory
        from multiprocessing.connection import Connection

        self.width, self.height = width, height
        self._color = shared_memory.SharedMemory(create=True, size=width * height * 3)
        self._depth = shared_memory.SharedMemory(create=True, size=width * height * 4)
        # Never fork this process (it runs threads), nor use multiprocessing's spawn (it re-imports
        # the caller's main script, which breaks a user script without a main guard): the child is
        # forked by the render zygote, a fresh interpreter that has the render stack imported, or
        # (where there is no fork) is a fresh interpreter of its own.
        mine, theirs = socket.socketpair()
        self.proc = self.pid = None
        if zygote.usable():
            zygote.RenderZygote.get().spawn(theirs)
        else:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "collect.sim.scene", str(theirs.fileno())], pass_fds=[theirs.fileno()]
            )
        theirs.close()
        self.conn = Connection(mine.detach())
        self.conn.send((rig_cfg, objects, width, height, self._color.name, self._depth.name, robot_only_color, n_balls))
        self._lock = threading.Lock()
        self.timeout_s = timeout_s
        self._ready = self._rendered = False

    def wait_ready(self) -> None:
        """Block until the child has built its world (processes start in parallel, then wait)."""
        if self._ready:
            return
        timeout_s = self.timeout_s
        msg = self._recv(timeout_s)
        if msg is None:
            self.close()
            raise RuntimeError(f"the sim camera process did not start within {timeout_s:g} s")
        if msg != "ready":
            self.close()
            raise RuntimeError(f"sim camera process: {msg}")
        self._ready = True

    def render(
        self, T_base_camera, K, arm_q, ee_q, ee_tag_mounted=False, object_poses=None, timeout_s: float = 5.0
    ) -> Rendered:
        with self._lock:
            self.conn.send(
                (
                    np.asarray(T_base_camera, float),
                    K,
                    np.asarray(arm_q, float),
                    np.asarray(ee_q, float),
                    bool(ee_tag_mounted),
                    object_poses,
                )
            )
            if not self._rendered:  # the first render builds the GL context: the start-up's limit
                timeout_s = max(timeout_s, self.timeout_s)
            msg = self._recv(timeout_s)
            if msg is None:
                raise RuntimeError(f"sim camera render took over {timeout_s:g} s")
            self._rendered = True
            if msg != "ok":
                raise RuntimeError(msg)
            color = np.ndarray((self.height, self.width, 3), np.uint8, buffer=self._color.buf).copy()
            depth = np.ndarray((self.height, self.width), np.float32, buffer=self._depth.buf).copy()
        return Rendered(color, depth)

    def _recv(self, timeout_s: float):
        """The child's next message (None: none within the timeout); a forked child first says its pid."""
        while True:
            if not self.conn.poll(timeout_s):
                return None
            msg = self.conn.recv()
            if isinstance(msg, tuple) and msg and msg[0] == "pid":
                self.pid = msg[1]
                continue
            return msg

    def close(self) -> None:
        try:
            self.conn.send(None)
        except (OSError, ValueError):
            pass
        if self.proc is not None:
            try:
                self.proc.wait(timeout=3)
            except Exception:
                self.proc.kill()
                self.proc.wait(timeout=1)
        else:
            if self.pid is None:
                try:
                    self._recv(3.0)  # a child still starting: its pid comes first
                except (EOFError, OSError):
                    pass
            if self.pid is not None:
                zygote.wait_gone(self.pid, 3.0)
        self.conn.close()
        for shm in (self._color, self._depth):
            shm.close()
            try:
                shm.unlink()
            except FileNotFoundError:
                pass


class RobotRenderProcess:
    """The preview's virtual robot for one camera, rendered in a child process (the same machinery
    as a sim camera's, robot only): no GL in the control loop's process. The parent's side has
    RobotRenderer's interface."""

    def __init__(self, rig_cfg, width: int, height: int, color):
        self.proc = WorldProcess(rig_cfg, (), width, height, robot_only_color=tuple(color))

    def wait_ready(self) -> None:
        self.proc.wait_ready()

    def render(self, arm_q, ee_q, T_base_camera, K) -> Rendered:
        self.proc.wait_ready()
        return self.proc.render(T_base_camera, K, arm_q, ee_q)

    def close(self) -> None:
        self.proc.close()


class WorldProcesses:
    """The sim rig's world as its cameras see it: one :class:`WorldProcess` per camera, the robot's
    q read from the sim arm and hand at each frame. ``ee_tag_mounted`` puts the calibration tag on
    the tool (only while calibrating)."""

    def __init__(self, rig_cfg, objects, arm_q_fn, ee_q_fn, poses_fn=None, n_balls: int = 0):
        """``poses_fn``: the moving objects' poses now ({name: 4x4}), from the physics world."""
        self.rig_cfg, self.objects, self.n_balls = rig_cfg, objects, n_balls
        self.arm_q_fn, self.ee_q_fn, self.poses_fn = arm_q_fn, ee_q_fn, poses_fn
        self.calib = rig_cfg.calibration
        self.ee_tag_mounted = False
        self._procs: dict[str, WorldProcess] = {}

    def T_tool_ee_tag(self) -> np.ndarray:
        return tool_tag_pose(self.calib)

    def T_base_table_tag(self) -> np.ndarray:
        return table_tag_pose(self.calib, self.rig_cfg.table_top_m)

    def add_camera(self, name: str, width: int, height: int) -> None:
        """Start the camera's process (returns at once; ``wait_ready`` waits for all of them)."""
        self._procs[name] = WorldProcess(self.rig_cfg, self.objects, width, height, n_balls=self.n_balls)

    def wait_ready(self) -> None:
        for p in self._procs.values():
            p.wait_ready()

    def camera_renderer(self, name: str) -> Callable:
        proc = self._procs[name]
        return lambda T, K: proc.render(
            T, K, self.arm_q_fn(), self.ee_q_fn(), self.ee_tag_mounted, self.poses_fn() if self.poses_fn else None
        )

    def close(self) -> None:
        for p in self._procs.values():
            p.close()
        self._procs.clear()


def _render_child(fd: int) -> None:
    from multiprocessing.connection import Connection

    conn = Connection(fd)
    conn.send(("pid", os.getpid()))
    try:
        args = conn.recv()
    except (EOFError, OSError):
        return
    # On a machine short of cores the control loop goes first, then the cameras (recorded data),
    # then the preview's robot (a display that may skip a frame).
    os.nice(15 if args[6] is not None else 5)
    _serve_world(conn, *args)


if __name__ == "__main__":  # a render child of its own, where there is no zygote (WorldProcess starts it)
    import sys

    _render_child(int(sys.argv[1]))
