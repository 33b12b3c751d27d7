"""IK on a PoseModel: wrapping, damping, limits, gimbal lock, masks, batched regulation.

The exact model (the simulator's ground truth) stands in for the learned one here,
so any error is the IK's own.
"""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.execute.ik import (
    IKSettings,
    PathTracker,
    Regulator,
    damped_pinv_solve,
    gimbal_lock,
    pose_error,
)
from kinlearn.execute.tasks import parse_path
from kinlearn.hal.registry import open_robot


@pytest.fixture(scope="module")
def iiwa():
    with open_robot("iiwa14") as handle:
        d = handle.robot.configure()
        yield d, handle.robot.ground_truth()


def _infinity(mask=("x", "y", "z", "roll", "pitch", "yaw"), rpy=(3.141593, 0.0, 3.141593), **gen):
    g = {"type": "infinity", "centre": [0.55, 0.0, 0.45], "size": [0.4, 0.2], "plane": "yz",
         "rpy": list(rpy), **gen}  # fmt: skip
    return parse_path(
        {
            "robot": "iiwa14",
            "controlled": list(mask),
            "path": {"duration": 6.0, "samples": 100, "generator": g},
        }  # fmt: skip
    ).task


def test_pose_error_wraps_angles():
    d = np.array([0, 0, 0, np.pi - 0.01, 0.2, -np.pi + 0.02])
    p = np.array([0, 0, 0, -np.pi + 0.01, 0.1, np.pi - 0.02])
    e = pose_error(d, p)
    assert np.allclose(e[3:], [-0.02, 0.1, 0.04])


def test_damped_solve_is_bounded_at_a_singularity():
    J = np.zeros((6, 7))
    J[np.arange(6), np.arange(6)] = 1.0
    J[1, 1] = 1e-9  # one nearly singular direction
    e = np.full(6, 0.01)
    step = damped_pinv_solve(J, e, IKSettings(), scale=0.5)
    assert np.all(np.isfinite(step))
    assert abs(step[1]) < 1e-5  # an undamped pseudo-inverse would give 1e7
    assert np.allclose(step[[0, 2, 3, 4, 5]], 0.01, rtol=5e-3)  # the others barely damped
    # far from singular: the damping is negligible
    step = damped_pinv_solve(np.eye(6, 7), e, IKSettings(), scale=0.5)
    assert np.allclose(step[:6], 0.01, rtol=1e-6)


def test_regulation_batch_reaches_random_poses(iiwa):
    d, gt = iiwa
    rng = np.random.default_rng(1)
    mid, half = (d.upper + d.lower) / 2, (d.upper - d.lower) / 2 * 0.4
    theta = d.home + rng.uniform(-half, half, size=(30, 7)) * 0.5 + 0 * mid
    targets = gt.pose(np.clip(theta, d.lower, d.upper))
    sol = Regulator(gt, lower=d.lower, upper=d.upper).solve(targets, np.ones(6, bool), d.home)
    assert sol.theta.shape == (30, 7)
    assert np.all(sol.theta >= d.lower) and np.all(sol.theta <= d.upper)
    assert np.mean(sol.converged) >= 0.9
    assert np.median(sol.position_error) < 1e-6 and np.median(sol.angle_error) < 1e-6
    # the result is a solution on the model: its pose equals the target
    e = pose_error(targets, gt.pose(sol.theta))
    assert np.all(np.abs(e[sol.converged]) < 1e-5)


def test_regulation_near_pi_wraps(iiwa):
    d, gt = iiwa
    home_pose = gt.pose(d.home)  # roll and yaw at ±π
    target = home_pose.copy()
    target[5] = np.pi - 1e-3 if home_pose[5] < 0 else -np.pi + 1e-3  # across the cut
    sol = Regulator(gt, lower=d.lower, upper=d.upper).solve(target[None], np.ones(6, bool), d.home)
    assert sol.converged[0]
    assert np.max(np.abs(sol.theta[0] - d.home)) < 0.01  # a small move, not a turn of 2π


def test_tracking_exact_model_and_feedback_beats_k0(iiwa):
    d, gt = iiwa
    path = _infinity()
    start = Regulator(gt, lower=d.lower, upper=d.upper).solve(path.poses[:1], path.mask, d.home)
    errs = {}
    for gain in (0.0, IKSettings.gain):
        tracker = PathTracker(gt, lower=d.lower, upper=d.upper, settings=IKSettings(gain=gain))
        res = tracker.track(path, start.theta[0], dt=0.01)
        actual = gt.pose(res.theta)
        e = pose_error(path.pose_at(res.times), actual)
        errs[gain] = np.linalg.norm(e[:, :3], axis=1).max()
        assert np.all(res.theta >= d.lower) and np.all(res.theta <= d.upper)
    assert errs[IKSettings.gain] < 1e-4  # 0.1 mm on the exact model
    assert errs[IKSettings.gain] < errs[0.0]  # the model feedback removes the K = 0 drift


def test_tracking_keeps_joint_limits(iiwa):
    d, gt = iiwa
    path = _infinity()
    start = Regulator(gt, lower=d.lower, upper=d.upper).solve(path.poses[:1], path.mask, d.home)
    th0 = start.theta[0]
    # a tight box around the start: the path cannot be followed exactly, the box must hold
    lower, upper = th0 - 0.15, th0 + 0.15
    lower[0], upper[0] = th0[0] - 0.05, th0[0] + 0.05
    tracker = PathTracker(gt, lower=lower, upper=upper, settings=IKSettings(limit_margin=0.0))
    res = tracker.track(path, th0, dt=0.01)
    assert np.all(res.theta >= lower - 1e-12) and np.all(res.theta <= upper + 1e-12)
    assert res.limit_steps > 0


def test_mask_tracks_only_the_controlled_components(iiwa):
    d, gt = iiwa
    path = _infinity(mask=("x", "y"), plane="xy")
    start = Regulator(gt, lower=d.lower, upper=d.upper).solve(path.poses[:1], path.mask, d.home)
    res = PathTracker(gt, lower=d.lower, upper=d.upper).track(path, start.theta[0], dt=0.01)
    e = pose_error(path.pose_at(res.times), gt.pose(res.theta))
    assert np.abs(e[:, :2]).max() < 1e-4
    # z and the angles are free: the minimum-norm solution does not hold them
    assert np.abs(e[:, 2]).max() > 1e-3 or np.abs(e[:, 3:]).max() > 1e-2


def test_gimbal_lock_is_detected_and_steps_stay_bounded(iiwa):
    d, gt = iiwa
    assert gimbal_lock(np.array([[0, np.radians(88), 0], [0, 0.3, 0]])).tolist() == [True, False]
    # flange pointing horizontally along -z... choose pitch = 89.5 deg (near gimbal lock)
    path = _infinity(rpy=(0.0, np.radians(89.5), 0.0), centre=[0.6, 0.0, 0.6], size=[0.1, 0.05])
    reg = Regulator(gt, lower=d.lower, upper=d.upper)
    start = reg.solve(path.poses[:1], path.mask, d.home)
    tracker = PathTracker(gt, lower=d.lower, upper=d.upper)
    res = tracker.track(path, start.theta[0], dt=0.01)
    assert res.gimbal_desired.size == path.times.size
    assert np.all(np.isfinite(res.theta))
    assert np.max(np.abs(np.diff(res.theta, axis=0))) < 0.2  # no blow-up


# -- the fast single-sample solve and step equal the reference (eigendecomposition) way -------
def _random_jacobians(rng, count):
    for i in range(count):
        J = rng.standard_normal((6, 7)) * rng.uniform(0.02, 1.0)
        if i % 3:  # near or at a singularity: the damping ramp is active
            U, S, Vt = np.linalg.svd(J, full_matrices=False)
            S[-1] *= rng.uniform(0.0, 0.05) * (i % 2)
            S[-2] *= rng.uniform(0.0, 1.0)
            J = (U * S) @ Vt
        m = int(rng.integers(2, 7))
        yield J[:m]


def test_cholesky_solve_equals_eigendecomposition_solve():
    from kinlearn.execute.ik import _dls_eigh, _dls_single

    rng = np.random.default_rng(0)
    s = IKSettings()
    ramps = 0
    for J in _random_jacobians(rng, 300):
        e = rng.standard_normal(J.shape[0])
        scale = float(rng.uniform(0.05, 1.0))
        ref = _dls_eigh(J, e, s, scale)
        for first in (True, False):
            got, ramp = _dls_single(J, e, s, scale, cholesky_first=first)
            np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-9 * np.abs(ref).max())
        s2_min = np.linalg.eigvalsh(J @ J.T)[0]
        assert ramp == (s2_min < (s.singular_value * scale) ** 2 - 1e-12)
        ramps += ramp
    assert 50 < ramps < 250  # both branches were exercised


@pytest.mark.parametrize("mask", [("x", "y", "z", "roll", "pitch", "yaw"), ("x", "y", "yaw")])
def test_fast_tracking_step_equals_the_reference_step(iiwa, mask, monkeypatch):
    import kinlearn.execute.ik as ik

    d, gt = iiwa
    path = _infinity(mask=mask)
    rng = np.random.default_rng(1)
    tracker = PathTracker(gt, lower=d.lower, upper=d.upper)
    cases = [d.home.copy(), np.zeros(7)]  # θ6 = 0: the iiwa's wrist singularity
    cases += [rng.uniform(d.lower, d.upper) * 0.9 for _ in range(6)]
    near = d.upper - 0.02
    cases.append(near)  # a step that runs into the limits
    k0 = path.pose_at(np.array([0.5, 0.51]))
    got = [tracker.step(th, k0[0], k0[1], path.mask, 0.01, scale=0.45) for th in cases]
    monkeypatch.setattr(ik, "dposv", None)  # scipy absent: the eigendecomposition path
    ref_tracker = PathTracker(gt, lower=d.lower, upper=d.upper)
    for th, g in zip(cases, got, strict=True):
        r = ref_tracker.step(th, k0[0], k0[1], path.mask, 0.01, scale=0.45)
        np.testing.assert_allclose(g[0], r[0], rtol=0, atol=1e-9)  # θ_next
        np.testing.assert_allclose(g[1], r[1], rtol=0, atol=1e-12)  # P̂(θ)
        np.testing.assert_allclose(g[2], r[2], rtol=0, atol=1e-12)  # error
        assert g[3] == r[3]
        assert np.all(g[0] >= tracker.lower - 1e-12) and np.all(g[0] <= tracker.upper + 1e-12)
    assert any(g[3] for g in got)  # the limit case was exercised
