"""The physics sim rig: the world is generated from the project's models with nothing welding an
object to the hand; servos lag their commands; each task's success predicate on constructed world
states (true, false, near misses) and in physics; start poses drawn per episode and reproducible."""

import dataclasses

import numpy as np
import pytest
from conftest import FakeClock

from collect.config import load_rig, load_task
from collect.sim.physics import PhysicsWorld, Placed
from collect.sim.success import TaskMonitor, hook_through_handle, tilt_deg, yaw_turn_deg
from collect.sim.variation import draw_placements, episode_seed

UP = np.array([1.0, 0.0, 0.0, 0.0])


def quat_yaw(deg):
    h = np.radians(deg) / 2
    return np.array([np.cos(h), 0.0, 0.0, np.sin(h)])


def quat_tilt(deg):  # about x
    h = np.radians(deg) / 2
    return np.array([np.cos(h), np.sin(h), 0.0, 0.0])


class StateWorld:
    """A world state set by the test: the poses and contacts a predicate reads."""

    def __init__(self, poses, contacts=()):
        self._poses, self._contacts = poses, set(contacts)

    def poses(self):
        return self._poses

    def contacts(self):
        return self._contacts


def check(task_name, poses, contacts=(), start=None):
    task = load_task(task_name)
    mon = TaskMonitor(task, StateWorld(poses, contacts))
    mon.start = start or {}
    return mon.check(poses, set(contacts))[0]


def test_the_world_is_the_projects_models_and_nothing_welds_objects_to_the_hand():
    import mujoco

    rig, task = load_rig(), load_task("hang")
    w = PhysicsWorld(rig, task.scene, FakeClock())
    m = w.model
    assert m.neq == 0  # no weld, no equality constraint
    names = {m.body(i).name for i in range(m.nbody)}
    assert {f"arm_link{i}" for i in range(1, 7)} <= names and "hand_palm_lower" in names
    assert m.nu == 6 + 16  # position servos: 6 arm joints, 16 LEAP joints
    mug = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "mug")
    assert m.body_parentid[mug] == 0 and m.body_jntnum[mug] == 1  # a free body of the world
    assert m.jnt_type[m.body_jntadr[mug]] == mujoco.mjtJoint.mjJNT_FREE
    rack = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "rack")
    assert m.body_jntnum[rack] == 0  # scenery is fixed to the table
    for kind in ("gripper", "vacuum"):
        cfg = dataclasses.replace(rig, end_effector=dataclasses.replace(rig.end_effector, kind=kind))
        wk = PhysicsWorld(cfg, task.scene, FakeClock())
        assert wk.model.neq == 0 and wk.model.nu == 6 + (2 if kind == "gripper" else 1)
        if kind == "vacuum":  # MuJoCo's adhesion actuator: a pull at the cup's contacts, not a weld
            a = mujoco.mj_name2id(wk.model, mujoco.mjtObj.mjOBJ_ACTUATOR, "act_tool_vacuum")
            assert wk.model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_BODY


def test_the_servos_lag_their_commands_and_gravity_acts():
    rig, task = load_rig(), load_task("pick_place")
    clock = FakeClock()
    w = PhysicsWorld(rig, task.scene, clock)
    home = np.array(rig.arm.home_q)
    w.reset(home, np.zeros(16))
    goal = home + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    w.command(arm_q=goal)
    clock.advance(20_000_000)
    early = w.arm_q()[0] - home[0]
    clock.advance(480_000_000)
    late = w.arm_q()[0] - home[0]
    assert 0.0 < early < 0.2 < late  # it moves toward the command, later than a perfect follower
    assert abs(late - 0.3) < 0.01
    z0 = w.poses()["block"][0][2]
    w.data.qpos[w.model.jnt_qposadr[w.model.body_jntadr[w.body_ids["block"]]] + 2] += 0.1  # lift it
    clock.advance(500_000_000)
    assert abs(w.poses()["block"][0][2] - z0) < 0.005  # it fell back onto the table


def test_hang_predicate_on_constructed_states():
    task = load_task("hang")
    mug, rack = (next(o for o in task.scene if o.name == n) for n in ("mug", "rack"))
    rack_pos, rack_q = np.array([0.40, -0.16, 0.0]), quat_yaw(-90)
    hook_z = 0.75 * rack.size_m[2]
    # The hook's axis is +y at x = 0.40; the handle (toward the mug's +x, yaw 180: world -x) loops it.
    on_hook = np.array([0.40 + 0.0555, -0.03, hook_z - 0.062])
    assert hook_through_handle(mug, on_hook, quat_yaw(180), rack, rack_pos, rack_q)
    poses = {"mug": (on_hook, quat_yaw(180)), "rack": (rack_pos, rack_q)}
    assert check("hang", poses, [("mug", "rack")])
    assert not check("hang", poses, [("mug", "rack"), ("mug", "world")])  # resting on the table
    assert not check("hang", poses, [("hand", "mug"), ("mug", "rack")])  # still held
    tip = on_hook + np.array([0.0, 0.12, 0.0])  # beyond the hook's tip: the loop hangs in the air next to it
    assert not hook_through_handle(mug, tip, quat_yaw(180), rack, rack_pos, rack_q)
    turned = quat_yaw(90)  # the handle's loop turned along the hook: the hook no longer threads it
    assert not hook_through_handle(mug, on_hook, turned, rack, rack_pos, rack_q)
    low = on_hook - np.array([0.0, 0.0, 0.05])  # below the hook: the loop's top bar under it
    assert not hook_through_handle(mug, low, quat_yaw(180), rack, rack_pos, rack_q)


def test_pick_place_pour_box_and_cups_predicates_on_constructed_states():
    tgt = np.array([0.45, -0.15, 0.0])
    on = {"block": (np.array([0.46, -0.14, 0.0]), UP), "target": (tgt, UP)}
    assert check("pick_place", on, [("block", "world")])
    assert not check("pick_place", on, [("block", "world"), ("block", "hand")])  # not released
    assert not check("pick_place", {**on, "block": (np.array([0.46, -0.25, 0.0]), UP)}, [("block", "world")])
    assert not check("pick_place", on, [])  # held up in the air, or falling

    bowl = np.array([0.44, -0.13, 0.0])
    balls = {f"ball{k}": (bowl + [0.02 * (k % 3 - 1), 0.02 * (k // 3), 0.02], UP) for k in range(6)}
    poses = {"pitcher": (np.array([0.44, 0.05, 0.0]), quat_tilt(90)), "bowl": (bowl, UP), **balls}
    assert check("pour", poses)
    out = {k: (p + [0.0, 0.25, 0.0], q) for k, (p, q) in balls.items()}
    assert not check("pour", {**poses, **dict(list(out.items())[:4])})  # 2 in: fewer than 3

    start = {"box": (np.array([0.46, 0.0, 0.0]), quat_yaw(5))}
    turned = {"box": (np.array([0.44, 0.02, 0.0]), quat_yaw(95))}
    assert check("box_rotation", turned, [("box", "world")], start)
    assert not check("box_rotation", {"box": (turned["box"][0], quat_yaw(60))}, [("box", "world")], start)
    tipped = quat_yaw(95) * 0 + np.array([np.cos(np.pi / 8), np.sin(np.pi / 8), 0, 0])  # 45 deg on its edge
    assert not check("box_rotation", {"box": (turned["box"][0], tipped)}, [("box", "world")], start)
    assert yaw_turn_deg(quat_yaw(270), quat_yaw(0)) == pytest.approx(90.0)

    orange = np.array([0.48, -0.13, 0.0])
    seated = {"cup_green": (orange + [0.0, 0.0, 0.008], UP), "cup_orange": (orange, UP)}
    assert check("cup_stacking", seated, [("cup_green", "cup_orange")])
    edge = {"cup_green": (orange + [0.03, 0.0, 0.05], quat_tilt(40)), "cup_orange": (orange, UP)}
    assert not check("cup_stacking", edge, [("cup_green", "cup_orange")])  # balanced on the rim
    beside = {"cup_green": (orange + [0.09, 0.0, 0.0], UP), "cup_orange": (orange, UP)}
    assert not check("cup_stacking", beside, [("cup_green", "world")])
    assert tilt_deg(quat_tilt(40)) == pytest.approx(40.0)


def test_a_cup_dropped_into_the_other_settles_stacked_in_physics_and_one_dropped_beside_does_not():
    task = load_task("cup_stacking")
    for dx, expect in ((0.0, True), (0.06, False)):
        clock = FakeClock()
        orange = next(o for o in task.scene if o.name == "cup_orange")
        placed = {
            "cup_orange": Placed("cup_orange", tuple(orange.position_m)),
            "cup_green": Placed("cup_green", (orange.position_m[0] + dx, orange.position_m[1], 0.16)),
        }
        w = PhysicsWorld(load_rig(), task.scene, clock, placed)
        w.reset(np.array(load_rig().arm.home_q), np.zeros(16), placed)
        mon = TaskMonitor(task, w)
        mon.reset()
        for _ in range(250):  # 2.5 s
            clock.advance(10_000_000)
            mon.update(clock.now_ns())
        assert (mon.first_ns is not None) == expect, mon.detail


def test_start_poses_differ_per_episode_and_repeat_per_seed():
    task = load_task("pick_place")
    seeds = [episode_seed(0, "s1", "pick_place", i) for i in range(3)]
    assert len(set(seeds)) == 3 and seeds[0] == episode_seed(0, "s1", "pick_place", 0)
    assert episode_seed(0, "s2", "pick_place", 0) != seeds[0]
    a, b = draw_placements(task.scene, seeds[0]), draw_placements(task.scene, seeds[1])
    assert a["block"].position_m != b["block"].position_m
    assert a == draw_placements(task.scene, seeds[0])
    block = next(o for o in task.scene if o.name == "block")
    for p in (a["block"], b["block"]):
        assert abs(p.position_m[0] - block.position_m[0]) <= block.randomize_xy_m[0]
        assert abs(p.yaw_deg - block.yaw_deg) <= block.randomize_yaw_deg
    assert a["target"].position_m == tuple(next(o for o in task.scene if o.name == "target").position_m)


def test_the_operator_misjudges_object_positions_more_without_the_preview_and_the_same_way_per_seed():
    from collect.bench.sim import headless_rig

    rig, task, clock = headless_rig("pick_place")
    try:
        pre = rig.reset_episode(5, "preview")
        nop = rig.reset_episode(5, "no-preview")
        again = rig.reset_episode(5, "no-preview")
        other = rig.reset_episode(6, "no-preview")
    finally:
        rig.close()
    assert pre["placed"] == nop["placed"]  # the error does not move the objects
    assert np.allclose(pre["operator_error_m"]["block"], 0.0)  # default: no error with the preview
    err = np.array(nop["operator_error_m"]["block"])
    assert 0.0 < np.linalg.norm(err) < 0.06 and nop["operator_error_m"] == again["operator_error_m"]
    assert other["operator_error_m"] != nop["operator_error_m"]


def test_the_scripted_judge_marks_what_the_world_shows_in_either_pedal_layout():
    from collect.config import PedalAction
    from collect.devices.pedal import FAILURE, PREVIEW, SUCCESS, OutcomeDecoder, ScriptedPedal

    for layout, verdict, switch in (("three_switch", True, SUCCESS), ("three_switch", False, FAILURE)):
        clock = FakeClock()
        seen = {"v": not verdict}  # what the world shows changes before the mark comes due
        pedal = ScriptedPedal([PedalAction(1.0, "judge")], layout, clock, judge=lambda seen=seen: seen["v"])
        pedal.restart()
        clock.advance(500_000_000)
        seen["v"] = verdict
        assert pedal.poll() == []
        clock.advance(1_000_000_000)
        events = pedal.poll()
        assert [(e.switch, e.pressed) for e in events] == [(switch, True), (switch, False)]
    for verdict, expected in ((True, "success"), (False, "failure")):
        clock = FakeClock()
        pedal = ScriptedPedal([PedalAction(1.0, "judge")], "single", clock, judge=lambda v=verdict: v)
        pedal.restart()
        decoder = OutcomeDecoder("single")
        marks = []
        for _ in range(300):  # 3 s: the gesture and the decoder's window after it
            clock.advance(10_000_000)
            for ev in pedal.poll():
                assert ev.switch == PREVIEW
                marks.append(decoder.feed(ev))
            marks.append(decoder.tick(clock.now_ns()))
        assert [m.outcome for m in marks if m is not None] == [expected]


@pytest.mark.slow
def test_the_same_seed_and_script_give_the_same_episode_and_the_scripted_demo_succeeds():
    from collect.bench.sim import headless_rig, run_episode

    rig, task, clock = headless_rig("pick_place")
    try:
        a, b = run_episode(rig, task, clock, 3), run_episode(rig, task, clock, 3)
        c = run_episode(rig, task, clock, 4)
    finally:
        rig.close()
    assert a["final"] == b["final"] and a["placed"] == b["placed"]  # deterministic
    assert c["placed"] != a["placed"]
    assert a["sim_success"] and c["sim_success"], (a["detail"], c["detail"])  # physics did it
    moved = np.linalg.norm(np.array(a["final"]["block"][0][:2]) - np.array(a["placed"]["block"][:2]))
    assert moved > 0.2  # the block travelled to the target through contact alone


@pytest.mark.slow
def test_record_hang_detects_success_and_stats_report_a_mark_the_world_disagrees_with(tmp_path):
    """As a user runs it: the scripted operator hangs the mug (the world says success, as the pedal
    does); with the mug put out of the script's way the pedal still says success, the world does
    not, and `collect stats` reports the disagreement."""
    import json

    from conftest import ROOT, SMALL_RIG, run_cli

    from collect.episode.reader import read_episode

    r = run_cli(
        "record",
        "--task",
        "hang",
        "--rig",
        SMALL_RIG,
        "--out",
        tmp_path,
        "--session",
        "s",
        "--speed",
        "10",
        "--no-viewer",
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    ep = read_episode(tmp_path / "s" / "hang" / "episode_000.mcap")
    assert ep.outcome["outcome"] == "success" and ep.outcome["sim_success"] is True, ep.outcome
    assert ep.outcome["sim_success_t_s"] > 10.0  # it held once the mug was on the hook, not at the start
    assert ep.counts["/sim/task"] > 100
    assert "seed" in ep.metadata["episode"]["sim"] and "mug" in ep.metadata["episode"]["sim"]["placed"]

    # The same task with the mug 12 cm away from where the script (no longer following it) reaches.
    text = (ROOT / "collect" / "tasks" / "hang.toml").read_text()
    text = text.replace("position_m = [0.46, 0.12, 0.045]", "position_m = [0.46, 0.24, 0.045]")
    text = text.replace(', relative_to = "mug"', "")
    text = text.replace('action = "judge"', 'action = "success"')  # an operator who marks success regardless
    moved = tmp_path / "hang_moved.toml"
    moved.write_text(text.replace('name = "hang"', 'name = "hang_moved"', 1))
    r = run_cli(
        "record",
        "--task",
        moved,
        "--rig",
        SMALL_RIG,
        "--out",
        tmp_path,
        "--session",
        "s",
        "--speed",
        "10",
        "--no-viewer",
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    ep = read_episode(tmp_path / "s" / "hang_moved" / "episode_000.mcap")
    assert ep.outcome["outcome"] == "success" and ep.outcome["sim_success"] is False
    r = run_cli("inspect", tmp_path / "s" / "hang_moved" / "episode_000.mcap")
    assert "sim world (hang): failure" in r.stdout and "disagrees with the mark" in r.stdout, r.stdout
    r = run_cli("stats", tmp_path / "s", "--out", tmp_path / "report", timeout=300)
    assert r.returncode == 0, r.stderr
    agree = {row["task"]: row for row in __import__("csv").DictReader(open(tmp_path / "report" / "sim_agreement.csv"))}
    assert agree["hang"]["agree"] == "1" and agree["hang_moved"]["marked_success_sim_failure"] == "1", agree
    assert "Sim rig" in (tmp_path / "report" / "index.md").read_text()
    manifest = json.loads((tmp_path / "s" / "session.json").read_text())
    assert [e["sim_success"] for e in manifest["episodes"]] == [True, False]

    # The objects' poses go into the dataset as observation.environment_state when asked.
    import os

    os.environ["HF_HUB_OFFLINE"] = "1"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "ds"
    r = run_cli(
        "export", "--format", "lerobot", "--out", out, tmp_path / "s", "--fps", "10", "--with-sim-state", timeout=600
    )
    assert r.returncode == 0, r.stdout + r.stderr
    ds = LeRobotDataset("local/ds", root=out)
    names = ds.meta.features["observation.environment_state"]["names"]
    assert "mug.z" in names and "rack.qw" in names
    data = ds.hf_dataset.to_pandas()
    first = data[data["episode_index"] == 0]
    env = np.stack(first["observation.environment_state"].to_numpy())
    mug = env[:, names.index("mug.x") : names.index("mug.x") + 3]
    assert np.ptp(mug[:, 2]) > 0.05  # the mug was lifted onto the hook, and the export saw it move
    placed = read_episode(tmp_path / "s" / "hang" / "episode_000.mcap").metadata["episode"]["sim"]["placed"]["mug"]
    assert np.linalg.norm(mug[0, :2] - np.array(placed[:2])) < 0.02  # the drawn start, not the nominal one
