"""Executing on iiwa14-lab: tasks relative to home in the tracker frame, a tool point, the
true pose in time with the servo lag and the dynamic deflection apart.

The arm's static truth (the settled marker pose) stands in for the learned model: the
exact-model IK, so what remains is what the lab adds.
"""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.errors import ConfigError
from kinlearn.execute.executor import ExecuteSettings, Executor
from kinlearn.execute.task_frame import ToolPoint, compose
from kinlearn.execute.tasks import load_path, parse_path
from kinlearn.hal.registry import open_robot, shipped_paths

PATHS = shipped_paths()
TOOL = [0.0, 0.02, 0.05]


def regulation(**changes):
    spec = load_path(PATHS["iiwa14-lab/regulation"])
    content = dict(spec.content)
    content["regulation"] = {**content["regulation"],
                             "targets": content["regulation"]["targets"][:3]}  # fmt: skip
    return parse_path({**content, **changes})


def test_regulation_relative_to_home_with_a_tool_point():
    spec = regulation(tool=TOOL)
    with open_robot("iiwa14-lab") as h:
        truth = h.robot.ground_truth()
        ex = Executor(h, truth)
        d = ex.connect()
        plan = ex.plan(spec)
        home = ToolPoint(truth, TOOL).pose(d.home)
        rows = spec.content["regulation"]["targets"]
        targets = np.array([[*t["position"], *t["rpy"]] for t in rows])
        np.testing.assert_allclose(plan.desired, compose(home, targets), atol=1e-12)
        rec = ex.run(plan)
        ev = ex.evaluate(plan, rec)
    assert rec.status == "completed" and ev["samples_reached"] == 3
    assert ev["source"].startswith("ground truth: the true pose")
    # settled at each target: the servo integral has removed the lag, the arm is at rest
    assert ev["settled_at_motor"]["eps_p_mm"]["max"] < 0.05
    assert ev["lag"]["eps_p_mm"]["max"] < 0.5
    assert ev["dynamic"]["eps_p_mm"]["max"] < 0.5
    assert ev["eps_p_mm"]["max"] < 1.0


def test_frame_base_needs_a_registration_the_model_does_not_have():
    with open_robot("iiwa14-lab") as h:
        ex = Executor(h, h.robot.ground_truth())
        ex.connect()
        with pytest.raises(ConfigError, match="frame: base, but the model learned") as err:
            ex.plan(regulation(frame="base"))
    assert err.value.field == "frame"


def test_servo_lag_is_identified_and_compensated_on_a_path():
    spec = load_path(PATHS["iiwa14-lab/infinity"])
    content = dict(spec.content)
    content["path"] = {**content["path"], "duration": 4.0, "samples": 40}
    spec = parse_path(content)
    ev = {}
    for compensate in (False, True):
        with open_robot("iiwa14-lab") as h:
            ex = Executor(
                h, h.robot.ground_truth(), settings=ExecuteSettings(compensate_lag=compensate)
            )
            ex.connect()
            plan = ex.plan(spec)
            rec = ex.run(plan)
            assert rec.status == "completed"
            ev[compensate] = ex.evaluate(plan, rec)
    lag = ev[True]["servo_lag"]
    assert 0.008 < lag["delay_s"] < 0.03
    assert "servo_lag" not in ev[False]
    plain, comp = (ev[c]["lag"]["eps_p_mm"]["mean"] for c in (False, True))
    assert comp < 0.3 * plain
    assert ev[True]["eps_p_mm"]["mean"] < ev[False]["eps_p_mm"]["mean"]
