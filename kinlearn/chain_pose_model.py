"""``ChainPoseModel``: a trained :class:`~kinlearn.chain_net.ChainNet` as a numpy
:class:`~kinlearn.pose_model.PoseModel` (float64).

With cores ``M_i = Σ_f φ_f(u_i) G_{i,f}``, prefix products ``L_i = M_1 ⋯ M_i`` and
suffixes ``S_i = M_i ⋯ M_n V``:

    H = L_n V,   ∂H/∂θ_i = L_{i−1} (Σ_f φ'_f(u_i) G_{i,f}) S_{i+1} / s_i,
    y = W vec H + b,   ∂y/∂θ = W ∂vec H/∂θ

then ``P = s_P ⊙ y_{0:3} + μ_P`` and, from ``R = y_{3:12}`` (row-major, not projected
onto SO(3)), the ZYX angles and their rows of the Jacobian (eq. 9 in this form):

    α = atan2(R₃₂, R₃₃),   β = atan2(−R₃₁, √(R₃₂² + R₃₃²)),   γ = atan2(R₂₁, R₁₁)
    dα = (R₃₃ dR₃₂ − R₃₂ dR₃₃)/(R₃₂² + R₃₃²)
    dβ = (−h dR₃₁ + R₃₁ dh)/(R₃₁² + h²),   h = √(R₃₂² + R₃₃²),  dh = (R₃₂ dR₃₂ + R₃₃ dR₃₃)/h
    dγ = (R₁₁ dR₂₁ − R₂₁ dR₁₁)/(R₁₁² + R₂₁²)

A batch uses the prefix/suffix form (a handful of batched matmuls over the ``n``
controls, independent of the batch size). One configuration (the control loop) uses
forward mode: the value ``h`` and its ``n`` tangents ``∂h/∂θ_j`` ride as column blocks of
one ``r × (n+1)q`` matrix ``Z``, so each control costs one matmul ``Z ← M_i Z`` plus its own
tangent block ``M'_i h``, and the readout of value and Jacobian is one matmul.
"""

from __future__ import annotations

import math

import numpy as np

from kinlearn.chain_net import OUTPUTS, ChainSpec
from kinlearn.trained_pose_model import TrainedPoseModel


class ChainPoseModel(TrainedPoseModel):
    """Pose ``[x, y, z, roll, pitch, yaw]`` and its 6×n Jacobian from a trained chain."""

    def __init__(
        self,
        spec: ChainSpec,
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
        n, F, r, q = spec.n_inputs, spec.n_features, spec.rank, spec.columns
        G = self.tensors["chain.G"].astype(np.float64).reshape(n, F, r * r)
        self._G = G  # (n, F, r²)
        self._V = self.tensors["chain.V"].astype(np.float64)
        W = self.tensors["chain.W"].astype(np.float64).copy()
        b = self.tensors["chain.b"].astype(np.float64).copy()
        # Fold the position de-normalisation into the readout.
        ps, po = np.asarray(spec.position_scale), np.asarray(spec.position_offset)
        W[:3] *= ps[:, None]
        b[:3] = po + ps * b[:3]
        self._W, self._b = W, b
        self._off = np.asarray(spec.input_offset)
        self._inv_scale = 1.0 / np.asarray(spec.input_scale)
        self._k = np.arange(1, spec.harmonics + 1, dtype=np.float64)
        self._r, self._q = r, q
        self._fast = None  # built on the first single-configuration call

    def raw(self, th: np.ndarray, *, jacobian: bool):
        """``y (N, 12)`` (de-normalised ``[P; R]``) and ``∂y/∂θ (N, 12, n)``."""
        N, n = th.shape
        r, q = self._r, self._q
        u = (th - self._off) * self._inv_scale
        ku = u[..., None] * self._k  # (N, n, H)
        c, s = np.cos(ku), np.sin(ku)
        phi = np.concatenate([np.ones((N, n, 1)), c, s], -1)  # (N, n, F)
        # All cores at once: (n, N, F) @ (n, F, r²).
        M = np.matmul(phi.transpose(1, 0, 2), self._G).reshape(n, N, r, r)
        S = np.empty((n + 1, N, r, q))
        S[n] = self._V
        for i in range(n - 1, -1, -1):
            np.matmul(M[i], S[i + 1], S[i])
        H = S[0]
        y = H.reshape(N, r * q) @ self._W.T + self._b
        if not jacobian:
            return y, None
        dphi = (
            np.concatenate([np.zeros((N, n, 1)), -s * self._k, c * self._k], -1)
            * self._inv_scale[:, None]
        )
        dM = np.matmul(dphi.transpose(1, 0, 2), self._G).reshape(n, N, r, r)
        L = np.empty((n, N, r, r))  # L[i] = M_1 ⋯ M_{i} (L[0] = I)
        L[0] = np.eye(r)
        for i in range(1, n):
            np.matmul(L[i - 1], M[i - 1], L[i])
        dH = L @ dM @ S[1:]  # (n, N, r, q): ∂H/∂θ_i
        dy = self._W @ dH.reshape(n, N, r * q).transpose(1, 2, 0)  # (N, 12, n)
        return y, dy

    def _single(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One configuration by forward mode (:class:`_ChainForward`)."""
        if self._fast is None:
            self._fast = _ChainForward(self)
        return self._fast.run(theta)

    def _pose(self, y: np.ndarray, dy: np.ndarray | None):
        N = y.shape[0]
        R = y[:, 3:OUTPUTS]
        r11, r21, r31, r32, r33 = R[:, 0], R[:, 3], R[:, 6], R[:, 7], R[:, 8]
        h2 = r32 * r32 + r33 * r33
        h = np.sqrt(h2)
        pose = np.empty((N, 6))
        pose[:, :3] = y[:, :3]
        pose[:, 3] = np.arctan2(r32, r33)
        pose[:, 4] = np.arctan2(-r31, h)
        pose[:, 5] = np.arctan2(r21, r11)
        if dy is None:
            return pose, None
        dR = dy[:, 3:OUTPUTS]
        d11, d21, d31, d32, d33 = dR[:, 0], dR[:, 3], dR[:, 6], dR[:, 7], dR[:, 8]
        J = np.empty((N, 6, dy.shape[2]))
        J[:, :3] = dy[:, :3]
        J[:, 3] = (r33[:, None] * d32 - r32[:, None] * d33) / h2[:, None]
        dh = (r32[:, None] * d32 + r33[:, None] * d33) / h[:, None]
        J[:, 4] = (-h[:, None] * d31 + r31[:, None] * dh) / (r31 * r31 + h2)[:, None]
        J[:, 5] = (r11[:, None] * d21 - r21[:, None] * d11) / (r11 * r11 + r21 * r21)[:, None]
        return pose, J

    def pose(self, theta: np.ndarray) -> np.ndarray:
        th, single = self._check(theta)
        pose, _ = self._pose(*self.raw(th, jacobian=False))
        return pose[0] if single else pose

    def pose_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(theta, np.ndarray) and theta.shape == (self.spec.n_inputs,):
            return self._single(theta.astype(np.float64, copy=False))
        th, single = self._check(theta)
        pose, J = self._pose(*self.raw(th, jacobian=True))
        return (pose[0], J[0]) if single else (pose, J)

    def rotation(self, theta: np.ndarray) -> np.ndarray:
        """The raw predicted rotation ``(N, 3, 3)`` (to check how far it is from SO(3))."""
        th, _ = self._check(theta)
        y, _ = self.raw(th, jacobian=False)
        return y[:, 3:OUTPUTS].reshape(-1, 3, 3)


class _ChainForward:
    """Single-configuration pose and Jacobian with preallocated buffers (forward mode).

    ``Z (r, q·(n+1))`` holds the value ``h`` and the tangents ``∂h/∂θ_j`` interleaved
    (column ``c·(n+1) + b``: block ``b`` = 0 for the value, ``j+1`` for control ``j``), so
    each control is one matmul into a fixed buffer (``[M_i; M'_i] Z`` gives ``Z' = M_i Z``
    and, in its block 0, control i's own tangent ``M'_i h``, copied into place), and
    ``Z.reshape(r·q, n+1)`` makes the readout of value and Jacobian one matmul ``W Z``.
    The RPY rows are one more: ``J = C(y) ∂y/∂θ`` with the 6 × 12 coefficients of the
    module docstring. About 25 numpy calls in all; the
    results are new arrays, the buffers are not. Not thread-safe: one model, one loop.
    """

    def __init__(self, model: ChainPoseModel) -> None:
        spec = model.spec
        n, r, q, H = spec.n_inputs, model._r, model._q, spec.harmonics
        F = 1 + 2 * H
        self.n, self.H = n, H
        self.G = model._G
        self.W, self.b = model._W, model._b
        self.identity_input = bool(np.all(model._off == 0) and np.all(model._inv_scale == 1))
        self.off, self.inv_scale = model._off, model._inv_scale
        self.k = model._k
        self.dk = self.k[None, :] * model._inv_scale[:, None]  # (n, H): ∂(k u)/∂θ
        self.ku = np.empty((n, H))
        PH = np.zeros((n, 2, F))  # per control: [φ; φ'] rows
        PH[:, 0, 0] = 1.0
        self.PH = PH
        self.cos_v, self.sin_v = PH[:, 0, 1 : 1 + H], PH[:, 0, 1 + H :]
        self.dcos_v, self.dsin_v = PH[:, 1, 1 : 1 + H], PH[:, 1, 1 + H :]
        self.MM = np.empty((n, 2, r * r))
        B = n + 1
        # Two (2r, q·B) buffers: rows [0, r) the value and tangents, rows [r, 2r) scratch
        # for M'_i Z (one matmul with the stacked [M_i; M'_i], whose block 0 is M'_i h).
        self.Z = [np.zeros((2 * r, q * B)), np.zeros((2 * r, q * B))]
        self.V = model._V
        self.value0 = self.Z[0][:r, 0::B]
        self.steps = []  # step k (control i = n−1−k) reads buffer k % 2, writes the other
        for k, i in enumerate(range(n - 1, -1, -1)):
            src, dst = self.Z[k % 2], self.Z[(k + 1) % 2]
            MdM = self.MM[i].reshape(2 * r, r)  # [M_i; M'_i]
            self.steps.append((MdM, src[:r], dst, dst[r:, 0::B], dst[:r, i + 1 :: B]))
        self.out = self.Z[n % 2][:r].reshape(r * q, B)
        C = np.zeros((6, OUTPUTS))
        C[:3, :3] = np.eye(3)
        self.C = C
        # C's RPY entries, flat: roll ← R32, R33; pitch ← R31, R32, R33; yaw ← R11, R21.
        self.c_idx = np.array([3 * 12 + 10, 3 * 12 + 11, 4 * 12 + 9, 4 * 12 + 10, 4 * 12 + 11,
                               5 * 12 + 3, 5 * 12 + 6])  # fmt: skip

    def run(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        matmul = np.matmul
        u = theta if self.identity_input else (theta - self.off) * self.inv_scale
        np.multiply(u[:, None], self.k, self.ku)
        np.cos(self.ku, self.cos_v)
        np.sin(self.ku, self.sin_v)
        np.multiply(self.sin_v, -self.dk, self.dcos_v)
        np.multiply(self.cos_v, self.dk, self.dsin_v)
        matmul(self.PH, self.G, self.MM)
        self.value0[...] = self.V
        copyto = np.copyto
        for MdM, src, dst, dh_new, dh in self.steps:
            matmul(MdM, src, dst)
            copyto(dh, dh_new)  # the tangent of control i: M'_i h, h before M_i
        Y = self.W @ self.out  # (12, n+1)
        y = (Y[:, 0] + self.b).tolist()
        r11, r21, r31, r32, r33 = y[3], y[6], y[9], y[10], y[11]
        h2 = r32 * r32 + r33 * r33
        h = math.sqrt(h2)
        g = 1.0 / (r31 * r31 + h2)
        e = 1.0 / (r11 * r11 + r21 * r21)
        self.C.flat[self.c_idx] = (
            r33 / h2,
            -r32 / h2,
            -h * g,
            r31 * g * r32 / h,
            r31 * g * r33 / h,
            -r21 * e,
            r11 * e,
        )
        pose = np.array(
            [y[0], y[1], y[2], math.atan2(r32, r33), math.atan2(-r31, h), math.atan2(r21, r11)]
        )
        return pose, matmul(self.C, Y[:, 1:])
