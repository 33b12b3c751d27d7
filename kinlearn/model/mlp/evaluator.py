"""``MLPPoseModel``: a trained :class:`~kinlearn.model.mlp.net.MLPNet` as a numpy
:class:`~kinlearn.model.pose_model.PoseModel` (float64): the forward pass and its
Jacobian ``∂y/∂θ`` carried through the layers (``∂h' = σ'(z) ⊙ W ∂h``), then ``P`` and the
ZYX angles of ``R`` with their Jacobian rows as the chain's
(:meth:`kinlearn.model.chain.evaluator.ChainPoseModel._pose`).
"""

from __future__ import annotations

import numpy as np

from kinlearn.model.chain.evaluator import ChainPoseModel
from kinlearn.model.mlp.spec import MLPSpec
from kinlearn.model.trained import TrainedPoseModel


def _act(name: str, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if name == "tanh":
        t = np.tanh(z)
        return t, 1 - t * t
    s = 1.0 / (1.0 + np.exp(-z))
    if name == "softplus":
        return np.logaddexp(0.0, z), s
    return z * s, s * (1 + z * (1 - s))


class MLPPoseModel(TrainedPoseModel):
    def __init__(self, spec: MLPSpec, tensors, *, robot_identity, training_range, meta=None):
        super().__init__(
            spec, robot_identity=robot_identity, training_range=training_range, meta=meta
        )
        self.tensors = {k: np.asarray(v) for k, v in tensors.items()}
        L = len(spec.layers) + 1
        self._W = [self.tensors[f"mlp.W{k}"].astype(np.float64) for k in range(L)]
        self._b = [self.tensors[f"mlp.b{k}"].astype(np.float64) for k in range(L)]
        ps, po = np.asarray(spec.position_scale), np.asarray(spec.position_offset)
        self._W[-1] = self._W[-1].copy()
        self._b[-1] = self._b[-1].copy()
        self._W[-1][:3] *= ps[:, None]
        self._b[-1][:3] = po + ps * self._b[-1][:3]
        self._rev = np.asarray(spec.revolute, dtype=bool)
        self._off, self._scale = np.asarray(spec.input_offset), np.asarray(spec.input_scale)

    def weights(self) -> dict[str, np.ndarray]:
        return dict(self.tensors)

    def diagnostics(self, theta: np.ndarray) -> dict:
        th, _ = self._check(theta)
        R = self.raw(th, jacobian=False)[0][:, 3:].reshape(-1, 3, 3)
        dev = np.linalg.norm(R @ np.swapaxes(R, 1, 2) - np.eye(3), axis=(1, 2))
        return {"rotation_orthonormality_max_dev": float(np.max(dev))}

    def raw(self, th: np.ndarray, *, jacobian: bool):
        """``y (N, 12)`` (de-normalised ``[P; R]``) and ``∂y/∂θ (N, 12, n)``."""
        N, n = th.shape
        rev = self._rev
        u = (th - self._off) / self._scale
        ang = th[:, rev]
        h = np.concatenate([u[:, ~rev], np.sin(ang), np.cos(ang)], axis=1)
        dh = None
        if jacobian:
            eye = np.eye(n)
            d_lin = np.broadcast_to(eye[~rev] / self._scale[~rev][:, None], (N, (~rev).sum(), n))
            e_rev = eye[rev]
            d_sin = np.cos(ang)[:, :, None] * e_rev
            d_cos = -np.sin(ang)[:, :, None] * e_rev
            dh = np.concatenate([d_lin, d_sin, d_cos], axis=1)  # (N, d, n)
        last = len(self._W) - 1
        for k, (W, b) in enumerate(zip(self._W, self._b, strict=True)):
            z = h @ W.T + b
            dz = None if dh is None else np.einsum("ij,njk->nik", W, dh)
            if k == last:
                h, dh = z, dz
            else:
                h, ds = _act(self.spec.activation, z)
                dh = None if dz is None else ds[:, :, None] * dz
        return h, dh

    _pose = ChainPoseModel._pose

    def pose(self, theta):
        th, single = self._check(theta)
        pose, _ = self._pose(*self.raw(th, jacobian=False))
        return pose[0] if single else pose

    def pose_and_jacobian(self, theta):
        th, single = self._check(theta)
        pose, J = self._pose(*self.raw(th, jacobian=True))
        return (pose[0], J[0]) if single else (pose, J)
