"""``kinlearn robots``, ``kinlearn pose`` and ``kinlearn render``."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from kinlearn.cli.main import main
from kinlearn.hal.registry import BACKENDS


def test_robots_lists_robots_and_backends(capsys):
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    for name in ("iiwa14", "paper7dof", "soft3cc", "constant_curvature"):
        assert name in out
    assert main(["robots", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    by_name = {r["name"]: r for r in data["robots"]}
    assert by_name["iiwa14"]["backend"] == "mujoco" and by_name["iiwa14"]["dof"] == 7
    assert by_name["soft3cc"]["backend"] == "constant_curvature" and by_name["soft3cc"]["dof"] == 6
    assert [b["name"] for b in data["backends"]] == list(BACKENDS)


def test_pose_json(capsys):
    assert main(["pose", "--robot", "iiwa14", "--q", "0,0,0,0,0,0,0", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(data["position"], [0.0, 0.0, 1.306], atol=1e-12)
    np.testing.assert_allclose(data["rotation"], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(data["rpy"], 0.0, atol=1e-12)
    assert main(["pose", "--robot", "iiwa14", "--q", "0,0.785,0,-1.571,0,0,0", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    # A planar arm: upper arm 0.785 rad from vertical, the elbow at -1.571 rad bends the
    # forearm + flange (0.40 + 0.126 m) further forward, to 2.356 rad from vertical.
    a, b = 0.785, 0.785 + 1.571
    x = 0.42 * np.sin(a) + 0.526 * np.sin(b)
    z = 0.36 + 0.42 * np.cos(a) + 0.526 * np.cos(b)
    np.testing.assert_allclose(data["position"], [x, 0.0, z], atol=1e-12)
    R = np.array(data["rotation"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert data["rpy_units"] == "rad" and "ZYX" in data["rpy_convention"]


def test_pose_text_and_home(capsys):
    assert main(["pose", "--robot", "soft3cc", "--q", "0,0,0,0,0,0"]) == 0
    out = capsys.readouterr().out
    assert "0.080000" in out and "position" in out and "rotation" in out
    assert main(["pose", "--robot", "paper7dof"]) == 0  # home
    assert "0.795495" in capsys.readouterr().out


def test_pose_needs_a_simulated_backend(tmp_path, capsys):
    path = tmp_path / "real.yaml"
    path.write_text(
        "name: r\nbackend: zenoh\ncontrols: [a]\nhome: [0]\ncontrol_period: 0.01\n"
        "limits: {lower: [-1], upper: [1], velocity: [1], acceleration: [1], jerk: [1]}\n"
    )
    code = main(["pose", "--robot", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize(
    ("robot", "pose", "size"),
    [
        ("iiwa14", "home", (160, 120)),
        # a negative first value after a space (#15 item 11), a frame larger than the
        # model's default 640x480 framebuffer (item 10: it was silently clamped)
        ("soft3cc", "-0.5,0,0.5,1,0.5,-1", (720, 500)),
    ],
)
def test_render_writes_a_png(tmp_path, robot, pose, size):
    out = tmp_path / "frame.png"
    env = dict(os.environ, MUJOCO_GL="egl")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "kinlearn.cli.main",
            "render",
            "--robot",
            robot,
            "--pose",
            pose,
            "-o",
            str(out),
            "--width",
            str(size[0]),
            "--height",
            str(size[1]),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    from matplotlib import image as mpimg

    img = mpimg.imread(out)
    assert img.shape[:2] == (size[1], size[0])
    assert img[..., :3].std() > 0.02  # not a blank frame


def test_render_bad_output(tmp_path, capsys):
    code = main(["render", "--robot", "iiwa14", "-o", str(tmp_path / "x.jpg")])
    err = capsys.readouterr().err
    assert code == 2 and "--output" in err


def test_negative_vector_values_after_a_space(capsys):
    """#15 item 11: ``--q -0.5,0.3,…`` is a value, not an unknown option."""
    assert main(["pose", "--robot", "iiwa14", "--q", "-0.5,0.3,0,-1.2,0,0,0", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["controls"]["joint1"] == -0.5 and data["controls"]["joint4"] == -1.2
    assert main(["pose", "--robot", "iiwa14", "--q", "-.5, -1e-3,0,0,0,0,0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["controls"]["joint2"] == -0.001
