"""Robust gating of a measured track: outliers found, few false alarms."""

from __future__ import annotations

import numpy as np

from kinlearn.calibration.robust_gating import gate


def test_gating_finds_outliers_and_few_false_alarms():
    rng = np.random.default_rng(2)
    t = np.arange(0, 60, 1 / 120)
    y = np.stack([0.3 * np.sin(0.7 * t), 0.2 * np.cos(1.3 * t), 0.1 * np.sin(2.1 * t + 1)], 1)
    y += 1e-4 * rng.standard_normal(y.shape)
    valid = np.ones(len(t), dtype=bool)
    valid[1000:1100] = False
    truth = rng.random(len(t)) < 0.003
    truth &= valid
    y[truth] += 0.02 * rng.standard_normal((truth.sum(), 3)) + 0.02
    res = gate(t, y, valid, np.full(3, 1e-4))
    np.testing.assert_array_equal(res.outlier & truth, truth)  # every outlier found
    assert np.sum(res.outlier & ~truth) <= 0.001 * valid.sum()
    assert not np.any(res.outlier & ~valid)
