"""The guard before motion: an ensemble's predicted error along the plan and the training
range, one refusal (exit 2) and one way past it (``--allow-extrapolation``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from dh_arm import dh_chain_model

from kinlearn.cli.main import main
from kinlearn.errors import ConfigError
from kinlearn.execute.executor import ExecuteSettings, Executor
from kinlearn.execute.tasks import parse_path
from kinlearn.hal.registry import open_robot
from kinlearn.model.chain.evaluator import ChainPoseModel
from kinlearn.model.ensemble import EnsemblePoseModel
from kinlearn.model.folder import save_model

SHORT = {
    "robot": "iiwa14",
    "path": {
        "duration": 3.0,
        "samples": 40,
        "generator": {"type": "infinity", "centre": [0.55, 0.0, 0.45], "size": [0.3, 0.15],
                      "plane": "yz", "rpy": [3.141593, 0.0, 3.141593]},
    },
}  # fmt: skip


def iiwa_ensemble(scale=1e-5, calibration=None, limit=None) -> EnsemblePoseModel:
    """The shipped iiwa14's exact kinematics, members perturbed by ``scale`` (a spread)."""
    with open_robot("iiwa14") as h:
        identity = h.robot.ground_truth().robot_identity
    base = dh_chain_model(robot_identity=identity)
    lo, hi = (np.full(7, -limit), np.full(7, limit)) if limit else base.training_range
    members = []
    for k in range(4):
        rng = np.random.default_rng(k)
        t = dict(base.weights())
        t["chain.G"] = t["chain.G"] + scale * rng.standard_normal(t["chain.G"].shape)
        members.append(
            ChainPoseModel(base.spec, t, robot_identity=identity, training_range=(lo, hi))
        )
    cal = calibration or {
        "tip": {"scale": 1.0, "floor": 0.0},
        "angle": {"scale": 1.0, "floor": 0.0},
        "median_bound": {"tip_mm": 1.0, "angle_deg": 1.0},
    }
    return EnsemblePoseModel(members, robot_identity=identity, training_range=(lo, hi),
                             calibration=cal)  # fmt: skip


def _plan(model, path, **settings):
    spec = parse_path(path, file="short.yaml")
    with open_robot("iiwa14") as h:
        ex = Executor(h, model, settings=ExecuteSettings(**settings))
        ex.connect()
        return ex.plan(spec)


def test_predicted_error_along_the_plan_refuses_or_passes():
    model = iiwa_ensemble()
    plan = _plan(model, SHORT)  # default limits: 1 mm, 0.5 deg (relative 5 x 1 is more)
    g = plan.guard
    assert g["uncertainty"] and g["flagged_samples"] == 0
    assert np.all(np.isfinite(g["predicted_tip_mm_95"]))
    assert 0 < np.max(g["predicted_tip_mm_95"]) < 1.0
    assert g["limits_95"] == {"tip_mm": 1.0, "angle_deg": 0.5}
    strict = dict(SHORT, guard={"position_mm": 1e-9, "angle_deg": 1e-9, "relative": None})
    expected = (
        r"short.yaml.*does not know 40 of 40 samples.*sample 0 "
        r"\(t = 0.00 s\): predicted error .* mm.*--allow-extrapolation"
    )
    with pytest.raises(ConfigError, match=expected):
        _plan(model, strict)
    # either limit flags: the relative one scales with the model's own calibration level
    rel = dict(SHORT, guard={"position_mm": 1e9, "angle_deg": 1e9, "relative": 1e-9})
    assert _plan(model, rel, allow_extrapolation=True).guard["flagged_samples"] == 40
    loose = dict(SHORT, guard={"position_mm": 1e9, "angle_deg": 1e9, "relative": None})
    assert _plan(model, loose).guard["flagged_samples"] == 0
    passed = _plan(model, strict, allow_extrapolation=True)
    assert passed.guard["flagged_samples"] == 40


def test_the_training_range_is_part_of_the_same_guard():
    model = iiwa_ensemble(limit=0.3)
    with pytest.raises(ConfigError, match="outside the training range.*--allow-extrapolation"):
        _plan(model, SHORT, ik_range="limits")
    plan = _plan(model, SHORT, ik_range="limits", allow_extrapolation=True)
    assert plan.guard["outside_training_range"].any()
    assert plan.guard["flagged"][plan.guard["outside_training_range"]].all()


def test_cli_dry_run_reports_refuses_and_runs_with_the_flag(tmp_path, capsys):
    save_model(tmp_path / "model", iiwa_ensemble(), meta={})
    path = tmp_path / "short.yaml"
    path.write_text(
        yaml.safe_dump(
            dict(SHORT, guard={"position_mm": 1e-9, "angle_deg": 1e-9, "relative": None})
        )  # fmt: skip
    )
    args = ["execute", str(path), "--model", str(tmp_path / "model")]
    assert main([*args, "--dry-run", "-o", str(tmp_path / "dry")]) == 0
    out = capsys.readouterr().out
    assert "predicted model error (95 % bound)" in out and "guard: the model does not know" in out
    assert main([*args, "-o", str(tmp_path / "refused")]) == 2
    err = capsys.readouterr().err
    assert "sample 0" in err and "--allow-extrapolation" in err
    assert not (tmp_path / "refused").exists()  # refused before anything moved or was written
    assert main([*args, "--allow-extrapolation", "-o", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert "model error: measured median" in out
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    u = metrics["evaluation"]["uncertainty"]
    assert u["samples"] == 40 and len(u["measured_tip_mm"]) == 40
    assert metrics["plan"]["guard"]["flagged_samples"] == 40
    header = (tmp_path / "run" / "desired_path.csv").read_text().splitlines()[0]
    assert "predicted_tip_mm_95" in header
