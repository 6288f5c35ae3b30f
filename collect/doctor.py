"""`collect doctor`: what the rig config expects, and what is actually there.

Each check is quick and never moves anything: the arm's address is probed with a TCP connect, a
serial port is opened and the LEAP motors pinged, RealSense serials are listed, a pedal device is
looked up, and each input stream's UDP port is listened on for a moment. Verdicts: ok, warn
(works, but look), fail (the session would not start or would be wrong).
"""

from __future__ import annotations

import glob
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

OK, WARN, FAIL = "ok", "warn", "fail"
XARM_PORT = 502  # the controller's command port (the SDK's control connection)


@dataclass
class Check:
    item: str
    expected: str
    verdict: str
    detail: str


def _serial_ports() -> list[str]:
    return sorted(glob.glob("/dev/ttyUSB*") + glob.glob("/dev/ttyACM*") + glob.glob("/dev/serial/by-id/*"))


def check_arm(cfg, timeout_s: float) -> Check:
    a = cfg.arm
    if a.kind == "sim":
        return Check("arm", "simulated xArm6", OK, "no hardware needed")
    if not a.ip:
        return Check("arm", "xArm", FAIL, "arm.ip is empty")
    t = time.perf_counter()
    try:
        with socket.create_connection((a.ip, XARM_PORT), timeout=timeout_s):
            pass
    except OSError as exc:
        return Check(
            "arm",
            f"xArm at {a.ip}",
            FAIL,
            f"no answer on {a.ip}:{XARM_PORT} ({exc.strerror or exc}); power, cable, same subnet?",
        )
    return Check(
        "arm",
        f"xArm at {a.ip}",
        OK,
        f"controller answers on port {XARM_PORT} ({(time.perf_counter() - t) * 1000:.0f} ms)",
    )


def check_end_effector(cfg, sdk=None) -> Check:
    d = cfg.end_effector
    if d.driver == "sim":
        return Check("end effector", f"simulated {d.kind}", OK, "no hardware needed")
    if d.driver == "xarm":
        ok = cfg.arm.kind == "xarm"
        return Check(
            "end effector",
            f"xArm {d.kind}",
            OK if ok else FAIL,
            "through the arm's controller" if ok else "needs arm.kind = 'xarm'",
        )
    expected = f"LEAP hand on {d.port} at {d.baudrate} baud"
    if not os.path.exists(d.port):
        ports = _serial_ports()
        return Check(
            "end effector", expected, FAIL, f"{d.port} does not exist; serial ports here: {', '.join(ports) or 'none'}"
        )
    if not os.access(d.port, os.R_OK | os.W_OK):
        return Check("end effector", expected, FAIL, f"no permission on {d.port} (add yourself to the dialout group)")
    if sdk is None:
        import dynamixel_sdk as sdk
    port = sdk.PortHandler(d.port)
    try:
        if not port.openPort() or not port.setBaudRate(d.baudrate):
            return Check("end effector", expected, FAIL, f"cannot open {d.port} at {d.baudrate} baud")
        ph = sdk.PacketHandler(2.0)
        found = [i for i in range(16) if ph.ping(port, i)[1] == sdk.COMM_SUCCESS]
    except Exception as exc:
        return Check("end effector", expected, FAIL, f"{d.port}: {exc}")
    finally:
        try:
            port.closePort()
        except Exception:
            pass
    missing = sorted(set(range(16)) - set(found))
    if missing:
        return Check("end effector", expected, FAIL, f"{len(found)} of 16 motors answer; missing ids {missing}")
    return Check("end effector", expected, OK, "16 of 16 motors answer")


def check_cameras(cfg, rs=None) -> list[Check]:
    out = []
    serials = None
    for c in cfg.cameras:
        if c.kind == "sim":
            out.append(Check(f"camera {c.name}", "simulated", OK, f"{c.width}x{c.height} at {c.fps:g} fps"))
        elif c.kind == "realsense":
            if serials is None:
                try:
                    if rs is None:
                        import pyrealsense2 as rs
                    serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
                except Exception as exc:
                    serials = []
                    out.append(Check(f"camera {c.name}", "RealSense", FAIL, f"pyrealsense2: {exc}"))
                    continue
            want = c.serial or "any"
            if (c.serial and c.serial in serials) or (not c.serial and len(serials) == 1):
                out.append(Check(f"camera {c.name}", f"RealSense {want}", OK, "connected"))
            else:
                out.append(
                    Check(
                        f"camera {c.name}",
                        f"RealSense {want}",
                        FAIL,
                        f"connected RealSense serials: {', '.join(serials) or 'none'}",
                    )
                )
        else:
            import cv2

            cap = cv2.VideoCapture(int(c.device) if c.device.isdigit() else c.device)
            ok = cap.isOpened() and cap.read()[0]
            cap.release()
            intr = "" if c.intrinsics_file else "; no intrinsics_file: fx/fy from the config"
            out.append(
                Check(
                    f"camera {c.name}",
                    f"OpenCV camera {c.device}",
                    OK if ok else FAIL,
                    ("delivers frames" if ok else f"cannot read frames from {c.device!r}") + intr,
                )
            )
            if ok and c.intrinsics_file and not Path(c.intrinsics_file).exists():
                out[-1] = Check(
                    f"camera {c.name}",
                    f"OpenCV camera {c.device}",
                    FAIL,
                    f"intrinsics_file {c.intrinsics_file} does not exist",
                )
    if not cfg.cameras:
        out.append(Check("cameras", "none configured", WARN, "no preview and no images in the dataset"))
    return out


def check_pedal(cfg, evdev_module=None) -> Check:
    p = cfg.pedal
    if p.kind == "scripted":
        return Check("pedal", "scripted (sim operator)", OK, "web page buttons also work")
    if p.kind == "keyboard":
        import sys

        tty = sys.stdin.isatty()
        return Check(
            "pedal",
            "keyboard / web page",
            OK if tty else WARN,
            "terminal keys live" if tty else "stdin is not a terminal: the web page's buttons are the pedal",
        )
    from collect.devices.pedal import PedalDeviceError, find_evdev_device

    try:
        dev = find_evdev_device(p.device, evdev_module)
    except (PedalDeviceError, ImportError) as exc:
        return Check("pedal", f"evdev {p.device or '?'}", FAIL, f"{exc}; the terminal and web paths remain")
    detail = f"{dev.path}: {dev.name}"
    dev.close()
    return Check("pedal", f"evdev {p.device}", OK, detail)


def check_udp(item: str, expected: str, address: str, port: int, listen_s: float, decode=None) -> Check:
    """Listen on the stream's port; each packet goes through the source's own decoder (``decode``,
    raising PacketError), so a sender of malformed packets is told apart from a healthy one."""
    from collect.devices.streams import PacketError, StreamStats

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((address, port))
    except OSError as exc:
        return Check(
            item, expected, WARN, f"cannot listen on {address}:{port} ({exc.strerror}): another program has it"
        )
    s.settimeout(0.1)
    stats, t_end = StreamStats(), time.monotonic() + listen_s
    while time.monotonic() < t_end:
        try:
            data, _ = s.recvfrom(65536)
        except TimeoutError:
            continue
        stats.packets += 1
        if decode is not None:
            try:
                decode(data)
            except PacketError as exc:
                stats.reject(str(exc))
            except Exception as exc:  # a decoder bug counts as a bad packet here too
                stats.reject(f"decoder error: {type(exc).__name__}")
    s.close()
    n = stats.packets
    if n == 0:
        return Check(item, expected, WARN, f"no packets on {address}:{port} in {listen_s:g} s (is the sender on?)")
    rate = f"{n / listen_s:.0f} packets/s on {address}:{port}"
    if stats.malformed:
        why = ", ".join(f"{k} {c}" for k, c in sorted(stats.errors.items(), key=lambda kv: -kv[1]))
        verdict = FAIL if stats.malformed == n else WARN
        return Check(
            item, expected, verdict, f"{rate}; {stats.malformed} of {n} malformed ({why}); last: {stats.last_error}"
        )
    return Check(item, expected, OK, rate)


def check_virtual_input(item: str, source: str, cfg) -> Check:
    """Keys / gamepad / VR controller: the viewer page they come from, or the host's pad."""
    if source in ("web", "webxr"):
        what = "viewer page keys, wheel and gamepad" if source == "web" else "VR controller (WebXR, viewer page)"
        if not cfg.preview.viewer:
            return Check(item, what, FAIL, "[preview] viewer = false: nothing serves the page it comes from")
        return Check(item, what, OK, f"from the viewer page on {cfg.preview.host}:{cfg.preview.port}")
    from collect.devices.pedal import PedalDeviceError, find_evdev_device

    spec = cfg.virtual_input.gamepad_device
    try:
        dev = find_evdev_device(spec)
    except (PedalDeviceError, ImportError) as exc:
        return Check(item, f"evdev gamepad {spec or '(virtual_input.gamepad_device)'}", FAIL, str(exc))
    name = f"{dev.path} ({dev.name})"
    dev.close()
    return Check(item, f"evdev gamepad {spec}", OK, name)


def check_inputs(cfg, listen_s: float) -> list[Check]:
    out = []
    b, h = cfg.body, cfg.hand_input
    if b.source in ("web", "webxr", "gamepad"):
        out.append(check_virtual_input("body input", b.source, cfg))
    elif b.source == "scripted":
        out.append(Check("body input", "scripted (sim operator)", OK, ""))
    elif b.source == "vmc":
        from collect.devices.body import VmcDecoder

        out.append(check_udp("body input", "VMC (OSC/UDP)", b.address, b.port, listen_s, VmcDecoder().feed))
    elif b.source == "rebocap":
        import importlib.util

        ok = importlib.util.find_spec("rebocap_ws_sdk") is not None
        out.append(
            Check(
                "body input",
                f"Rebocap SDK (port {b.port})",
                OK if ok else FAIL,
                "rebocap_ws_sdk importable" if ok else "rebocap_ws_sdk is not installed (the vendor's wrapper)",
            )
        )
    else:
        ok = bool(b.file) and Path(b.file).exists()
        out.append(Check("body input", f"replay {b.file}", OK if ok else FAIL, "" if ok else "file missing"))
    if h.source in ("web", "webxr", "gamepad"):
        out.append(check_virtual_input("glove input", h.source, cfg))
    elif h.source == "scripted":
        out.append(Check("glove input", "scripted (sim operator)", OK, ""))
    elif h.source == "udcap":
        from collect.devices import udcap

        out.append(
            check_udp(
                "glove input", "UDCAP (UDP JSON)", h.address, h.port, listen_s, lambda data: udcap.decode(data, h.side)
            )
        )
    else:
        ok = bool(h.file) and Path(h.file).exists()
        out.append(Check("glove input", f"replay {h.file}", OK if ok else FAIL, "" if ok else "file missing"))
    return out


def check_preview(cfg) -> list[Check]:
    out = []
    try:
        from collect.preview.render import ViewRenderer

        v = ViewRenderer(64, 48)
        v.close()
        out.append(
            Check("renderer", f"pyrender ({os.environ.get('PYOPENGL_PLATFORM', 'osmesa')})", OK, "offscreen GL works")
        )
    except Exception as exc:
        out.append(Check("renderer", "pyrender offscreen", FAIL, f"{type(exc).__name__}: {exc} (libosmesa6?)"))
    from collect.preview.calibration import CalibrationError, RigCalibration, calibration_path

    path = calibration_path(cfg.calibration_root, cfg.name)
    if not cfg.cameras:
        return out
    if not path.exists():
        sim = all(c.kind == "sim" for c in cfg.cameras)
        out.append(
            Check(
                "camera calibration",
                str(path),
                OK if sim else WARN,
                "none: the sim rig uses its true camera poses"
                if sim
                else "none: run `collect calibrate cameras` (no virtual robot until then)",
            )
        )
        return out
    try:
        cal = RigCalibration.load(path)
    except CalibrationError as exc:
        return out + [Check("camera calibration", str(path), FAIL, str(exc))]
    from collect.sim.scene import intrinsics_of

    warnings = cal.warnings(cfg.name, {c.name: intrinsics_of(c) for c in cfg.cameras}, cfg.calibration.max_age_days)
    out.append(
        Check("camera calibration", str(path), WARN if warnings else OK, "; ".join(warnings) or f"made {cal.created}")
    )
    return out


def check_output(cfg) -> Check:
    from collect.episode.manager import OutputError, check_writable

    try:
        check_writable(Path(cfg.output_root))
    except OutputError as exc:
        return Check("output", cfg.output_root, FAIL, str(exc))
    return Check("output", cfg.output_root, OK, "writable")


def run_checks(cfg, listen_s: float = 1.0, timeout_s: float = 1.0) -> list[Check]:
    return (
        [check_arm(cfg, timeout_s), check_end_effector(cfg)]
        + check_cameras(cfg)
        + [check_pedal(cfg)]
        + check_inputs(cfg, listen_s)
        + check_preview(cfg)
        + [check_output(cfg)]
    )
