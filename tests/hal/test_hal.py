"""The HAL lifecycle and measurement noise of the simulated backends."""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.errors import LifecycleError, LimitError
from kinlearn.geometry.rotations import geodesic_angle
from kinlearn.hal import JointSample, LifecycleState, PoseSample
from kinlearn.hal.config import NoiseConfig
from kinlearn.hal.registry import load_robot_config, open_robot
from kinlearn.robots.measurement_noise import rotation_from_vector

ROBOTS = ["iiwa14", "paper7dof", "soft3cc"]


def _with_noise(name: str, **noise):
    config = load_robot_config(name)
    return config.model_copy(update={"noise": NoiseConfig(**noise)})


@pytest.mark.parametrize("name", ROBOTS)
def test_write_before_activate_raises(name):
    robot = open_robot(name).robot
    with pytest.raises(LifecycleError):
        robot.read()  # not configured yet
    robot.configure()
    with pytest.raises(LifecycleError):
        robot.write(robot.description.home)
    robot.activate()
    robot.deactivate()
    with pytest.raises(LifecycleError):
        robot.write(robot.description.home)
    robot.close()
    assert robot.state is LifecycleState.FINALIZED
    with pytest.raises(LifecycleError):
        robot.read()


@pytest.mark.parametrize("name", ROBOTS)
def test_limits_are_enforced_and_nothing_moves(name):
    robot = open_robot(_with_noise(name)).robot
    with robot:
        robot.activate()
        d = robot.description
        before, t0 = robot.true_theta(), robot.sim_time
        outside = d.home.copy()
        outside[1] = d.upper[1] + 0.01
        with pytest.raises(LimitError, match=d.control_names[1]):
            robot.write(outside)
        jump = d.home.copy()
        jump[0] += 3 * d.velocity[0] * d.control_period  # three periods' worth in one
        jump = np.clip(jump, d.lower, d.upper)
        with pytest.raises(LimitError, match="jumps"):
            robot.write(jump)
        with pytest.raises(LimitError):
            robot.write(np.full(d.dof, np.nan))
        np.testing.assert_array_equal(robot.true_theta(), before)
        assert robot.sim_time == t0
        # A step within the velocity limit is taken, and advances one control period.
        step = d.home + 0.5 * d.velocity * d.control_period * np.sign(d.upper - d.home - 1e-3)
        robot.write(step)
        np.testing.assert_allclose(robot.true_theta(), step)
        assert robot.sim_time == pytest.approx(t0 + d.control_period)


@pytest.mark.parametrize("name", ROBOTS)
def test_activation_holds_the_measured_state(name):
    robot = open_robot(name).robot  # default noise: measured θ differs from the truth
    robot.configure()
    measured = robot.activate()
    assert measured.valid
    np.testing.assert_array_equal(robot.last_command, measured.theta)
    # The servo now holds what was measured: re-sending it is not a jump.
    np.testing.assert_allclose(robot.true_theta(), measured.theta)
    robot.write(robot.last_command)
    assert np.max(np.abs(measured.theta - robot.description.home)) < 1e-2
    robot.close()


@pytest.mark.parametrize("name", ROBOTS)
def test_context_manager_and_sensor_share_the_clock(name):
    handle = open_robot(name)
    with handle:
        robot, sensor = handle.robot, handle.sensor
        with robot:
            assert robot.state is LifecycleState.INACTIVE
            first = robot.activate()
            sensor.configure()
            q = robot.last_command
            for _ in range(20):
                robot.write(q)
            js, ps = robot.read(), sensor.read()
            assert isinstance(js, JointSample) and isinstance(ps, PoseSample)
            assert js.t == ps.t == pytest.approx(20 * robot.description.control_period)
            assert js.seq == first.seq + 1  # samples are counted
        assert robot.state is LifecycleState.FINALIZED


@pytest.mark.parametrize("name", ["iiwa14", "soft3cc"])
def test_noise_statistics_match_the_config(name):
    sigma_q, sigma_p, sigma_r, drop = 2e-3, 1e-3, 0.01, 0.05
    config = _with_noise(
        name,
        theta_sigma=sigma_q,
        position_sigma=sigma_p,
        orientation_sigma=sigma_r,
        drop_rate=drop,
        seed=7,
    )
    handle = open_robot(config)
    robot, sensor = handle.robot, handle.sensor
    robot.configure()
    sensor.configure()
    truth = robot.true_theta()
    _, p_true, R_true = robot.true_tip()
    n = 4000
    js = [robot.read() for _ in range(n)]
    ps = [sensor.read() for _ in range(n)]
    valid_q = np.array([s.valid for s in js])
    valid_p = np.array([s.valid for s in ps])
    for valid in (valid_q, valid_p):
        assert abs((1 - valid.mean()) - drop) < 0.015
    assert all(np.all(np.isnan(s.theta)) for s, v in zip(js, valid_q, strict=True) if not v)
    assert all(np.all(np.isnan(s.position)) for s, v in zip(ps, valid_p, strict=True) if not v)
    dq = np.array([s.theta for s in js])[valid_q] - truth
    assert np.std(dq) == pytest.approx(sigma_q, rel=0.05)
    assert abs(np.mean(dq)) < 4 * sigma_q / np.sqrt(dq.size)
    dp = np.array([s.position for s in ps])[valid_p] - p_true
    assert np.std(dp) == pytest.approx(sigma_p, rel=0.05)
    # Rotation vector with σ per axis: the squared angle averages 3σ².
    angles = geodesic_angle(np.array([s.rotation for s in ps])[valid_p], R_true)
    assert np.sqrt(np.mean(angles**2)) == pytest.approx(np.sqrt(3) * sigma_r, rel=0.05)
    R = np.array([s.rotation for s in ps])[valid_p]
    np.testing.assert_allclose(
        R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )

    # Seeded: the same seed repeats the sequence, another seed does not.
    again = open_robot(config)
    again.robot.configure()
    again.sensor.configure()
    np.testing.assert_array_equal(again.robot.read().theta, js[0].theta)
    np.testing.assert_array_equal(again.sensor.read().position, ps[0].position)
    other = open_robot(
        config.model_copy(update={"noise": config.noise.model_copy(update={"seed": 8})})
    )
    other.robot.configure()
    assert not np.array_equal(other.robot.read().theta, js[0].theta)


def test_shipped_default_noise():
    arm = load_robot_config("iiwa14").noise
    assert (arm.theta_sigma, arm.position_sigma, arm.orientation_sigma, arm.drop_rate) == (
        1e-4,
        5e-4,
        0.005,
        0.005,
    )
    soft = load_robot_config("soft3cc").noise
    assert (soft.theta_sigma, soft.position_sigma, soft.orientation_sigma, soft.drop_rate) == (
        1e-3,
        1e-4,
        0.005,
        0.005,
    )


def test_rotation_from_vector_is_exact():
    rng = np.random.default_rng(3)
    for w in [
        np.zeros(3),
        1e-7 * rng.normal(size=3),
        1e-3 * rng.normal(size=3),
        rng.normal(size=3),
    ]:
        R = rotation_from_vector(w)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert geodesic_angle(np.eye(3), R) == pytest.approx(np.linalg.norm(w), abs=1e-12)
        np.testing.assert_allclose(R @ w, w, atol=1e-14)  # the axis is fixed


# -- the registry: one answer to "simulated?", options validated once ---------------------
def test_simulated_is_answered_one_way():
    from kinlearn.hal import ground_truth_of
    from kinlearn.hal.registry import is_simulated, shipped_ground_truth

    for name, simulated in (("iiwa14", True), ("soft3cc", True), ("iiwa14-zenoh", False),
                            ("iiwa14-can", False)):  # fmt: skip
        assert is_simulated(load_robot_config(name)) is simulated, name
    with open_robot("soft3cc") as handle:
        gt = ground_truth_of(handle.robot)
        assert gt is not None and gt.robot_identity == handle.robot.configure().identity()
    assert ground_truth_of(object()) is None
    identity = gt.robot_identity
    with shipped_ground_truth(identity) as found:
        assert found is not None and found.robot_identity == identity
    with shipped_ground_truth({**identity, "limits_hash": "0" * 16}) as found:
        assert found is None  # the shipped robot changed since: no ground truth
    with shipped_ground_truth({**identity, "name": "not-shipped"}) as found:
        assert found is None


def test_backend_options_are_validated_once(monkeypatch):
    from kinlearn.robots.mujoco_arm import MujocoArmOptions

    calls = []
    validate = MujocoArmOptions.model_validate.__func__

    def counted(cls, data, **kwargs):
        calls.append(data)
        return validate(cls, data, **kwargs)

    monkeypatch.setattr(MujocoArmOptions, "model_validate", classmethod(counted))
    with open_robot("iiwa14"):
        pass
    assert len(calls) == 1  # by the registry; the backend gets them validated
