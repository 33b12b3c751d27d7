"""Closed-form kinematics of a multi-segment constant-curvature (CC) continuum robot.

Each segment ``k`` is an arc of length ``ℓ_k`` with bending angle ``ρ_k`` (= κ ℓ,
rad) in the bending plane at angle ``Ψ_k`` about the segment's base z axis
(Webster & Jones 2010, eq. 2). Convention (**twist-free**)::

    R_k = Rz(Ψ_k) · Ry(ρ_k) · Rz(−Ψ_k)
    p_k = ℓ_k · [cos Ψ_k · f(ρ_k),  sin Ψ_k · f(ρ_k),  g(ρ_k)]
    f(ρ) = (1 − cos ρ)/ρ = 2 sin²(ρ/2)/ρ,    g(ρ) = sin ρ / ρ

"Twist-free" means the backbone has no torsion: a straight segment (ρ = 0) is
the identity whatever Ψ, and Ψ only picks the plane the segment bends in (the
paper calls Ψ the "twist" angle; here it is that plane angle). Segments compose
as ``T = T_1 · T_2 · T_3``: the tip is ``p = p_1 + R_1 p_2 + R_1 R_2 p_3``,
``R = R_1 R_2 R_3``, in the base frame (z up the straight robot).

Parametrisation: *signed* bending ``ρ ∈ [−a, a]`` with ``Ψ ∈ [−π/2, π/2]``,
rather than ``ρ ≥ 0`` with ``Ψ ∈ (−π, π]``. Both reach every bend, since
``(ρ, Ψ)`` and ``(−ρ, Ψ + π)`` give the same transform, but the signed form has
no wrap-around in Ψ, puts the straight pose in the middle of the ρ range (a
smooth excitation passes through it instead of bouncing off a boundary), and
both controls are plain intervals that a min–max scaled excitation can span.
Ψ is still undetermined at ρ = 0 (its Jacobian column vanishes there), as in
any (bend, plane) parametrisation.

Numerics: ``f`` and ``g`` use their Taylor series for ``|ρ| < 1e-2`` (never
dividing by ρ near zero; error < 1e-22) and the exact forms elsewhere, so the
model is smooth and continuous across ρ = 0. The Jacobian is exact to machine
precision by the **complex step**: every function here is analytic, so
``∂y/∂θ_k = Im y(θ + i h e_k) / h`` with ``h = 1e-30`` and no cancellation.
"""

from __future__ import annotations

import math

import numpy as np

from kinlearn.hal.ground_truth import GroundTruth

_SERIES_BELOW = 1e-2
_H = 1e-30


def _f(rho):
    """``(1 − cos ρ)/ρ``, real or complex, safe at ρ = 0."""
    r2 = rho * rho
    series = rho * (0.5 - r2 / 24.0 * (1.0 - r2 / 30.0 * (1.0 - r2 / 56.0 * (1.0 - r2 / 90.0))))
    small = np.abs(np.real(rho)) < _SERIES_BELOW
    safe = np.where(small, 1.0, rho)
    exact = 2.0 * np.sin(0.5 * safe) ** 2 / safe
    return np.where(small, series, exact)


def _g(rho):
    """``sin ρ / ρ``, real or complex, safe at ρ = 0."""
    r2 = rho * rho
    series = 1.0 - r2 / 6.0 * (1.0 - r2 / 20.0 * (1.0 - r2 / 42.0 * (1.0 - r2 / 72.0)))
    small = np.abs(np.real(rho)) < _SERIES_BELOW
    safe = np.where(small, 1.0, rho)
    return np.where(small, series, np.sin(safe) / safe)


def segment_transform(rho, psi, length):
    """Arrays ``(...)`` → rotation ``(..., 3, 3)`` and position ``(..., 3)`` of one arc."""
    cr, sr = np.cos(rho), np.sin(rho)
    cp, sp = np.cos(psi), np.sin(psi)
    v = 1.0 - cr
    R = np.empty((*np.shape(rho), 3, 3), dtype=np.result_type(rho, psi, float))
    # Rz(Ψ) Ry(ρ) Rz(−Ψ), expanded.
    R[..., 0, 0] = 1.0 - v * cp * cp
    R[..., 0, 1] = -v * cp * sp
    R[..., 0, 2] = sr * cp
    R[..., 1, 0] = -v * cp * sp
    R[..., 1, 1] = 1.0 - v * sp * sp
    R[..., 1, 2] = sr * sp
    R[..., 2, 0] = -sr * cp
    R[..., 2, 1] = -sr * sp
    R[..., 2, 2] = cr
    f = _f(rho)
    p = np.stack([length * cp * f, length * sp * f, length * _g(rho)], axis=-1)
    return R, p


class ConstantCurvature(GroundTruth):
    """Tip pose of ``len(segment_lengths)`` CC segments; controls ``[ρ1, Ψ1, ρ2, Ψ2, …]``."""

    def __init__(self, segment_lengths, *, robot_identity: dict) -> None:
        super().__init__(robot_identity)
        self.lengths = tuple(float(v) for v in segment_lengths)
        self.dof = 2 * len(self.lengths)

    def _batch(self, theta) -> np.ndarray:
        theta = np.atleast_2d(np.asarray(theta))
        if theta.shape[-1] != self.dof:
            raise ValueError(f"expected (N, {self.dof}) configurations, got {theta.shape}")
        return theta

    def _fk(self, theta: np.ndarray):
        R = None
        p = None
        for k, length in enumerate(self.lengths):
            Rk, pk = segment_transform(theta[:, 2 * k], theta[:, 2 * k + 1], length)
            if R is None:
                R, p = Rk, pk
            else:
                p = p + np.einsum("nij,nj->ni", R, pk)
                R = R @ Rk
        return p, R

    def fk(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta = self._batch(np.asarray(theta, dtype=np.float64))
        return self._fk(theta)

    def fk_one(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """One configuration ``(n,)`` → ``(3,)``, ``(3, 3)``: the same maths in scalar form,
        for the simulator's per-sample tip pose (``fk`` costs ~100 µs for one row)."""
        R = np.eye(3)
        p = np.zeros(3)
        for k, length in enumerate(self.lengths):
            rho, psi = float(theta[2 * k]), float(theta[2 * k + 1])
            cr, sr, cp, sp = math.cos(rho), math.sin(rho), math.cos(psi), math.sin(psi)
            v = 1.0 - cr
            if abs(rho) < _SERIES_BELOW:
                r2 = rho * rho
                f = rho * (
                    0.5 - r2 / 24.0 * (1.0 - r2 / 30.0 * (1.0 - r2 / 56.0 * (1.0 - r2 / 90.0)))
                )
                g = 1.0 - r2 / 6.0 * (1.0 - r2 / 20.0 * (1.0 - r2 / 42.0 * (1.0 - r2 / 72.0)))
            else:
                f = 2.0 * math.sin(0.5 * rho) ** 2 / rho
                g = sr / rho
            Rk = np.array(
                [
                    [1.0 - v * cp * cp, -v * cp * sp, sr * cp],
                    [-v * cp * sp, 1.0 - v * sp * sp, sr * sp],
                    [-sr * cp, -sr * sp, cr],
                ]
            )
            p = p + R @ np.array([length * cp * f, length * sp * f, length * g])
            R = R @ Rk
        return p, R

    def tip_positions(self, theta: np.ndarray) -> np.ndarray:
        return self.fk(theta)[0]

    def geometric_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Complex-step ``J_p`` and ``J_ω`` (``ω = vee(Ṙ Rᵀ)``), exact to rounding."""
        theta = self._batch(np.asarray(theta, dtype=np.float64))
        N, n = theta.shape
        _, R0 = self._fk(theta)
        stepped = np.repeat(theta[:, None, :], n, axis=1).astype(np.complex128)
        stepped[:, np.arange(n), np.arange(n)] += 1j * _H
        p, R = self._fk(stepped.reshape(N * n, n))
        dp = (p.imag / _H).reshape(N, n, 3)
        dR = (R.imag / _H).reshape(N, n, 3, 3)
        S = dR @ np.swapaxes(R0, -1, -2)[:, None]  # Ṙ Rᵀ = [ω]×
        w = np.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], axis=-1)
        return np.swapaxes(dp, 1, 2), np.swapaxes(w, 1, 2)

    def arc_frames(self, theta: np.ndarray, *, pieces: int) -> tuple[np.ndarray, np.ndarray]:
        """Frames along the backbone of one configuration: ``pieces`` equal sub-arcs per segment.

        A CC segment split into ``K`` equal parts is ``K`` arcs of bend ``ρ/K`` in the same
        plane, so this is exact. Returns positions ``(S·K + 1, 3)`` and rotations
        ``(S·K + 1, 3, 3)``, base first, tip last.
        """
        q = self._batch(np.asarray(theta, dtype=np.float64))[0]
        P = [np.zeros(3)]
        Rs = [np.eye(3)]
        for k, length in enumerate(self.lengths):
            Rk, pk = segment_transform(
                np.array(q[2 * k] / pieces), np.array(q[2 * k + 1]), length / pieces
            )
            for _ in range(pieces):
                P.append(P[-1] + Rs[-1] @ pk)
                Rs.append(Rs[-1] @ Rk)
        return np.array(P), np.array(Rs)
