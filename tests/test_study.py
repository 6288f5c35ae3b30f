"""Export to LeRobot v3.0 and study statistics, from recorded sessions; questionnaires; practice."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import DATA, SMALL_RIG, FakeClock, run_cli

from collect.clock import wall_ns
from collect.episode import log as L
from collect.episode.manager import OutputError, Session
from collect.episode.questionnaire import (
    ITEM_KEYS,
    AnswerError,
    practice_start,
    practice_stop,
    record_practice,
    record_questionnaire,
)
from collect.episode.reader import read_episode

# ------------------------------------------------------------------ synthetic sessions (stats)


def _fake_episode(path, outcome, wall_s, included_s, ee_kind="leap"):
    clock = FakeClock()
    log = L.EpisodeLog(path, clock)
    t0 = clock.now_ns()
    log.metadata("rig", {"end_effector": {"kind": ee_kind}})
    clock.advance(int(wall_s * 1e9))
    log.write(
        L.T_SEGMENT,
        clock.now_ns(),
        {"index": 0, "kind": "continuous", "start_ns": t0, "end_ns": clock.now_ns(), "excluded": False},
    )
    log.metadata(
        "outcome",
        {
            "outcome": outcome,
            "reason": "test",
            "start_ns": t0,
            "mark_ns": clock.now_ns(),
            "end_ns": clock.now_ns(),
            "wall_time_s": wall_s,
            "included_time_s": included_s,
        },
    )
    log.close()


def _fake_session(root, operator, condition, episodes, ee_kind="leap", answers=None, practice_s=None):
    """episodes: [(task, outcome, wall_s)]"""
    folder = root / f"{operator}_{condition}"
    manifest = {
        "session": folder.name,
        "operator": operator,
        "condition": condition,
        "created_wall_ns": wall_ns(),
        "rig": {"end_effector": {"kind": ee_kind}},
        "episodes": [],
    }
    for k, (task, outcome, wall_s) in enumerate(episodes):
        (folder / task).mkdir(parents=True, exist_ok=True)
        rel = f"{task}/episode_{k:03d}.mcap"
        _fake_episode(folder / rel, outcome, wall_s, wall_s - 1.0, ee_kind)
        manifest["episodes"].append({"task": task, "index": k, "file": rel, "status": "recorded", "outcome": outcome})
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "session.json").write_text(json.dumps(manifest))
    s = Session.load(folder)
    if answers is not None:
        record_questionnaire(s, dict(zip(ITEM_KEYS, answers)), "hang")
    if practice_s is not None:
        record_practice(s, operator, condition, practice_s)
    return folder


@pytest.fixture
def study(tmp_path):
    """5 operators x 2 conditions; preview always faster by a known amount; known outcomes."""
    roots = []
    for k in range(5):
        op = f"u{k}"
        roots.append(
            _fake_session(
                tmp_path,
                op,
                "preview",
                [("hang", "success", 20.0 + k), ("hang", "success", 22.0 + k), ("pour", "success", 30.0)],
                answers=[2, 2, 1, 2, 5],
                practice_s=100.0 + 10 * k,
            )
        )
        roots.append(
            _fake_session(
                tmp_path,
                op,
                "no-preview",
                [("hang", "success", 30.0 + k), ("hang", "failure", 50.0), ("pour", "success", 30.0)],
                ee_kind="gripper" if k == 4 else "leap",
                answers=[4, 3, 3, 4, 3],
                practice_s=200.0,
            )
        )
    return tmp_path, roots


def test_stats_reproduce_known_answers_exactly(study):
    from collect.study.stats import (
        condition_difference,
        episode_table,
        likert_summary,
        load_sessions,
        paired_tests,
        practice_summary,
        practice_table,
        questionnaire_table,
        table_ii,
    )

    _, roots = study
    ss = load_sessions(roots)
    df, notes = episode_table(ss)
    assert len(df) == 30 and notes == []
    t2 = table_ii(df).set_index(["task", "condition"])
    hang_p, hang_n = t2.loc[("hang", "preview")], t2.loc[("hang", "no-preview")]
    assert hang_p["success_rate"] == 1.0 and hang_n["success_rate"] == 0.5
    times_p = np.array([20.0 + k for k in range(5)] + [22.0 + k for k in range(5)])
    assert hang_p["time_mean_s"] == pytest.approx(times_p.mean())
    assert hang_p["time_std_s"] == pytest.approx(times_p.std(ddof=1))
    assert hang_n["time_mean_s"] == pytest.approx(32.0) and hang_n["time_std_s"] == pytest.approx(
        np.std([30, 31, 32, 33, 34], ddof=1)
    )
    assert t2.loc[("pour", "preview"), "time_std_s"] == 0.0
    diff = condition_difference(table_ii(df)).set_index("task")
    assert diff.loc["hang", "success_rate_diff"] == -0.5
    assert diff.loc["hang", "time_mean_diff_s"] == pytest.approx(32.0 - times_p.mean())
    lk = likert_summary(questionnaire_table(ss)).set_index(["item", "condition"])
    assert lk.loc[("mental_demand", "no-preview"), "mean"] == 4.0 and lk.loc[("mental_demand", "preview"), "std"] == 0.0
    ps = practice_summary(practice_table(ss)).set_index("modality")
    assert ps.loc["preview", "mean_s"] == 120.0 and ps.loc["preview", "std_s"] == pytest.approx(
        np.std([100, 110, 120, 130, 140], ddof=1)
    )
    tests = paired_tests(df, questionnaire_table(ss), min_pairs=5).set_index(["task", "measure"])
    # Every operator faster with preview (5 pairs, all the same sign): exact two-sided p = 2 / 2^5.
    t = tests.loc[("hang", "time_s")]
    assert t["n"] == 5 and t["statistic"] == 0.0 and t["p"] == pytest.approx(0.0625)
    assert tests.loc[("pour", "time_s"), "note"] == "all pairs equal"
    assert paired_tests(df, questionnaire_table(ss), min_pairs=6).loc[0, "note"] == "fewer than 6 pairs"


def test_stats_report_files_and_end_effector_table(study, tmp_path):
    _, roots = study
    out = tmp_path / "report"
    r = run_cli("stats", *roots, "--out", out)
    assert r.returncode == 0, r.stderr
    names = set(os.listdir(out))
    for f in (
        "index.md",
        "episodes.csv",
        "table_ii.csv",
        "table_ii.tex",
        "table_iii.csv",
        "workload.png",
        "practice.png",
        "paired_tests.csv",
        "workload.tex",
    ):
        assert f in names, f
    index = (out / "index.md").read_text()
    assert "Table II" in index and "Table III" in index and "gripper" in index


def test_stats_name_a_broken_file_and_count_the_rest(study):
    from collect.study.stats import episode_table, load_sessions

    _, roots = study
    bad = roots[0] / "hang" / "episode_000.mcap"
    bad.write_bytes(bad.read_bytes()[: len(bad.read_bytes()) // 2])  # cut in half, as a crash would
    df, notes = episode_table(load_sessions(roots))
    assert len(df) == 29 and any("episode_000.mcap" in n and "collect recover" in n for n in notes)


def test_questionnaire_refuses_answers_outside_1_to_5(tmp_path):
    folder = _fake_session(tmp_path, "u9", "preview", [("hang", "success", 10.0)])
    s = Session.load(folder)
    for bad in ([0, 2, 3, 4, 5], [1, 2, 3, 4, 6], [1, 2, 3.5, 4, 5], [1, 2, True, 4, 5], ["x", 2, 3, 4, 5]):
        with pytest.raises(AnswerError):
            record_questionnaire(s, dict(zip(ITEM_KEYS, bad)))
    with pytest.raises(AnswerError, match="missing"):
        record_questionnaire(s, {"mental_demand": 3})
    assert "questionnaires" not in json.loads((folder / "session.json").read_text())
    r = run_cli("questionnaire", "--session", folder, "--answers", "1,2,3,4,9")
    assert r.returncode == 2 and "outside 1..5" in r.stderr
    r = run_cli("questionnaire", "--session", folder, "--answers", "1,2,3,4,5", "--task", "hang")
    assert r.returncode == 0, r.stderr
    q = json.loads((folder / "session.json").read_text())["questionnaires"]
    assert (
        q[0]["answers"] == dict(zip(ITEM_KEYS, [1, 2, 3, 4, 5])) and q[0]["operator"] == "u9" and q[0]["task"] == "hang"
    )


def test_practice_start_stop_and_misuse(tmp_path):
    folder = _fake_session(tmp_path, "u8", "preview", [("hang", "success", 10.0)])
    s = Session.load(folder)
    practice_start(s, "u8", "preview")
    with pytest.raises(OutputError, match="already running"):
        practice_start(s, "u8", "preview")
    e = practice_stop(s, "u8", "preview")
    assert e["seconds"] >= 0 and e["stop_wall_ns"] >= e["start_wall_ns"]
    with pytest.raises(OutputError, match="no running practice"):
        practice_stop(s, "u8", "preview")
    with pytest.raises(OutputError, match="modality"):
        practice_start(s, "u8", "vr")
    r = run_cli("practice", "start", "--operator", "u8", "--modality", "other", "--session", folder)
    assert r.returncode == 0, r.stderr
    assert json.loads((folder / "session.json").read_text())["practice"][-1]["modality"] == "other"


# ------------------------------------------------------------------ recorded sessions (export)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    for cond in ("preview", "no-preview"):
        r = run_cli(
            "record",
            "--task",
            DATA / "short.toml",
            "--episodes",
            "2",
            "--speed",
            "5",
            "--out",
            out,
            "--session",
            f"u1_{cond}",
            "--operator",
            "u1",
            "--condition",
            cond,
            "--rig",
            SMALL_RIG,
            "--no-viewer",
            timeout=600,
        )
        assert r.returncode == 0, r.stdout + r.stderr
    return out


@pytest.mark.slow
def test_export_lerobot_from_included_segments_only(recorded, tmp_path):
    os.environ["HF_HUB_OFFLINE"] = "1"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    sessions = sorted(p for p in recorded.iterdir() if p.is_dir())
    # A crashed file beside the good ones: reported by name, skipped, the rest exported.
    good = sessions[0] / "short" / "episode_000.mcap"
    stray = sessions[0] / "short" / "episode_007.mcap"
    stray.write_bytes(good.read_bytes()[:5000])
    out = tmp_path / "ds"
    r = run_cli("export", "--format", "lerobot", "--out", out, *sessions, "--fps", "10", timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads((out / "meta" / "collect_export.json").read_text())
    bad = [e for e in report["episodes"] if e["file"].endswith("episode_007.mcap")]
    assert bad and not bad[0]["included"] and "unreadable" in bad[0]["reason"]
    assert "episode_007.mcap" in r.stdout
    kept = [e for e in report["episodes"] if e["included"]]
    assert len(kept) == 4

    ds = LeRobotDataset("local/ds", root=out)
    assert ds.fps == 10 and ds.num_episodes == 4
    eps = ds.meta.episodes.to_pandas() if hasattr(ds.meta.episodes, "to_pandas") else ds.meta.episodes
    data = ds.hf_dataset.to_pandas()
    for e in kept:
        i = e["lerobot_episode_index"]
        src = read_episode(e["file"])
        inc = src.included_segments()
        expected = sum((s["end_ns"] - s["start_ns"]) / 1e9 for s in inc) * 10
        frames = data[data["episode_index"] == i]
        assert abs(len(frames) - expected) <= len(inc), (len(frames), expected)
        # Every frame comes from an included segment, never from a preview one.
        t0 = src.outcome["start_ns"]
        t = np.array([v[0] if hasattr(v, "__len__") else v for v in frames["source_time_s"]])
        in_inc = np.zeros(len(t), bool)
        for s in inc:
            in_inc |= (t >= (s["start_ns"] - t0) / 1e9 - 1e-3) & (t < (s["end_ns"] - t0) / 1e9 + 1e-3)
        assert in_inc.all()
        for s in src.segments:
            if s["kind"] == "preview":
                inside = (t > (s["start_ns"] - t0) / 1e9 + 1e-3) & (t < (s["end_ns"] - t0) / 1e9 - 1e-3)
                assert not inside.any()
        # Timestamps are re-based: continuous from 0 at the dataset fps.
        assert np.allclose(np.diff(frames["timestamp"].to_numpy()), 0.1, atol=1e-4)
        # Labels and timings match the MCAP outcome.
        row = eps[eps["episode_index"] == i].iloc[0]
        assert row["outcome"] == src.outcome["outcome"] and bool(row["success"]) == (
            src.outcome["outcome"] == "success"
        )
        assert row["wall_time_s"] == pytest.approx(src.outcome["wall_time_s"])
        assert row["included_time_s"] == pytest.approx(src.outcome["included_time_s"])
        succ = np.array([bool(np.ravel(v)[0]) for v in frames["next.success"]])
        done = np.array([bool(np.ravel(v)[0]) for v in frames["next.done"]])
        assert done[-1] and not done[:-1].any()
        assert succ[-1] == (src.outcome["outcome"] == "success") and not succ[:-1].any()
    stats = json.loads((out / "meta" / "stats.json").read_text())
    for cam in ("top_down", "third_person"):
        std = np.ravel(stats[f"observation.images.{cam}"]["std"])
        assert np.all((std > 0.02) & (std < 0.5)), (cam, std)  # pixel spread of a real scene, in [0, 1] units
    item = ds[0]
    assert item["observation.images.top_down"].shape == (3, 120, 160)
    assert item["observation.state"].shape == (22,) and item["task"] == "Move the hand forward and back."
    # The videos hold every frame, in order: the last frame of each episode decodes, and decoded
    # frames match what was fed from the MCAP (lossy codec: a small mean error; a dropped or
    # shifted frame, or swapped colour channels, gives a large one).
    from collect.export.lerobot_export import EpisodeData

    cams = ["third_person", "top_down"]
    for e in kept:
        i = e["lerobot_episode_index"]
        rows = np.flatnonzero(data["episode_index"].to_numpy() == i)
        fed = [imgs for _t, _s, _a, imgs in EpisodeData(Path(e["file"]), cams).frames(10, cams)]
        assert len(fed) == len(rows)
        for k in (0, len(rows) // 2, len(rows) - 1):
            got = ds[int(rows[k])]
            for cam in cams:
                img = (got[f"observation.images.{cam}"].numpy().transpose(1, 2, 0) * 255).astype(np.float32)
                err = np.abs(img - fed[k][cam].astype(np.float32)).mean()
                assert err < 6.0, (e["file"], k, cam, err)


@pytest.mark.slow
def test_export_filters_and_says_why(recorded, tmp_path):
    sessions = sorted(p for p in recorded.iterdir() if p.is_dir())
    out = tmp_path / "only"
    r = run_cli("export", "--out", out, *sessions, "--condition", "preview", "--fps", "5", timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads((out / "meta" / "collect_export.json").read_text())
    assert {e["condition"] for e in report["episodes"] if e["included"]} == {"preview"}
    assert all("condition no-preview not selected" == e["reason"] for e in report["episodes"] if not e["included"])
    r = run_cli("export", "--out", out, *sessions)
    assert r.returncode == 2 and "--overwrite" in r.stderr
    r = run_cli("export", "--out", tmp_path / "none", *sessions, "--operator", "nobody")
    assert r.returncode == 2 and "nothing to export" in r.stderr and "operator u1 not selected" in r.stderr


def test_export_never_lets_lerobots_encoder_drop_a_frame():
    """lerobot's streaming encoder drops a frame after 0.1 s on a full queue; the export waits for
    room instead, and refuses an episode whose encoder did drop one."""
    import queue
    import threading
    import time

    from collect.export.lerobot_compat import wait_for_encoders
    from collect.export.lerobot_export import ExportError, check_no_frames_dropped

    class Encoder:
        def __init__(self):
            self._frame_queues = {"cam": queue.Queue(maxsize=2)}
            self._frame_queues["cam"].put(1)
            self._frame_queues["cam"].put(2)
            self._threads = {"cam": threading.Thread(target=self._drain_later)}
            self._dropped_frames = {}
            self._threads["cam"].start()

        def _drain_later(self):
            time.sleep(0.3)  # a slow encoder: longer than lerobot's 0.1 s put timeout
            self._frame_queues["cam"].get()
            time.sleep(0.2)

    class DS:
        _streaming_encoder = Encoder()

    ds = DS()
    t0 = time.perf_counter()
    wait_for_encoders(ds)
    assert time.perf_counter() - t0 >= 0.25 and not ds._streaming_encoder._frame_queues["cam"].full()
    ds._streaming_encoder._threads["cam"].join()
    check_no_frames_dropped(ds, Path("x.mcap"))  # nothing dropped: no error
    ds._streaming_encoder._dropped_frames = {"observation.images.cam": 3}
    with pytest.raises(ExportError, match="x.mcap.*dropped frames"):
        check_no_frames_dropped(ds, Path("x.mcap"))
    # A dead encoder thread with a full queue: no endless wait (lerobot's add_frame then says why).
    ds._streaming_encoder._frame_queues["cam"].put(3)  # full again (2 of 2)
    assert ds._streaming_encoder._frame_queues["cam"].full()
    wait_for_encoders(ds)


def test_fast_video_encoder_keeps_every_frame_and_reports_failures(tmp_path):
    import av

    from collect.export.video import FastVideoEncoder

    enc = FastVideoEncoder(10, "h264", queue_maxsize=2)  # a tiny queue: the producer must wait, not drop
    enc.episode_length = 25
    enc.start_episode(["observation.images.cam"], tmp_path)
    frames = [np.full((48, 64, 3), (10 * k, 255 - 10 * k, 128), np.uint8) for k in range(25)]
    for f in frames:
        enc.feed_frame("observation.images.cam", f)
    ((path, stats),) = enc.finish_episode().values()
    with av.open(str(path)) as c:
        decoded = [fr.to_ndarray(format="rgb24") for fr in c.decode(video=0)]
    assert len(decoded) == 25
    # Colours survive (RGB order and range): the red channel rises, the green one falls.
    assert abs(float(decoded[0][..., 0].mean()) - 0) < 8 and abs(float(decoded[-1][..., 0].mean()) - 240) < 8
    assert abs(float(decoded[-1][..., 1].mean()) - 15) < 8
    assert {"mean", "std", "min", "max"} <= set(stats) and stats["mean"].shape == (3,)
    # The statistics are those of the frames (lerobot's own streaming encoder squares uint8 pixels,
    # which wraps around and gave a std of ~1e-6 in the exported dataset's stats).
    raw = np.stack(frames).reshape(-1, 3).astype(np.float64)
    assert np.allclose(stats["mean"], raw.mean(axis=0), atol=0.5)
    assert np.allclose(stats["std"], raw.std(axis=0), rtol=0.02, atol=0.5)
    # A frame the encoder cannot take (4 channels): it fails, and says so instead of hanging.
    enc.start_episode(["observation.images.cam"], tmp_path)
    enc.feed_frame("observation.images.cam", frames[0])
    with pytest.raises(RuntimeError, match="video encoder for observation.images.cam"):
        for _ in range(50):
            enc.feed_frame("observation.images.cam", np.zeros((48, 64, 4), np.uint8))
        enc.finish_episode()
    enc.close()


def test_skipping_lerobots_image_embedding_changes_nothing_for_a_video_dataset():
    """The export skips lerobot's per-row ``embed_images`` while saving a dataset without image
    features; on such a table lerobot's function must be the identity (else the skip would
    change the data), and with an image feature it must stay in place."""
    import lerobot.datasets.lerobot_dataset as lds
    from lerobot.datasets.utils import embed_images, get_hf_features_from_features

    import datasets
    from collect.export.lerobot_compat import no_image_embedding

    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "source_time_s": {"dtype": "float32", "shape": (1,), "names": None},
        "observation.images.cam": {"dtype": "video", "shape": (4, 4, 3), "names": ["height", "width", "channels"]},
        "timestamp": {"dtype": "float32", "shape": (1,), "names": None},
        "frame_index": {"dtype": "int64", "shape": (1,), "names": None},
        "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
        "index": {"dtype": "int64", "shape": (1,), "names": None},
        "task_index": {"dtype": "int64", "shape": (1,), "names": None},
    }
    hf = get_hf_features_from_features(features)
    n = 5
    rows = {
        "observation.state": np.arange(3 * n, dtype=np.float32).reshape(n, 3),
        "next.success": np.array([[False]] * (n - 1) + [[True]]),
        "source_time_s": np.linspace(0, 1, n, dtype=np.float32)[:, None],
        "timestamp": np.linspace(0, 1, n, dtype=np.float32),
        "frame_index": np.arange(n),
        "episode_index": np.zeros(n, int),
        "index": np.arange(n),
        "task_index": np.zeros(n, int),
    }
    table = datasets.Dataset.from_dict({k: rows[k] for k in hf}, features=hf, split="train")
    assert embed_images(table).data.table.equals(table.data.table)
    original = lds.embed_images
    with no_image_embedding(features):
        assert lds.embed_images is not original and lds.embed_images(table) is table
    assert lds.embed_images is original
    with no_image_embedding({**features, "observation.images.png": {"dtype": "image", "shape": (4, 4, 3)}}):
        assert lds.embed_images is original


def test_export_refuses_a_bad_codec_or_preset_before_touching_anything(tmp_path):
    from collect.export.lerobot_export import ExportError, export_lerobot

    for kw, match in (
        ({"vcodec": "mjpeg"}, "unknown video codec"),
        ({"vcodec": "libsvtav1", "video_preset": "superfast"}, "libsvtav1 takes 0"),
        ({"vcodec": "h264", "video_preset": "12"}, "h264 takes one of"),
        ({"vcodec": "h264", "video_preset": "superfast", "fast_encoder": False}, "needs our encoder"),
    ):
        with pytest.raises(ExportError, match=match):
            export_lerobot([tmp_path / "no-session"], tmp_path / "out", **kw)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_export_actions_lead_the_state_and_the_options_policies_need(recorded, tmp_path):
    """The action of frame t is the command in force over the next frame interval: on the physics
    rig, where the servoed arm lags its command, it is closer to the next state than to this one.
    The output root is taken as every session under it; images resized, views chosen; the ee action
    space is the FK of the commanded joints; the conventions are in meta/info.json."""
    os.environ["HF_HUB_OFFLINE"] = "1"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from collect.export.lerobot_export import EpisodeData
    from collect.robots.models import ArmKinematics

    joint, ee = tmp_path / "joint", tmp_path / "ee"
    opts = ["--fps", "10", "--image-size", "96x96", "--cameras", "top_down", "--format", "lerobot"]
    for out, space in ((joint, "joint"), (ee, "ee")):
        r = run_cli("export", "--out", out, recorded, *opts, "--action-space", space, timeout=900)
        assert r.returncode == 0, r.stdout + r.stderr
    info = json.loads((ee / "meta" / "info.json").read_text())
    assert info["collect"]["action_space"] == "ee"
    assert "next frame interval" in info["features"]["action"]["description"]
    assert info["features"]["action"]["names"][:3] == ["tool.x", "tool.y", "tool.z"]
    assert "observation.images.third_person" not in info["features"]
    dj, de = LeRobotDataset("local/joint", root=joint), LeRobotDataset("local/ee", root=ee)
    assert dj.num_episodes == 4 and dj[0]["observation.images.top_down"].shape == (3, 96, 96)
    a = np.stack([np.asarray(v, float) for v in dj.hf_dataset.to_pandas()["action"]])
    s = np.stack([np.asarray(v, float) for v in dj.hf_dataset.to_pandas()["observation.state"]])
    epi = dj.hf_dataset.to_pandas()["episode_index"].to_numpy()
    same = epi[:-1] == epi[1:]
    moving = same & (np.abs(s[1:, :6] - s[:-1, :6]).max(axis=1) > 1e-3)
    assert moving.sum() > 20
    to_next = np.abs(a[:-1, :6] - s[1:, :6])[moving].mean()
    to_now = np.abs(a[:-1, :6] - s[:-1, :6])[moving].mean()
    assert to_next < to_now, (to_next, to_now)
    # The ee actions are the FK of the joint actions, frame for frame.
    kin = ArmKinematics.from_config("xarm6", (0.0, 0.0, 0.0))
    e = np.stack([np.asarray(v, float) for v in de.hf_dataset.to_pandas()["action"]])
    for k in range(0, len(a), 17):
        pos, R = kin.fk(a[k, :6])
        assert np.allclose(e[k, :3], pos, atol=1e-5) and np.allclose(e[k, 3:9], np.r_[R[:, 0], R[:, 1]], atol=1e-5)
        assert np.allclose(e[k, 9:], a[k, 6:], atol=1e-6)
    # Every frame's action is a command of its own segment (or the state before its first one).
    report = json.loads((joint / "meta" / "collect_export.json").read_text())
    for e in (e for e in report["episodes"] if e["included"]):  # (a test above leaves a broken file beside them)
        data = EpisodeData(Path(e["file"]), [])
        for times, start, end in data.segment_samples(10):
            idx = data.action_indices(times, start, end, 10)
            sent = data.cmd_t[idx[idx >= 0]]
            assert ((sent >= start) & (sent <= end)).all()
            assert (sent <= times[idx >= 0] + 1e8).all()  # never more than one frame ahead
    r = run_cli("stats", recorded, "--out", tmp_path / "report")
    assert r.returncode == 0 and "u1_no-preview" in r.stdout and "u1_preview" in r.stdout, r.stdout + r.stderr
    r = run_cli("export", "--format", "lerobot", "--out", tmp_path / "x", tmp_path, timeout=120)
    assert r.returncode != 0 and "neither a session folder" in r.stdout + r.stderr
    r = run_cli("export", "--format", "lerobot", "--out", tmp_path / "y", recorded, "--cameras", "wrist")
    assert r.returncode != 0 and "--cameras wrist: not recorded" in r.stdout + r.stderr
