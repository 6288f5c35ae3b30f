"""Input stream health in the log: a real UDCAP stream with malformed packets mixed in is recorded
by `collect record`, and `collect inspect` shows the counts by reason."""

import socket
import threading
import time

import numpy as np
import pytest
from conftest import SHORT_TASK, SMALL_RIG, run_cli

from collect.devices import udcap
from collect.episode.reader import read_episode

pytestmark = pytest.mark.slow


def test_inspect_shows_malformed_udcap_packets_by_reason(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    rig = tmp_path / "rig.toml"
    rig.write_text(
        SMALL_RIG.read_text() + f'\n[hand_input]\nsource = "udcap"\nport = {port}\nstall_timeout_ms = 500\n'
        "\n[preview]\nviewer = false\n"
    )
    good = udcap.encode(np.r_[np.full(24, 5.0), [1.0, 0.0, 0.0, 0.0]])
    bad = {
        "not JSON": b"\x00garbage",
        "out of range": udcap.encode(np.r_[np.full(24, 5000.0), [1, 0, 0, 0]]),
        "incomplete": udcap.encode(np.full(10, 5.0)),
    }
    stop = threading.Event()
    sent = {k: 0 for k in bad}

    def glove():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            i = 0
            while not stop.is_set():
                s.sendto(good, ("127.0.0.1", port))
                if i % 10 == 0:  # one bad packet of each kind every 10 good ones
                    for k, p in bad.items():
                        s.sendto(p, ("127.0.0.1", port))
                        sent[k] += 1
                i += 1
                time.sleep(0.01)

    t = threading.Thread(target=glove, daemon=True)
    t.start()
    try:
        r = run_cli(
            "record", "--task", SHORT_TASK, "--rig", rig, "--out", tmp_path / "out", "--speed", "1", timeout=300
        )
    finally:
        stop.set()
        t.join()
    assert r.returncode == 0, r.stdout + r.stderr
    (mcap,) = list((tmp_path / "out").glob("*/short/episode_000.mcap"))
    inputs = read_episode(mcap).metadata["loop"]["inputs"]
    hand = inputs["hand"]
    assert hand["source"].startswith("UDCAP glove") and hand["frames"] > 100
    assert set(hand["malformed_by_reason"]) == set(bad)
    assert hand["malformed"] == sum(hand["malformed_by_reason"].values())
    for k in bad:  # every bad packet of the episode was counted under its reason (none before it started)
        assert 5 <= hand["malformed_by_reason"][k] <= sent[k]
    assert inputs["body"]["malformed"] == 0 and inputs["body"]["source"].startswith("scripted")
    r = run_cli("inspect", mcap)
    assert r.returncode == 0, r.stderr
    row = next(line for line in r.stdout.splitlines() if line.strip().startswith("input hand"))
    assert f"{hand['malformed']} malformed" in row, row
    for k in bad:
        assert f"{k} {hand['malformed_by_reason'][k]}" in row, row
    events = [e for e in read_episode(mcap).events if e.get("event") == "input_error"]
    assert events and events[0]["source"] == "hand"
