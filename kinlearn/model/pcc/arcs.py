"""The PCC maths (Webster & Jones 2010): tendon displacements → arc parameters → tip pose.

Section ``k`` bends by ``θ_k`` in the plane at ``φ_k``; its *bend vector* is
``u_k = θ_k [cos φ_k, sin φ_k]``. Frames are twist-free (``Rz(φ) Ry(θ) Rz(−φ)``, a
rotation by ``θ`` about ``(−sin φ, cos φ, 0)``), so a tendon keeps its angle ``σ`` about
the backbone in every section it passes. A tendon at radius ``r`` and angle ``σ``
shortens by ``r θ_j cos(φ_j − σ) = r u_j·e(σ)`` over section ``j`` (``e(σ) = [cos σ,
sin σ]``), whatever the section's length; a tendon of section ``k`` ends at the distal
disc of section ``k`` and passes every section ``j ≤ k``, so its displacement is the sum

    q_{k,i} − z_{k,i} = r_k e(σ_{k,i}) · w_k,      w_k = Σ_{j ≤ k} u_j.

With ``t ≥ 3`` tendons equally spaced, ``Σ_i e e^T = (t/2) I`` and ``Σ_i e = 0``: the
least-squares bend from a section's tendons is ``w_k = 2/(t r_k) Σ_i q_{k,i} e(σ_{k,i})
− c_k`` (the common mode of a section's tendons, pretension, does not bend it; the zero
offsets enter only as ``c_k = 2/(t r_k) Σ_i z_{k,i} e(σ_{k,i})``, i.e. ``z_k = r_k E_k c_k``
up to that common mode), and ``u_k = w_k − w_{k−1}``: a linear map.

One arc of length ``L`` with ``θ = |u|``, ``a = sin θ / θ``, ``b = (1 − cos θ)/θ²``
(series below 1e-4 rad, never a division by ``θ``), ``ω = (−u_y, u_x, 0)``:

    R = I + a [ω]× + b [ω]×²,      p = L [b u_x, b u_y, a]

and the sections compose by multiplying transforms, base first. The tracker sees
``P = R_b (p_tip + R_tip o) + p_b`` and ``R = R_b R_tip R_m`` (its frame ``(R_b, p_b)``,
the tracked body's offset ``o`` and rotation ``R_m`` in the tip frame).
"""

from __future__ import annotations

import numpy as np

from kinlearn.geometry.so3 import exp as so3_exp


def tendon_directions(sections: int, tendons: int, direction: int, angle: np.ndarray):
    """``E (S, t, 2)``: ``e(σ_{k,i})`` with ``σ_{k,i} = σ_k + direction · 2π i / t``."""
    i = np.arange(tendons)
    sigma = np.asarray(angle)[:, None] + direction * 2 * np.pi * i / tendons
    return np.stack([np.cos(sigma), np.sin(sigma)], axis=-1)


def bend_vectors(
    q: np.ndarray,
    *,
    tendons: int,
    direction: int,
    radius: np.ndarray,
    angle: np.ndarray,
    bend_offset: np.ndarray,
) -> np.ndarray:
    """``u (N, S, 2)`` from tendon displacements ``q (N, S·t)`` (module docstring)."""
    S = len(radius)
    E = tendon_directions(S, tendons, direction, angle)  # (S, t, 2)
    qs = np.asarray(q).reshape(-1, S, tendons)
    w = 2.0 / (tendons * np.asarray(radius))[:, None] * np.einsum("nst,stc->nsc", qs, E)
    w = w - np.asarray(bend_offset)
    u = w.copy()
    u[:, 1:] -= w[:, :-1]
    return u


def zero_offsets(*, radius, angle, bend_offset, tendons: int, direction: int) -> np.ndarray:
    """The tendon zero offsets ``z (S·t,)`` (zero mean per section) the bend offsets mean."""
    E = tendon_directions(len(radius), tendons, direction, angle)
    z = np.asarray(radius)[:, None] * np.einsum("stc,sc->st", E, np.asarray(bend_offset))
    return z.reshape(-1)


def arc_transforms(u: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each section's rotation ``(N, S, 3, 3)`` and position ``(N, S, 3)`` (module docstring)."""
    ux, uy = u[..., 0], u[..., 1]
    t2 = ux * ux + uy * uy
    small = t2 < 1e-8
    t = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 1 - t2 / 6 + t2 * t2 / 120, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - np.cos(t)) / np.where(small, 1, t2))
    R = np.empty(u.shape[:-1] + (3, 3))
    # [ω]× = [[0, 0, ux], [0, 0, uy], [−ux, −uy, 0]];  [ω]×² = ω ωᵀ − θ² I, ω = (−uy, ux, 0)
    R[..., 0, 0] = 1 + b * (uy * uy - t2)
    R[..., 0, 1] = -b * ux * uy
    R[..., 0, 2] = a * ux
    R[..., 1, 0] = -b * ux * uy
    R[..., 1, 1] = 1 + b * (ux * ux - t2)
    R[..., 1, 2] = a * uy
    R[..., 2, 0] = -a * ux
    R[..., 2, 1] = -a * uy
    R[..., 2, 2] = 1 - b * t2
    L = np.asarray(length)
    p = np.stack([L * b * ux, L * b * uy, L * a], axis=-1)
    return R, p


def tip_transform(u: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tip's rotation ``(N, 3, 3)`` and position ``(N, 3)``: the sections' product."""
    Rs, ps = arc_transforms(u, length)
    R, p = Rs[:, 0], ps[:, 0]
    for k in range(1, Rs.shape[1]):
        p = p + np.einsum("nij,nj->ni", R, ps[:, k])
        R = R @ Rs[:, k]
    return R, p


def tracked_pose(
    R_tip: np.ndarray, p_tip: np.ndarray, *, base: np.ndarray, marker: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The tracker's ``(R, P)``: ``P = R_b (p + R o) + p_b``, ``R = R_b R R_m``."""
    Rb, pb = so3_exp(np.asarray(base[:3])), np.asarray(base[3:])
    Rm, o = so3_exp(np.asarray(marker[:3])), np.asarray(marker[3:])
    P = (p_tip + R_tip @ o) @ Rb.T + pb
    return Rb @ R_tip @ Rm, P
