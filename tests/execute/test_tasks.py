"""path.yaml: schema, generators, and one clear error per kind of bad file."""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.errors import ConfigError
from kinlearn.execute.tasks import (
    DesiredPath,
    RegulationTask,
    check_robot,
    load_path,
    parse_path,
)
from kinlearn.hal.registry import shipped_paths

PATHS = shipped_paths()


def _path(generator: dict, **extra) -> dict:
    path = {"duration": 4.0, "samples": 41, "generator": generator}
    path.update(extra)
    return {"robot": "iiwa14", "path": path}


INF = {"type": "infinity", "centre": [0.5, 0.0, 0.4], "size": [0.4, 0.2], "plane": "yz",
       "rpy": [3.0, 0.1, -3.0]}  # fmt: skip


def test_every_simulated_robot_ships_paths():
    # the wheel installs them as package data (tests/test_packaging.py runs one outside the repo)
    for robot in ("iiwa14", "paper7dof", "soft3cc"):
        assert {f"{robot}/infinity", f"{robot}/regulation"} <= set(PATHS)


@pytest.mark.parametrize("name", sorted(PATHS))
def test_shipped_paths_load(name):
    file = PATHS[name]
    spec = load_path(file)
    assert spec.robot == name.split("/")[0]
    if isinstance(spec.task, DesiredPath):
        assert spec.task.poses.shape == (spec.task.times.size, 6)
    else:
        # the paper's 100 random targets; the lab arm's few poses around home; softtendon's 30
        count = 8 if spec.relative_to == "home" else 30 if spec.robot == "softtendon" else 100
        assert spec.task.targets.shape == (count, 6)
    assert np.all(
        np.isfinite(spec.task.poses if isinstance(spec.task, DesiredPath) else spec.task.targets)
    )


def test_infinity_shape_and_timing():
    task = parse_path(_path(INF)).task
    P = task.poses
    assert np.allclose(P[0, :3], [0.5, 0.0, 0.4]) and np.allclose(P[-1, :3], [0.5, 0.0, 0.4])
    assert np.isclose(P[:, 1].max() - P[:, 1].min(), 0.4, atol=2e-3)  # width along y
    assert np.isclose(P[:, 2].max() - P[:, 2].min(), 0.2, atol=2e-3)  # height along z
    assert np.allclose(P[:, 0], 0.5)
    # smooth timing: starts and ends at rest
    t = np.array([0.0, 1e-4, 4.0 - 1e-4, 4.0])
    q = task.pose_at(t)
    assert np.linalg.norm(q[1, :3] - q[0, :3]) < 1e-9
    assert np.linalg.norm(q[3, :3] - q[2, :3]) < 1e-9
    assert np.allclose(P[:, 3:], [3.0, 0.1, -3.0])
    assert task.mask.all()


def test_constant_timing_moves_at_start():
    task = parse_path(_path(INF, timing="constant")).task
    q = task.pose_at(np.array([0.0, 1e-3]))
    assert np.linalg.norm(q[1, :3] - q[0, :3]) > 1e-5


def test_square_rests_at_corners_and_turns_yaw():
    gen = {"type": "square", "centre": [0.5, 0, 0.4], "side": 0.2, "rpy": [3.14, 0, 0],
           "rpy_amplitude": [0, 0, 0.5]}  # fmt: skip
    task = parse_path(_path(gen, duration=8.0, samples=101)).task
    P = task.poses
    assert np.allclose(np.abs(P[:, :2] - [0.5, 0.0]).max(axis=0), 0.1)
    corner = task.pose_at(np.array([2.0 - 1e-4, 2.0]))  # end of the first side
    assert np.linalg.norm(corner[1, :3] - corner[0, :3]) < 1e-9
    assert np.isclose(P[:, 5].max(), 0.5, atol=1e-3) and np.isclose(P[:, 5].min(), -0.5, atol=1e-3)


def test_circle_and_line():
    circle = {"type": "circle", "centre": [0.1, 0.2, 0.3], "radius": 0.05, "plane": "xz"}
    path = {"duration": 2, "samples": 50, "generator": circle}
    task = parse_path({"robot": "r", "controlled": ["x", "z"], "path": path}).task
    r = np.hypot(task.poses[:, 0] - 0.1, task.poses[:, 2] - 0.3)
    assert np.allclose(r, 0.05) and np.allclose(task.poses[:, 1], 0.2)
    assert task.mask.tolist() == [True, False, True, False, False, False]
    line = {"type": "line", "start": [0, 0, 0], "end": [0.1, 0, 0], "rpy": [0, 0, 3.0],
            "rpy_end": [0, 0, -3.0]}  # fmt: skip
    task = parse_path(_path(line)).task
    assert np.allclose(task.poses[-1, :3], [0.1, 0, 0])
    # yaw turns the short way across ±π (3.0 → -3.0 is +0.283 rad), never through 0
    assert np.all(np.abs(task.poses[:, 5]) > 2.9)


def test_waypoints_interpolate_angles_on_the_circle():
    data = {
        "robot": "iiwa14",
        "path": {
            "waypoints": [
                {"t": 0.0, "position": [0.5, 0, 0.5], "rpy": [0, 0, 3.1]},
                {"t": 1.0, "position": [0.6, 0, 0.5], "rpy": [0, 0, -3.1]},
            ],
            "samples": 11,
        },
    }
    task = parse_path(data).task
    assert np.isclose(task.poses[5, 0], 0.55)
    assert np.isclose(abs(task.poses[5, 5]), np.pi)  # through ±π, not through 0


def test_regulation_form():
    targets = [{"position": [0, 0, 0.08]}, {"position": [0.01, 0, 0.07]}]
    data = {"robot": "soft3cc", "controlled": ["x", "y", "z"], "regulation": {"targets": targets}}
    task = parse_path(data).task
    assert isinstance(task, RegulationTask)
    assert task.targets.shape == (2, 6) and task.mask.tolist()[:3] == [True] * 3


BAD = [
    ("missing robot", {"path": {"duration": 1, "samples": 5, "generator": INF}}, "robot",
     "required field is missing"),
    ("missing samples", {"robot": "iiwa14", "path": {"duration": 1, "generator": INF}}, "path",
     "samples is required"),
    ("missing centre", _path({k: v for k, v in INF.items() if k != "centre"}),
     "path.generator.infinity.centre", "required field is missing"),
    ("unknown generator", _path({"type": "spiral", "centre": [0, 0, 0]}), "path.generator",
     "spiral"),
    ("nan", _path({**INF, "centre": [0.5, float("nan"), 0.4]}), "path.generator.infinity.centre.1",
     "finite"),
    ("inf duration", {"robot": "iiwa14", "path": {"duration": float("inf"), "samples": 5,
                                                   "generator": INF}}, "path.duration", "finite"),
    ("unknown field", {**_path(INF), "speed": 3}, "speed", "unknown field"),
    ("both tasks", {**_path(INF), "regulation": {"targets": [{"position": [0, 0, 0]}]}}, None,
     "exactly one of path or regulation"),
    ("rpy needed", _path({k: v for k, v in INF.items() if k != "rpy"}), "path.generator.rpy",
     "rpy is required"),
    ("unknown component", {**_path(INF), "controlled": ["x", "w"]}, "controlled.1", "x"),
]  # fmt: skip


@pytest.mark.parametrize("name,data,field,text", BAD, ids=[b[0] for b in BAD])
def test_bad_path_files(name, data, field, text, tmp_path):
    import yaml

    file = tmp_path / "path.yaml"
    file.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as err:
        load_path(file)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(str(file))
    if field:
        assert err.value.field == field, message
    assert text.lower() in message.lower()


def test_path_for_another_robot():
    spec = parse_path(_path(INF), file="p.yaml")
    check_robot(spec, "iiwa14")
    with pytest.raises(ConfigError, match="path is for robot 'iiwa14', but the robot is 'soft3cc'"):
        check_robot(spec, "soft3cc")


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_path(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_path(bad)


def test_cli_bad_path_exits_2_with_one_line(tmp_path, capsys):
    import yaml

    from kinlearn.cli.main import main

    file = tmp_path / "path.yaml"
    file.write_text(yaml.safe_dump(_path({**INF, "size": [0.4, float("inf")]})))
    code = main(["execute", str(file), "--model", str(tmp_path / "no-model")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1
    assert f"{file}: path.generator.infinity.size.1:" in err and "finite" in err


# -- issue #15 item 8: bounded path files, long waypoint lists as CSV ------------------------
def _csv_path(tmp_path, csv: str, **path):
    (tmp_path / "wp.csv").write_text(csv)
    file = tmp_path / "path.yaml"
    extra = "".join(f"  {k}: {v}\n" for k, v in path.items())
    file.write_text(f"robot: iiwa14\npath:\n  waypoints_csv: wp.csv\n{extra}")
    return file


def test_waypoints_from_csv_equal_the_same_waypoints_in_yaml(tmp_path):
    rows = [(0.0, 0.5, 0.0, 0.5, 0.0, 0.0, 3.1), (1.0, 0.6, 0.0, 0.5, 0.0, 0.0, -3.1)]
    csv = "t,x,y,z,roll,pitch,yaw\n" + "".join(",".join(map(str, r)) + "\n" for r in rows)
    from_csv = load_path(_csv_path(tmp_path, csv, samples=11)).task
    wps = [{"t": r[0], "position": list(r[1:4]), "rpy": list(r[4:])} for r in rows]
    from_yaml = parse_path({"robot": "iiwa14", "path": {"waypoints": wps, "samples": 11}}).task
    np.testing.assert_array_equal(from_csv.poses, from_yaml.poses)
    np.testing.assert_array_equal(from_csv.times, from_yaml.times)


@pytest.mark.parametrize(
    ("csv", "says"),
    [
        ("t,x,y\n0,1,2\n", r"wp.csv: line 1: header 't,x,y': expected t,x,y,z or t,x,y,z,roll"),
        (
            "t,x,y,z,roll,pitch,yaw\n0,1,2,3,0,0,0\n1,a,2,3,0,0,0\n",
            r"wp.csv: not a table of numbers",
        ),
        ("t,x,y,z,roll,pitch,yaw\n0,1,2,3,0,0,0\n", r"wp.csv: needs at least 2 rows"),
        ("t,x,y,z,roll,pitch,yaw\n0,1,2,3,0,0,0\n1,1,2,nan,0,0,0\n", r"wp.csv: line 3: non-finite"),
        ("t,x,y,z,roll,pitch,yaw\n0,1,2,3,0,0,0\n0,1,2,3,0,0,0\n", r"wp.csv: line 3: .*increase"),
        ("t,x,y,z\n0,1,2,3\n1,1,2,3\n", r"wp.csv: line 1: roll,pitch,yaw columns are required"),
        ("t,x,y,z,roll,pitch,yaw\n\xff", r"wp.csv: (line 2: )?not UTF-8"),
    ],
)
def test_bad_waypoint_csv_is_one_line(tmp_path, csv, says):
    file = _csv_path(tmp_path, "")
    (tmp_path / "wp.csv").write_bytes(csv.encode("latin-1"))
    with pytest.raises(ConfigError, match=says) as info:
        load_path(file)
    assert "\n" not in str(info.value)


def test_path_file_size_and_waypoint_count_are_bounded(tmp_path, monkeypatch):
    import kinlearn.execute.tasks as tasks

    big = tmp_path / "big.yaml"
    big.write_text("robot: iiwa14\n" + "#" * tasks.MAX_PATH_FILE_BYTES)
    with pytest.raises(ConfigError, match=r"big.yaml: file is larger than 256 KiB .*waypoints_csv"):
        load_path(big)
    monkeypatch.setattr(tasks, "MAX_WAYPOINTS", 5)
    rows = "".join(f"{t},0.5,0,0.5,0,0,0\n" for t in range(7))
    with pytest.raises(ConfigError, match=r"wp.csv: 7 waypoints, more than 5"):
        load_path(_csv_path(tmp_path, "t,x,y,z,roll,pitch,yaw\n" + rows))
    wps = [{"t": float(t), "position": [0.5, 0, 0.5], "rpy": [0, 0, 0]} for t in range(100_001)]
    with pytest.raises(ConfigError, match=r"path.waypoints: List should have at most 100000"):
        parse_path({"robot": "iiwa14", "path": {"waypoints": wps}})
