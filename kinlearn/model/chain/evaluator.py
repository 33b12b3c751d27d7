"""``ChainPoseModel``: a trained :class:`~kinlearn.model.chain.net.ChainNet` as a numpy
:class:`~kinlearn.model.pose_model.PoseModel` (float64).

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

With repeated slots (a control driving several cores, :class:`~kinlearn.model.chain.net.ChainSpec`)
the products run over the cores and a control's Jacobian column is the sum of its cores'.
A batch uses the prefix/suffix form (a handful of batched matmuls over the cores,
independent of the batch size). One configuration (the control loop) uses
forward mode: the value ``h`` and its ``n`` tangents ``∂h/∂θ_j`` ride as column blocks of
one ``r × (n+1)q`` matrix ``Z``, so each control costs one matmul ``Z ← M_i Z`` plus its own
tangent block ``M'_i h``, and the readout of value and Jacobian is one matmul.
"""

from __future__ import annotations

import math

import numpy as np

from kinlearn.model.chain.spec import OUTPUTS, ChainSpec
from kinlearn.model.trained import TrainedPoseModel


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
        K, F, r, q = spec.n_cores, spec.n_features, spec.rank, spec.columns
        G = self.tensors["chain.G"].astype(np.float64).reshape(K, F, r * r)
        self._G = G  # (K, F, r²)
        # Core k reads control c(k); ``_P (K, n)`` sums the cores' Jacobian columns per control.
        self._slots = np.asarray(spec.core_controls)
        self._reorder = list(spec.core_controls) != list(range(spec.n_inputs))
        self._P = np.zeros((K, spec.n_inputs))
        self._P[np.arange(K), self._slots] = 1.0
        self._V = self.tensors["chain.V"].astype(np.float64)
        W = self.tensors["chain.W"].astype(np.float64).copy()
        b = self.tensors["chain.b"].astype(np.float64).copy()
        # Fold the position de-normalisation into the readout.
        ps, po = np.asarray(spec.position_scale), np.asarray(spec.position_offset)
        W[:3] *= ps[:, None]
        b[:3] = po + ps * b[:3]
        self._W, self._b = W, b
        self._off = np.asarray(spec.input_offset)[self._slots]  # per core
        self._inv_scale = 1.0 / np.asarray(spec.input_scale)[self._slots]
        self._k = np.arange(1, spec.harmonics + 1, dtype=np.float64)
        self._r, self._q = r, q
        self._fast = None  # built on the first single-configuration call

    # -- the model folder (kinlearn.model.folder; from_weights: the constructor) -------
    def weights(self) -> dict[str, np.ndarray]:
        """The model folder's tensors (inverse of :meth:`from_weights`)."""
        return dict(self.tensors)

    def diagnostics(self, theta: np.ndarray) -> dict:
        """How far the learned ``R`` (not projected onto SO(3)) is from a rotation on ``theta``."""
        R = self.rotation(theta)
        dev = np.linalg.norm(R @ np.swapaxes(R, 1, 2) - np.eye(3), axis=(1, 2))
        return {"rotation_orthonormality_max_dev": float(np.max(dev))}

    def raw(self, th: np.ndarray, *, jacobian: bool):
        """``y (N, 12)`` (de-normalised ``[P; R]``) and ``∂y/∂θ (N, 12, n)``."""
        if self._reorder:
            th = th[:, self._slots]  # one column per core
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
        dy = self._W @ dH.reshape(n, N, r * q).transpose(1, 2, 0)  # (N, 12, K)
        return y, (dy @ self._P if self._reorder else dy)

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
    each core is one matmul into a fixed buffer (``[M_k; M'_k] Z`` gives ``Z' = M_k Z``
    and, in its block 0, the core's own tangent ``M'_k h``, copied into its control's
    block, or added there when a core to its right already drives that control), and
    ``Z.reshape(r·q, n+1)`` makes the readout of value and Jacobian one matmul ``W Z``.
    The RPY rows are one more: ``J = C(y) ∂y/∂θ`` with the 6 × 12 coefficients of the
    module docstring. About 22 numpy calls in all; the
    results are new arrays, the buffers are not. Not thread-safe: one model, one loop.
    """

    def __init__(self, model: ChainPoseModel) -> None:
        spec = model.spec
        n, K, r, q, H = spec.n_inputs, spec.n_cores, model._r, model._q, spec.harmonics
        F = 1 + 2 * H
        self.slots = model._slots if model._reorder else None
        # Features in the order [1, cos u…cos Hu, sin Hu…sin u] (G's axis permuted to match):
        # then all 2H harmonics are one sin() of ``kθ·a + c`` (cos x = sin(x + π/2)), and
        # φ' is that row reversed times ``[−k…, k…]·∂u/∂θ`` — 4 numpy calls, not 8.
        perm = [0, *range(1, H + 1), *range(2 * H, H, -1)]
        self.G = np.ascontiguousarray(model._G[:, perm])
        self.W, self.b = model._W, model._b
        a = model._k[None, :] * model._inv_scale[:, None]  # (K, H): ∂(k u)/∂θ
        c = -a * model._off[:, None]
        self.a2 = np.concatenate([a, a[:, ::-1]], axis=1)  # (K, 2H)
        self.c2 = np.concatenate([c + math.pi / 2, c[:, ::-1]], axis=1)
        self.d2 = np.concatenate([-a, a[:, ::-1]], axis=1)
        self.x = np.empty((K, 2 * H))
        PH = np.zeros((K, 2, F))  # per core: [φ; φ'] rows
        PH[:, 0, 0] = 1.0
        self.PH = PH
        self.phi, self.phi_rev, self.dphi = PH[:, 0, 1:], PH[:, 0, :0:-1], PH[:, 1, 1:]
        self.MM = np.empty((K, 2, r * r))
        B = n + 1  # value + one tangent block per control (a repeated control's cores add)
        # Two (2r, q·B) buffers: rows [0, r) the value and tangents, rows [r, 2r) scratch
        # for M'_j Z (one matmul with the stacked [M_j; M'_j], whose block 0 is M'_j h).
        # The first step reads a constant buffer: V as the value, no tangents yet.
        start = np.zeros((r, q * B))
        start[:, 0::B] = model._V
        Z = [np.zeros((2 * r, q * B)), np.zeros((2 * r, q * B))]
        self.steps = []  # step k (core j = K−1−k) writes buffer k % 2
        seen: set[int] = set()
        src = start
        for k, j in enumerate(range(K - 1, -1, -1)):
            i = int(model._slots[j])  # the core's control
            dst = Z[k % 2]
            MdM = self.MM[j].reshape(2 * r, r)  # [M_j; M'_j]
            # A control's first core (from the right) writes its tangent; later ones add.
            put = np.add if i in seen else None
            seen.add(i)
            self.steps.append((MdM, src[:r], dst, dst[r:, 0::B], dst[:r, i + 1 :: B], put))
            src = dst
        self.out = src[:r].reshape(r * q, B)
        C = np.zeros((6, OUTPUTS))
        C[:3, :3] = np.eye(3)
        self.C = C
        # C's RPY entries, flat: roll ← R32, R33; pitch ← R31, R32, R33; yaw ← R11, R21.
        self.c_idx = np.array([3 * 12 + 10, 3 * 12 + 11, 4 * 12 + 9, 4 * 12 + 10, 4 * 12 + 11,
                               5 * 12 + 3, 5 * 12 + 6])  # fmt: skip

    def run(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        matmul = np.matmul
        if self.slots is not None:
            theta = theta[self.slots]
        np.multiply(theta[:, None], self.a2, self.x)
        np.add(self.x, self.c2, self.x)
        np.sin(self.x, self.phi)
        np.multiply(self.phi_rev, self.d2, self.dphi)
        matmul(self.PH, self.G, self.MM)
        copyto = np.copyto
        for MdM, src, dst, dh_new, dh, put in self.steps:
            matmul(MdM, src, dst)
            if put is None:
                copyto(dh, dh_new)  # the tangent of core j's control: M'_j h, h before M_j
            else:
                put(dh, dh_new, out=dh)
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
