"""Ruckig smoothing: exact on feasible references, never outside a limit."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kinlearn.execute.trajectory_smoother import TrajectorySmoother, check_commands
from kinlearn.hal.description import RobotDescription


def _description(n=3, *, vel=1.0, acc=5.0, jerk=50.0, period=0.005, span=2.0) -> RobotDescription:
    return RobotDescription(
        name="test",
        control_names=tuple(f"q{i}" for i in range(n)),
        units=("rad",) * n,
        lower=-np.full(n, span),
        upper=np.full(n, span),
        velocity=np.full(n, vel),
        acceleration=np.full(n, acc),
        jerk=np.full(n, jerk),
        home=np.zeros(n),
        control_period=period,
        revolute=(True,) * n,
    )


def _violations(d: RobotDescription, traj, *, margin=1.0, tol=1e-6):
    """Limits broken by the commands themselves (finite differences of what is streamed)."""
    p = traj.position
    dt = d.control_period
    out = []
    if check_commands(d, p):
        out.append(check_commands(d, p))
    v = np.diff(p, axis=0) / dt
    a = np.diff(p, 2, axis=0) / dt**2
    if np.any(np.abs(v) > d.velocity * margin * (1 + tol) + tol):
        out.append(f"velocity {np.abs(v).max():.4g}")
    # per-period differences of a jerk-limited profile: |Δ²p/dt²| ≤ a_max (+ a jerk term)
    if np.any(np.abs(a) > d.acceleration * margin + d.jerk * margin * dt + tol):
        out.append(f"acceleration {np.abs(a).max():.4g}")
    if np.any(np.abs(traj.velocity) > d.velocity * margin * (1 + tol)):
        out.append("ruckig velocity")
    if np.any(np.abs(traj.acceleration) > d.acceleration * margin * (1 + tol)):
        out.append("ruckig acceleration")
    jerk = np.diff(traj.acceleration, axis=0) / dt
    if np.any(np.abs(jerk) > d.jerk * margin * (1 + 1e-3) + tol):
        out.append(f"jerk {np.abs(jerk).max():.4g}")
    return out


def test_feasible_reference_is_reproduced_exactly():
    d = _description()
    sm = TrajectorySmoother(d, margin=1.0)
    t = np.arange(0, 4.0 + 1e-9, d.control_period)
    s = t / 4.0
    law = s**3 * (10 - 15 * s + 6 * s**2)  # starts and ends at rest
    theta = 0.3 * np.sin(2 * np.pi * law)[:, None] * np.array([1.0, -0.5, 0.2])
    assert sm.time_scale(t, theta, coarse_period=0.1) == 1.0
    traj, report = sm.follow(t, theta)
    assert report.max_deviation < 1e-8
    assert not _violations(d, traj)
    assert np.allclose(traj.velocity[-1], 0) and np.allclose(traj.position[-1], theta[-1])


def test_too_fast_path_is_time_scaled_and_reported():
    d = _description(vel=0.5)
    sm = TrajectorySmoother(d, margin=0.95)
    t = np.linspace(0, 1.0, 201)
    theta = np.column_stack([np.sin(2 * np.pi * t) * 0.5, np.zeros_like(t), np.zeros_like(t)])
    lam = sm.time_scale(t, theta, coarse_period=0.05)
    assert lam > 6.0  # peak 3.14 rad/s against 0.475 rad/s
    traj, report = sm.follow(t, theta, scale=lam)
    assert report.time_scale == lam and report.reference_duration == lam * 1.0
    assert not _violations(d, traj, margin=0.95)


def test_feasible_path_is_not_warped():
    d = _description()
    sm = TrajectorySmoother(d, margin=1.0)
    t = np.arange(0, 4.0 + 1e-9, d.control_period)
    theta = 0.3 * np.sin(np.pi * t / 4.0)[:, None] ** 2 * np.array([1.0, -0.5, 0.2])
    assert np.array_equal(sm.time_warp(t, theta, coarse_period=0.02), t)


def test_a_burst_is_slowed_locally_not_the_whole_path():
    # A slow 10 s path with a 0.2 rad jump within 20 ms at t = 5 s (what an IK step on an
    # ill-conditioned model Jacobian does): only its neighbourhood may be slowed, and the
    # warped reference must be one Ruckig can follow (no rounding off by tenths of a rad).
    d = _description(vel=1.5, acc=8.0, jerk=80.0)
    sm = TrajectorySmoother(d, margin=0.95)
    t = np.arange(0, 10.0 + 1e-9, d.control_period)
    slow = 0.2 * np.sin(2 * np.pi * t / 10.0)
    burst = 0.1 * (1 + np.tanh((t - 5.0) / 0.005))
    theta = np.column_stack([slow + burst, -slow, 0.5 * slow])
    uniform = sm.time_scale(t, theta, coarse_period=0.02)
    warped = sm.time_warp(t, theta, coarse_period=0.02)
    assert np.all(np.diff(warped) >= np.diff(t) * (1 - 1e-12))  # only ever slower
    assert warped[-1] < 0.5 * uniform * t[-1]  # far shorter than slowing everything
    far = (t < 4.0) | (t > 6.0)
    assert np.allclose(np.diff(warped)[far[:-1]], np.diff(t)[far[:-1]])  # untouched far off
    traj, report = sm.follow(warped, theta)
    _, slowed = sm.follow(t, theta, scale=uniform)
    # measured: uniform scaling (10.6x) still rounds the step off by 0.28 rad, the warp
    # (1.24x overall) by 0.014 rad
    assert report.max_deviation < 0.02 and report.max_deviation < 0.1 * slowed.max_deviation
    assert not _violations(d, traj, margin=0.95)


def test_move_to_and_stop_are_within_limits():
    d = _description()
    sm = TrajectorySmoother(d, margin=0.9)
    move = sm.move_to(np.zeros(3), np.array([1.5, -1.0, 0.2]))
    assert np.allclose(move.position[-1], [1.5, -1.0, 0.2]) and np.allclose(move.velocity[-1], 0)
    assert not _violations(d, move, margin=0.9)
    brake = sm.stop(np.zeros(3), np.array([0.85, -0.8, 0.1]), np.array([2.0, 0, 0]))
    assert np.allclose(brake.velocity[-1], 0, atol=1e-9)
    assert not _violations(d, brake, margin=0.9)


def test_check_commands_catches_jumps_and_limits():
    d = _description()
    p = np.zeros((3, 3))
    assert check_commands(d, p) is None
    p[2, 1] = 0.1  # 0.1 rad in 5 ms = 20 rad/s
    assert "steps" in check_commands(d, p)
    p[2, 1] = 2.5
    assert "outside" in check_commands(d, p)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    vel=st.floats(0.2, 3.0),
    acc=st.floats(1.0, 20.0),
    jerk_factor=st.floats(2.0, 30.0),
    amplitude=st.floats(0.05, 1.0),
    duration=st.floats(0.3, 1.5),
    sharp=st.booleans(),
)
def test_property_no_command_violates_a_limit(
    seed, vel, acc, jerk_factor, amplitude, duration, sharp
):
    """Random joint paths (smooth or with corners) and random limits: every streamed
    command is within position, per-period step, velocity, acceleration and jerk limits."""
    d = _description(vel=vel, acc=acc, jerk=acc * jerk_factor, span=2.0, period=0.01)
    sm = TrajectorySmoother(d, margin=0.95)
    rng = np.random.default_rng(seed)
    t = np.linspace(0, duration, int(duration / d.control_period) + 1)
    if sharp:  # piecewise linear through random points: corners the smoother must round
        knots = rng.uniform(-amplitude, amplitude, size=(6, 3))
        tk = np.linspace(0, duration, 6)
        theta = np.column_stack([np.interp(t, tk, knots[:, i]) for i in range(3)])
    else:
        f = rng.uniform(0.2, 2.0, size=(3, 3))
        ph = rng.uniform(0, 2 * np.pi, size=(3, 3))
        theta = sum(np.sin(2 * np.pi * f[k] * t[:, None] + ph[k]) for k in range(3)) / 3
        theta *= amplitude
    theta = np.clip(theta, -1.9, 1.9)
    lam = sm.time_scale(t, theta, coarse_period=duration / 20)
    traj, _ = sm.follow(t, theta, scale=lam)
    assert not _violations(d, traj, margin=0.95)
    assert np.allclose(traj.velocity[-1], 0, atol=1e-9)


def test_reference_riding_a_position_limit_stays_inside_it():
    """An IK path that runs into a limit and stays there: the spline's overshoot is not sent."""
    d = _description(2)
    times = np.linspace(0.0, 4.0, 81)
    q = np.zeros((81, 2))
    # joint 0 runs up to (and sits on) its upper limit, then turns back sharply
    q[:, 0] = np.minimum(2.0 * np.sin(np.pi * times / 4.0) * 1.3, d.upper[0])
    q[:, 1] = np.maximum(-1.5 * times, d.lower[1])
    sm = TrajectorySmoother(d)
    traj, _ = sm.follow(times, q, scale=sm.time_scale(times, q, coarse_period=0.05))
    assert np.all(traj.position <= d.upper + 1e-12)
    assert np.all(traj.position >= d.lower - 1e-12)
    assert not _violations(d, traj)
