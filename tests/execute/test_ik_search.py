"""The self-motion search over a whole path (kinlearn.execute.ik_search) and the fork it uses."""

from __future__ import annotations

import numpy as np
import pytest

from kinlearn.execute.ik import length_scale
from kinlearn.execute.ik_qp import JointLimits, QPRegulator, QPTracker, _PathData, _Run
from kinlearn.execute.ik_search import reversed_path, reversed_track, search, starts_at_rest
from kinlearn.execute.tasks import parse_path
from kinlearn.hal.registry import open_robot


@pytest.fixture(scope="module")
def setup():
    with open_robot("iiwa14") as handle:
        d = handle.robot.configure()
        gt = handle.robot.ground_truth()
    gen = {"type": "infinity", "centre": [0.55, 0.0, 0.45], "size": [0.2, 0.1], "plane": "yz",
           "rpy": [3.141593, 0.0, 3.141593]}  # fmt: skip
    content = {"robot": "iiwa14", "controlled": ["x", "y", "z", "roll", "pitch", "yaw"],
               "path": {"duration": 3.0, "samples": 60, "generator": gen}}  # fmt: skip
    path = parse_path(content).task
    lim = JointLimits(d.lower, d.upper, d.velocity, d.acceleration, d.jerk)
    start = QPRegulator(gt, lower=d.lower, upper=d.upper).solve(path.poses[:1], path.mask, d.home)
    return d, gt, path, lim, start.theta[0]


def _run(tracker, data, theta0):
    scale = length_scale(tracker.model, theta0)
    return _Run(tracker.prepare(data.mask, data.h, scale), data, theta0)


def test_fork_at_the_same_rate_continues_identically_and_a_new_rate_moves_in_the_null_space(
    setup,
):
    d, gt, path, lim, th0 = setup
    tracker = QPTracker(gt, limits=lim)
    data = _PathData(path, d.control_period)
    a = _run(tracker, data, th0)
    for k in range(100):
        a.advance(k)
    same, other = a.fork(0.0), a.fork(0.3)
    for k in range(100, 300):
        a.advance(k)
        same.advance(k)
        other.advance(k)
    np.testing.assert_array_equal(same.theta[:301], a.theta[:301])
    np.testing.assert_array_equal(other.theta[:101], a.theta[:101])
    moved = np.max(np.abs(other.theta[300] - a.theta[300]))
    assert moved > 1e-2  # the self-motion went somewhere ...
    assert other.worst[0] < 2e-5 and other.worst[1] < 2e-4  # ... without leaving the path
    vel = np.abs(np.diff(other.theta[:301], axis=0)) / data.h
    assert np.all(vel <= d.velocity * (1 + 1e-9))


def test_search_returns_a_complete_track_within_the_tolerance_and_the_limits(setup):
    d, gt, path, lim, th0 = setup
    tracker = QPTracker(gt, limits=lim)
    tol = (2e-5, 2e-4)
    tr, changes = search(
        tracker, path, th0[None], dt=d.control_period, tolerance=tol, rates=(0.0, 0.3), beam=2
    )
    assert tr.complete
    assert np.max(tr.position_error) <= tol[0] and np.max(tr.angle_error) <= tol[1]
    assert np.all(tr.theta >= d.lower) and np.all(tr.theta <= d.upper)
    vel = np.abs(np.diff(tr.theta, axis=0)) / np.diff(tr.times)[:, None]
    assert np.all(vel <= d.velocity * (1 + 1e-9))
    assert all(0.0 <= t < path.duration and c in (0.0, 0.3) for t, c in changes)


def test_a_track_of_the_reversed_path_reversed_tracks_the_path_from_rest(setup):
    d, gt, path, lim, _ = setup
    back = reversed_path(path)
    np.testing.assert_allclose(back.pose_at(np.array([0.0])), path.poses[-1:], atol=1e-12)
    end = QPRegulator(gt, lower=d.lower, upper=d.upper).solve(back.poses[:1], path.mask, d.home)
    tracker = QPTracker(gt, limits=lim)
    tr, _ = search(
        tracker, back, end.theta, dt=d.control_period, tolerance=(2e-5, 2e-4), rates=(0.0,),
        settle=1.0,
    )  # fmt: skip
    fwd = reversed_track(tr)
    assert fwd.times[0] == 0.0 and np.isclose(fwd.times[-1], path.duration)
    P = gt.pose(fwd.theta)
    err = np.linalg.norm(P[:, :3] - path.pose_at(fwd.times)[:, :3], axis=1)
    assert np.max(err) < 2e-5
    assert starts_at_rest(fwd, tracker.limits, tracker.settings.limit_fraction)
