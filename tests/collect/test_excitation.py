"""Excitation motions: every limit kept, seeded, home to home, contact-free, range covered."""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.collect.contact_checker import ContactChecker
from kinlearn.collect.excitation import Excitation, ExcitationSettings, range_coverage
from kinlearn.errors import ConfigError
from kinlearn.hal.registry import load_robot_config


def _excitation(
    robot: str, *, samples: int = 150, seed: int = 0, config=None, method: str = "waypoints"
):
    config = config or load_robot_config(robot)
    settings = ExcitationSettings(
        samples_per_motion=samples,
        sample_period=config.sample_period,
        control_period=config.control_period,
        method=method,
    )
    free = ContactChecker.from_config(config)
    return Excitation(config.robot_description(), settings, seed=seed, free=free), config


def _check_limits(theta: np.ndarray, desc, dt: float) -> None:
    """Finite differences of the command stream, at rest at home before and after."""
    pad = 3
    stream = np.concatenate([np.repeat(theta[:1], pad, 0), theta, np.repeat(theta[-1:], pad, 0)])
    tol = 1e-9
    assert np.all(stream >= desc.lower - tol) and np.all(stream <= desc.upper + tol)
    v = np.diff(stream, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    for name, value, limit in (
        ("velocity", v, desc.velocity),
        ("acceleration", a, desc.acceleration),
        ("jerk", j, desc.jerk),
    ):
        ratio = np.max(np.abs(value) / limit)
        assert ratio <= 1.0 + 1e-6, f"{name} reaches {ratio:.3f} of its limit"


@pytest.mark.parametrize("method", ["waypoints", "cosines"])
@pytest.mark.parametrize("robot", ["iiwa14", "soft3cc"])
def test_no_command_violates_a_limit(robot, method):
    ex, config = _excitation(robot, method=method)
    desc = config.robot_description()
    for i in range(3):
        m = ex.motion(i)
        _check_limits(m.theta, desc, config.control_period)
        # the Ruckig velocities agree with the commands (they are what the dataset stores)
        fd = np.gradient(m.theta, config.control_period, axis=0)
        assert np.max(np.abs(fd - m.velocity)) < 0.05 * np.max(desc.velocity)


@pytest.mark.parametrize("method", ["waypoints", "cosines"])
def test_motion_starts_and_ends_at_rest_at_home(method):
    ex, config = _excitation("iiwa14", method=method)
    m = ex.motion(0)
    home = config.robot_description().home
    ticks = (150 - 1) * ex.ticks_per_sample + 1
    assert m.theta.shape == (ticks, 7)
    np.testing.assert_allclose(m.theta[0], home, atol=1e-12)
    np.testing.assert_allclose(m.theta[-1], home, atol=1e-9)
    assert np.all(np.abs(m.velocity[[0, -1]]) < 1e-9)
    assert m.sample_theta.shape == (150, 7)


@pytest.mark.parametrize("method", ["waypoints", "cosines"])
def test_motions_are_seeded_and_independent_of_order(method):
    ex, _ = _excitation("iiwa14", seed=7, method=method)
    later = ex.motion(2).theta
    fresh, _ = _excitation("iiwa14", seed=7, method=method)
    np.testing.assert_array_equal(fresh.motion(2).theta, later)
    other, _ = _excitation("iiwa14", seed=8, method=method)
    assert not np.allclose(other.motion(2).theta, later)
    assert not np.allclose(ex.motion(1).theta, later)


@pytest.mark.parametrize("method", ["waypoints", "cosines"])
def test_arm_motions_are_contact_free(method):
    ex, config = _excitation("iiwa14", samples=200, method=method)
    checker = ContactChecker.from_config(config)
    for i in range(2):
        m = ex.motion(i)
        assert checker.free(m.theta[::2]).all()


@pytest.mark.parametrize("method", ["waypoints", "cosines"])
def test_coverage_spans_most_of_each_range(method):
    ex, config = _excitation("iiwa14", samples=443, method=method)
    desc = config.robot_description()
    thetas = [ex.motion(i).theta for i in range(4)]
    cov = range_coverage(np.concatenate(thetas), desc)
    assert np.all(cov > 0.8), cov
    assert np.all(cov <= 1.0 + 1e-12)


@pytest.mark.parametrize("method", ["waypoints", "cosines"])
def test_workspace_box_keeps_the_tip_inside(method):
    base = load_robot_config("iiwa14")
    box = [[-1.0, -1.0, 0.25], [1.0, 1.0, 1.2]]
    config = base.model_copy(update={"workspace_box": box})
    ex, _ = _excitation("iiwa14", samples=120, config=config, method=method)
    m = ex.motion(0)
    P = ex.free.kinematics.tip_positions(m.theta[::2])
    assert np.all(P >= np.array(box[0]) - 1e-9) and np.all(P <= np.array(box[1]) + 1e-9)


def test_move_home_is_within_limits():
    ex, config = _excitation("iiwa14")
    desc = config.robot_description()
    start = desc.home + np.array([0.3, -0.2, 0.1, 0.2, 0.0, 0.1, -0.3])
    cmds = ex.move(start, desc.home)
    np.testing.assert_allclose(cmds[-1], desc.home)
    _check_limits(np.concatenate([start[None], cmds]), desc, config.control_period)
    assert ex.move(desc.home, desc.home).shape == (0, 7)


def test_cosine_motions_keep_moving_and_are_recorded_in_the_meta():
    """Cosines do not dwell: almost no sample is at rest (rest-to-rest segments do)."""
    ex, config = _excitation("iiwa14", samples=200, method="cosines")
    desc = config.robot_description()
    m = ex.motion(0)
    step = np.abs(np.diff(m.sample_theta, axis=0)) / (desc.velocity * config.sample_period)
    resting = np.mean(np.max(step, axis=1) < 0.02)
    assert resting < 0.1, resting
    assert ex.settings.to_dict()["method"] == "cosines"
    with pytest.raises(ConfigError):
        ExcitationSettings(
            samples_per_motion=10, sample_period=0.1, control_period=0.005, method="x"
        )


def test_cosine_contact_failures_shrink_toward_home_and_terminate():
    """A ``free`` check that refuses anything far from home still ends with a motion."""
    config = load_robot_config("iiwa14")
    desc = config.robot_description()
    settings = ExcitationSettings(
        samples_per_motion=60,
        sample_period=config.sample_period,
        control_period=config.control_period,
        method="cosines",
        max_attempts=12,
    )
    home = desc.home

    def free(theta):
        return np.max(np.abs(theta - home), axis=1) < 0.5

    ex = Excitation(desc, settings, seed=1, free=free)
    m = ex.motion(0)
    assert free(m.theta).all()
    _check_limits(m.theta, desc, config.control_period)
