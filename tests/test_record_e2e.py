"""End to end: `collect record` on the sim rig, as a user runs it, then the files read back."""

import json

import pytest
from conftest import SMALL_RIG, run_cli
from mcap.reader import make_reader

from collect.episode.reader import check_segments, read_episode
from collect.teleop.collision.nets import CollisionNets
from collect.teleop.collision.runtime import DEFAULT_WEIGHTS

pytestmark = pytest.mark.slow


def _session(out):
    (session,) = [p for p in out.iterdir() if p.is_dir()]
    return session


def test_record_hang_two_episodes(tmp_path):
    r = run_cli(
        "record",
        "--task",
        "hang",
        "--episodes",
        "2",
        "--speed",
        "10",
        "--out",
        tmp_path,
        "--operator",
        "u01",
        "--rig",
        SMALL_RIG,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "pedal: scripted pedal" in r.stdout and "terminal keys: off" in r.stdout
    manifest_hash = CollisionNets.load(DEFAULT_WEIGHTS).meta["manifest_hash"]
    assert f"hand self-collision: CPN + CCN {DEFAULT_WEIGHTS} (manifest {manifest_hash})" in r.stdout, r.stdout
    session = _session(tmp_path)
    manifest = json.loads((session / "session.json").read_text())
    assert manifest["operator"] == "u01" and manifest["condition"] == "preview"
    files = sorted((session / "hang").glob("episode_*.mcap"))
    assert [f.name for f in files] == ["episode_000.mcap", "episode_001.mcap"]
    assert [e["status"] for e in manifest["episodes"]] == ["recorded", "recorded"]
    for f in files:
        ep = read_episode(f)
        assert check_segments(ep) == []
        kinds = [(s["kind"], s["excluded"]) for s in ep.segments]
        assert ("preview", True) in kinds
        assert ("aligned", False) in kinds and ("continuous", False) in kinds
        o = ep.outcome
        assert o["outcome"] == "success"
        # Wall time runs from start to the mark; included time is the sum of included segments.
        assert o["wall_time_s"] == pytest.approx((o["mark_ns"] - o["start_ns"]) / 1e9)
        inc = sum(s["end_ns"] - s["start_ns"] for s in ep.included_segments()) / 1e9
        assert o["included_time_s"] == pytest.approx(inc)
        assert 20 < o["wall_time_s"] < 40 and 0 < inc < o["wall_time_s"]
        for topic in (
            "/input/body",
            "/input/glove",
            "/teleop/target",
            "/robot/command",
            "/robot/state",
            "/preview/state",
            "/mode",
            "/camera/top_down/image",
            "/camera/third_person/calibration",
            "/loop/stats",
        ):
            assert ep.counts.get(topic, 0) > 0, topic
        for name in ("session", "task", "rig", "episode", "outcome", "loop"):
            assert name in ep.metadata
        assert ep.metadata["loop"]["cycles"] > 0
        # Which nets shaped the hand's commands: the file and its manifest's hash, with the data.
        assert manifest_hash in ep.metadata["episode"]["hand_collision"]
        # No command reached the robot during a preview segment.
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            for seg in ep.segments:
                if seg["kind"] != "preview":
                    continue
                for _, _, msg in reader.iter_messages(topics=["/robot/command"]):
                    assert json.loads(msg.data)["mode"] != "PREVIEW"
    r = run_cli("inspect", files[0])
    assert r.returncode == 0, r.stderr
    for word in (
        "continuous",
        "preview",
        "aligned",
        "excluded",
        "included",
        "success",
        "/robot/command",
        "loop",
        "missed",
        "dropped frames",
    ):
        assert word in r.stdout, word


def test_no_preview_condition_never_previews(tmp_path):
    r = run_cli(
        "record",
        "--task",
        "pick_place",
        "--condition",
        "no-preview",
        "--operator",
        "u03",
        "--episodes",
        "1",
        "--speed",
        "10",
        "--out",
        tmp_path,
        "--rig",
        SMALL_RIG,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    (f,) = (_session(tmp_path) / "pick_place").glob("episode_*.mcap")
    ep = read_episode(f)
    assert [s["kind"] for s in ep.segments] == ["continuous"]
    assert ep.outcome["outcome"] == "success"
    assert ep.counts.get("/preview/state", 0) == 0


def test_discard_renames_and_number_is_recorded_again(tmp_path):
    args = (
        "record",
        "--task",
        "tests/data/short.toml",
        "--speed",
        "10",
        "--out",
        tmp_path,
        "--rig",
        SMALL_RIG,
        "--session",
        "s1",
    )
    assert run_cli(*args, "--episodes", "2").returncode == 0
    folder = tmp_path / "s1" / "short"
    r = run_cli("discard", folder / "episode_001.mcap")
    assert r.returncode == 0, r.stderr
    assert (folder / "episode_001.discarded-1.mcap").exists() and not (folder / "episode_001.mcap").exists()
    assert run_cli(*args, "--episodes", "1").returncode == 0
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["episode_000.mcap", "episode_001.discarded-1.mcap", "episode_001.mcap"]
    manifest = json.loads((tmp_path / "s1" / "session.json").read_text())
    assert [(e["index"], e["status"]) for e in manifest["episodes"]] == [
        (0, "recorded"),
        (1, "discarded"),
        (1, "recorded"),
    ]
    # The discarded take is still a complete, readable episode (nothing is lost).
    assert read_episode(folder / "episode_001.discarded-1.mcap").outcome["outcome"] == "success"
