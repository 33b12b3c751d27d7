"""softtendon (issue #17): settled samples, their record, the refused settings, and a
collect → fit → execute (dry run) smoke inside the feasible set."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kinlearn.cli.main import main
from kinlearn.collect.collector import collect
from kinlearn.data.dataset import Dataset
from kinlearn.errors import ConfigError
from kinlearn.hal.registry import load_robot_config, shipped_ground_truth, shipped_paths

# the tracker's true clock (robot.yaml: clock_offset + latency, drift): given, so three
# short motions are enough here (the estimate needs longer ones: tools/bench_tendon.py)
CLOCK = (3.2 + 0.008, 3.0e-5)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("tendon") / "data"
    collect("softtendon", path, motions=3, samples_per_motion=40, seed=1, tracker_clock=CLOCK)
    return Dataset.open(path)


def test_samples_are_settled_shapes(dataset):
    meta = dataset.meta
    qs = meta["quasi_static"]
    assert meta["schema_version"] == 4 and qs["settle"] == qs["settle_time"] == 0.2
    per_sample = meta["sample_period"] + qs["settle"]
    assert qs["robot_time_per_sample"] == pytest.approx(per_sample)
    errors = []
    with shipped_ground_truth(meta["robot_identity"]) as gt:
        for i in dataset.motion_indices:
            rec = dataset.motion(i)
            assert np.allclose(np.diff(rec.robot_time), per_sample)  # waits included
            assert np.allclose(np.diff(rec.t), meta["sample_period"])  # path time
            label = rec.pose_valid
            assert label.mean() > 0.5
            assert np.all(rec.tip_speed[label] <= qs["tip_speed_tolerance"])
            settled, _ = gt.fk(rec.theta_cmd[label])
            errors.append(np.linalg.norm(rec.position_raw[label] - settled, axis=1))
            entry = meta["motions"][i]["settled"]
            assert entry["robot_seconds"] == pytest.approx(39 * per_sample + 0.01)
    e = np.concatenate(errors)
    assert np.median(e) < 1e-4 and e.max() < 5e-4  # the tracker's noise, not transients


def test_settings_that_would_record_transients_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="shorter than the robot's settle time") as err:
        collect("softtendon", tmp_path / "a", motions=3, samples_per_motion=40, settle=0.1)
    assert err.value.field == "settle"
    with pytest.raises(ConfigError, match="whole number of control periods"):
        collect("softtendon", tmp_path / "b", motions=3, samples_per_motion=40, settle=0.205)
    with pytest.raises(ConfigError, match="for a quasi-static robot"):
        collect("soft3cc", tmp_path / "c", motions=2, samples_per_motion=10, settle=0.2)


def test_fit_and_plan_inside_the_feasible_set(dataset, tmp_path, capsys):
    """A tiny model plans the shipped regulation (dry run, IK on the model): every planned
    command inside the feasible set and the model's training range."""
    model = tmp_path / "model"
    fit = ["fit", str(dataset.path), "-o", str(model), "--epochs", "30", "--no-progress"]
    assert main([*fit, "--set", "threads=1"]) == 0
    run = tmp_path / "run"
    path = shipped_paths()["softtendon/regulation"]
    assert main(["execute", str(path), "--model", str(model), "--dry-run", "-o", str(run)]) == 0
    d = load_robot_config("softtendon").robot_description()
    planned = np.loadtxt(run / "planned.csv", delimiter=",", skiprows=1)
    stream = planned[:, 1 : 1 + d.dof]
    doc = json.loads((model / "model.json").read_text())
    lo, hi = (np.array(doc["training_range"][k]) for k in ("lower", "upper"))
    assert np.all(d.feasible.contains(stream))
    assert np.all(stream >= lo - 1e-9) and np.all(stream <= hi + 1e-9)
    guard = json.loads((run / "metrics.json").read_text())["plan"]["guard"]
    assert not any(guard["outside_training_range"])
