"""Build a rig's objects from its config: arm, end effector, input sources, pedal, cameras.

The CLI wires; nothing here runs a loop. Each device kind has its builder below; a config naming
hardware that is absent or a driver that cannot start fails at start with one line naming the key,
never half-way through a session. ``Rig`` holds them typed by the interfaces the loop relies on
(collect/robots/base.py, collect/devices/base.py, camera.py, pedal.py, preview/align.py).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from collect.config import ConfigError, RigConfig, TaskConfig
from collect.devices.base import BodySource, HandSource
from collect.devices.body import RebocapSource, VmcSource, amass_replay, mcap_replay
from collect.devices.camera import Camera, SimCamera
from collect.devices.pedal import MergedPedal, ScriptedPedal, TerminalKeys
from collect.devices.udcap import UdcapSource
from collect.episode.log import T_BODY, T_GLOVE
from collect.messages import CameraIntrinsics
from collect.preview.align import Planner
from collect.preview.planner import OmplPlanner
from collect.preview.render import RobotGeometry, robot_geometry
from collect.robots.base import Arm, EndEffector
from collect.robots.leap import PROJECT_MODEL, HandModel
from collect.robots.models import LEAP_LOWER, LEAP_UPPER, LEAP_VELOCITY, ArmCollision, ArmKinematics
from collect.robots.sim import PhysicsArm, PhysicsEndEffector, SimArm, SimEndEffector
from collect.sim.operator import ScriptedBodySource, ScriptedHandSource, ScriptedOperator
from collect.sim.physics import PhysicsWorld
from collect.sim.scene import WorldProcesses, intrinsics_of, look_at
from collect.sim.success import TaskMonitor
from collect.sim.variation import draw_placements, object_offsets, operator_errors
from collect.teleop.calibrate import operator_map_path
from collect.teleop.collision.runtime import DEFAULT_WEIGHTS, CollisionCorrector, correction_check
from collect.teleop.hand import EndEffectorAdapter, make_adapter
from collect.teleop.pipeline import TeleopPipeline
from collect.teleop.skeleton import Skeleton
from collect.teleop.wrist import WristMapper

if TYPE_CHECKING:
    from collect.clock import Clock
    from collect.preview.service import PreviewService
    from collect.preview.viewer import Viewer

__all__ = ["Rig", "body_source", "build_rig", "hand_source", "load_intrinsics", "robot_geometry"]


@dataclass
class Rig:
    cfg: RigConfig
    clock: Clock
    kin: ArmKinematics
    adapter: EndEffectorAdapter
    arm: Arm
    ee: EndEffector
    body: BodySource
    hand: HandSource
    pedal: MergedPedal
    cameras: list[Camera] = field(default_factory=list)
    operator: ScriptedOperator | None = None
    scripted_pedal: ScriptedPedal | None = None
    ee_velocity_limit: float = LEAP_VELOCITY
    hand_model: HandModel | None = None
    glove_map: str = ""
    corrector: CollisionCorrector | None = None
    planner: Planner | None = None  # None: the loop's joint interpolation
    # What guards the hand against self-collision, for the start-up lines and each episode's
    # metadata: the nets' file and its manifest's hash, or why there are none ("" without a hand model).
    hand_collision: str = ""
    world: WorldProcesses | None = None  # the sim rig's rendered world (None on a real rig)
    # The preview's robot renderers, started with the rig (camera name -> RobotRenderProcess).
    robot_renderers: dict = field(default_factory=dict)
    # Keys / gamepad / VR controller sources by kind (web, webxr, gamepad): the viewer feeds the web ones.
    virtual_inputs: dict = field(default_factory=dict)
    task: TaskConfig | None = None
    physics: PhysicsWorld | None = None  # the sim rig's MuJoCo world (None on a real rig or the kinematic sim)
    episode_sim: dict = field(default_factory=dict)  # this episode's seed and drawn object poses
    monitor: TaskMonitor | None = None  # the task's success predicate on the physics world
    geometry: RobotGeometry | None = None  # the robot's meshes, for the preview
    scene_message: object = None  # the Foxglove SceneUpdate of the rig and task, built once (~40 ms)
    preview: PreviewService | None = None  # when the preview runs
    viewer: Viewer | None = None

    def new_pipeline(self) -> TeleopPipeline:
        return TeleopPipeline(
            Skeleton(), WristMapper(self.cfg.mapping), self.kin, self.adapter, self.cfg.hand_input.side, self.corrector
        )

    def reset_episode(self, seed: int | None = None, condition: str = "preview") -> dict:
        """Reset to home before a new episode: the sim rig places its joints there and, with physics,
        draws the objects' start poses from ``seed`` (the scripted operator follows them, with the
        condition's error in judging where they are). Returns the episode's seed, drawn poses and
        operator errors (empty on a real rig)."""
        home = np.asarray(self.cfg.arm.home_q, float)
        self.episode_sim = {}
        if self.physics is not None:
            seed = seed if seed is not None else self.cfg.sim.seed
            placed = draw_placements(self.task.scene, seed)
            self.physics.reset(home, self.adapter.open_q, placed)
            self.episode_sim = {"seed": seed, "placed": {n: [*p.position_m, p.yaw_deg] for n, p in placed.items()}}
            if self.operator is not None:
                sim = self.cfg.sim
                sigma = sim.operator_error_preview_m if condition == "preview" else sim.operator_error_no_preview_m
                errors = operator_errors(self.task.scene, seed, sigma)
                offsets = object_offsets(self.task.scene, placed)
                self.operator.follow({n: offsets[n] + errors[n] for n in offsets})
                self.episode_sim["operator_error_m"] = {n: np.round(e, 4).tolist() for n, e in errors.items()}
        elif isinstance(self.arm, SimArm):
            self.arm.teleport(home)
            self.ee.teleport(self.adapter.open_q)
        return self.episode_sim

    def start_script(self, t0_ns: int) -> None:
        """The scripted operator (sim) starts its motion and pedal actions at the episode start."""
        if self.operator is not None:
            self.operator.restart(t0_ns)
        for src in (self.body, self.hand):
            src.restart(t0_ns)
        if self.scripted_pedal is not None:
            self.scripted_pedal.restart(t0_ns)

    def start_cameras(self) -> None:
        for cam in self.cameras:
            cam.start()

    def start_preview(
        self,
        status: dict,
        log=print,
        viewer: bool | None = None,
        port: int | None = None,
        extra_routes: dict | None = None,
        pages: dict | None = None,
    ) -> None:
        """The preview thread over the cameras, and the viewer page with its pedal buttons."""
        from collect.preview.service import PreviewService, camera_poses
        from collect.sim.scene import RobotRenderProcess

        pc = self.cfg.preview
        poses = {}
        if pc.enabled and self.cameras:
            poses = camera_poses(self, log)
            # The virtual robot renders in child processes: no GL in the control loop's process
            # (OSMesa beside toppra in one process corrupted its heap).
            procs, started = {}, self.robot_renderers
            self.robot_renderers = {}
            try:
                for name, vp in poses.items():
                    p = started.pop(name, None)
                    if p is not None and (p.proc.width, p.proc.height) == (vp.K.width, vp.K.height):
                        procs[name] = p
                        continue
                    if p is not None:
                        p.close()
                    procs[name] = RobotRenderProcess(
                        self.cfg, vp.K.width, vp.K.height, tuple(c / 255 for c in pc.tint_rgb)
                    )
                for p in started.values():  # cameras without a pose get no virtual robot
                    p.close()
                for p in procs.values():
                    p.wait_ready()
            except RuntimeError as exc:
                for p in procs.values():
                    p.close()
                log(f"warning: the preview renderer did not start ({exc}); no virtual robot this session")
                procs = None
            if procs is not None:
                self.preview = PreviewService(self.geometry, self.cameras, poses, pc, status, procs)
                self.preview.start()
        self._aim_virtual_inputs(poses, log)
        web = {k: v for k, v in self.virtual_inputs.items() if k in ("web", "webxr")}
        if web:
            extra_routes = {**(extra_routes or {}), "/input": self._input_route(web)}
            status["virtual_input"] = "+".join(web)
            status["pad_buttons"] = ",".join(str(b) for b in self.cfg.virtual_input.pad_pedal_buttons)
        if pc.viewer if viewer is None else viewer:
            from collect.preview.viewer import start_viewer

            self.viewer, web = start_viewer(
                status,
                self.preview,
                self.clock,
                pc.host,
                pc.port if port is None else port,
                log,
                extra_routes,
                pages,
                pc.token or None,
            )
            self.pedal.pedals.append(web)
            self.pedal.description += f"; {web.description}"

    def _aim_virtual_inputs(self, poses: dict, log) -> None:
        """Keys and sticks move the target as seen through ``[virtual_input] view`` (default: the first camera)."""
        from collect.devices.virtual_wrist import view_axes

        if not self.virtual_inputs:
            return
        name = self.cfg.virtual_input.view or next(iter(poses), "")
        if self.cfg.virtual_input.view and name not in poses:
            log(f"warning: virtual_input.view {name!r} is not a calibrated camera; keys move along the base axes")
        axes = view_axes(poses[name].T_base_camera if name in poses else None)
        for v in self.virtual_inputs.values():
            v.wrist.axes = axes

    @staticmethod
    def _input_route(sources: dict):
        """POST /input: a message from the viewer page to the source of its kind."""
        from collect.devices.streams import PacketError

        by_kind = {kind: src for src in sources.values() for kind in src.kinds}

        def route(body: dict):
            src = by_kind.get(body.get("kind")) or next(iter(sources.values()))  # which refuses and counts it
            try:
                return 200, src.feed(body)
            except PacketError as exc:
                return 400, {"error": str(exc)}

        return route

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()
        if self.preview is not None:
            self.preview.stop()
        for cam in self.cameras:
            cam.stop()
        if self.world is not None:
            self.world.close()
        for p in self.robot_renderers.values():
            p.close()
        self.robot_renderers = {}
        for dev in (self.pedal, self.body, self.hand, self.arm, self.ee):
            try:
                dev.close()
            except Exception:
                pass


def build_rig(
    cfg: RigConfig,
    task: TaskConfig,
    clock,
    keyboard: bool = True,
    operator: str | None = None,
    with_preview: bool = False,
) -> Rig:
    """Every device of the rig, started; ``operator`` picks their own glove calibration if there is
    one; ``with_preview``: also start the preview's robot renderers (``Rig.start_preview`` uses them)."""
    # The render processes start first: each takes a second or two to build its scene, in
    # parallel with the rest of the rig's start-up instead of after it.
    world, renderers = start_render_processes(cfg, task, with_preview)
    try:
        rig = _build_devices(cfg, task, clock, keyboard, operator)
    except BaseException:
        for p in renderers.values():
            p.close()
        if world is not None:
            world.close()
        raise
    rig.robot_renderers = renderers
    # The planner warms up while this thread waits for the render processes' first frames.
    warm = threading.Thread(target=rig.planner.warm_up, name="planner-warm-up") if rig.planner else None
    if warm is not None:
        warm.start()
    try:
        add_cameras(rig, task, world)
    finally:
        if warm is not None:
            warm.join()
    return rig


def uses_physics(cfg: RigConfig) -> bool:
    """Whether the rig runs the MuJoCo world (a sim arm and end effector with ``[sim] physics``)."""
    return cfg.arm.kind == "sim" and cfg.sim.physics and cfg.end_effector.driver == "sim"


def start_render_processes(cfg: RigConfig, task: TaskConfig, with_preview: bool) -> tuple[WorldProcesses | None, dict]:
    """The sim cameras' world renderers and the preview's robot renderers, started, not waited for."""
    from collect.sim.scene import RobotRenderProcess

    world, renderers = None, {}
    sim_cams = [c for c in cfg.cameras if c.kind == "sim"]
    if sim_cams:
        world = WorldProcesses(cfg, task.scene, None, None, None, task.balls if uses_physics(cfg) else 0)
        for cam_cfg in sim_cams:
            world.add_camera(cam_cfg.name, cam_cfg.width, cam_cfg.height)
    if with_preview and cfg.preview.enabled:
        tint = tuple(c / 255 for c in cfg.preview.tint_rgb)
        for cam_cfg in cfg.cameras:
            renderers[cam_cfg.name] = RobotRenderProcess(cfg, cam_cfg.width, cam_cfg.height, tint)
    return world, renderers


def _build_devices(cfg: RigConfig, task: TaskConfig, clock, keyboard: bool, operator: str | None) -> Rig:
    src = cfg.source_file or "<rig>"
    try:
        kin = ArmKinematics.from_config(cfg.arm.model, cfg.arm.tool_offset_m)
    except (FileNotFoundError, ValueError) as exc:
        raise ConfigError(src, "arm.model", cfg.arm.model, f"a loadable arm model ({exc})") from None
    hand_model, corrector, hand_collision = hand_guard(cfg)
    adapter, glove_map = end_effector_adapter(cfg, hand_model, operator)
    ee_vmax = LEAP_VELOCITY if adapter.kind == "leap" else 2.0
    physics = physics_world(cfg, task, clock)
    arm, ee = arm_and_end_effector(cfg, kin, adapter, ee_vmax, clock, physics)
    try:
        virtual = virtual_inputs(cfg, clock, kin)
        script, body, hand = input_sources(cfg, task, clock, virtual)
        pedal, scripted_pedal = build_pedal(cfg, task, clock, keyboard)
    except ConfigError:
        arm.close()
        ee.close()
        raise
    for v in virtual.values():  # a gamepad's pedal buttons
        if getattr(v, "pedal", None) is not None:
            pedal.pedals.append(v.pedal)
            pedal.description += f"; {v.pedal.description}"
    rig = Rig(
        cfg,
        clock,
        kin,
        adapter,
        arm,
        ee,
        body,
        hand,
        pedal,
        [],
        script,
        scripted_pedal,
        ee_vmax,
        hand_model,
        glove_map,
        corrector,
        align_planner(cfg, kin, ee_vmax),
        hand_collision=hand_collision,
        task=task,
        physics=physics,
        monitor=TaskMonitor(task, physics) if physics is not None and task.success.kind != "none" else None,
        virtual_inputs=virtual,
    )
    if scripted_pedal is not None and rig.monitor is not None:
        scripted_pedal.judge = lambda: rig.monitor.value  # the operator marks what they see
    rig.geometry = RobotGeometry(
        kin,
        hand_model if adapter.kind == "leap" else None,
        cfg.end_effector.collision_box_m,
        hand_urdf_path=None if cfg.end_effector.model == PROJECT_MODEL else cfg.end_effector.model,
    )
    return rig


def hand_guard(cfg: RigConfig) -> tuple[HandModel | None, CollisionCorrector | None, str]:
    """The hand's model, its collision nets (None: the exact check alone guards) and a line that
    says which guards it (for the start-up lines and each episode's metadata)."""
    src = cfg.source_file or "<rig>"
    if cfg.end_effector.kind != "leap":
        return None, None, ""
    try:
        hand_model = HandModel.load(cfg.end_effector.model)
    except Exception as exc:  # pinocchio raises ValueError / RuntimeError for a bad URDF
        raise ConfigError(
            src,
            "end_effector.model",
            cfg.end_effector.model,
            f"'leap_right' or a loadable hand URDF with joints '0'..'15' ({exc})",
        ) from None
    nets = cfg.end_effector.collision_nets
    if nets == "off":
        return hand_model, None, "exact check only (end_effector.collision_nets = off)"
    if nets == "default" and cfg.end_effector.model != PROJECT_MODEL:  # the shipped nets fit the project's model only
        return (
            hand_model,
            None,
            (
                "exact check only (the shipped nets are the project's model's: collect "
                "train-collision generate/train --urdf trains this hand's)"
            ),
        )
    if nets == "default" and not DEFAULT_WEIGHTS.exists():
        return hand_model, None, f"exact check only (no shipped nets at {DEFAULT_WEIGHTS})"
    path = DEFAULT_WEIGHTS if nets == "default" else Path(nets)
    try:
        corrector = CollisionCorrector.load(path, correction_check(hand_model), hand=hand_model)
    except Exception as exc:  # missing or foreign file
        raise ConfigError(
            src,
            "end_effector.collision_nets",
            nets,
            f"a weights file written by collect train-collision ({type(exc).__name__}: {exc})",
        ) from None
    return (
        hand_model,
        corrector,
        (f"CPN + CCN {path} (manifest {corrector.nets.meta.get('manifest_hash')}), then the exact check"),
    )


def end_effector_adapter(
    cfg: RigConfig, hand_model: HandModel | None, operator: str | None
) -> tuple[EndEffectorAdapter, str]:
    """The glove-to-end-effector map (the operator's own calibration when there is one) and its file."""
    lower = hand_model.lower if hand_model is not None else LEAP_LOWER
    upper = hand_model.upper if hand_model is not None else LEAP_UPPER
    glove_map = cfg.end_effector.glove_map
    if operator is not None:  # the operator's own calibration, when `collect calibrate glove` made one
        own = operator_map_path(cfg.calibration_root, operator, glove_map)
        if own.exists():
            glove_map = str(own)
    try:
        return make_adapter(cfg.end_effector.kind, glove_map, lower, upper, cfg.virtual_input.grasp_map), glove_map
    except ValueError as exc:
        key, value = "end_effector.glove_map", cfg.end_effector.glove_map
        if "grasp map" in str(exc) or "open and closed" in str(exc):
            key, value = "virtual_input.grasp_map", cfg.virtual_input.grasp_map
        raise ConfigError(cfg.source_file or "<rig>", key, value, str(exc)) from None


VIRTUAL_SOURCES = ("web", "webxr", "gamepad")


def virtual_inputs(cfg: RigConfig, clock, kin: ArmKinematics) -> dict:
    """The keys / gamepad / VR controller sources the rig's [body] and [hand_input] name, one per
    kind (a body and a hand of one kind share it). Their target starts at the home tool pose."""
    from collect.devices.virtual_input import WebInput, WebXRInput

    kinds = [k for k in VIRTUAL_SOURCES if k in (cfg.body.source, cfg.hand_input.source)]
    stall_ms = max(cfg.body.stall_timeout_ms, cfg.hand_input.stall_timeout_ms)
    _, R_home = kin.fk(np.asarray(cfg.arm.home_q, float))
    out = {}
    for kind in kinds:
        mapper = WristMapper(cfg.mapping)
        if kind == "gamepad":
            from collect.devices.gamepad import EvdevGamepad
            from collect.devices.pedal import PedalDeviceError, find_evdev_device

            try:
                dev = find_evdev_device(cfg.virtual_input.gamepad_device)
                out[kind] = EvdevGamepad(dev, clock, cfg.virtual_input, mapper, R_home, stall_ms)
            except (PedalDeviceError, ImportError, OSError) as exc:
                for v in out.values():
                    v.close()
                raise ConfigError(
                    cfg.source_file or "<rig>",
                    "virtual_input.gamepad_device",
                    cfg.virtual_input.gamepad_device,
                    f"a readable gamepad ({exc})",
                ) from None
        else:
            out[kind] = (WebInput if kind == "web" else WebXRInput)(clock, cfg.virtual_input, mapper, R_home, stall_ms)
    return out


def input_sources(
    cfg: RigConfig, task: TaskConfig, clock, virtual: dict | None = None
) -> tuple[ScriptedOperator | None, BodySource, HandSource]:
    """The body and glove streams (the task's scripted operator behind the sim ones; ``virtual``:
    the keys / gamepad / VR controller sources by kind)."""
    src = cfg.source_file or "<rig>"
    script = None
    if cfg.body.source == "scripted" or cfg.hand_input.source == "scripted":
        script = ScriptedOperator(
            task.operator.keyframes, Skeleton(), WristMapper(cfg.mapping), cfg.body.rate_hz, cfg.hand_input.rate_hz
        )
    try:
        body = body_source(cfg, clock, script, virtual)
    except (OSError, RuntimeError, ValueError) as exc:
        raise ConfigError(src, "body.source", cfg.body.source, f"a body source that starts ({exc})") from None
    try:
        hand = hand_source(cfg, clock, script, virtual)
    except (OSError, RuntimeError, ValueError) as exc:
        body.close()
        raise ConfigError(
            src, "hand_input.source", cfg.hand_input.source, f"a glove source that starts ({exc})"
        ) from None
    return script, body, hand


def build_pedal(cfg: RigConfig, task: TaskConfig, clock, keyboard: bool) -> tuple[MergedPedal, ScriptedPedal | None]:
    """The configured pedal merged with the terminal keys (the viewer page joins when it starts)."""
    scripted_pedal = None
    if cfg.pedal.kind == "scripted":
        scripted_pedal = ScriptedPedal(task.operator.pedal, cfg.pedal.layout, clock)
        main_pedal = scripted_pedal
    elif cfg.pedal.kind == "keyboard":
        main_pedal = None
    else:
        from collect.devices.pedal import EvdevPedal, PedalDeviceError, find_evdev_device

        try:
            main_pedal = EvdevPedal(find_evdev_device(cfg.pedal.device), cfg.pedal.keys, clock, cfg.pedal.grab)
        except (PedalDeviceError, ImportError) as exc:
            raise ConfigError(
                cfg.source_file or "<rig>", "pedal.device", cfg.pedal.device, f"a readable pedal ({exc})"
            ) from None
    keys = TerminalKeys(clock) if (keyboard and (cfg.pedal.keyboard_fallback or main_pedal is None)) else None
    return MergedPedal(main_pedal, keys), scripted_pedal


def align_planner(cfg: RigConfig, kin: ArmKinematics, ee_vmax: float) -> Planner | None:
    """OMPL over the exact collision check, or None for the loop's joint interpolation
    (``[arm] planner = "joint"``)."""
    if cfg.arm.planner != "ompl":
        return None
    collision = ArmCollision(kin, cfg.end_effector.collision_box_m, cfg.table_top_m, cfg.table_xy_m)
    planner = OmplPlanner(
        lambda q: not collision.in_collision(q),
        collision.reason,
        kin.lower,
        kin.upper,
        cfg.arm.velocity_limit_rad_s,
        cfg.arm.acceleration_limit_rad_s2,
        ee_vmax,
        timeout_s=cfg.arm.planning_timeout_s,
        check_dt=1.0 / cfg.control_rate_hz,
    )
    return planner  # build_rig warms it up (so that the first align does not pay for it)


def add_cameras(rig: Rig, task: TaskConfig, world: WorldProcesses | None) -> None:
    """The rig's cameras, each with its first frame taken; the sim ones render the task's world
    (``world``: their render processes, started by ``start_render_processes``)."""
    cfg, src = rig.cfg, rig.cfg.source_file or "<rig>"
    if world is not None:
        rig.world = world
        world.arm_q_fn, world.ee_q_fn = rig.arm.read_q, rig.ee.read_q
        world.poses_fn = rig.physics.object_matrices if rig.physics is not None else None
        try:
            world.wait_ready()
        except RuntimeError as exc:
            rig.close()
            raise ConfigError(src, "cameras", "sim", f"sim cameras that start ({exc})") from None
    for cam_cfg in cfg.cameras:
        try:
            cam = _camera(cfg, cam_cfg, rig, rig.clock)
        except (OSError, RuntimeError, ValueError, ImportError) as exc:
            rig.close()
            raise ConfigError(src, f"cameras.{cam_cfg.name}", cam_cfg.kind, f"a camera that starts ({exc})") from None
        rig.cameras.append(cam)
        try:
            cam.grab()  # the first frame (a sim camera builds its GL scene, about a second): not in an episode
        except (OSError, RuntimeError) as exc:
            rig.close()
            why = f"a camera that gives a frame ({exc})"
            raise ConfigError(src, f"cameras.{cam_cfg.name}", cam_cfg.kind, why) from None


def physics_world(cfg: RigConfig, task: TaskConfig, clock) -> PhysicsWorld | None:
    """The sim rig's MuJoCo world (``[sim] physics``), or None (a real arm, or the kinematic sim)."""
    if not uses_physics(cfg):
        return None
    world = PhysicsWorld(cfg, task.scene, clock, n_balls=task.balls, balls_in=task.balls_in)
    world.reset(np.asarray(cfg.arm.home_q, float), np.zeros(16 if cfg.end_effector.kind == "leap" else 1))
    return world


def arm_and_end_effector(
    cfg: RigConfig, kin, adapter, ee_vmax: float, clock, physics: PhysicsWorld | None = None
) -> tuple[Arm, EndEffector]:
    src = cfg.source_file or "<rig>"
    if physics is not None:
        arm = PhysicsArm(physics, kin.joint_names, kin.lower, kin.upper)
        ee = PhysicsEndEffector(physics, adapter.kind, adapter.dof, adapter.lower, adapter.upper)
        return arm, ee
    if cfg.arm.kind == "sim":
        arm = SimArm(kin.joint_names, cfg.arm.home_q, kin.lower, kin.upper, cfg.arm.velocity_limit_rad_s, clock)
    else:
        from collect.robots.xarm import XArmDriver, XArmError

        try:
            arm = XArmDriver(cfg.arm.ip, kin, cfg.arm.velocity_limit_rad_s, cfg.control_rate_hz, clock)
            arm.connect()
        except (XArmError, OSError, ImportError) as exc:
            raise ConfigError(src, "arm.ip", cfg.arm.ip, f"a reachable xArm ({exc})") from None
    d = cfg.end_effector
    try:
        if d.driver == "sim":
            ee = SimEndEffector(adapter.kind, adapter.dof, adapter.open_q, adapter.lower, adapter.upper, ee_vmax, clock)
        elif d.driver == "dynamixel":
            if d.kind != "leap":
                raise ValueError("the dynamixel driver drives the LEAP hand (end_effector.kind = 'leap')")
            from collect.robots.leap_dynamixel import LeapDynamixel

            ee = LeapDynamixel(
                d.port,
                d.baudrate,
                d.kp,
                d.kp_side,
                d.kd,
                d.kd_side,
                d.ki,
                d.current_limit_ma,
                d.comm_retries,
                adapter.lower,
                adapter.upper,
            )
            ee.connect()
        else:  # the xArm's own gripper or vacuum
            from collect.robots.xarm import XArmDriver, XArmGripper, XArmVacuum

            if not isinstance(arm, XArmDriver) or d.kind == "leap":
                raise ValueError(
                    "end_effector.driver = 'xarm' is the xArm gripper or vacuum on an xArm (arm.kind = 'xarm')"
                )
            ee = XArmGripper(arm) if d.kind == "gripper" else XArmVacuum(arm)
            ee.connect()
    except Exception as exc:  # DynamixelError, XArmError, ValueError
        arm.close()
        raise ConfigError(src, "end_effector.driver", d.driver, f"an end effector that starts ({exc})") from None
    return arm, ee


def _camera(cfg: RigConfig, cam_cfg, rig, clock):
    from collect.devices.camera import OpenCVCamera, RealSenseCamera

    if cam_cfg.kind == "sim":
        return SimCamera(
            cam_cfg.name,
            intrinsics_of(cam_cfg),
            look_at(cam_cfg.position_m, cam_cfg.look_at_m),
            cam_cfg.fps,
            rig.world.camera_renderer(cam_cfg.name),
            clock,
            cam_cfg.jpeg_quality,
        )
    if cam_cfg.kind == "realsense":
        return RealSenseCamera(
            cam_cfg.name, cam_cfg.serial, cam_cfg.width, cam_cfg.height, cam_cfg.fps, clock, cam_cfg.jpeg_quality
        )
    K = intrinsics_of(cam_cfg)
    if cam_cfg.intrinsics_file:
        K = load_intrinsics(cam_cfg.intrinsics_file, cam_cfg.width, cam_cfg.height)
    return OpenCVCamera(
        cam_cfg.name, cam_cfg.device, cam_cfg.width, cam_cfg.height, cam_cfg.fps, K, clock, cam_cfg.jpeg_quality
    )


def load_intrinsics(path: str, width: int, height: int) -> CameraIntrinsics:
    """fx, fy, cx, cy (+ distortion) from a JSON file (e.g. from OpenCV's checkerboard calibration)."""
    import json

    try:
        d = json.loads(Path(path).read_text())
        return CameraIntrinsics(
            width,
            height,
            float(d["fx"]),
            float(d["fy"]),
            float(d["cx"]),
            float(d["cy"]),
            tuple(float(x) for x in d.get("distortion", (0, 0, 0, 0, 0))),
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(
            f"intrinsics file {path}: {type(exc).__name__}: {exc} (expected JSON with fx, fy, cx, cy)"
        ) from None


def body_source(cfg: RigConfig, clock, operator: ScriptedOperator | None, virtual: dict | None = None) -> BodySource:
    """The configured mocap suit stream (or the scripted operator's, a replay, keys, a gamepad or a
    VR controller)."""
    b = cfg.body
    if b.source in VIRTUAL_SOURCES:
        if not virtual or b.source not in virtual:
            raise ValueError(f"body.source = {b.source!r} needs its virtual input (virtual_inputs)")
        return virtual[b.source].body
    if b.source == "scripted":
        return ScriptedBodySource(operator, clock)
    if b.source == "vmc":
        return VmcSource(clock, b.address, b.port)
    if b.source == "rebocap":
        return RebocapSource(clock, b.port, b.quat_order, b.preset)
    if not b.file:
        raise ValueError("body.source = 'replay' needs body.file")
    if b.file.endswith(".npz"):
        return amass_replay(b.file, clock)
    return mcap_replay(b.file, clock, T_BODY)


def hand_source(cfg: RigConfig, clock, operator: ScriptedOperator | None, virtual: dict | None = None) -> HandSource:
    """The configured glove stream (or the scripted operator's, a replay, or a closure from keys, a
    trigger or a VR controller)."""
    h = cfg.hand_input
    if h.source in VIRTUAL_SOURCES:
        if not virtual or h.source not in virtual:
            raise ValueError(f"hand_input.source = {h.source!r} needs its virtual input (virtual_inputs)")
        return virtual[h.source].hand
    if h.source == "scripted":
        return ScriptedHandSource(operator, clock, h.side)
    if h.source == "udcap":
        return UdcapSource(clock, h.address, h.port, h.side)
    if not h.file:
        raise ValueError("hand_input.source = 'replay' needs hand_input.file")
    return mcap_replay(h.file, clock, T_GLOVE)
