"""Tracker clock estimation from data alone, on a synthetic 4-joint arm."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinlearn.collect.time_alignment import (
    AlignmentError,
    JointTrack,
    TrackerTrack,
    basis,
    estimate_clock,
    frame_times,
)

# (d, a, alpha) of a 4-joint arm, a marker 5 cm off the last frame
ROWS = [
    (0.36, 0.0, -math.pi / 2),
    (0.0, 0.3, math.pi / 2),
    (0.42, 0.0, -math.pi / 2),
    (0.0, 0.2, 0.0),
]
MARKER = np.array([0.03, -0.02, 0.04])
OFFSET, DRIFT, LATENCY = 2.7, 40e-6, 0.008


def fk(q: np.ndarray) -> np.ndarray:
    """Marker positions of the synthetic arm (N, 3)."""
    N = q.shape[0]
    T = np.tile(np.eye(4), (N, 1, 1))
    for i, (d, a, al) in enumerate(ROWS):
        c, s = np.cos(q[:, i]), np.sin(q[:, i])
        A = np.zeros((N, 4, 4))
        A[:, 0, 0], A[:, 0, 1], A[:, 0, 2], A[:, 0, 3] = (
            c,
            -s * math.cos(al),
            s * math.sin(al),
            a * c,
        )
        A[:, 1, 0], A[:, 1, 1], A[:, 1, 2], A[:, 1, 3] = (
            s,
            c * math.cos(al),
            -c * math.sin(al),
            a * s,
        )
        A[:, 2, 1], A[:, 2, 2], A[:, 2, 3], A[:, 3, 3] = math.sin(al), math.cos(al), d, 1.0
        T = T @ A
    return T[:, :3, :3] @ MARKER + T[:, :3, 3], T[:, :3, :3]


def trajectory(rng, duration: float):
    """Smooth random joint motion q(t): a few sines per joint, from and back to rest."""
    f = rng.uniform(0.05, 0.4, (4, 3))
    ph = rng.uniform(0, 2 * np.pi, (4, 3))
    amp = rng.uniform(0.2, 0.6, (4, 3))

    def q(t):
        t = np.asarray(t)
        ramp = np.clip(np.minimum(t, duration - t) / 3.0, 0.0, 1.0)
        w = (ramp * ramp * (3 - 2 * ramp))[:, None]
        tt = t[:, None, None]
        return w * np.sum(amp * (np.sin(2 * np.pi * f * tt + ph) - np.sin(ph)), axis=-1)

    return q


def synthetic(motions=6, duration=20.0, seed=0, *, jump=None, swap=False):
    rng = np.random.default_rng(seed)
    joints, trackers = [], []
    for m in range(motions):
        q = trajectory(rng, duration)
        t0 = 40.0 * m
        tj = t0 + np.arange(0, duration, 0.01)
        theta = q(tj - t0) + 5e-5 * rng.standard_normal((len(tj), 4))
        joints.append(JointTrack(tj, theta, np.ones(len(tj), dtype=bool)))
        offset = OFFSET + (jump if jump is not None and m >= motions // 2 else 0.0)
        k = np.arange(
            math.ceil(100 * (offset + (1 + DRIFT) * t0)),
            100 * (offset + (1 + DRIFT) * (t0 + duration)),
        )
        tau = k / 100.0
        t_cap = (tau - offset) / (1 + DRIFT)
        source = trajectory(np.random.default_rng(seed + 999 + m), duration) if swap else q
        P, R = fk(source(t_cap - t0))
        P = P + 1e-4 * rng.standard_normal(P.shape)
        valid = np.ones(len(k), dtype=bool)
        out = rng.random(len(k)) < 0.005
        P[out] += 0.03 * rng.standard_normal((out.sum(), 3))
        g = len(k) // 3
        valid[g : g + 40] = False  # an occlusion of 0.4 s
        P[~valid] = np.nan
        stamp = tau + LATENCY + rng.uniform(-0.002, 0.002, len(k))
        trackers.append(TrackerTrack(stamp, k, P, R, valid))
    return joints, trackers


def estimate(joints, trackers):
    return estimate_clock(joints, trackers, revolute=[True] * 4, lower=[-3.0] * 4, upper=[3.0] * 4)


def test_shift_and_drift_are_recovered_to_a_fraction_of_a_millisecond():
    joints, trackers = synthetic()
    est = estimate(joints, trackers)
    t = np.concatenate([j.t for j in joints])
    err = est.shift(t) - (OFFSET + LATENCY + DRIFT * t)
    assert np.max(np.abs(err)) < 2e-4
    assert abs(est.d - DRIFT) < 2e-6
    assert np.max(est.shift_sigma(t)) < 2e-4
    assert est.frame_period == pytest.approx(0.01, rel=1e-6)  # frame numbers took the jitter
    assert np.max(np.abs(err)) < 5 * np.max(est.shift_sigma(t))  # the σ is honest
    d = est.to_dict()
    assert d["method"].startswith("estimated") and len(d["motion_shift"]) == 6


def test_frame_times_remove_the_stamp_jitter():
    _, trackers = synthetic(motions=2)
    times, period, jitter = frame_times(trackers)
    assert 0.5e-3 < jitter < 1.5e-3  # ±2 ms uniform: 1.15 ms rms
    true = trackers[0].seq / 100.0 + LATENCY
    assert np.max(np.abs(times[0] - true)) < 1e-4


def test_untrustworthy_estimates_are_errors_that_say_why():
    with pytest.raises(AlignmentError, match="disagree"):
        estimate(*synthetic(jump=0.02))  # the tracker clock jumps by 20 ms mid-collection
    with pytest.raises(AlignmentError, match="correlate|disagree"):
        estimate(*synthetic(swap=True))  # the tracker watches another motion


def test_basis_is_exact_for_a_revolute_chain():
    rng = np.random.default_rng(1)
    q = rng.uniform(-3, 3, (400, 4))
    P, _ = fk(q)
    Phi = basis(q, [True] * 4, None, None, 4)
    assert Phi.shape[1] == 81
    W, *_ = np.linalg.lstsq(Phi, P, rcond=None)
    assert np.max(np.abs(Phi @ W - P)) < 1e-10
