"""Bad robot configs: one line naming the file and the field, exit code 2, no traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from kinlearn.cli.main import main
from kinlearn.errors import ConfigError
from kinlearn.hal.registry import load_robot_config, robots_dir

Q7 = "0,0.785,0,-1.571,0,0,0"


def _write(tmp_path: Path, robot: str, edit) -> Path:
    data = yaml.safe_load((robots_dir() / robot / "robot.yaml").read_text())
    if "backend_options" in data and "model" in data["backend_options"]:
        data["backend_options"]["model"] = str(
            robots_dir() / robot / data["backend_options"]["model"]
        )
    edit(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _set(key_path: str, value):
    def edit(data):
        *parents, last = key_path.split(".")
        node = data
        for key in parents:
            node = node[key]
        node[last] = value

    return edit


def _run(capsys, argv) -> tuple[int, str]:
    code = main(argv)
    err = capsys.readouterr().err
    return code, err


CASES = [
    ("iiwa14", _set("backend", "warp"), "backend", "unknown backend 'warp'"),
    ("iiwa14", _set("colour", "red"), "colour", "unknown field"),
    ("iiwa14", _set("control_period", "fast"), "control_period", "number"),
    ("iiwa14", _set("limits.lower", [3.0, -2, -2, -2, -2, -2, -3]), "limits", "not below upper"),
    ("iiwa14", _set("home", [0.0] * 6), "home", "home has 6 values"),
    ("iiwa14", _set("backend_options.model", "nope.xml"), "backend_options.model", "not found"),
    ("iiwa14", _set("backend_options.colour", 1), "backend_options.colour", "unknown field"),
    ("iiwa14", _set("backend_options.tool_offset", [0.1, 0.2]), "backend_options.tool_offset", ""),
    ("iiwa14", _set("backend_options.mode", "torque"), "backend_options.mode", "kinematic"),
    ("iiwa14", _set("noise.drop_rate", 2.0), "noise.drop_rate", ""),
    (
        "soft3cc",
        _set("backend_options.segment_lengths", [0.03, -0.02, 0.03]),
        "segment_lengths",
        "",
    ),
    ("soft3cc", _set("controls", ["a", "b", "c", "d"]), "", "controls"),
]


@pytest.mark.parametrize(("robot", "edit", "field", "text"), CASES)
def test_bad_config_is_one_line_with_file_and_field(tmp_path, capsys, robot, edit, field, text):
    path = _write(tmp_path, robot, edit)
    q = Q7 if robot == "iiwa14" else "0,0,0,0,0,0"
    code, err = _run(capsys, ["pose", "--robot", str(path), "--q", q])
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert str(path) in err and field in err and text in err, err


def test_missing_file(tmp_path, capsys):
    missing = tmp_path / "nowhere.yaml"
    code, err = _run(capsys, ["pose", "--robot", str(missing), "--q", Q7])
    assert code == 2 and str(missing) in err and "not found" in err and err.count("\n") == 1


def test_invalid_yaml(tmp_path, capsys):
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nbackend: [mujoco\n")
    code, err = _run(capsys, ["pose", "--robot", str(path)])
    assert code == 2 and str(path) in err and "invalid YAML" in err and err.count("\n") == 1


def test_unknown_robot_name(capsys):
    code, err = _run(capsys, ["pose", "--robot", "r2d2"])
    assert code == 2 and "unknown robot 'r2d2'" in err and "iiwa14" in err


@pytest.mark.parametrize(
    ("q", "text"), [("1,2,3", "expected 7 values"), ("0,9,0,0,0,0,0", "joint2"), ("a,b", "numbers")]
)
def test_bad_controls(capsys, q, text):
    code, err = _run(capsys, ["pose", "--robot", "iiwa14", "--q", q])
    assert code == 2 and "--q" in err and text in err and err.count("\n") == 1


def test_bad_config_in_a_real_process(tmp_path):
    path = _write(tmp_path, "iiwa14", _set("backend", "warp"))
    env = dict(os.environ, MUJOCO_GL="egl")
    proc = subprocess.run(
        [sys.executable, "-m", "kinlearn.cli.main", "pose", "--robot", str(path), "--q", Q7],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert f"{path}: backend: unknown backend 'warp' (known:" in proc.stderr


@pytest.mark.parametrize("name", ["iiwa14", "paper7dof", "soft3cc"])
def test_shipped_configs_are_valid(name):
    config = load_robot_config(name)
    assert config.name == name
    d = config.robot_description()
    assert d.within_limits(d.home)
    assert round(config.sample_period / config.control_period) * config.control_period == (
        pytest.approx(config.sample_period)
    )
    if config.collision_model:
        assert config.resolve(config.collision_model).is_file()


# -- issue #15 items 7, 8, 10: every YAML file read the same careful way -----------------
# a "billion laughs": 10 aliases per level, 7 levels = 10^7 values from 200 bytes
BOMB = b"l0: &l0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + b"".join(
    f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 10)}]\n".encode() for i in range(1, 7)
)


def _robot_yaml(tmp_path, text: str | bytes, name="robot.yaml"):
    from kinlearn.hal.registry import shipped_robots

    base = shipped_robots()["iiwa14"].read_text()
    file = tmp_path / name
    data = text if isinstance(text, bytes) else base.replace(*text.split("|", 1)).encode()
    file.write_bytes(data)
    return file


@pytest.mark.parametrize(
    ("edit", "says"),
    [
        (b"name: iiwa14\nsummary: caf\xe9\n", r"robot.yaml: line 2: not UTF-8 text \(byte 0xe9"),
        (b"\xff\xfe n\x00a\x00", r"robot.yaml: line 1: not UTF-8 text \(byte 0xff"),
        (b"a: 1\nb: 2\na: 3\n", r"robot.yaml: line 3: duplicate key 'a' \(also on line 1\)"),
        (BOMB, r"robot.yaml: line 6: expands to more than 1000000 values through its aliases"),
        (b"x: " + b"1" * (1 << 20) + b"\n", r"robot.yaml: file is larger than 1024 KiB"),
    ],
)
def test_yaml_problems_are_one_line(tmp_path, edit, says):
    from kinlearn.hal.config import read_yaml

    with pytest.raises(ConfigError, match=says) as info:
        read_yaml(_robot_yaml(tmp_path, edit))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("edit", "says"),
    [
        # a limit written as a string was silently converted to a number
        (
            "control_period: 0.005|control_period: '0.005'",
            "control_period: Input should be a valid number",
        ),
        ("sample_period: 0.1|sample_period: true", "sample_period: Input should be a valid number"),
    ],
)
def test_robot_config_is_strict(tmp_path, edit, says):
    from kinlearn.hal.registry import load_robot_config

    file = _robot_yaml(tmp_path, edit)
    assert edit.split("|")[1] in file.read_text()  # the edit applied
    with pytest.raises(ConfigError, match=f"robot.yaml: {says}"):
        load_robot_config(file)


def test_yaml_exponent_without_a_dot_is_a_number(tmp_path):
    """YAML 1.1 (PyYAML) reads ``1e-3`` as a string; strict validation would then refuse
    what a user means as a number: kinlearn reads it as YAML 1.2 does."""
    from kinlearn.hal.config import read_yaml

    file = tmp_path / "n.yaml"
    file.write_text("a: 1e-3\nb: -2E+2\nc: '1e-3'\nd: 5\n")
    assert read_yaml(file) == {"a": 0.001, "b": -200.0, "c": "1e-3", "d": 5}
