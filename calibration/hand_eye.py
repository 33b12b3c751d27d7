"""Robot-world / hand-eye registration ``A_i X = Y B_i`` with its uncertainty.

``A_i = T_base←flange`` of sample ``i`` (the robot's nominal kinematics at the measured
joint angles), ``B_i = T_tracker←marker`` (the tracker's measurement); the unknowns are the
marker on the flange ``X = T_flange←marker`` and the tracker's frame in the base frame
``Y = T_base←tracker``. Solved in three steps:

1. rotations, linear: ``R_A R_X = R_Y R_B`` is ``(R_B ⊗ R_A) vec R_X − vec R_Y = 0``
   (column-major vec); the right singular vector of the stacked ``9N × 18`` system with
   the smallest singular value gives both up to scale, each projected onto SO(3);
2. translations, linear least squares: ``R_A t_X − t_Y = R_Y t_B − t_A``;
3. Gauss–Newton on all twelve parameters (rotations as local rotation vectors),
   residuals ``p: t_A + R_A t_X − t_Y − R_Y t_B`` (m) and ``r: log(R_Yᵀ R_A R_X R_Bᵀ)``
   (rad) scaled by ``σ_p``, ``σ_r``.

Uncertainty: the spread of the solution over a bootstrap of whole motions (the residuals
of a nominal model are systematic, so a noise-only covariance would flatter it), as 1σ of
the six components of ``X`` and of ``Y`` (translation m, rotation vector rad).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HandEye:
    X: np.ndarray  # 4x4 T_flange←marker
    Y: np.ndarray  # 4x4 T_base←tracker
    sigma_X: np.ndarray  # (6,) 1σ: translation (m), rotation vector (rad)
    sigma_Y: np.ndarray  # (6,)
    rms_position: float  # m, residual of A X against Y B
    rms_rotation: float  # rad
    samples: int

    def to_dict(self) -> dict:
        return {
            "model": "A X = Y B, A = T_base<-flange (nominal), B = T_tracker<-marker",
            "X_flange_marker": self.X.tolist(),
            "Y_base_tracker": self.Y.tolist(),
            "sigma_X": self.sigma_X.tolist(),
            "sigma_Y": self.sigma_Y.tolist(),
            "sigma_units": "translation m (3), rotation vector rad (3)",
            "rms_position": self.rms_position,
            "rms_rotation": self.rms_rotation,
            "samples": self.samples,
        }


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def _exp(w: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(w)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if a < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(a) / a * K + (1 - np.cos(a)) / (a * a) * (K @ K)


def _log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of ``(N, 3, 3)`` rotations (small-angle safe)."""
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    a = np.arccos(c)
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    s = np.where(a < 1e-8, 2.0, 2 * np.sin(np.maximum(a, 1e-8)) / np.maximum(a, 1e-8))
    return v / s[..., None]


def _linear(A: np.ndarray, B: np.ndarray):
    RA, RB, tA, tB = A[:, :3, :3], B[:, :3, :3], A[:, :3, 3], B[:, :3, 3]
    N = len(A)
    # MᵀM of the stacked rows [K_i, −I], K_i = R_B ⊗ R_A, accumulated (18 x 18)
    K = np.einsum("nij,nkl->nikjl", RB, RA).reshape(N, 9, 9)
    MtM = np.zeros((18, 18))
    MtM[:9, :9] = np.einsum("nki,nkj->ij", K, K)
    MtM[:9, 9:] = -K.sum(axis=0).T
    MtM[9:, :9] = -K.sum(axis=0)
    MtM[9:, 9:] = N * np.eye(9)
    _, _, Vt = np.linalg.svd(MtM)
    v = Vt[-1]
    RX = v[:9].reshape(3, 3, order="F")
    RY = v[9:].reshape(3, 3, order="F")
    scale = np.cbrt(np.linalg.det(RX))
    RX, RY = _project_so3(RX / scale), _project_so3(RY / scale)
    # translations: R_A t_X − t_Y = R_Y t_B − t_A
    L = np.concatenate([RA, -np.broadcast_to(np.eye(3), (N, 3, 3))], axis=2).reshape(3 * N, 6)
    rhs = (np.einsum("ij,nj->ni", RY, tB) - tA).reshape(3 * N)
    t, *_ = np.linalg.lstsq(L, rhs, rcond=None)
    return RX, t[:3], RY, t[3:]


def _residuals(A, B, RX, tX, RY, tY, sp, sr):
    RA, RB, tA, tB = A[:, :3, :3], B[:, :3, :3], A[:, :3, 3], B[:, :3, 3]
    rp = tA + np.einsum("nij,j->ni", RA, tX) - tY - np.einsum("ij,nj->ni", RY, tB)
    E = np.einsum("ji,njk,kl,nml->nim", RY, RA, RX, RB)  # R_Yᵀ R_A R_X R_Bᵀ
    rr = _log(E)
    return np.concatenate([rp / sp, rr / sr], axis=1)


def _refine(A, B, RX, tX, RY, tY, sp, sr, iterations=10):
    for _ in range(iterations):
        r0 = _residuals(A, B, RX, tX, RY, tY, sp, sr).ravel()
        J = np.empty((r0.size, 12))
        h = 1e-7
        for k in range(12):
            d = np.zeros(12)
            d[k] = h
            RXk = RX @ _exp(d[3:6])
            RYk = RY @ _exp(d[9:12])
            rk = _residuals(A, B, RXk, tX + d[:3], RYk, tY + d[6:9], sp, sr).ravel()
            J[:, k] = (rk - r0) / h
        step, *_ = np.linalg.lstsq(J, -r0, rcond=None)
        RX, tX = RX @ _exp(step[3:6]), tX + step[:3]
        RY, tY = RY @ _exp(step[9:12]), tY + step[6:9]
        if np.max(np.abs(step)) < 1e-10:
            break
    return RX, tX, RY, tY


def _homogeneous(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def solve(
    A: np.ndarray, B: np.ndarray, *, sigma_position: float = 1e-3, sigma_rotation: float = 1e-2
):
    """``(X, Y)`` of ``A_i X = Y B_i`` (4x4 stacks), linear start then Gauss–Newton."""
    RX, tX, RY, tY = _linear(A, B)
    RX, tX, RY, tY = _refine(A, B, RX, tX, RY, tY, sigma_position, sigma_rotation)
    return _homogeneous(RX, tX), _homogeneous(RY, tY)


def register(
    A: np.ndarray,
    B: np.ndarray,
    motion: np.ndarray,
    *,
    max_samples: int = 2000,
    bootstrap: int = 20,
    seed: int = 0,
    sigma_position: float = 1e-3,
    sigma_rotation: float = 1e-2,
) -> HandEye:
    """Solve ``A X = Y B`` on (a thinning of) the samples, σ by a bootstrap of motions."""
    rng = np.random.default_rng(seed)
    keep = (
        np.sort(rng.permutation(len(A))[:max_samples])
        if len(A) > max_samples
        else np.arange(len(A))
    )
    A, B, motion = A[keep], B[keep], motion[keep]
    X, Y = solve(A, B, sigma_position=sigma_position, sigma_rotation=sigma_rotation)
    r = _residuals(A, B, X[:3, :3], X[:3, 3], Y[:3, :3], Y[:3, 3], 1.0, 1.0)
    motions = np.unique(motion)
    draws_X, draws_Y = [], []
    if len(motions) >= 3:
        for _ in range(bootstrap):
            pick = rng.choice(motions, len(motions), replace=True)
            rows = np.concatenate([np.flatnonzero(motion == m) for m in pick])
            Xb, Yb = solve(
                A[rows], B[rows], sigma_position=sigma_position, sigma_rotation=sigma_rotation
            )
            draws_X.append(np.r_[Xb[:3, 3] - X[:3, 3], _log((X[:3, :3].T @ Xb[:3, :3])[None])[0]])
            draws_Y.append(np.r_[Yb[:3, 3] - Y[:3, 3], _log((Y[:3, :3].T @ Yb[:3, :3])[None])[0]])
        sX, sY = np.std(draws_X, axis=0), np.std(draws_Y, axis=0)
    else:
        sX = sY = np.full(6, np.inf)
    return HandEye(
        X=X,
        Y=Y,
        sigma_X=sX,
        sigma_Y=sY,
        rms_position=float(np.sqrt(np.mean(np.sum(r[:, :3] ** 2, axis=1)))),
        rms_rotation=float(np.sqrt(np.mean(np.sum(r[:, 3:] ** 2, axis=1)))),
        samples=len(A),
    )
