"""kinlearn.execute.ik_qp: SO(3) errors, masks, the QP and its bounds, tracking, regulation.

The exact model (the simulator's ground truth) stands in for the learned one, so any error
is the IK's own. ``_RPYOnly`` hides the exact model's ``frame_and_jacobian``, so the path
a learned model takes (RPY pose and Jacobian only) is tested too.
"""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.execute.ik_plan import PlanSettings, plan_path
from kinlearn.execute.ik_qp import (
    JointLimits,
    QPRegulator,
    QPSettings,
    QPTracker,
    _Rows,
    free_axes_rows,
    masked_angle_error,
    posture_flow,
    row_weights,
    solve_box_qp,
    task_rows,
)
from kinlearn.execute.tasks import parse_path
from kinlearn.geometry import so3
from kinlearn.geometry.rotations import matrix_from_rpy, rpy_rate_matrix
from kinlearn.hal.registry import open_robot

MASKS = {
    "full": (1, 1, 1, 1, 1, 1),
    "position": (1, 1, 1, 0, 0, 0),
    "tilt (yaw free)": (1, 1, 1, 1, 1, 0),
    "pointing (roll free)": (1, 1, 1, 0, 1, 1),
    "pitch free": (1, 1, 1, 1, 0, 1),
    "x, y, yaw": (1, 1, 0, 0, 0, 1),
    "pitch only": (0, 0, 1, 0, 1, 0),
    "roll only": (1, 0, 1, 1, 0, 0),
}


class _RPYOnly:
    """A model with the PoseModel protocol only (as a learned model)."""

    def __init__(self, gt):
        self.gt = gt
        self.robot_identity = gt.robot_identity

    def pose(self, theta):
        return self.gt.pose(theta)

    def pose_and_jacobian(self, theta):
        return self.gt.pose_and_jacobian(theta)


@pytest.fixture(scope="module")
def iiwa():
    with open_robot("iiwa14") as handle:
        d = handle.robot.configure()
        yield d, handle.robot.ground_truth()


def _limits(d) -> JointLimits:
    return JointLimits(d.lower, d.upper, d.velocity, d.acceleration, d.jerk)


def _infinity(mask=("x", "y", "z", "roll", "pitch", "yaw"), rpy=(3.141593, 0.0, 3.141593), **g):
    gen = {"type": "infinity", "centre": [0.55, 0.0, 0.45], "size": [0.4, 0.2], "plane": "yz",
           "rpy": list(rpy), **g}  # fmt: skip
    content = {"robot": "iiwa14", "controlled": list(mask),
               "path": {"duration": 6.0, "samples": 100, "generator": gen}}  # fmt: skip
    return parse_path(content).task


# -- masks ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", [k for k in MASKS if sum(MASKS[k][3:]) not in (0, 3)])
def test_partial_mask_rows_annihilate_the_free_rotations(name):
    am = np.array(MASKS[name][3:], dtype=bool)
    rng = np.random.default_rng(1)
    rpy = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi], (50, 3))
    rpy[0, 1] = np.pi / 2  # gimbal lock: still defined
    R = matrix_from_rpy(rpy)
    C = free_axes_rows(R, rpy, am)
    assert np.all(np.isfinite(C))
    assert np.allclose(C @ np.swapaxes(C, -1, -2), np.eye(int(am.sum())), atol=1e-12)
    E = rpy_rate_matrix(rpy)  # columns: the rotation axes of roll, pitch and yaw
    free = C @ E[..., :, ~am]
    ok = np.abs(np.cos(rpy[:, 1])) > 1e-6  # at gimbal lock roll and yaw share one axis
    assert np.allclose(free[ok], 0.0, atol=1e-12)
    # and the controlled angles are seen: d(controlled)/dt = 0 ⇔ C ω = 0 away from gimbal lock
    ctrl = C @ E[..., :, am]
    assert np.all(np.abs(np.linalg.det(ctrl[ok])) > 1e-6)


def test_masked_target_leaves_free_angles_free(iiwa):
    d, gt = iiwa
    mask = np.array(MASKS["tilt (yaw free)"], dtype=bool)
    theta = d.home[None]
    pose = gt.pose(theta)
    target = pose.copy()
    target[0, 5] += 1.0  # another yaw: free, no error
    w = row_weights(mask, 0.3)
    t = task_rows(gt, theta, target, None, mask, 1.0, w)
    assert t.angle_error[0] < 1e-12 and np.allclose(t.b, 0.0, atol=1e-12)
    target[0, 3] += 0.01  # another roll: seen, as the rotation to the nearest valid one
    t = task_rows(gt, theta, target, None, mask, 1.0, w)
    # roll turns about the tool's x axis; its part about the vertical is free (yaw)
    assert abs(t.angle_error[0] - 0.01 * np.cos(pose[0, 4])) < 1e-6


@pytest.mark.parametrize("name", list(MASKS))
@pytest.mark.parametrize("direct", [True, False], ids=["frame", "rpy"])
def test_one_configuration_rows_equal_the_batched_rows(iiwa, name, direct):
    d, gt = iiwa
    model = gt if direct else _RPYOnly(gt)
    mask = np.array(MASKS[name], dtype=bool)
    rng = np.random.default_rng(2)
    w = row_weights(mask, 0.27)
    rows = _Rows(model, mask, w, 7)
    for _ in range(5):
        th = rng.uniform(d.lower, d.upper) * 0.8
        des = gt.pose(th + rng.normal(0, 0.05, 7))
        nxt = gt.pose(th + rng.normal(0, 0.05, 7))
        A, b, pose, pe, ae = rows.build(th, des.tolist(), nxt.tolist(), 0.5)
        t = task_rows(model, th[None], des[None], nxt[None], mask, 0.5, w)
        np.testing.assert_allclose(A, t.A[0], atol=1e-12)
        np.testing.assert_allclose(b, t.b[0], atol=1e-12)
        np.testing.assert_allclose(pose, t.pose[0], atol=1e-12)
        assert abs(pe - t.position_error[0]) < 1e-12 and abs(ae - t.angle_error[0]) < 1e-12


# -- the QP ---------------------------------------------------------------------------------------
def test_unconstrained_step_is_the_qp_minimiser_and_posture_stays_in_the_null_space(iiwa):
    d, gt = iiwa
    tracker = QPTracker(gt, limits=_limits(d))
    path = _infinity()
    st = tracker.prepare(path.mask, 0.005, 0.45)
    rng = np.random.default_rng(3)
    done = 0
    while done < 10:
        th = rng.uniform(d.lower, d.upper) * 0.7
        des = gt.pose(th + rng.normal(0, 1e-3, 7)).tolist()
        A, b, *_ = st.rows.build(th, des, des, 0.5)
        b = np.array(b)
        if np.linalg.svd(A, compute_uv=False)[-1] ** 2 < st.solver.eps2:
            continue  # near a singularity the damped null space leaks into the task
        done += 1
        g = rng.normal(0, 1e-3, 7)
        wide = [-1.0] * 7, [1.0] * 7
        x, used, _ = st.solver.solve(A, b, g, *wide)
        assert not used
        st.solver.ramped = False
        lam2 = st.solver.damping(A @ A.T)
        H = A.T @ A + lam2 * np.eye(7)
        ref = solve_box_qp(H, -(A.T @ b + lam2 * g), -np.ones(7), np.ones(7))
        np.testing.assert_allclose(x, ref, atol=1e-10)
        x0, _, _ = st.solver.solve(A, b, None, *wide)
        # the posture moves the task only by the damping's leak, λ²/σ² of it
        assert np.linalg.norm(A @ (x - x0)) < 1e-4 * np.linalg.norm(A @ g)
        # a bound that cuts the step: DAQP solves, the bound holds
        lo, hi = [-1.0] * 7, [1.0] * 7
        j = int(np.argmax(np.abs(x)))
        hi[j], lo[j] = (0.5 * x[j], -1.0) if x[j] > 0 else (1.0, 0.5 * x[j])
        y, used, _ = st.solver.solve(A, b, g, lo, hi)
        assert used and lo[j] - 1e-12 <= y[j] <= hi[j] + 1e-12


def test_posture_flow_pulls_only_near_the_limits(iiwa):
    d, _ = iiwa
    lim = _limits(d)
    th = np.array([0.0, 0.5 * d.upper[1], -0.9 * d.upper[2], 0.99 * d.upper[3], 0, 0, 0])
    u0 = QPSettings().posture_start
    f = posture_flow(th, lim, 1.0, u0)
    assert f[0] == 0 and f[1] == 0  # within posture_start of the middle: nothing
    assert f[2] > 0 and f[3] < 0 and abs(f[3]) > abs(f[2])  # towards the middle, stronger nearer
    # the one-configuration step computes the same flow
    for ramp in (0.0, 0.5):
        s = QPSettings(posture_speed=1e6, posture_ramp=ramp)
        tracker = QPTracker(iiwa[1], limits=lim, settings=s)
        st = tracker.prepare(np.ones(6, bool), 0.005, 0.45)
        full = 0.005 * s.posture_gain * posture_flow(th, tracker.limits, 1.0, u0)
        for k, fade in ((0, 0.0 if ramp else 1.0), (50, 0.5 if ramp else 1.0), (100, 1.0)):
            st.k = k  # from rest the flow fades in over posture_ramp (quintic, half at half)
            np.testing.assert_allclose(st._posture_step(th, th.tolist()), fade * full, atol=1e-15)


def test_steps_respect_velocity_acceleration_and_brake_before_a_limit(iiwa):
    """Driven at a joint limit at full speed: never past it, never faster or harsher."""
    d, gt = iiwa
    lim = _limits(d)
    s = QPSettings(limit_margin=0.0)
    st = QPTracker(gt, limits=lim, settings=s).prepare(np.ones(6, bool), 0.005, 0.45)
    th = d.home.copy()
    th[0] = d.upper[0] - 0.05
    far = gt.pose(np.where(np.arange(7) == 0, d.upper + 1.0, th))  # beyond the limit
    prev = None
    v_lim, a_lim = s.limit_fraction * d.velocity, s.limit_fraction * d.acceleration
    for _ in range(400):
        x, *_ = st.step(th, far.tolist(), far.tolist(), prev)
        assert np.all(np.abs(x) <= v_lim * 0.005 + 1e-12)
        if prev is not None:
            assert np.all(np.abs(x - prev) <= a_lim * 0.005**2 + 1e-12)
        th = th + x
        assert np.all(th <= d.upper + 1e-12) and np.all(th >= d.lower - 1e-12)
        prev = x.tolist()
    assert th[0] > d.upper[0] - 0.02  # it went there (and stopped in time)


# -- tracking and regulation -----------------------------------------------------------------
@pytest.mark.parametrize("direct", [True, False], ids=["frame", "rpy"])
def test_tracking_the_exact_model_within_a_micrometre_scale(iiwa, direct):
    d, gt = iiwa
    model = gt if direct else _RPYOnly(gt)
    path = _infinity()
    start = QPRegulator(model, lower=d.lower, upper=d.upper).solve(
        path.poses[:1], path.mask, d.home
    )
    res = QPTracker(model, limits=_limits(d)).track(path, start.theta[0], dt=0.01)
    actual = gt.pose(res.theta)
    desired = path.pose_at(res.times)
    # first order at 10 ms steps: ½|Δθ|²·|∂²p/∂θ²| per step, tens of µm at most
    assert np.linalg.norm(desired[:, :3] - actual[:, :3], axis=1).max() < 5e-5
    assert masked_angle_error(desired[:, 3:], actual[:, 3:], np.ones(3, bool)).max() < 1e-4
    assert np.all(res.theta >= d.lower) and np.all(res.theta <= d.upper)
    v = np.abs(np.diff(res.theta, axis=0)) / 0.01
    assert np.all(v <= d.velocity)


def test_full_orientation_through_pitch_90_degrees_has_no_gimbal_lock(iiwa):
    """The old IK damps its RPY rows there; the SO(3) error does not see the RPY map."""
    d, gt = iiwa
    path = _infinity(rpy=(0.3, np.radians(89.99), -0.4), centre=[0.6, 0.0, 0.6], size=[0.1, 0.05])
    plan = plan_path(gt, path, limits=_limits(d), home=d.home, dt=0.01,
                     plan=PlanSettings(starts=4, seeds=8))  # fmt: skip
    res = plan.track
    R_d = matrix_from_rpy(path.pose_at(res.times)[:, 3:])
    _, R = gt.fk(res.theta)
    angle = np.linalg.norm(so3.log(R_d @ np.swapaxes(R, -1, -2)), axis=1)
    assert angle.max() < 1e-4
    assert res.gimbal_desired.size == path.times.size


def test_yaw_free_tracking_does_not_follow_yaw(iiwa):
    d, gt = iiwa
    full = _infinity(rpy=(np.pi, 0.0, 0.0), rpy_amplitude=[0.0, 0.0, 0.8])
    tilt = _infinity(mask=("x", "y", "z", "roll", "pitch"), rpy=(np.pi, 0.0, 0.0),
                     rpy_amplitude=[0.0, 0.0, 0.8])  # fmt: skip
    start = QPRegulator(gt, lower=d.lower, upper=d.upper).solve(full.poses[:1], full.mask, d.home)
    yaw_error = {}
    for name, path in (("full", full), ("tilt", tilt)):
        res = QPTracker(gt, limits=_limits(d)).track(path, start.theta[0], dt=0.01)
        actual = gt.pose(res.theta)
        desired = path.pose_at(res.times)
        assert np.linalg.norm(desired[:, :3] - actual[:, :3], axis=1).max() < 1e-5
        _, R = gt.fk(res.theta)
        assert np.abs(R[:, 2, 2] + 1.0).max() < 1e-8  # the tool points down in both
        yaw_error[name] = np.abs(np.angle(np.exp(1j * (desired[:, 5] - actual[:, 5])))).max()
    assert yaw_error["full"] < 1e-5 and yaw_error["tilt"] > 0.3  # yaw followed only when asked


def test_regulation_batch_within_limits_and_masks(iiwa):
    d, gt = iiwa
    rng = np.random.default_rng(4)
    theta = d.home + rng.uniform(-0.6, 0.6, (30, 7))
    targets = gt.pose(np.clip(theta, d.lower, d.upper))
    for name in ("full", "position", "tilt (yaw free)"):
        mask = np.array(MASKS[name], dtype=bool)
        sol = QPRegulator(gt, lower=d.lower, upper=d.upper).solve(targets, mask, d.home)
        assert np.all(sol.theta >= d.lower) and np.all(sol.theta <= d.upper)
        assert np.mean(sol.converged) >= 0.9
        ok = sol.converged
        assert np.max(sol.position_error[ok]) < 1e-6 and np.max(sol.angle_error[ok]) < 1e-6


def test_soft_robot_position_task_uses_the_redundancy():
    with open_robot("soft3cc") as h:
        d = h.robot.configure()
        gt = h.robot.ground_truth()
    content = {"robot": "soft3cc", "controlled": ["x", "y", "z"],
               "path": {"duration": 6.0, "samples": 100, "generator": {
                   "type": "circle", "centre": [0.02, 0.0, 0.07], "radius": 0.01,
                   "plane": "xy"}}}  # fmt: skip
    path = parse_path(content).task
    lim = _limits(d)
    start = QPRegulator(gt, lower=d.lower, upper=d.upper).solve(path.poses[:1], path.mask, d.home)
    assert start.converged[0]
    res = QPTracker(gt, limits=lim).track(path, start.theta[0], dt=0.01)
    err = np.linalg.norm(path.pose_at(res.times)[:, :3] - gt.pose(res.theta)[:, :3], axis=1)
    assert err.max() < 1e-5
    assert np.all(res.theta >= d.lower) and np.all(res.theta <= d.upper)


def test_fast_bounds_equal_the_general_ones(iiwa):
    d, gt = iiwa
    st = QPTracker(gt, limits=_limits(d)).prepare(np.ones(6, bool), 0.005, 0.45)
    rng = np.random.default_rng(5)
    for _ in range(2000):
        th = rng.uniform(d.lower - 0.05, d.upper + 0.05)
        near = rng.random(7) < 0.5  # many joints close to a limit: the braking room binds
        th = np.where(near, d.upper - rng.uniform(0, 0.05, 7), th)
        p1 = rng.uniform(-1, 1, 7) * d.velocity * 0.005
        p2 = p1 + rng.normal(0, 1e-4, 7)
        aw = rng.normal(0, 1e-4, 7).tolist()
        fast = st._bounds(th.tolist(), p1.tolist(), p2.tolist(), aw)
        ref = st._bounds_any(th.tolist(), p1.tolist(), p2.tolist(), aw)
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-15)
        assert np.all(np.array(fast[0]) <= np.array(fast[1]))
