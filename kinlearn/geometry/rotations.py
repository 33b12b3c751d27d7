"""Rotation conventions, used everywhere in kinlearn.

**RPY convention (ZYX, extrinsic x-y-z):** ``R = Rz(yaw) · Ry(pitch) · Rx(roll)``,
angles ``[roll, pitch, yaw]`` in rad, ``pitch ∈ [-π/2, π/2]``. This is the
usual roll-pitch-yaw about the fixed base axes and what the authors' code
extracted (FACTS.md); datasets and models record it as ``"rpy": "ZYX"``.

Angular velocity in the base frame and RPY rates are related by
``ω = E(rpy) · d(rpy)/dt`` with

    E = [[cγ cβ, -sγ, 0],
         [sγ cβ,  cγ, 0],
         [ -sβ,    0, 1]]

(α roll, β pitch, γ yaw). ``det E = cos β``: singular at pitch = ±90° (gimbal lock).
"""

from __future__ import annotations

import numpy as np

RPY_CONVENTION = "ZYX"  # R = Rz(yaw) Ry(pitch) Rx(roll)


def wrap_angle(x):
    """Wrap angles to (-π, π]."""
    return np.arctan2(np.sin(x), np.cos(x))


def rpy_from_matrix(R: np.ndarray) -> np.ndarray:
    """``[..., 3, 3]`` rotation matrices → ``[..., 3]`` roll, pitch, yaw (ZYX)."""
    R = np.asarray(R, dtype=np.float64)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = np.arctan2(-R[..., 2, 0], np.hypot(R[..., 0, 0], R[..., 1, 0]))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def matrix_from_rpy(rpy: np.ndarray) -> np.ndarray:
    """``[..., 3]`` roll, pitch, yaw → ``[..., 3, 3]`` with R = Rz(yaw) Ry(pitch) Rx(roll)."""
    rpy = np.asarray(rpy, dtype=np.float64)
    a, b, g = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    ca, sa, cb, sb, cg, sg = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    R = np.empty((*rpy.shape[:-1], 3, 3))
    R[..., 0, 0] = cg * cb
    R[..., 0, 1] = cg * sb * sa - sg * ca
    R[..., 0, 2] = cg * sb * ca + sg * sa
    R[..., 1, 0] = sg * cb
    R[..., 1, 1] = sg * sb * sa + cg * ca
    R[..., 1, 2] = sg * sb * ca - cg * sa
    R[..., 2, 0] = -sb
    R[..., 2, 1] = cb * sa
    R[..., 2, 2] = cb * ca
    return R


def rpy_rate_matrix(rpy: np.ndarray) -> np.ndarray:
    """``E(rpy)`` with ``ω = E · d(rpy)/dt`` (see module docstring), shape ``[..., 3, 3]``."""
    rpy = np.asarray(rpy, dtype=np.float64)
    b, g = rpy[..., 1], rpy[..., 2]
    cb, sb, cg, sg = np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    E = np.zeros((*rpy.shape[:-1], 3, 3))
    E[..., 0, 0] = cg * cb
    E[..., 0, 1] = -sg
    E[..., 1, 0] = sg * cb
    E[..., 1, 1] = cg
    E[..., 2, 0] = -sb
    E[..., 2, 2] = 1.0
    return E


def rpy_jacobian_from_angular(rpy: np.ndarray, J_omega: np.ndarray) -> np.ndarray:
    """RPY Jacobian ``E(rpy)⁻¹ · J_ω`` from the geometric angular Jacobian ``[..., 3, n]``."""
    return np.linalg.solve(rpy_rate_matrix(rpy), J_omega)


def geodesic_angle(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle (rad) of the rotation ``R1ᵀ R2``: the geodesic distance on SO(3)."""
    R1 = np.asarray(R1, dtype=np.float64)
    R2 = np.asarray(R2, dtype=np.float64)
    Rrel = np.swapaxes(R1, -1, -2) @ R2
    # atan2 of (|skew part|, trace part) is accurate at small and large angles alike.
    skew = np.stack(
        [
            Rrel[..., 2, 1] - Rrel[..., 1, 2],
            Rrel[..., 0, 2] - Rrel[..., 2, 0],
            Rrel[..., 1, 0] - Rrel[..., 0, 1],
        ],
        axis=-1,
    )
    trace = Rrel[..., 0, 0] + Rrel[..., 1, 1] + Rrel[..., 2, 2]
    return np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), 0.5 * (trace - 1.0))
