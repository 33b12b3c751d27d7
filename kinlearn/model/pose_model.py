"""The ``PoseModel`` protocol: what IK and the executor need of a kinematic model.

Both the learned model (``kinlearn.model.AugNet`` via its pose wrapper) and a
simulator's ground truth (``GroundTruth``) satisfy it, so the IK can be checked
against the exact model. The pose is ``[x, y, z, roll, pitch, yaw]`` (m, rad;
RPY in the ZYX convention of :mod:`kinlearn.geometry.rotations`) and the Jacobian is the
6×n matrix of eq. (6): rows ``[J_p; J_roll; J_pitch; J_yaw]``.

Inputs may be one configuration ``(n,)`` or a batch ``(N, n)``; outputs follow.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class PoseModel(Protocol):
    @property
    def robot_identity(self) -> dict: ...

    def pose(self, theta: np.ndarray) -> np.ndarray:
        """``(n,)`` → ``(6,)`` or ``(N, n)`` → ``(N, 6)``."""
        ...

    def pose_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(n,)`` → ``((6,), (6, n))`` or ``(N, n)`` → ``((N, 6), (N, 6, n))``."""
        ...
