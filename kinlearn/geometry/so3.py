"""SO(3) maps the IK works with: ``hat``, ``exp`` (Rodrigues) and ``log``, batched.

A rotation error inside the IK is the rotation vector ``log(R_d R̂ᵀ)`` in the base
frame, so it is defined everywhere (no RPY gimbal lock); RPY appears only in files and
reports (:mod:`kinlearn.geometry.rotations`). For ``R = exp([ω]×)`` with ``φ = ‖ω‖``::

    R = I + sin φ [a]× + (1 − cos φ) [a]×²,   a = ω/φ
    φ = atan2(‖s‖, (tr R − 1)/2),   s = vee(R − Rᵀ)/2 = sin φ · a

``log`` divides ``s`` by ``sin φ/φ`` (its series below 1e-4); near ``φ = π``, where
``s → 0``, the axis comes from the symmetric part ``(R + Rᵀ)/2 − cos φ I = (1 − cos φ) a aᵀ``
(the largest diagonal entry, sign from ``s``).
"""

from __future__ import annotations

import numpy as np


def hat(w: np.ndarray) -> np.ndarray:
    """``[..., 3]`` → the skew matrices ``[w]× [..., 3, 3]`` (``[w]× v = w × v``)."""
    w = np.asarray(w, dtype=np.float64)
    K = np.zeros((*w.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    return K


def exp(w: np.ndarray) -> np.ndarray:
    """Rotation vectors ``[..., 3]`` → rotation matrices ``[..., 3, 3]`` (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    phi2 = np.sum(w * w, axis=-1)
    phi = np.sqrt(phi2)
    small = phi < 1e-4
    safe = np.where(small, 1.0, phi)
    a = np.where(small, 1.0 - phi2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - phi2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = hat(w)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def log(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` → rotation vectors ``[..., 3]`` (``|ω| ≤ π``)."""
    R = np.asarray(R, dtype=np.float64)
    s = 0.5 * np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    sn = np.linalg.norm(s, axis=-1)
    phi = np.arctan2(sn, c)
    small = phi < 1e-4
    scale = np.where(small, 1.0 + phi * phi / 6.0, phi / np.where(small, 1.0, np.sin(phi)))
    w = s * scale[..., None]
    near_pi = (c < -0.99) & ~small
    if np.any(near_pi):
        if w.ndim == 1:
            return _log_near_pi(R, s, c, phi)
        w[near_pi] = _log_near_pi(R[near_pi], s[near_pi], c[near_pi], phi[near_pi])
    return w


def _log_near_pi(R: np.ndarray, s: np.ndarray, c: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """The axis from the symmetric part (accurate where ``sin φ`` is small)."""
    S = 0.5 * (R + np.swapaxes(R, -1, -2)) - c[..., None, None] * np.eye(3)
    S = S / np.maximum(1.0 - c, 1e-300)[..., None, None]  # = a aᵀ
    diag = np.stack([S[..., 0, 0], S[..., 1, 1], S[..., 2, 2]], axis=-1)
    i = np.argmax(diag, axis=-1)
    col = np.take_along_axis(S, i[..., None, None], axis=-1)[..., 0]  # a · a_i
    a = col / np.sqrt(np.maximum(np.take_along_axis(diag, i[..., None], axis=-1), 1e-300))
    sign = np.where(np.sum(a * s, axis=-1) < 0.0, -1.0, 1.0)
    return a * (sign * phi)[..., None]


def log_one(R: np.ndarray) -> np.ndarray:
    """:func:`log` of one ``3×3`` matrix with Python floats (the control loop's path)."""
    r = R.ravel().tolist()
    sx, sy, sz = 0.5 * (r[7] - r[5]), 0.5 * (r[2] - r[6]), 0.5 * (r[3] - r[1])
    c = 0.5 * (r[0] + r[4] + r[8] - 1.0)
    sn = (sx * sx + sy * sy + sz * sz) ** 0.5
    if c < -0.99:
        return log(R)
    phi = np.arctan2(sn, c)
    k = 1.0 + phi * phi / 6.0 if phi < 1e-4 else phi / np.sin(phi)
    return np.array([sx * k, sy * k, sz * k])
