"""Ground-truth kinematics of a simulated robot: for evaluation and tests only.

"Is this robot simulated?" has one answer: it is a :class:`SimulatedRobot` (for a backend
class, :func:`kinlearn.hal.registry.is_simulated`). Its ground truth is reached through
:func:`ground_truth_of` (``robot.ground_truth()``) and nothing else; learning code
(model, train, ik) never calls it. It satisfies :class:`~kinlearn.model.pose_model.PoseModel`,
so the IK can be run on the exact model to show it adds no error of its own.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from kinlearn.geometry.rotations import rpy_from_matrix, rpy_jacobian_from_angular


class GroundTruth(ABC):
    """Exact forward kinematics and geometric Jacobian, batched."""

    def __init__(self, robot_identity: dict) -> None:
        self._identity = dict(robot_identity)

    @property
    def robot_identity(self) -> dict:
        return dict(self._identity)

    @abstractmethod
    def fk(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, n)`` → tip positions ``(N, 3)`` (m) and rotations ``(N, 3, 3)``."""

    @abstractmethod
    def geometric_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, n)`` → ``J_p (N, 3, n)`` and ``J_ω (N, 3, n)`` in the base frame."""

    def frame_and_jacobian(self, theta: np.ndarray):
        """``(p, R, J_p, J_ω)`` (base frame) for ``(n,)`` or ``(N, n)``: the IK's frame, with
        no RPY on the way (:mod:`kinlearn.ik_qp`)."""
        theta = np.asarray(theta, dtype=np.float64)
        th = np.atleast_2d(theta)
        P, R = self.fk(th)
        Jp, Jw = self.geometric_jacobian(th)
        if theta.ndim == 1:
            return P[0], R[0], Jp[0], Jw[0]
        return P, R, Jp, Jw

    # -- PoseModel --------------------------------------------------------------
    def pose(self, theta: np.ndarray) -> np.ndarray:
        theta = np.asarray(theta, dtype=np.float64)
        single = theta.ndim == 1
        P, R = self.fk(np.atleast_2d(theta))
        out = np.concatenate([P, rpy_from_matrix(R)], axis=-1)
        return out[0] if single else out

    def pose_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta = np.asarray(theta, dtype=np.float64)
        single = theta.ndim == 1
        th = np.atleast_2d(theta)
        P, R = self.fk(th)
        rpy = rpy_from_matrix(R)
        Jp, Jw = self.geometric_jacobian(th)
        J = np.concatenate([Jp, rpy_jacobian_from_angular(rpy, Jw)], axis=-2)
        pose = np.concatenate([P, rpy], axis=-1)
        return (pose[0], J[0]) if single else (pose, J)


class SimulatedRobot:
    """Mixin for simulated backends: the one, clearly named door to ground truth."""

    def ground_truth(self) -> GroundTruth:  # pragma: no cover - implemented by backends
        raise NotImplementedError


def ground_truth_of(robot) -> GroundTruth | None:
    """The robot's ground truth if it is simulated, else ``None``."""
    return robot.ground_truth() if isinstance(robot, SimulatedRobot) else None
