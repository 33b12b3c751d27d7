"""``CompliantPoseModel``: a trained :class:`~kinlearn.model.compliant.net.CompliantNet` as a
numpy :class:`~kinlearn.model.pose_model.PoseModel` (float64).

The pose is the chain's at the link angles ``θ' = θ + δ(θ)``, ``δ = s_c c ⊙ ∇U``; its
Jacobian is the chain's there times the Jacobian of the deflected angles:

    J(θ) = J_chain(θ') (I + diag(s_c c) ∇²U(θ))
    ∂²U/∂θ_i∂θ_j = l_i N'_i (N_{i+1} ⋯ N_{j−1}) N'_j ρ_j  (i < j),   ∂²U/∂θ_i² = l_i N''_i ρ_i

with the prefix rows ``l_i`` and suffix columns ``ρ_i`` of :mod:`kinlearn.model.compliant.net`
(``n(n−1)/2`` row-vector products: the potential's rank is small).
"""

from __future__ import annotations

import numpy as np

from kinlearn.model.chain.evaluator import ChainPoseModel
from kinlearn.model.compliant.net import COMPLIANCE_SCALE
from kinlearn.model.compliant.spec import CompliantSpec
from kinlearn.model.trained import TrainedPoseModel

CHAIN_TENSORS = ("chain.G", "chain.V", "chain.W", "chain.b")


class CompliantPoseModel(TrainedPoseModel):
    """Pose ``[x, y, z, roll, pitch, yaw]`` and its 6×n Jacobian from a trained compliant chain."""

    def __init__(
        self,
        spec: CompliantSpec,
        tensors: dict[str, np.ndarray],
        *,
        robot_identity: dict,
        training_range: tuple[np.ndarray, np.ndarray],
        meta: dict | None = None,
    ) -> None:
        super().__init__(
            spec, robot_identity=robot_identity, training_range=training_range, meta=meta
        )
        self.tensors = {k: np.asarray(v) for k, v in tensors.items()}
        self.chain = ChainPoseModel(
            spec.chain_spec(),
            {k: self.tensors[k] for k in CHAIN_TENSORS},
            robot_identity=robot_identity,
            training_range=training_range,
        )
        n, F, r = spec.n_inputs, spec.potential_features, spec.potential_rank
        self._E = self.tensors["potential.E"].astype(np.float64).reshape(n, F, r * r)
        self._a = self.tensors["potential.a"].astype(np.float64)
        self._v = self.tensors["potential.v"].astype(np.float64)
        self._sc = COMPLIANCE_SCALE * self.tensors["potential.c"].astype(np.float64)
        self._off = np.asarray(spec.input_offset)
        self._inv = 1.0 / np.asarray(spec.input_scale)
        self._k = np.arange(1, spec.potential_harmonics + 1, dtype=np.float64)
        self._r = r

    def weights(self) -> dict[str, np.ndarray]:
        """The model folder's tensors (inverse of :meth:`from_weights`)."""
        return dict(self.tensors)

    def diagnostics(self, theta: np.ndarray) -> dict:
        th, _ = self._check(theta)
        delta, _ = self.deflection(th, hessian=False)
        return {
            **self.chain.diagnostics(th + delta),
            "deflection_max_rad": float(np.max(np.abs(delta))) if len(delta) else 0.0,
        }

    def deflection(self, th: np.ndarray, *, hessian: bool):
        """``δ (N, n)`` and, with ``hessian``, ``∂δ/∂θ (N, n, n)``."""
        N, n = th.shape
        r = self._r
        ku = ((th - self._off) * self._inv)[..., None] * self._k
        c, s = np.cos(ku), np.sin(ku)
        k1 = self._k * self._inv[:, None]  # (n, H): ∂(k u)/∂θ
        one, zero = np.ones((N, n, 1)), np.zeros((N, n, 1))
        phi = np.concatenate([one, c, s], -1)
        d1 = np.concatenate([zero, -s * k1, c * k1], -1)

        def cores(f):
            return np.matmul(f.transpose(1, 0, 2), self._E).reshape(n, N, r, r)

        M, M1 = cores(phi), cores(d1)
        left = np.empty((n, N, r))
        left[0] = self._a
        for i in range(n - 1):
            left[i + 1] = np.einsum("br,brs->bs", left[i], M[i])
        right = np.empty((n, N, r))
        right[n - 1] = self._v
        for i in range(n - 1, 0, -1):
            right[i - 1] = np.einsum("brs,bs->br", M[i], right[i])
        lM1 = np.einsum("ibr,ibrs->ibs", left, M1)
        grad = np.einsum("ibs,ibs->bi", lM1, right)
        delta = grad * self._sc
        if not hessian:
            return delta, None
        M2 = cores(np.concatenate([zero, -c * k1**2, -s * k1**2], -1))
        M1r = np.einsum("ibrs,ibs->ibr", M1, right)  # N'_j ρ_j
        H = np.empty((N, n, n))
        H[:, np.arange(n), np.arange(n)] = np.einsum("ibr,ibrs,ibs->bi", left, M2, right)
        for i in range(n - 1):
            w = lM1[i]
            for j in range(i + 1, n):
                H[:, i, j] = H[:, j, i] = np.einsum("br,br->b", w, M1r[j])
                w = np.einsum("br,brs->bs", w, M[j])
        D = H * self._sc[None, :, None]
        D[:, np.arange(n), np.arange(n)] += 1.0
        return delta, D

    def _single_deflection(self, th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``δ (n,)`` and ``∂δ/∂θ (n, n)`` of one configuration (the control loop's call):
        the rows ``l_i N'_i N_{i+1} ⋯ N_{j−1}`` of all ``i < j`` ride as one matrix."""
        n, r = th.shape[0], self._r
        ku = ((th - self._off) * self._inv)[:, None] * self._k
        c, s = np.cos(ku), np.sin(ku)
        k1 = self._k * self._inv[:, None]
        f = np.zeros((n, 3, 1 + 2 * len(self._k)))
        f[:, 0, 0] = 1.0
        H = len(self._k)
        f[:, 0, 1 : 1 + H], f[:, 0, 1 + H :] = c, s
        f[:, 1, 1 : 1 + H], f[:, 1, 1 + H :] = -s * k1, c * k1
        f[:, 2, 1 : 1 + H], f[:, 2, 1 + H :] = -c * k1**2, -s * k1**2
        cores = np.matmul(f, self._E).reshape(n, 3, r, r)
        M, M1, M2 = cores[:, 0], cores[:, 1], cores[:, 2]
        left = np.empty((n, r))
        left[0] = self._a
        for i in range(n - 1):
            left[i + 1] = left[i] @ M[i]
        right = np.empty((n, r))
        right[n - 1] = self._v
        for i in range(n - 1, 0, -1):
            right[i - 1] = M[i] @ right[i]
        lM1 = np.matmul(left[:, None, :], M1)[:, 0]  # (n, r)
        Q = np.matmul(M1, right[:, :, None])[:, :, 0]  # N'_j ρ_j
        Hs = np.empty((n, n))
        Hs[np.arange(n), np.arange(n)] = np.matmul(
            np.matmul(left[:, None, :], M2), right[:, :, None]
        )[:, 0, 0]
        rows = lM1[:1]
        for j in range(1, n):
            col = rows @ Q[j]
            Hs[:j, j] = col
            Hs[j, :j] = col
            rows = np.concatenate([rows @ M[j], lM1[j : j + 1]])
        D = Hs * self._sc[:, None]
        D[np.arange(n), np.arange(n)] += 1.0
        return np.sum(lM1 * right, axis=1) * self._sc, D

    def pose(self, theta: np.ndarray) -> np.ndarray:
        th, single = self._check(theta)
        delta, _ = self.deflection(th, hessian=False)
        pose = self.chain.pose(th + delta)
        return pose[0] if single else pose

    def pose_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(theta, np.ndarray) and theta.shape == (self.spec.n_inputs,):
            delta, D = self._single_deflection(theta.astype(np.float64, copy=False))
            pose, Jc = self.chain.pose_and_jacobian(theta + delta)
            return pose, Jc @ D
        th, single = self._check(theta)
        delta, D = self.deflection(th, hessian=True)
        if single:
            pose, Jc = self.chain.pose_and_jacobian(th[0] + delta[0])
            return pose, Jc @ D[0]
        pose, Jc = self.chain.pose_and_jacobian(th + delta)
        return pose, Jc @ D
