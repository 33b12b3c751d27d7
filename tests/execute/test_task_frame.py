"""Path frames: a tool point, another frame, poses relative to home; Jacobians by differences."""

from __future__ import annotations

import numpy as np
from dh_arm import DHArm

from kinlearn.execute.task_frame import InFrame, ToolPoint, compose, relative_to
from kinlearn.execute.tasks import parse_path
from kinlearn.geometry.rotations import matrix_from_rpy, wrap_angle


def _fd_jacobian(model, q, h=1e-6):
    J = np.empty((6, len(q)))
    for j in range(len(q)):
        d = np.zeros(len(q))
        d[j] = h
        diff = model.pose(q + d) - model.pose(q - d)
        diff[3:] = wrap_angle(diff[3:])
        J[:, j] = diff / (2 * h)
    return J


def test_tool_point_and_frame_wrappers_give_consistent_jacobians():
    arm = DHArm()
    T = np.eye(4)
    T[:3, :3] = matrix_from_rpy(np.array([0.3, -0.2, 1.1]))
    T[:3, 3] = [1.0, -2.0, 0.5]
    q = np.array([0.1, 0.7, -0.3, -1.2, 0.4, 0.5, -0.2])
    for model in (
        ToolPoint(arm, [0.02, -0.03, 0.1]),
        InFrame(arm, T),
        InFrame(ToolPoint(arm, [0, 0, 0.05]), T),
    ):
        pose, J = model.pose_and_jacobian(q)
        np.testing.assert_allclose(pose, model.pose(q), atol=1e-12)
        np.testing.assert_allclose(J, _fd_jacobian(model, q), atol=1e-6)
    base = arm.pose(q)
    tool = ToolPoint(arm, [0.0, 0.0, 0.1]).pose(q)
    R = matrix_from_rpy(base[3:])
    np.testing.assert_allclose(tool[:3], base[:3] + R @ [0, 0, 0.1], atol=1e-12)


def test_relative_to_home_composes_the_task():
    data = {
        "robot": "iiwa14-lab",
        "relative_to": "home",
        "path": {"duration": 4.0, "samples": 5, "generator": {
            "type": "line", "start": [0, 0, 0], "end": [0.1, 0, 0], "rpy": [0, 0, 0]}},
    }  # fmt: skip
    spec = parse_path(data)
    assert spec.relative_to == "home" and spec.frame == "tracker" and spec.tool is None
    home = np.array([0.5, 0.2, 0.3, 0.0, 0.0, np.pi / 2])  # x axis of home along world y
    task = relative_to(spec.task, home)
    np.testing.assert_allclose(task.poses[-1, :3], [0.5, 0.3, 0.3], atol=1e-12)
    np.testing.assert_allclose(task.pose_at(np.array([4.0]))[0], task.poses[-1], atol=1e-12)
    np.testing.assert_allclose(compose(home, np.zeros((1, 6)))[0], home, atol=1e-12)
