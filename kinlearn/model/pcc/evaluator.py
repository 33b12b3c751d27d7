"""``PCCPoseModel``: the fitted PCC baseline as a numpy
:class:`~kinlearn.model.pose_model.PoseModel` (maths: :mod:`kinlearn.model.pcc.arcs`).

Its constants are the model folder's tensors (:meth:`PCCSpec.tensor_shapes`). The
Jacobian is a central difference of the closed form, ``(f(θ + h e_j) − f(θ − h e_j)) / 2h``
with ``h_j`` a millionth of control ``j``'s training range (angles differenced wrapped),
all ``2n`` offsets in one batch: a baseline, not a fast path.
"""

from __future__ import annotations

import numpy as np

import kinlearn.model.pcc.arcs as arcs
from kinlearn.geometry.rotations import rpy_from_matrix, wrap_angle
from kinlearn.model.pcc.spec import PCCSpec
from kinlearn.model.trained import TrainedPoseModel

NAMES = ("radius", "length", "angle", "bend_offset", "base", "marker")


class PCCPoseModel(TrainedPoseModel):
    """Pose ``[x, y, z, roll, pitch, yaw]`` and its 6×n Jacobian of a PCC tendon robot."""

    def __init__(
        self,
        spec: PCCSpec,
        tensors: dict[str, np.ndarray],
        *,
        robot_identity: dict,
        training_range: tuple[np.ndarray, np.ndarray],
        meta: dict | None = None,
    ) -> None:
        super().__init__(
            spec, robot_identity=robot_identity, training_range=training_range, meta=meta
        )
        self.params = {k: np.asarray(tensors[f"pcc.{k}"], dtype=np.float64) for k in NAMES}
        lo, hi = self.training_range
        self._h = 1e-6 * np.maximum(hi - lo, 1e-3)

    def weights(self) -> dict[str, np.ndarray]:
        return {f"pcc.{k}": v.copy() for k, v in self.params.items()}

    def bends(self, theta: np.ndarray) -> np.ndarray:
        """Each section's bend vector ``u (N, S, 2)`` (rad) at ``theta``."""
        th, _ = self._check(theta)
        p = self.params
        return arcs.bend_vectors(
            th,
            tendons=self.spec.tendons,
            direction=self.spec.direction,
            radius=p["radius"],
            angle=p["angle"],
            bend_offset=p["bend_offset"],
        )

    def tracked(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tracker's rotation ``(N, 3, 3)`` and position ``(N, 3)``."""
        R, p = arcs.tip_transform(self.bends(theta), self.params["length"])
        return arcs.tracked_pose(R, p, base=self.params["base"], marker=self.params["marker"])

    def zero_offsets(self) -> np.ndarray:
        """The tendon zero offsets (m, zero mean per section) of the fitted bend offsets."""
        p = self.params
        return arcs.zero_offsets(
            radius=p["radius"],
            angle=p["angle"],
            bend_offset=p["bend_offset"],
            tendons=self.spec.tendons,
            direction=self.spec.direction,
        )

    def _poses(self, th: np.ndarray) -> np.ndarray:
        R, P = self.tracked(th)
        return np.concatenate([P, rpy_from_matrix(R)], axis=1)

    def pose(self, theta: np.ndarray) -> np.ndarray:
        th, single = self._check(theta)
        pose = self._poses(th)
        return pose[0] if single else pose

    def pose_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th, single = self._check(theta)
        N, n = th.shape
        steps = np.eye(n) * self._h  # (n, n)
        shifted = np.concatenate([th[:, None] + steps, th[:, None] - steps], axis=1)
        both = self._poses(np.concatenate([th, shifted.reshape(-1, n)]))
        pose, rest = both[:N], both[N:].reshape(N, 2, n, 6)
        d = rest[:, 0] - rest[:, 1]  # (N, n, 6)
        d[..., 3:] = wrap_angle(d[..., 3:])
        J = np.swapaxes(d / (2 * self._h[None, :, None]), 1, 2)
        return (pose[0], J[0]) if single else (pose, J)
