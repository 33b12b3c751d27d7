"""Fixtures shared by the driver tests."""

from __future__ import annotations

import pytest

LINE_PATH = """\
robot: iiwa14
description: 3 cm line from the model's own tip at home, position only (link loss tests)
controlled: [x, y, z]
tolerance: {{position: 0.3, angle_deg: 180.0}}
path:
  duration: 3.0
  samples: 30
  timing: smooth
  generator: {{type: line, start: {start}, end: {end}, rpy: [3.141593, 0.0, 3.141593]}}
"""


@pytest.fixture(scope="session")
def small_model(tmp_path_factory):
    """``(model folder, path file)``: a quick, inaccurate model (in-process data, 20 epochs)
    and a 3 cm line from where that model puts the tip at home (IK stays near home). Only a
    transport is under test where it is used, hence the loose tolerance. Built once."""
    from kinlearn.cli.main import main  # in process: no Python start-up per step
    from kinlearn.hal.registry import load_robot_config
    from kinlearn.model.folder import load_model

    root = tmp_path_factory.mktemp("small_model")
    ds, model = str(root / "ds"), root / "model"
    argv = ["--motions", "3", "--samples", "40", "-o", ds, "--no-progress"]
    assert main(["collect", "--robot", "iiwa14", *argv]) == 0
    fit = ["fit", ds, "-o", str(model), "--epochs", "20", "--seeds", "1", "--no-progress"]
    assert main(fit) == 0
    home = load_robot_config("iiwa14").robot_description().home
    tip = load_model(model).pose(home)[:3]
    path = root / "line.yaml"
    start, end = tip.round(4).tolist(), (tip + [0, 0.03, 0]).round(4).tolist()
    path.write_text(LINE_PATH.format(start=start, end=end))
    return model, path
