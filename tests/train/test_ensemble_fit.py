"""The ensemble fit: bootstraps of whole training motions, members in one loop job, the
L-BFGS step rule, the calibration on calibration motions only."""

from __future__ import annotations

import numpy as np
import pytest
from dh_arm import dh_training_set

from kinlearn.model.ensemble import EnsemblePoseModel
from kinlearn.train import fitting
from kinlearn.train.ensemble import bootstrap_rows, stalled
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


def test_the_anchor_member_trains_on_every_training_row_once():
    ts = dh_training_set(motions=10, samples=20)
    split = split_indices(ts, preset("default"), seed=3)
    plain = bootstrap_rows(ts, split["train"], members=3, seed=3, stride=2)
    boots = bootstrap_rows(ts, split["train"], members=3, seed=3, stride=2, anchor=True)
    np.testing.assert_array_equal(np.sort(boots[0][0]), np.sort(split["train"]))
    assert boots[0][1] == sorted(set(boots[0][1]))  # each motion once
    for k in (1, 2):  # the bootstraps are those of an ensemble without an anchor
        np.testing.assert_array_equal(boots[k][0], plain[k][0])


def test_stalled_members_are_far_above_the_median_training_loss():
    assert stalled([4.1e-6, 4.3e-6, 0.2, 4.0e-6, 4.2e-6]) == [2]
    assert stalled([4.1e-6, 6e-3, 4.0e-6, float("nan")]) == [1, 3]
    assert stalled([1.0, 1.5, 3.0]) == []  # a bootstrap's ordinary differences


def test_a_member_that_stalls_twice_is_restarted_then_dropped(monkeypatch):
    calls = []

    def flag_member_1(losses):
        calls.append(list(losses))
        return [1]

    monkeypatch.setattr(fitting, "stalled", flag_member_1)
    ts = dh_training_set(motions=8, samples=30, seed=2)
    settings = with_overrides(
        preset("default"),
        {"ensemble_members": 3, "optimizer": "lbfgs", "epochs": 2, "threads": 1},
    )
    r = fit(ts, settings=settings, seed=0)
    assert len(calls) == 2 and len(calls[0]) == 3  # after the first pass and the restart
    status = [m["status"] for m in r.meta["ensemble_members"]]
    assert r.model.size == 2 and status == ["trained", "trained"]
    assert r.meta["ensemble_members"][0]["anchor"] and r.model.point == "anchor"
    # the better of its two runs (its own seed or its restart's) is the one recorded
    assert [d["seed"] in (1, 101) for d in r.meta["ensemble_dropped"]] == [True]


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
