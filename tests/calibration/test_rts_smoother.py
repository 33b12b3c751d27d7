"""KF + RTS smoother: equals filterpy, beats finite differences, no spike at ±π, gaps."""

from __future__ import annotations

import numpy as np

from kinlearn.calibration.rts_smoother import (
    RtsSmoother,
    SmootherSettings,
    filterpy_reference,
    transition,
)
from kinlearn.geometry.rotations import wrap_angle

H = 0.02  # reading period


def _signal(n: int = 600):
    t = np.arange(n) * H
    y = np.stack([np.sin(0.7 * t) + 0.3 * np.sin(2.1 * t), 0.5 * np.cos(1.3 * t)], axis=1)
    dy = np.stack([0.7 * np.cos(0.7 * t) + 0.63 * np.cos(2.1 * t), -0.65 * np.sin(1.3 * t)], 1)
    return t, y, dy


def test_transition_is_the_integrator_chain():
    F, Q = transition(0.1, 4)
    np.testing.assert_allclose(F[0], [1, 0.1, 0.005, 0.1**3 / 6])
    np.testing.assert_allclose(Q, Q.T)
    assert np.all(np.linalg.eigvalsh(Q) > 0)
    F3, Q3 = transition(0.1, 3)
    np.testing.assert_allclose(Q3[2, 2], 0.1)


def test_vectorised_smoother_equals_filterpy():
    rng = np.random.default_rng(1)
    _, y, _ = _signal(300)
    z = y + 1e-3 * rng.standard_normal(y.shape)
    valid = rng.random(y.shape) > 0.1
    valid[0] = True
    z[~valid] = np.nan
    sm = RtsSmoother(H)
    q = np.array([3.0, 300.0])
    r = np.full(2, 1e-6)
    xf, Pf, xp, Pp, _, start = sm.filter(z, valid, r, q)
    ours = sm.rts(xf, Pf, xp, Pp, start)
    ref = filterpy_reference(z, valid, np.full(2, 1e-3), q, smoother=sm)
    np.testing.assert_allclose(ours, ref, rtol=1e-7, atol=1e-8)


def test_smoothed_rates_beat_central_differences_on_noise():
    rng = np.random.default_rng(2)
    _, y, dy = _signal()
    sigma = 1e-3
    z = y + sigma * rng.standard_normal(y.shape)
    out = RtsSmoother(H).smooth(z, np.ones(len(z), bool), np.full(2, sigma))
    cd = (z[2:] - z[:-2]) / (2 * H)
    err_cd = np.sqrt(np.mean((cd - dy[1:-1]) ** 2))
    err_s = np.sqrt(np.mean((out.rate[1:-1] - dy[1:-1]) ** 2))
    print(f"rate RMS: central differences {err_cd:.4g}, smoothed {err_s:.4g}")
    assert err_cd / err_s > 5
    assert np.sqrt(np.mean((out.value - y) ** 2)) < sigma


def test_angle_crossing_pi_has_no_spike():
    rng = np.random.default_rng(3)
    t = np.arange(400) * H
    true = np.pi - 1.0 + 0.4 * t + 0.2 * np.sin(t)  # crosses +π near t = 2 s and stays past it
    true_rate = 0.4 + 0.2 * np.cos(t)
    sigma = 2e-3
    z = wrap_angle(true + sigma * rng.standard_normal(t.shape))[:, None]
    assert np.any(np.abs(np.diff(z[:, 0])) > np.pi)  # the measurement does wrap
    out = RtsSmoother(H).smooth(z, np.ones(len(t), bool), [sigma], angular=True)
    err = wrap_angle(out.value[:, 0] - true)
    assert np.max(np.abs(err)) < 4 * sigma
    assert np.all(out.value <= np.pi) and np.all(out.value > -np.pi)
    assert np.max(np.abs(out.rate[:, 0] - true_rate)[5:-5]) < 0.05


def test_missing_readings_are_predicted_not_spiked():
    rng = np.random.default_rng(4)
    _, y, dy = _signal()
    sigma = 1e-4
    z = y + sigma * rng.standard_normal(y.shape)
    valid = np.ones(len(z), bool)
    valid[:5] = False  # leading gap: no estimate
    valid[200:210] = False  # a 0.2 s dropout
    z[~valid] = np.nan
    out = RtsSmoother(H).smooth(z, valid, np.full(2, sigma))
    assert np.all(np.isnan(out.value[:5]))
    gap = slice(200, 210)
    assert np.all(np.isfinite(out.value[gap]))
    assert np.max(np.abs(out.value[gap] - y[gap])) < 20 * sigma
    assert np.max(np.abs(out.rate[5:] - dy[5:])) < 0.05


def test_ml_q_follows_the_signal():
    rng = np.random.default_rng(5)
    t = np.arange(500) * H
    calm = np.sin(0.2 * t)
    wild = np.sin(3.0 * t) * np.sin(0.5 * t)
    z = np.stack([calm, wild], 1) + 1e-4 * rng.standard_normal((500, 2))
    q = RtsSmoother(H, SmootherSettings()).fit_q(z, np.ones_like(z, bool), np.full(2, 1e-8))
    assert q[1] > 10 * q[0]


def test_filterpy_engine_gives_the_numpy_engines_result():
    """``engine="filterpy"`` runs filterpy's KalmanFilter + RTS for real, with the same output."""
    rng = np.random.default_rng(3)
    t = np.arange(300) * 0.01
    truth = np.stack([np.sin(t), 0.5 * np.cos(2 * t)], axis=1)
    z = truth + rng.normal(scale=1e-3, size=truth.shape)
    valid = rng.random(300) > 0.02
    valid[:3] = False  # leading invalid readings: both engines leave them NaN
    a = RtsSmoother(0.01, SmootherSettings()).smooth(z, valid, np.full(2, 1e-3))
    b = RtsSmoother(0.01, SmootherSettings(engine="filterpy")).smooth(z, valid, np.full(2, 1e-3))
    assert np.all(np.isnan(b.value[:3]))
    np.testing.assert_allclose(b.value[3:], a.value[3:], rtol=0, atol=1e-8)
    np.testing.assert_allclose(b.rate[3:], a.rate[3:], rtol=0, atol=1e-6)
