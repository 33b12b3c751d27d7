"""Excitation motions: every limit kept, seeded, home to home, contact-free, range covered."""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.contact_checker import ContactChecker
from kinlearn.excitation import Excitation, ExcitationSettings, range_coverage
from kinlearn.registry import load_robot_config


def _excitation(robot: str, *, samples: int = 150, seed: int = 0, config=None):
    config = config or load_robot_config(robot)
    settings = ExcitationSettings(
        samples_per_motion=samples,
        sample_period=config.sample_period,
        control_period=config.control_period,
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


@pytest.mark.parametrize("robot", ["iiwa14", "soft3cc"])
def test_no_command_violates_a_limit(robot):
    ex, config = _excitation(robot)
    desc = config.robot_description()
    for i in range(3):
        m = ex.motion(i)
        _check_limits(m.theta, desc, config.control_period)
        # the Ruckig velocities agree with the commands (they are what the dataset stores)
        fd = np.gradient(m.theta, config.control_period, axis=0)
        assert np.max(np.abs(fd - m.velocity)) < 0.05 * np.max(desc.velocity)


def test_motion_starts_and_ends_at_rest_at_home():
    ex, config = _excitation("iiwa14")
    m = ex.motion(0)
    home = config.robot_description().home
    ticks = (150 - 1) * ex.ticks_per_sample + 1
    assert m.theta.shape == (ticks, 7)
    np.testing.assert_allclose(m.theta[0], home, atol=1e-12)
    np.testing.assert_allclose(m.theta[-1], home, atol=1e-9)
    assert np.all(np.abs(m.velocity[[0, -1]]) < 1e-9)
    assert m.sample_theta.shape == (150, 7)


def test_motions_are_seeded_and_independent_of_order():
    ex, _ = _excitation("iiwa14", seed=7)
    later = ex.motion(2).theta
    fresh, _ = _excitation("iiwa14", seed=7)
    np.testing.assert_array_equal(fresh.motion(2).theta, later)
    other, _ = _excitation("iiwa14", seed=8)
    assert not np.allclose(other.motion(2).theta, later)
    assert not np.allclose(ex.motion(1).theta, later)


def test_arm_motions_are_contact_free():
    ex, config = _excitation("iiwa14", samples=200)
    checker = ContactChecker.from_config(config)
    for i in range(2):
        m = ex.motion(i)
        assert checker.free(m.theta[::2]).all()


def test_coverage_spans_most_of_each_range():
    ex, config = _excitation("iiwa14", samples=443)
    desc = config.robot_description()
    thetas = [ex.motion(i).theta for i in range(4)]
    cov = range_coverage(np.concatenate(thetas), desc)
    assert np.all(cov > 0.8), cov
    assert np.all(cov <= 1.0 + 1e-12)


def test_workspace_box_keeps_the_tip_inside():
    base = load_robot_config("iiwa14")
    box = [[-1.0, -1.0, 0.25], [1.0, 1.0, 1.2]]
    config = base.model_copy(update={"workspace_box": box})
    ex, _ = _excitation("iiwa14", samples=120, config=config)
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
