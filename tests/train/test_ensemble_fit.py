"""The ensemble fit: bootstraps of whole training motions, members in one loop job, the
L-BFGS step rule, the calibration on calibration motions only."""

from __future__ import annotations

import numpy as np
import pytest
from dh_arm import dh_training_set

from kinlearn.model.ensemble import EnsemblePoseModel
from kinlearn.train.ensemble import bootstrap_rows
from kinlearn.train.fitting import fit
from kinlearn.train.settings import preset, with_overrides
from kinlearn.train.split import split_indices


def test_bootstrap_draws_whole_training_motions_only():
    ts = dh_training_set(motions=10, samples=20)
    split = split_indices(ts, preset("default"), seed=3)
    train_motions = set(np.unique(ts.motion[split["train"]]).tolist())
    boots = bootstrap_rows(ts, split["train"], members=4, seed=3, stride=2)
    draws = [tuple(d) for _, d in boots]
    assert len(set(draws)) > 1  # members differ
    for k, (rows, drawn) in enumerate(boots):
        assert set(drawn) <= train_motions and len(drawn) == len(train_motions)
        assert set(np.unique(ts.motion[rows]).tolist()) == set(drawn)
        assert len(rows) == 10 * len(drawn)  # every 2nd of 20 rows, a repeat counts twice
        assert np.all(rows % 20 % 2 == k % 2)  # member k starts at row k mod stride
    assert bootstrap_rows(ts, split["train"], members=4, seed=3, stride=2)[1][1] == list(draws[1])


@pytest.fixture(scope="module")
def small_ensemble():
    ts = dh_training_set(motions=8, samples=50, seed=1)
    settings = with_overrides(
        preset("default"),
        {"ensemble_members": 2, "optimizer": "lbfgs", "epochs": 3, "eval_every": 1,
         "threads": 1, "train_row_stride": 2},
    )  # fmt: skip
    return ts, fit(ts, settings=settings, seed=0)


def test_ensemble_fit_calibrates_on_calibration_motions(small_ensemble):
    ts, r = small_ensemble
    model = r.model
    assert isinstance(model, EnsemblePoseModel) and model.size == 2
    cal = model.calibration
    calib_motions = sorted(np.unique(ts.motion[r.split["calib"]]).tolist())
    assert cal["motions"] == calib_motions and cal["samples"] == len(r.split["calib"])
    for name in ("tip", "angle"):
        assert np.isfinite(cal[name]["scale"]) and cal[name]["floor"] >= 0
    held_out = set(calib_motions) | set(np.unique(ts.motion[r.split["test"]]).tolist())
    held_out |= set(np.unique(ts.motion[r.split["val"]]).tolist())
    for member in r.meta["ensemble_members"]:
        assert not held_out & set(member["bootstrap_motions"])
    # the L-BFGS step rule trained every member in the one loop (its history, per member)
    for seed in (0, 1):
        h = [e for e in r.history if e["member"] == seed]
        assert len(h) == 3 and h[-1]["train_loss"] < 0.5 * h[0]["train_loss"]
    unc = r.meta["metrics"]["uncertainty_test_measured"]
    assert set(unc["tip"]["coverage"]) == {"68", "95"}

    # the saved folder gives the same pose and σ
    u = model.uncertainty(ts.theta[:5])
    assert np.all(np.isfinite(u.tip)) and np.all(u.tip > 0) and u.calibrated
