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
    """``(model folder, path file)``: the analytic iiwa14 written exactly as a chain model
    (nothing trained: only a transport is under test where it is used) and a 3 cm line from
    its tip at home. (A model trained for seconds planned this line 340x slowed down: the
    IK on a wrong model ran into the limits, and the plan took minutes.)"""
    from dh_arm import dh_chain_model

    from kinlearn.hal.registry import load_robot_config
    from kinlearn.model.folder import save_model

    root = tmp_path_factory.mktemp("small_model")
    description = load_robot_config("iiwa14").robot_description()
    model = dh_chain_model(robot_identity=description.identity())
    folder = save_model(root / "model", model, meta={})
    tip = model.pose(description.home)[:3]
    path = root / "line.yaml"
    start, end = tip.round(4).tolist(), (tip + [0, 0.03, 0]).round(4).tolist()
    path.write_text(LINE_PATH.format(start=start, end=end))
    return folder, path
