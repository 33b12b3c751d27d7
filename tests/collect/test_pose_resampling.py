"""Tracker frames onto joint instants: Hermite + slerp values, labels clear of gaps and outliers."""

from __future__ import annotations

import numpy as np

from kinlearn.collect.pose_resampling import frames_clear, gate_frames, resample
from kinlearn.geometry.quaternions import matrix_from_quat
from kinlearn.geometry.rotations import geodesic_angle


def _track(t):
    p = np.stack([0.3 * np.sin(0.9 * t), 0.2 * np.cos(1.1 * t), 0.5 + 0.1 * np.sin(2.0 * t)], 1)
    a = 0.8 * np.sin(0.7 * t)
    q = np.stack([np.cos(a / 2), np.sin(a / 2) * 0.6, np.sin(a / 2) * 0.8, 0 * a], 1)
    return p, matrix_from_quat(q)


def test_interpolation_is_accurate_and_labels_avoid_gaps_and_outliers():
    rate = 120.0
    tf = np.arange(0, 20, 1 / rate)
    P, R = _track(tf)
    valid = np.ones(len(tf), dtype=bool)
    valid[600:660] = False  # a 0.5 s gap
    rng = np.random.default_rng(0)
    P = P + 1e-4 * rng.standard_normal(P.shape) * 0  # noise-free: interpolation error only
    P[1200] += 0.03  # an outlier
    outlier = gate_frames(tf, P, R, valid, position_sigma=1e-4, quaternion_sigma=5e-4)
    assert outlier[1200] and outlier.sum() == 1
    usable = valid & ~outlier
    at = np.arange(0.05, 19.95, 0.01)
    out = resample(tf, P, R, usable, at, margin=2.5 / rate, outlier=outlier)
    Pt, Rt = _track(at)
    ok = out.valid
    assert np.max(np.linalg.norm(out.position[ok] - Pt[ok], axis=1)) < 2e-6
    assert np.max(geodesic_angle(out.rotation[ok], Rt[ok])) < 1e-4
    # no label inside the gap or within the margin of it or of the outlier
    gap = (at > tf[600] - 2.5 / rate) & (at < tf[659] + 2.5 / rate)
    near_out = np.abs(at - tf[1200]) <= 2.5 / rate
    assert not out.label[gap].any() and not out.label[near_out].any()
    # and few labels lost elsewhere
    assert out.label[~gap & ~near_out].mean() > 0.999


def test_frames_clear_needs_frames_on_both_sides():
    t = np.arange(10.0)
    usable = np.ones(10, dtype=bool)
    assert frames_clear(t, usable, np.array([4.5]), 1.0)[0]
    assert not frames_clear(t, usable, np.array([9.5]), 0.4)[0]  # past the last frame
    usable[5] = False
    assert not frames_clear(t, usable, np.array([4.5]), 1.0)[0]
