"""`collect eval`: a policy trained by lerobot-train (a few steps, in the test) runs on the sim rig;
its actions pass the same safety chain as an operator's, its episodes are recorded with the policy
named, a NaN or far-away policy ends the episode aborted with the reason, the pedal hands the
robot back to the operator, and `collect stats` reports the policy beside the human conditions."""

import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import DATA, ROOT, run_cli
from mcap.reader import make_reader

from collect.config import load_rig
from collect.episode.reader import read_episode
from collect.robots.models import ArmKinematics

pytestmark = pytest.mark.slow
os.environ["HF_HUB_OFFLINE"] = "1"  # lerobot never reaches for the hub here
SMALL_RIG = DATA / "small_cameras.toml"


def _train_tiny_act(dataset, out, repo_id, steps, *extra):
    """lerobot-train a few steps of a tiny ACT on ``dataset`` into ``out``."""
    train = shutil.which("lerobot-train", path=os.path.dirname(sys.executable))
    args = [
        train, f"--dataset.repo_id={repo_id}", f"--dataset.root={dataset}", "--policy.type=act",
        "--policy.device=cpu", f"--steps={steps}", "--batch_size=2", f"--output_dir={out}",
        "--policy.push_to_hub=false", f"--save_freq={steps}", "--wandb.enable=false", "--policy.dim_model=64",
        "--policy.n_heads=2", "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1",
        "--policy.n_decoder_layers=1", "--policy.chunk_size=10", "--policy.n_action_steps=10",
        "--num_workers=0", *extra,
    ]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    r = subprocess.run(args, capture_output=True, text=True, timeout=900, cwd=Path(out).parent, env=env)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """record 2 episodes -> export (64x48, one view) -> lerobot-train 4 steps of a tiny ACT."""
    root = tmp_path_factory.mktemp("policy")
    r = run_cli("record", "--task", "pick_place", "--episodes", "2", "--speed", "5", "--out", root / "rec",
                "--rig", SMALL_RIG, "--no-viewer", timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    r = run_cli("export", "--format", "lerobot", "--out", root / "ds", root / "rec", "--fps", "15",
                "--image-size", "64x48", "--cameras", "top_down", timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    _train_tiny_act(root / "ds", root / "train", "local/ds", 4, "--policy.pretrained_backbone_weights=null")
    return root


def _short_task(tmp_path, seconds=30):
    text = (ROOT / "collect" / "tasks" / "pick_place.toml").read_text()
    path = tmp_path / "pick_place.toml"
    path.write_text(re.sub(r"time_limit_s = \d+", f"time_limit_s = {seconds}", text))
    return path


def _eval(trained, tmp_path, *extra, policy=None, timeout=600):
    tmp_path.mkdir(parents=True, exist_ok=True)
    return run_cli("eval", "--policy", policy or trained / "train", "--task", _short_task(tmp_path),
                   "--rig", SMALL_RIG, "--out", tmp_path / "eval", "--speed", "5", "--no-viewer", *extra,
                   timeout=timeout)  # fmt: skip


def _one_episode(tmp_path):
    (mcap,) = list((tmp_path / "eval").glob("*/pick_place/episode_000.mcap"))
    return mcap, read_episode(mcap)


def test_a_policy_runs_an_episode_through_the_safety_chain_and_is_named_in_it(trained, tmp_path):
    r = _eval(trained, tmp_path, "--max-action-jump", "100")
    assert r.returncode == 0, r.stdout + r.stderr
    mcap, ep = _one_episode(tmp_path)
    e = ep.metadata["episode"]
    assert e["condition"] == "policy" and e["policy"]["type"] == "act"
    assert e["policy"]["path"].endswith("pretrained_model") and len(e["policy"]["config_hash"]) == 16
    assert e["policy"]["dataset"]["repo_id"] == "local/ds" and e["policy"]["action_space"] == "joint"
    assert ep.outcome["outcome"] in ("success", "failure") and "sim_success" in ep.outcome
    assert ep.outcome["policy"]["inferences"] > 10 and ep.outcome["policy"]["actions_used"] > 10
    # Every command passed the safety chain: within the joint limits, at most the velocity limit per cycle.
    cfg = load_rig(SMALL_RIG)
    kin = ArmKinematics.from_config(cfg.arm.model, cfg.arm.tool_offset_m)
    with open(mcap, "rb") as fh:
        cmds = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=["/robot/command"])]
    q = np.array([c["arm_q"] for c in cmds if "arm_q" in c])
    assert len(q) > 100
    assert (q >= kin.lower - 1e-9).all() and (q <= kin.upper + 1e-9).all()
    step = np.abs(np.diff(q, axis=0)).max()
    assert step <= cfg.arm.velocity_limit_rad_s / cfg.control_rate_hz + 1e-9, step
    for c in cmds[::25]:  # and inside the workspace
        pos, _ = kin.fk(np.asarray(c["arm_q"]))
        assert (pos >= np.asarray(cfg.arm.workspace_min_m) - 1e-6).all()
        assert (pos <= np.asarray(cfg.arm.workspace_max_m) + 1e-6).all()


def test_a_policy_far_from_the_robot_or_outputting_nan_ends_the_episode_aborted(trained, tmp_path):
    r = _eval(trained, tmp_path / "far")
    assert r.returncode == 0, r.stdout + r.stderr
    _, ep = _one_episode(tmp_path / "far")
    assert ep.outcome["outcome"] == "aborted" and "stayed far from the robot" in ep.outcome["reason"]
    r = run_cli("stats", tmp_path / "far" / "eval", "--out", tmp_path / "far" / "report")
    assert r.returncode == 0 and "counted as the policy's failure" in r.stdout, r.stdout + r.stderr
    assert "0/1" in (tmp_path / "far" / "report" / "index.md").read_text()
    # A policy whose weights are NaN: its actions are NaN, nothing of it is sent.
    from safetensors.torch import load_file, save_file

    bad = tmp_path / "nan_policy"
    shutil.copytree(trained / "train" / "checkpoints" / "last" / "pretrained_model", bad)
    weights = load_file(bad / "model.safetensors")
    save_file(
        {k: v * float("nan") if v.is_floating_point() else v for k, v in weights.items()}, bad / "model.safetensors"
    )
    r = _eval(trained, tmp_path / "nan", policy=bad)
    assert r.returncode == 0, r.stdout + r.stderr
    mcap, ep = _one_episode(tmp_path / "nan")
    assert ep.outcome["outcome"] == "aborted" and "finite" in ep.outcome["reason"], ep.outcome
    with open(mcap, "rb") as fh:
        cmds = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=["/robot/command"])]
    home = np.asarray(load_rig(SMALL_RIG).arm.home_q)
    assert all(np.allclose(c["arm_q"], home, atol=1e-6) for c in cmds if "arm_q" in c)  # the arm held


def test_the_pedal_hands_the_robot_to_the_operator_and_stats_report_the_policy(trained, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    task = _short_task(tmp_path, seconds=60)
    proc = subprocess.Popen(
        [sys.executable, "-m", "collect", "eval", "--policy", trained / "train", "--task", task, "--rig", SMALL_RIG,
         "--out", trained / "rec", "--viewer", "--viewer-port", "0", "--max-action-jump", "100"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env,
    )  # fmt: skip
    try:
        url = token = None
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline:
            m = re.search(r"viewer: (http://127\.0\.0\.1:\d+/)\?token=([A-Za-z0-9_-]+)", proc.stdout.readline())
            if m:
                url, token = m.groups()
        assert url, "no viewer URL"

        def pedal(switch, pressed):
            req = urllib.request.Request(
                url + "pedal",
                method="POST",
                headers={"Content-Type": "application/json", "X-Collect-Token": token},
                data=json.dumps({"switch": switch, "pressed": pressed}).encode(),
            )
            assert urllib.request.urlopen(req, timeout=10).status == 200

        time.sleep(3.0)  # the policy drives
        pedal(0, True)  # the operator takes over: preview, then align, then teleop
        time.sleep(1.0)
        pedal(0, False)
        time.sleep(3.0)
        pedal(1, True)  # and marks success
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out
    (mcap,) = list((trained / "rec").glob("*_policy_policy/pick_place/episode_000.mcap"))
    ep = read_episode(mcap)
    assert ep.outcome["intervened"] is True and ep.outcome["outcome"] == "success", ep.outcome
    assert any(e["event"] == "intervened" for e in ep.events)
    kinds = [s["kind"] for s in ep.segments]
    assert "preview" in kinds and "aligned" in kinds, kinds
    r = run_cli("stats", trained / "rec", "--out", tmp_path / "report")
    assert r.returncode == 0, r.stdout + r.stderr
    table = (tmp_path / "report" / "table_ii.csv").read_text()
    assert "policy" in table and "preview" in table, table


def test_a_state_only_policy_reads_the_sim_worlds_object_poses(trained, tmp_path):
    """--cameras none --with-sim-state: a low-dim dataset (joints + the objects' poses); eval feeds
    the policy the world's poses in the dataset's layout."""
    demos = [p for p in (trained / "rec").iterdir() if p.is_dir() and "policy" not in p.name]
    r = run_cli("export", "--format", "lerobot", "--out", tmp_path / "ds", *demos, "--fps", "15",
                "--cameras", "none", "--with-sim-state", timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert not [k for k in info["features"] if k.startswith("observation.images")], info["features"]
    env = info["features"]["observation.environment_state"]
    objects = [n.removesuffix(".x") for n in env["names"][::7]]
    assert "block" in objects and env["shape"] == [7 * len(objects)], env
    assert env["names"][:7] == [f"{objects[0]}.{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")], env
    _train_tiny_act(tmp_path / "ds", tmp_path / "train", "local/state", 2)
    r = run_cli("eval", "--policy", tmp_path / "train", "--task", _short_task(tmp_path), "--rig",
                SMALL_RIG, "--out", tmp_path / "eval", "--speed", "5", "--no-viewer", "--max-action-jump", "100",
                timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    _, ep = _one_episode(tmp_path)
    policy = ep.metadata["episode"]["policy"]
    assert policy["env_objects"] == objects and policy["cameras"] == {}, policy
    assert ep.outcome["policy"]["inferences"] > 10, ep.outcome
    # A dataset that does not name the objects: the policy is refused with the reason, nothing recorded.
    meta = tmp_path / "ds" / "meta" / "info.json"
    info["features"]["observation.environment_state"].pop("names")
    meta.write_text(json.dumps(info))
    r = run_cli("eval", "--policy", tmp_path / "train", "--task", "pick_place", "--rig", SMALL_RIG,
                "--out", tmp_path / "eval2", "--no-viewer", timeout=600)  # fmt: skip
    assert r.returncode != 0 and "does not name the objects" in r.stdout + r.stderr, r.stdout + r.stderr
    assert not list((tmp_path / "eval2").glob("**/*.mcap"))
