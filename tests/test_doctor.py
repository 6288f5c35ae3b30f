"""`collect doctor`: verdicts against a rig whose hardware is absent, emulated or faked."""

import dataclasses
import socket
import threading
import time

from conftest import DATA, run_cli
from dxl_emulator import DxlBus

from collect import doctor
from collect.config import load_rig

LAB = DATA / "lab_rig.toml"


def test_doctor_on_the_sim_rig_is_ready():
    r = run_cli("doctor", "--listen", "0.1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "ready" in r.stdout and "fail" not in r.stdout.split("ready")[0].replace("0 fail", "")


def test_doctor_names_every_missing_device_and_fails():
    r = run_cli("doctor", "--rig", LAB, "--listen", "0.1")
    assert r.returncode == 1
    out = " ".join(r.stdout.split())
    for text in ("192.0.2.10", "/dev/ttyUSB0 does not exist", "RealSense", "0c45:7403", "no packets on 127.0.0.1:5555"):
        assert text in out, text


def test_doctor_finds_the_hand_on_a_bus_and_streams_on_their_ports():
    cfg = load_rig(LAB)
    bus = DxlBus()
    try:
        ee = dataclasses.replace(cfg.end_effector, port=bus.port)
        c = doctor.check_end_effector(dataclasses.replace(cfg, end_effector=ee))
        assert c.verdict == doctor.OK and "16 of 16" in c.detail
    finally:
        bus.close()
    bus = DxlBus(ids=range(14))
    try:
        ee = dataclasses.replace(cfg.end_effector, port=bus.port)
        c = doctor.check_end_effector(dataclasses.replace(cfg, end_effector=ee))
        assert c.verdict == doctor.FAIL and "missing ids [14, 15]" in c.detail
    finally:
        bus.close()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    stop = threading.Event()

    def send():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not stop.is_set():
                s.sendto(b"{}", ("127.0.0.1", port))
                time.sleep(0.01)

    t = threading.Thread(target=send, daemon=True)
    t.start()
    try:
        c = doctor.check_udp("glove input", "UDCAP", "127.0.0.1", port, 0.5)
    finally:
        stop.set()
        t.join()
    assert c.verdict == doctor.OK and "packets/s" in c.detail


def test_doctor_probes_the_arm_address(monkeypatch):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    monkeypatch.setattr(doctor, "XARM_PORT", srv.getsockname()[1])
    cfg = load_rig(LAB)
    cfg = dataclasses.replace(cfg, arm=dataclasses.replace(cfg.arm, ip="127.0.0.1"))
    try:
        assert doctor.check_arm(cfg, 1.0).verdict == doctor.OK
    finally:
        srv.close()
    assert doctor.check_arm(cfg, 0.5).verdict == doctor.FAIL


def test_a_rig_naming_absent_hardware_fails_at_start_with_one_line(tmp_path):
    r = run_cli("record", "--task", "hang", "--rig", LAB, "--out", tmp_path, "--no-viewer", timeout=120)
    assert r.returncode == 2 and "arm.ip" in r.stderr and "192.0.2.10" in r.stderr and "Traceback" not in r.stderr


def test_doctor_warns_about_a_glove_sending_malformed_packets():
    import numpy as np

    from collect.devices import udcap

    cfg = load_rig(LAB)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    good = udcap.encode(np.full(28, 10.0).tolist()[:24] + [1.0, 0.0, 0.0, 0.0], cfg.hand_input.side)
    nan = udcap.encode([float("nan")] * 28, cfg.hand_input.side)

    def verdict(packets):
        stop = threading.Event()

        def send():
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                while not stop.is_set():
                    for p in packets:
                        s.sendto(p, ("127.0.0.1", port))
                    time.sleep(0.01)

        t = threading.Thread(target=send, daemon=True)
        t.start()
        try:
            h = dataclasses.replace(cfg.hand_input, source="udcap", address="127.0.0.1", port=port)
            return [
                c for c in doctor.check_inputs(dataclasses.replace(cfg, hand_input=h), 0.5) if c.item == "glove input"
            ][0]
        finally:
            stop.set()
            t.join()

    assert verdict([good]).verdict == doctor.OK
    c = verdict([good, nan, b"{not json"])
    assert (
        c.verdict == doctor.WARN and "malformed" in c.detail and "not JSON" in c.detail and "out of range" in c.detail
    )
    c = verdict([b"{not json"])
    assert c.verdict == doctor.FAIL and "not JSON" in c.detail


def test_doctor_checks_keys_gamepads_and_vr_controllers_where_they_come_from():
    cfg = load_rig("sim_keyboard")
    body, glove = doctor.check_inputs(cfg, 0.1)
    assert body.verdict == glove.verdict == "ok" and "viewer page" in body.detail
    no_page = dataclasses.replace(cfg, preview=dataclasses.replace(cfg.preview, viewer=False))
    assert doctor.check_inputs(no_page, 0.1)[0].verdict == "fail"
    pad = dataclasses.replace(
        cfg,
        body=dataclasses.replace(cfg.body, source="gamepad"),
        virtual_input=dataclasses.replace(cfg.virtual_input, gamepad_device="/dev/input/event99"),
    )
    check = doctor.check_inputs(pad, 0.1)[0]
    assert check.verdict == "fail" and "event99" in check.detail
