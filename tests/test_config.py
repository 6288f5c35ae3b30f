"""Config loading: good configs load; every bad one fails with one line naming file, key, value."""

import pytest
from conftest import SHORT_TASK, run_cli

from collect.config import ConfigError, known_tasks, load_rig, load_task

TASKS = ["pick_place", "hang", "pour", "box_rotation", "cup_stacking"]


def test_default_rig_is_simulated():
    rig = load_rig()
    assert rig.arm.kind == "sim" and rig.body.source == "scripted" and rig.pedal.kind == "scripted"
    assert rig.control_rate_hz == 100
    assert {c.name for c in rig.cameras} == {"top_down", "third_person"}


@pytest.mark.parametrize("name", TASKS)
def test_every_task_loads_with_a_preview_cycle_and_an_outcome_mark(name):
    task = load_task(name)
    actions = [p.action for p in task.operator.pedal]
    # The scripted operator ends by judging the world (success or failure by what it sees).
    assert "press" in actions and "release" in actions and "judge" in actions
    assert actions.index("press") < actions.index("release") < actions.index("judge")
    assert 20 <= max(p.t for p in task.operator.pedal) <= 40  # episodes of 20-40 s
    assert task.instruction and task.time_limit_s > max(p.t for p in task.operator.pedal)


def test_known_tasks_are_the_five_of_the_study():
    assert set(TASKS) <= set(known_tasks())


BAD_RIGS = [
    ("[rig]\ncontrol_rate_hz = 1000\n", "control_rate_hz", "1000"),
    ("[rig]\ncontol_rate_hz = 100\n", "contol_rate_hz", "no such key"),
    ('[arm]\nkind = "ur5"\n', "arm.kind", "one of"),
    ("[arm]\nhome_q = [0, 1]\n", "arm.home_q", "6 joint angles"),
    ('[arm]\nhome_q = [0, 1, 2, 3, 4, "x"]\n', "arm.home_q[5]", "'x'"),
    ('[arm]\nkind = "xarm"\n', "arm.ip", "IP address"),
    ('[pedal]\nlayout = "two"\n', "pedal.layout", "three_switch"),
    ('[[cameras]]\nname = "a"\nfps = -1\n', "cameras[0].fps", "-1"),
    ('[[cameras]]\nname = "a"\n[[cameras]]\nname = "a"\n', "cameras.name", "unique"),
    ("[mapping]\nscale = true\n", "mapping.scale", "True"),
    ("[rig\n", "<syntax>", "valid TOML"),
    ('[body]\nsource = "keyboard"\n', "body.source", "'web'"),
    ("[virtual_input]\ndead_zone = 2\n", "virtual_input.dead_zone", "2"),
    ("[virtual_input]\npad_pedal_buttons = [0, 1]\n", "virtual_input.pad_pedal_buttons", "[0, 1]"),
    ("[virtual_input]\nspeed_m_s = -0.1\n", "virtual_input.speed_m_s", "-0.1"),
]


@pytest.mark.parametrize("text,key,fragment", BAD_RIGS)
def test_bad_rig_config_is_one_line_naming_file_key_value(tmp_path, text, key, fragment):
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_rig(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert str(path) in msg and key in msg and fragment in msg and "expected" in msg


def test_missing_rig_file(tmp_path):
    with pytest.raises(ConfigError, match="an existing TOML file"):
        load_rig(tmp_path / "nope.toml")


BAD_TASKS = [
    ("time_limit_s = 0", "time_limit_s"),
    ("keyframes = [{ t = 1.0, pos = [0, 0, 0] }, { t = 0.5, pos = [0, 0, 0] }]", "keyframes[1].t"),
    ("keyframes = [{ t = 0.0, pos = [0, 0] }, { t = 1.0, pos = [0, 0, 0] }]", "pos"),
    ("keyframes = [{ t = 0.0, pos = [0, 0, 0], grip = 2 }, { t = 1.0, pos = [0, 0, 0] }]", "grip"),
    ('pedal = [{ t = 1.0, action = "jump" }]', "action"),
]


@pytest.mark.parametrize("replace,key", BAD_TASKS)
def test_bad_task_config(tmp_path, replace, key):
    lines = SHORT_TASK.read_text().splitlines()
    field = replace.split(" =")[0]
    out, skip = [], False
    for line in lines:
        if skip:
            skip = not line.startswith("]")
            continue
        if line.startswith(field + " ="):
            out.append(replace)
            skip = line.rstrip().endswith("[")
            continue
        out.append(line)
    path = tmp_path / "task.toml"
    path.write_text("\n".join(out) + "\n")
    with pytest.raises(ConfigError) as err:
        load_task(str(path))
    assert key in str(err.value) and str(path) in str(err.value)


def test_cli_bad_config_unknown_task_unwritable_output_are_one_line_errors(tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_text('[rig]\ncontrol_rate_hz = "fast"\n')
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    cases = [
        (["record", "--task", "hang", "--rig", bad, "--out", tmp_path], "control_rate_hz"),
        (["record", "--task", "fly_to_moon", "--out", tmp_path], "fly_to_moon"),
        (["record", "--task", "hang", "--out", blocker / "sub"], "cannot write to output folder"),
        (["record", "--task", "hang", "--condition", "maybe", "--out", tmp_path], "--condition"),
        (["inspect", tmp_path / "missing.mcap"], "no such episode file"),
    ]
    for args, fragment in cases:
        r = run_cli(*args, timeout=120)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert "Traceback" not in r.stderr + r.stdout
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and fragment in lines[0], (args, r.stderr)
    # Nothing was recorded by any failed start.
    assert not list(tmp_path.rglob("*.mcap"))
