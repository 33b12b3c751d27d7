"""Where a path's poses live: the model's frame or the base, a tool point, relative to home.

A model learns the tracked body's pose in the tracker's frame (``frame: tracker``; for a
tracker that reports in the robot's base, that frame is the base). A path file may ask
for more, and these wrappers give the IK a :class:`~kinlearn.model.pose_model.PoseModel`
of exactly what the path controls:

- :class:`ToolPoint` — the pose of a point ``o`` fixed in the tracked body (a tool tip):
  ``P' = P + R o``, ``R' = R``; ``J_p' = J_p − [R o]× J_ω``, ``J_ω = E(rpy) J_rpy``.
- :class:`InFrame` — the pose in another frame, ``T = T_base←tracker`` (a registration,
  :mod:`kinlearn.calibration.hand_eye`): ``P' = R_T P + p_T``, ``R' = R_T R``;
  ``J_p' = R_T J_p``, ``J_ω' = R_T J_ω``.
- :func:`relative_to` — task poses given relative to a reference pose ``T_0`` (the model's
  pose at home): ``P = P_0 + R_0 p``, ``R = R_0 R_rel``, so a shipped path is placed where
  the robot is, whatever the tracker's placement.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from kinlearn.geometry.rotations import matrix_from_rpy, rpy_from_matrix, rpy_rate_matrix


def _skew(v: np.ndarray) -> np.ndarray:
    S = np.zeros((*v.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


class _Wrapped:
    def __init__(self, model) -> None:
        self.model = model

    @property
    def robot_identity(self) -> dict:
        return self.model.robot_identity

    def __getattr__(self, name):  # training_range and the like come from the model
        return getattr(self.model, name)

    def pose(self, theta: np.ndarray) -> np.ndarray:
        single = np.ndim(theta) == 1
        P, R = self._map(*self._split(self.model.pose(np.atleast_2d(theta))))
        out = np.concatenate([P, rpy_from_matrix(R)], axis=-1)
        return out[0] if single else out

    def pose_and_jacobian(self, theta: np.ndarray):
        single = np.ndim(theta) == 1
        pose, J = self.model.pose_and_jacobian(np.atleast_2d(theta))
        P, R = self._split(pose)
        Jp, Jw = J[:, :3], rpy_rate_matrix(pose[:, 3:]) @ J[:, 3:]
        P2, R2, Jp2, Jw2 = self._map_jacobian(P, R, Jp, Jw)
        rpy2 = rpy_from_matrix(R2)
        J2 = np.concatenate([Jp2, np.linalg.solve(rpy_rate_matrix(rpy2), Jw2)], axis=1)
        out = np.concatenate([P2, rpy2], axis=-1)
        return (out[0], J2[0]) if single else (out, J2)

    @staticmethod
    def _split(pose: np.ndarray):
        return pose[:, :3], matrix_from_rpy(pose[:, 3:])


class ToolPoint(_Wrapped):
    """The pose of a tool point ``offset`` (m, in the tracked body's frame)."""

    def __init__(self, model, offset) -> None:
        super().__init__(model)
        self.offset = np.asarray(offset, dtype=np.float64)

    def _map(self, P, R):
        return P + R @ self.offset, R

    def _map_jacobian(self, P, R, Jp, Jw):
        r = R @ self.offset
        return P + r, R, Jp - _skew(r) @ Jw, Jw


class InFrame(_Wrapped):
    """The pose in another frame: ``T`` (4x4) maps the model's frame into it."""

    def __init__(self, model, T) -> None:
        super().__init__(model)
        self.T = np.asarray(T, dtype=np.float64)

    def _map(self, P, R):
        Rt, pt = self.T[:3, :3], self.T[:3, 3]
        return P @ Rt.T + pt, Rt @ R

    def _map_jacobian(self, P, R, Jp, Jw):
        Rt = self.T[:3, :3]
        P2, R2 = self._map(P, R)
        return P2, R2, Rt @ Jp, Rt @ Jw


def compose(reference: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Poses ``(N, 6)`` given relative to ``reference (6,)`` → absolute poses."""
    P0, R0 = reference[:3], matrix_from_rpy(reference[3:])
    poses = np.atleast_2d(poses)
    P = P0 + poses[:, :3] @ R0.T
    R = R0 @ matrix_from_rpy(poses[:, 3:])
    return np.concatenate([P, rpy_from_matrix(R)], axis=1)


def relative_to(task, reference: np.ndarray):
    """The task (a ``DesiredPath`` or ``RegulationTask``), its poses composed onto ``reference``."""
    reference = np.asarray(reference, dtype=np.float64)
    if hasattr(task, "targets"):
        return replace(task, targets=compose(reference, task.targets))
    inner = task.pose_at
    return replace(
        task,
        poses=compose(reference, task.poses),
        pose_at=lambda t: compose(reference, inner(t)),
    )
