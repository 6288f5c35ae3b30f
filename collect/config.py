"""Rig and task configuration (TOML), validated on load.

Every problem is reported as one line that names the file, the key, the value found and what was
expected, so that an operator can fix a config without reading a traceback.

The schema is written as dataclasses; each field's metadata says what a valid value is. The
loader walks the TOML table against the dataclass, refuses unknown keys (a typo must not be
silently ignored: ``contol_rate_hz`` would otherwise leave the default in place), checks types,
ranges and choices, and builds the dataclass.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

PACKAGE_DIR = Path(str(importlib.resources.files("collect")))  # works for editable and plain installs
DEFAULT_RIG = PACKAGE_DIR / "rigs" / "sim.toml"
TASKS_DIR = PACKAGE_DIR / "tasks"  # the shipped tasks; --task also takes a path to a task TOML


class ConfigError(ValueError):
    """A config file is wrong. ``str(err)`` is the one line shown to the user."""

    def __init__(self, file: str | Path, key: str, value: Any, expected: str):
        self.file, self.key, self.value, self.expected = str(file), key, value, expected
        shown = "<missing>" if value is _MISSING else repr(value)
        super().__init__(f"{file}: {key} = {shown}: expected {expected}")


_MISSING = object()


def spec(
    default: Any = dataclasses.MISSING,
    *,
    expected: str | None = None,
    choices=None,
    min=None,
    max=None,
    length=None,
    pattern: str | None = None,
    secret: bool = False,
    default_factory=dataclasses.MISSING,
) -> Any:
    """A dataclass field with validation metadata. ``pattern``: a regex a string must match in full;
    ``secret``: the value never leaves the process (``to_dict`` redacts it from logs and manifests)."""
    meta = {
        "expected": expected,
        "choices": choices,
        "min": min,
        "max": max,
        "length": length,
        "pattern": pattern,
        "secret": secret,
    }
    if default_factory is not dataclasses.MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


# ----------------------------------------------------------------------------------------------
# Rig


@dataclass(frozen=True)
class ArmConfig:
    kind: str = spec("sim", choices=("sim", "xarm"))
    model: str = spec("xarm6", expected="'xarm6' or a path to a URDF file")
    ip: str = spec("", expected="the arm controller's IP address (xarm only)")
    home_q: tuple[float, ...] = spec(
        default_factory=lambda: (0.0, -0.6, -0.9, 0.0, 1.5, 0.0), length=6, expected="6 joint angles in rad"
    )
    # Flange-to-tool transform: the end effector's grasp point, in the flange frame (m).
    tool_offset_m: tuple[float, ...] = spec(default_factory=lambda: (0.0, 0.0, 0.0), length=3)
    velocity_limit_rad_s: float = spec(
        3.14, min=0.01, max=3.14, expected="a joint speed in rad/s within the xArm6's 3.14"
    )
    acceleration_limit_rad_s2: float = spec(20.0, min=0.1, max=20.0)
    # The tool point must stay inside this box (robot base frame, m); outside, the arm holds.
    workspace_min_m: tuple[float, ...] = spec(default_factory=lambda: (-0.2, -0.7, 0.02), length=3)
    workspace_max_m: tuple[float, ...] = spec(default_factory=lambda: (0.8, 0.7, 0.9), length=3)
    # Align planner: 'ompl' (RRT-Connect over the exact collision check, toppra timing) or 'joint'
    # (the straight joint-space interpolation, no collision check).
    planner: str = spec("ompl", choices=("ompl", "joint"))
    planning_timeout_s: float = spec(1.0, min=0.05, max=30.0)


@dataclass(frozen=True)
class EndEffectorConfig:
    kind: str = spec("leap", choices=("leap", "gripper", "vacuum"))
    driver: str = spec("sim", choices=("sim", "dynamixel", "xarm"))
    glove_map: str = spec("udcap_leap_right", expected="a glove map name or a path to a TOML map")
    model: str = spec("leap_right", expected="'leap_right' (the project's model) or a path to a hand URDF")
    # CPN + CCN weights: 'default' = the shipped ones for the project's LEAP model, 'off', or a path.
    collision_nets: str = spec("default", expected="'default', 'off' or a weights file from collect train-collision")
    port: str = spec("/dev/ttyUSB0")
    # LEAP over Dynamixel (leap_hand.md): current-based position control, gains and current limit.
    baudrate: int = spec(4_000_000, min=9600, max=4_500_000)
    kp: int = spec(600, min=0, max=16383)
    kp_side: int = spec(450, min=0, max=16383)  # the abduction motors 0 / 4 / 8
    kd: int = spec(200, min=0, max=16383)
    kd_side: int = spec(150, min=0, max=16383)
    ki: int = spec(0, min=0, max=16383)
    current_limit_ma: float = spec(350.0, min=10.0, max=550.0)
    comm_retries: int = spec(3, min=0, max=20)
    # The end effector as one box on the flange for the arm's collision checks (m), from the
    # flange along its z axis.
    collision_box_m: tuple[float, ...] = spec(default_factory=lambda: (0.10, 0.10, 0.08), length=3)


@dataclass(frozen=True)
class BodyInputConfig:
    # web: the viewer page's keys, mouse and gamepad; webxr: a VR controller; gamepad: a USB pad on
    # this machine (evdev). Their settings: [virtual_input].
    source: str = spec("scripted", choices=("scripted", "rebocap", "vmc", "replay", "web", "webxr", "gamepad"))
    address: str = spec("127.0.0.1")
    port: int = spec(39539, min=1, max=65535)
    stall_timeout_ms: float = spec(100.0, min=1.0, max=10_000.0)
    rate_hz: float = spec(60.0, min=1.0, max=1000.0)
    file: str = spec("", expected="a motion file for source = 'replay' (AMASS .npz or an episode .mcap)")
    quat_order: str = spec("xyzw", choices=("xyzw", "wxyz"))  # Rebocap: to be checked on a device
    preset: str = spec("default", choices=("default", "smplx"))  # Rebocap coordinate preset


@dataclass(frozen=True)
class HandInputConfig:
    # web / webxr / gamepad: a hand closure from keys, the mouse wheel or a trigger ([virtual_input]).
    source: str = spec("scripted", choices=("scripted", "udcap", "replay", "web", "webxr", "gamepad"))
    address: str = spec("127.0.0.1")
    port: int = spec(5555, min=1, max=65535)
    side: str = spec("right", choices=("left", "right"))
    stall_timeout_ms: float = spec(100.0, min=1.0, max=10_000.0)
    rate_hz: float = spec(100.0, min=1.0, max=1000.0)
    file: str = spec("", expected="an episode .mcap to replay for source = 'replay'")


@dataclass(frozen=True)
class PedalConfig:
    kind: str = spec("scripted", choices=("scripted", "keyboard", "evdev"))
    # three_switch: switch 0 = preview (hold), 1 = success, 2 = failure.
    # single: hold = preview; a quick double tap = success, a triple tap = failure.
    layout: str = spec("three_switch", choices=("three_switch", "single"))
    tap_max_s: float = spec(0.25, min=0.05, max=2.0, expected="the longest press (s) read as a tap")
    gesture_window_s: float = spec(0.6, min=0.1, max=5.0, expected="the longest gap (s) between taps of one gesture")
    device: str = spec("", expected="an evdev device path or vendor:product")
    # evdev: the key of each switch (a 3-switch pedal often sends a, b, c; a single one sends b).
    keys: tuple[str, ...] = spec(
        default_factory=lambda: ("KEY_A", "KEY_B", "KEY_C"),
        expected="evdev key names, one per switch: preview, success, failure",
    )
    grab: bool = spec(True)  # keep the pedal's keystrokes from other applications
    keyboard_fallback: bool = spec(True)


@dataclass(frozen=True)
class CameraConfig:
    name: str = spec(expected="a camera name (letters, digits, _)")
    kind: str = spec("sim", choices=("sim", "realsense", "opencv"))
    width: int = spec(640, min=16, max=4096)
    height: int = spec(480, min=16, max=4096)
    fps: float = spec(30.0, min=1.0, max=120.0)
    jpeg_quality: int = spec(85, min=10, max=100)
    serial: str = spec("")  # realsense: the device's serial number ("" = the only one)
    device: str = spec("0", expected="opencv: a camera index (0) or a device path / video file")
    # opencv: a JSON file with fx, fy, cx, cy (and distortion) from a checkerboard calibration;
    # without it the config's fx / fy and the image centre are used (a warning says so).
    intrinsics_file: str = spec("")
    fx: float = spec(600.0, min=1.0)
    fy: float = spec(600.0, min=1.0)
    # Where the camera is in the robot base frame (m): exact for a sim camera; for a real one a
    # rough placement that aims the calibration poses (the calibration file gives the true pose).
    position_m: tuple[float, ...] = spec(default_factory=lambda: (1.2, 0.0, 0.8), length=3)
    look_at_m: tuple[float, ...] = spec(default_factory=lambda: (0.3, 0.0, 0.1), length=3)


@dataclass(frozen=True)
class MappingConfig:
    """Operator wrist -> robot end effector: p_e = p_e0 + S R_bh (p_w - p_w0), R_e = R_bh R_w R_wt."""

    scale: float = spec(1.0, min=0.05, max=10.0)
    # Orientation of the human world frame (feet midpoint, SMPL-X axes: x left, y up, z forward)
    # in the robot base frame, as roll/pitch/yaw in degrees (extrinsic xyz). The default says the
    # operator faces the robot's +x with y up: human z -> robot x, human x -> robot y.
    human_to_robot_rpy_deg: tuple[float, ...] = spec(default_factory=lambda: (90.0, 0.0, 90.0), length=3)
    # Fixed rotation from the human wrist frame to the robot tool frame (deg).
    wrist_to_tool_rpy_deg: tuple[float, ...] = spec(default_factory=lambda: (0.0, 90.0, 0.0), length=3)
    lowpass_hz: float = spec(0.0, min=0.0, max=100.0, expected="a cutoff in Hz (0 = off)")


@dataclass(frozen=True)
class CalibrationConfig:
    """Camera calibration with tag36h11 AprilTags (`collect calibrate cameras`)."""

    tag_size_m: float = spec(0.08, min=0.01, max=1.0, expected="the edge of the tag's black square in m")
    ee_tag_id: int = spec(0, min=0, max=586)  # the tag on the end effector's bracket (fixed cameras)
    table_tag_id: int = spec(1, min=0, max=586)  # the tag on the table (floating cameras)
    # The table tag is printed larger: a floating camera's pose rests on that one tag's pose.
    table_tag_size_m: float = spec(0.15, min=0.01, max=1.0)
    poses: int = spec(12, min=4, max=100, expected="robot poses per fixed camera (>= 4)")
    max_age_days: float = spec(30.0, min=0.0)  # an older calibration file loads with a warning
    # Per camera: "fixed" (eye-to-hand, from robot poses) or "floating" (from the table tag).
    floating_cameras: tuple[str, ...] = spec(default_factory=tuple)
    # Where the bracket holds the end-effector tag in the tool frame, roughly: the robot poses are
    # aimed with it and the solver finds the exact one. The sim rig mounts its tag exactly here.
    ee_tag_offset_m: tuple[float, ...] = spec(default_factory=lambda: (0.0, -0.13, 0.02), length=3)
    ee_tag_rpy_deg: tuple[float, ...] = spec(default_factory=lambda: (180.0, 0.0, 0.0), length=3)
    # The sim rig's table tag (a real rig's lies wherever it was stuck; calibration finds it).
    sim_table_tag_xy_m: tuple[float, ...] = spec(default_factory=lambda: (0.62, 0.32), length=2)
    sim_table_tag_yaw_deg: float = spec(20.0)


@dataclass(frozen=True)
class PreviewConfig:
    """The virtual robot over the camera images, and the viewer page that shows it."""

    enabled: bool = spec(True)
    fps: float = spec(15.0, min=1.0, max=60.0, expected="composited frames per second (renders are dropped beyond)")
    opacity: float = spec(0.55, min=0.05, max=1.0)
    tint_rgb: tuple[int, ...] = spec(default_factory=lambda: (60, 200, 255), length=3)
    occlusion: bool = spec(True)  # real objects nearer than the virtual robot hide it (needs depth)
    show_in_teleop: bool = spec(False)  # draw the robot's command as a ghost outside PREVIEW too
    viewer: bool = spec(True)
    # 127.0.0.1 keeps the page on this machine. A headset on the LAN needs the LAN address here.
    host: str = spec("127.0.0.1")
    port: int = spec(8765, min=0, max=65535, expected="a TCP port (0: any free one)")
    # The page's access token; empty: a new random one each run. Fixed, a headset can bookmark the URL.
    token: str = spec(
        "",
        pattern=r"([A-Za-z0-9_-]{16,128})?",
        secret=True,
        expected="16 to 128 letters, digits, '-' or '_' (or empty: a random token each run)",
    )
    jpeg_quality: int = spec(75, min=10, max=100)


@dataclass(frozen=True)
class SimConfig:
    """The simulated rig's world (arm.kind = "sim")."""

    # MuJoCo physics: the arm and end effector servoed, objects that move through contact. False:
    # kinematic joints that follow the commands and a world that never moves.
    physics: bool = spec(True)
    # Every episode's object start poses are drawn from this seed, the session and the episode index.
    seed: int = spec(0, min=0)
    # The scripted operator's error in judging where an object is (m, standard deviation, drawn per
    # episode): with the preview they see the virtual robot reach and correct; without it they judge
    # the real robot's camera views alone, so they miss by more, and physics decides what follows.
    operator_error_preview_m: float = spec(0.0, min=0.0, max=0.1)
    operator_error_no_preview_m: float = spec(0.01, min=0.0, max=0.1)


@dataclass(frozen=True)
class VirtualInputConfig:
    """Keys, gamepads and VR controllers ([body] / [hand_input] source = web, webxr or gamepad)."""

    speed_m_s: float = spec(0.10, min=0.005, max=1.0, expected="the tool's speed at a full key or stick (m/s)")
    rot_speed_deg_s: float = spec(45.0, min=1.0, max=360.0)
    speed_levels: tuple[float, ...] = spec(
        default_factory=lambda: (0.3, 1.0, 2.0), min=0.05, max=5.0, expected="speed multipliers (keys 1, 2, 3)"
    )
    closure_per_s: float = spec(1.5, min=0.1, max=20.0, expected="how fast a held key closes the hand (1/s)")
    wheel_step: float = spec(0.1, min=0.01, max=1.0, expected="the closure one mouse-wheel notch adds")
    dead_zone: float = spec(0.12, min=0.0, max=0.9, expected="stick values read as 0 below this")
    max_message_hz: float = spec(200.0, min=10.0, max=2000.0, expected="messages a second a source accepts")
    reach_m: float = spec(0.8, min=0.05, max=2.0, expected="how far the keys' target may go from its start (m)")
    # The camera whose view aligns the keys and sticks (right / forward on the table); "" = the first.
    view: str = spec("")
    xr_max_jump_m: float = spec(0.15, min=0.01, max=2.0, expected="the largest controller move between two messages")
    xr_grip_to_wrist_rpy_deg: tuple[float, ...] = spec(default_factory=lambda: (0.0, 0.0, 0.0), length=3)
    grasp_map: str = spec("leap_grasp", expected="a grasp synergy map name or a path to one (LEAP closure)")
    gamepad_device: str = spec("", expected="the pad's evdev path or vendor:product (source = 'gamepad')")
    # The pad's buttons that act as pedal switches (standard layout): preview (hold), success, failure.
    pad_pedal_buttons: tuple[int, ...] = spec(default_factory=lambda: (0, 9, 8), length=3, min=0, max=15)


@dataclass(frozen=True)
class RigConfig:
    name: str = spec("sim")
    control_rate_hz: float = spec(
        100.0, min=10.0, max=250.0, expected="a control rate in Hz within 10..250 (xArm servo max)"
    )
    output_root: str = spec("datasets")
    calibration_root: str = spec("calibration", expected="the folder of per-operator and camera calibrations")
    # The table the arm stands on: its top height and extent (x0, y0, x1, y1) in the base frame (m).
    table_top_m: float = spec(0.0, min=-2.0, max=2.0)
    table_xy_m: tuple[float, ...] = spec(default_factory=lambda: (-0.3, -0.8, 1.0, 0.8), length=4)
    arm: ArmConfig = spec(default_factory=ArmConfig)
    end_effector: EndEffectorConfig = spec(default_factory=EndEffectorConfig)
    body: BodyInputConfig = spec(default_factory=BodyInputConfig)
    hand_input: HandInputConfig = spec(default_factory=HandInputConfig)
    pedal: PedalConfig = spec(default_factory=PedalConfig)
    mapping: MappingConfig = spec(default_factory=MappingConfig)
    cameras: tuple[CameraConfig, ...] = spec(default_factory=tuple)
    calibration: CalibrationConfig = spec(default_factory=CalibrationConfig)
    preview: PreviewConfig = spec(default_factory=PreviewConfig)
    sim: SimConfig = spec(default_factory=SimConfig)
    virtual_input: VirtualInputConfig = spec(default_factory=VirtualInputConfig)
    source_file: str = spec("")


# ----------------------------------------------------------------------------------------------
# Task


@dataclass(frozen=True)
class Keyframe:
    """One pose of the scripted operator, in the robot base frame relative to the start pose."""

    t: float = spec(min=0.0, expected="a time in s from the episode start")
    pos: tuple[float, ...] = spec(length=3, expected="a displacement [dx, dy, dz] in m")
    rpy: tuple[float, ...] = spec(
        default_factory=lambda: (180.0, 0.0, 0.0), length=3, expected="the tool orientation [roll, pitch, yaw] in deg"
    )
    grip: float = spec(0.0, min=0.0, max=1.0, expected="hand closure 0 (open) .. 1 (closed)")
    # On the physics sim rig: the keyframe moves with this scene object's drawn start pose (its
    # offset from the task's nominal position), so scripted demos follow the objects.
    relative_to: str = spec("", expected="the name of a [[scene]] object, or empty")


@dataclass(frozen=True)
class PedalAction:
    t: float = spec(min=0.0)
    # judge: the scripted operator marks what the sim world shows (success if the task's predicate holds).
    action: str = spec(choices=("press", "release", "success", "failure", "judge"))


SHAPES = ("box", "cylinder", "sphere", "mug", "cup", "bowl", "pitcher", "rack", "area")
SUCCESS_KINDS = ("none", "hang", "pick_place", "pour", "box_rotation", "cup_stacking")


@dataclass(frozen=True)
class SuccessConfig:
    """What success means in the physics world, computed from the object poses and contacts."""

    kind: str = spec("none", choices=SUCCESS_KINDS)
    object: str = spec("", expected="the [[scene]] object the task moves")
    target: str = spec("", expected="the [[scene]] object it must end on, in or at")
    hold_s: float = spec(1.0, min=0.0, max=30.0, expected="seconds the condition must hold")
    min_balls: int = spec(3, min=1, max=100, expected="balls that must end in the target (pour)")
    min_turn_deg: float = spec(80.0, min=1.0, max=180.0, expected="the box's turn about the vertical (box_rotation)")
    max_tilt_deg: float = spec(15.0, min=1.0, max=90.0, expected="how far from upright the object may end")


@dataclass(frozen=True)
class SceneObject:
    name: str = spec()
    size_m: tuple[float, ...] = spec(
        length=3, expected="[x, y, z] extent in m (cylindrical shapes: diameter, -, height)"
    )
    position_m: tuple[float, ...] = spec(length=3, expected="its centre in the base frame, m (z: half its height)")
    color: tuple[int, ...] = spec(default_factory=lambda: (200, 120, 60), length=3)
    shape: str = spec("box", choices=SHAPES)
    # 0: fixed to the table (scenery); > 0: a free body on the physics sim rig.
    mass_kg: float = spec(0.0, min=0.0, max=20.0)
    yaw_deg: float = spec(0.0, min=-360.0, max=360.0)
    # Each episode draws the start pose uniformly within +- these of the nominal one (seeded).
    randomize_xy_m: tuple[float, ...] = spec(default_factory=lambda: (0.0, 0.0), length=2, min=0.0, max=0.5)
    randomize_yaw_deg: float = spec(0.0, min=0.0, max=180.0)


@dataclass(frozen=True)
class OperatorScript:
    keyframes: tuple[Keyframe, ...] = spec(expected="a list of keyframes, t increasing, at least 2")
    pedal: tuple[PedalAction, ...] = spec(default_factory=tuple)


@dataclass(frozen=True)
class TaskConfig:
    name: str = spec()
    instruction: str = spec(expected="the instruction text shown to the operator")
    time_limit_s: float = spec(min=1.0, max=3600.0)
    operator: OperatorScript = spec(expected="a scripted operator table [operator]")
    episodes_per_condition: int = spec(10, min=1, max=1000)
    scene: tuple[SceneObject, ...] = spec(default_factory=tuple)
    success: SuccessConfig = spec(default_factory=SuccessConfig)
    balls: int = spec(0, min=0, max=40, expected="small balls in the [[scene]] object named by balls_in (pour)")
    balls_in: str = spec("")
    source_file: str = spec("")


# ----------------------------------------------------------------------------------------------
# Loader


def _describe(tp) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        return "a list"
    if dataclasses.is_dataclass(tp):
        return "a table"
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(tp, str(tp))


def _convert(value: Any, tp, meta: dict, file, key: str):
    expected = meta.get("expected")

    def fail(what: str | None = None):
        raise ConfigError(file, key, value, what or expected or _describe(tp))

    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            fail(f"a table ({_describe(tp)})")
        return _build(tp, value, file, key)
    if origin is tuple:
        if not isinstance(value, list):
            fail()
        (item_tp, _ellipsis) = typing.get_args(tp)
        if meta.get("length") is not None and len(value) != meta["length"]:
            fail(expected or f"a list of {meta['length']} values")
        items = tuple(_convert(v, item_tp, {}, file, f"{key}[{i}]") for i, v in enumerate(value))
        for i, v in enumerate(items):
            _check_range(v, meta, file, f"{key}[{i}]", expected)
        return items
    if tp is bool:
        if not isinstance(value, bool):
            fail()
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail()
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail()
        value = float(value)
        if not math.isfinite(value):
            fail()
    elif tp is str:
        if not isinstance(value, str):
            fail()
        if meta.get("pattern") is not None and not re.fullmatch(meta["pattern"], value):
            fail()
    if meta.get("choices") is not None and value not in meta["choices"]:
        fail("one of " + ", ".join(repr(c) for c in meta["choices"]))
    _check_range(value, meta, file, key, expected)
    return value


def _check_range(value, meta, file, key, expected):
    lo, hi = meta.get("min"), meta.get("max")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            rng = f"{lo if lo is not None else '-inf'}..{hi if hi is not None else 'inf'}"
            raise ConfigError(file, key, value, f"{expected or 'a value'} in {rng}")


def _build(cls, table: dict, file, prefix: str = ""):
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in table:
        if name not in fields or name == "source_file":
            where = f"{prefix}.{name}" if prefix else name
            raise ConfigError(
                file,
                where,
                table[name],
                f"no such key; known keys: {', '.join(k for k in fields if k != 'source_file')}",
            )
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name in table:
            tp = hints[name]
            if isinstance(tp, types.UnionType):
                tp = typing.get_args(tp)[0]
            kwargs[name] = _convert(table[name], tp, dict(f.metadata), file, key)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(file, key, _MISSING, f.metadata.get("expected") or _describe(hints[name]))
    return cls(**kwargs)


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, "<file>", str(path), "an existing TOML file") from None
    except IsADirectoryError:
        raise ConfigError(path, "<file>", str(path), "a TOML file, not a folder") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<syntax>", str(exc), "valid TOML") from None
    except UnicodeDecodeError:
        raise ConfigError(path, "<file>", "<binary>", "a UTF-8 TOML file") from None


def load_rig(path: str | Path | None = None) -> RigConfig:
    """A rig file, or the name of one shipped in collect/rigs/ (``sim``, ``sim_keyboard``)."""
    path = Path(path) if path else DEFAULT_RIG
    shipped = DEFAULT_RIG.parent / f"{path}.toml"
    if not path.suffix and not path.exists() and shipped.exists():
        path = shipped
    table = _read_toml(path)
    if "rig" in table:
        # Top-level [rig] holds the scalar settings; the device sections stand beside it.
        table = {**table.pop("rig"), **table}
    cams = table.get("cameras")
    names = [c.get("name") for c in cams] if isinstance(cams, list) else []
    rig = _build(RigConfig, table, path)
    if len(set(names)) != len(names):
        raise ConfigError(path, "cameras.name", names, "unique camera names")
    if rig.end_effector.kind == "leap" and rig.end_effector.driver == "xarm":
        raise ConfigError(path, "end_effector.driver", "xarm", "'sim' or 'dynamixel' for a LEAP hand")
    if rig.arm.kind == "xarm" and not rig.arm.ip:
        raise ConfigError(path, "arm.ip", "", "the arm controller's IP address for kind = 'xarm'")
    return dataclasses.replace(rig, source_file=str(path))


def task_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return TASKS_DIR / f"{name_or_path}.toml"


def known_tasks() -> list[str]:
    return sorted(p.stem for p in TASKS_DIR.glob("*.toml"))


def load_task(name_or_path: str) -> TaskConfig:
    path = task_path(name_or_path)
    if not path.exists():
        raise ConfigError(
            path, "--task", name_or_path, "a known task (" + ", ".join(known_tasks()) + ") or a task TOML file"
        )
    table = _read_toml(path)
    if "task" in table:
        table = {**table.pop("task"), **table}
    task = _build(TaskConfig, table, path)
    kfs = task.operator.keyframes
    if len(kfs) < 2:
        raise ConfigError(path, "operator.keyframes", len(kfs), "at least 2 keyframes")
    for i in range(1, len(kfs)):
        if kfs[i].t <= kfs[i - 1].t:
            raise ConfigError(
                path, f"operator.keyframes[{i}].t", kfs[i].t, f"a time after the previous keyframe's {kfs[i - 1].t}"
            )
    names = [o.name for o in task.scene]
    if len(set(names)) != len(names):
        raise ConfigError(path, "scene.name", names, "unique scene object names")
    for i, k in enumerate(kfs):
        if k.relative_to and k.relative_to not in names:
            raise ConfigError(
                path,
                f"operator.keyframes[{i}].relative_to",
                k.relative_to,
                "the name of a [[scene]] object: " + ", ".join(names),
            )
    for key in ("object", "target"):
        v = getattr(task.success, key)
        if v and v not in names:
            raise ConfigError(path, f"success.{key}", v, "the name of a [[scene]] object: " + ", ".join(names))
    if task.success.kind != "none" and not task.success.object:
        raise ConfigError(path, "success.object", "", f"the object that {task.success.kind} moves")
    if task.balls and task.balls_in not in names:
        raise ConfigError(path, "balls_in", task.balls_in, "the [[scene]] object the balls start in")
    for i, p in enumerate(task.operator.pedal):
        if p.t > task.time_limit_s:
            raise ConfigError(
                path, f"operator.pedal[{i}].t", p.t, f"a time within the task's time limit {task.time_limit_s} s"
            )
    return dataclasses.replace(task, source_file=str(path))


REDACTED = "<redacted>"


def to_dict(cfg) -> dict:
    """A plain dict of a config (for MCAP metadata and the session manifest), secrets redacted."""

    def walk(obj):
        if dataclasses.is_dataclass(obj):
            return {
                f.name: (REDACTED if f.metadata.get("secret") and getattr(obj, f.name) else walk(getattr(obj, f.name)))
                for f in dataclasses.fields(obj)
            }
        if isinstance(obj, (list, tuple)):
            return type(obj)(walk(v) for v in obj)
        return obj

    return walk(cfg)
