"""Unit quaternions ``[w, x, y, z]`` for smoothing orientations without angle wraps.

The collector smooths the tip orientation as the four components of a
sign-continuous unit quaternion (smooth, bounded, no ±π wrap, no RPY singularity)
and derives RPY and its rates from the smoothed quaternion and its derivative:

    ω = 2 · vec(q̇ ⊗ q*)          (base-frame angular velocity, for R = R(q), Ṙ = [ω]× R)
    d(rpy)/dt = E(rpy)⁻¹ · ω       (E from :func:`kinlearn.geometry.rotations.rpy_rate_matrix`)

so the RPY increments are paired with Δθ at the same instant like every other channel.
"""

from __future__ import annotations

import numpy as np

from kinlearn.geometry.rotations import rpy_from_matrix, rpy_rate_matrix


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation matrices → ``(..., 4)`` unit quaternions, ``w ≥ 0`` not enforced.

    Shepperd's method: the largest of ``w, x, y, z`` is found from the trace and the
    diagonal, then the others from off-diagonal sums, so no division by a small number.
    """
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=1)
    which = np.argmax(np.nan_to_num(cand, nan=-np.inf), axis=1)
    q = np.empty((R.shape[0], 4))
    for case in range(4):
        rows = which == case
        if not rows.any():
            continue
        r = R[rows]
        if case == 0:
            s = 2.0 * np.sqrt(np.maximum(1.0 + tr[rows], 0.0))
            q[rows] = np.stack(
                [0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                 (r[:, 1, 0] - r[:, 0, 1]) / s], axis=1)  # fmt: skip
        elif case == 1:
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], 0.0))
            q[rows] = np.stack(
                [(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                 (r[:, 0, 2] + r[:, 2, 0]) / s], axis=1)  # fmt: skip
        elif case == 2:
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2], 0.0))
            q[rows] = np.stack(
                [(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s,
                 (r[:, 1, 2] + r[:, 2, 1]) / s], axis=1)  # fmt: skip
        else:
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1], 0.0))
            q[rows] = np.stack(
                [(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                 (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s], axis=1)  # fmt: skip
    q[np.any(~np.isfinite(R.reshape(-1, 9)), axis=1)] = np.nan
    return q.reshape(*shape, 4)


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` quaternions (normalised here) → ``(..., 3, 3)``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def make_continuous(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Flip signs so that consecutive valid quaternions have a non-negative dot product."""
    q = np.array(q, dtype=np.float64, copy=True)
    rows = np.flatnonzero(valid)
    if rows.size < 2:
        return q
    v = q[rows]
    dots = np.sum(v[1:] * v[:-1], axis=1)
    flips = np.concatenate([[1.0], np.cumprod(np.where(dots < 0, -1.0, 1.0))])
    q[rows] = v * flips[:, None]
    return q


def angular_velocity(q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
    """Base-frame ω ``(..., 3)`` from a (not necessarily unit) quaternion and its rate."""
    q = np.asarray(q, dtype=np.float64)
    qdot = np.asarray(qdot, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    u = q / norm
    # the rate of the normalised quaternion: remove the radial part, divide by |q|
    ud = (qdot - np.sum(u * qdot, axis=-1, keepdims=True) * u) / norm
    w0, v0 = ud[..., :1], ud[..., 1:]
    w1, v1 = u[..., :1], -u[..., 1:]  # conjugate of u
    # vector part of ud ⊗ u*: w0·v1 + w1·v0 + v0 × v1
    vec = w0 * v1 + w1 * v0 + np.cross(v0, v1)
    return 2.0 * vec


def rpy_and_rates(q: np.ndarray, qdot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RPY (ZYX) and its time derivative from a smoothed quaternion and its rate.

    Rows with NaN stay NaN; at pitch = ±90° the RPY rates are unbounded (gimbal lock).
    """
    ok = np.all(np.isfinite(q), axis=-1) & np.all(np.isfinite(qdot), axis=-1)
    rpy = np.full((*q.shape[:-1], 3), np.nan)
    rates = np.full((*q.shape[:-1], 3), np.nan)
    if ok.any():
        rpy[ok] = rpy_from_matrix(matrix_from_quat(q[ok]))
        omega = angular_velocity(q[ok], qdot[ok])
        rates[ok] = np.linalg.solve(rpy_rate_matrix(rpy[ok]), omega[..., None])[..., 0]
    return rpy, rates


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions ``(..., 4)`` at fractions ``u``.

    ``q(u) = sin((1−u)Ω)/sin Ω · q0 + sin(uΩ)/sin Ω · q1`` with ``cos Ω = |q0·q1|`` (the
    shorter arc: ``q1`` is flipped when the dot product is negative); a normalised linear
    blend where ``Ω`` is tiny.
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    omega = np.arccos(np.clip(dot, -1.0, 1.0))
    small = omega < 1e-6
    s = np.sin(np.where(small, 1.0, omega))
    a = np.where(small, 1.0 - u, np.sin((1.0 - u) * omega) / s)
    b = np.where(small, u, np.sin(u * omega) / s)
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)
