"""Differential IK as one small QP per step, on a :class:`~kinlearn.model.pose_model.PoseModel`.

The IK sees only the model's pose and Jacobian; it never touches a simulator.

**The frame.** From the model's pose ``[p̂, rpy]`` and Jacobian rows ``[J_p; J_rpy]``:
``R̂ = R(rpy)`` and the base-frame angular Jacobian ``J_ω = E(rpy)·J_rpy``
(:mod:`kinlearn.geometry.rotations`). A model with ``frame_and_jacobian(θ) → (p, R, J_p,
J_ω)`` gives them directly, with no RPY on the way.

**The task** of step ``k`` (IK step ``h``, feedback gain ``K``, ``κ = min(K·h, 1)``)::

    A = W [J_p ; C J_ω]
    b = W [Δp_d + κ (p_d − p̂) ;  C (log(R*_{k+1} R*_kᵀ) + κ log(R*_k R̂ᵀ))] − s_{k−1}

with rotation errors on SO(3) (:mod:`kinlearn.geometry.so3`), ``W`` the row weights (1 for
metres, ``angle_weight·ℓ`` for radians, ℓ the model's length scale) and only the controlled
components. ``s_{k−1}`` (``curvature``) is the last step's second-order residual, the
error the linear model predicted after it minus the error found: fed forward once more,
it cancels the ``½ xᵀ∇²P x`` a first-order step leaves (on the exact iiwa14, the infinity
path's largest error drops from 5 µm to 0.05 µm).

**Orientation masks** (a subset of roll, pitch, yaw; ZYX, ``R = Rz(γ)Ry(β)Rx(α)``): a free
angle is a free rotation, about the tool's x axis (roll), the axis ``Rz(γ)·y`` (pitch) or
the base z axis (yaw) — the columns of ``E``. ``R*`` is the desired rotation with the free
angles taken from ``R̂``, and ``C`` an orthonormal basis of the angular velocities
orthogonal to the free axes: all three controlled, ``C = I``; one free axis, the plane
orthogonal to it; one controlled angle, its row of ``E⁻¹`` normalised (roll ``[cγ, sγ,
0]``, pitch ``[−sγ, cγ, 0]``, yaw ``[sβcγ, sβsγ, cβ]``). Nothing divides by ``cos β``:
yaw-free tilt tasks, pointing tasks (roll free) and full poses have no gimbal lock. The
error of a partial mask, ``|C log(R* R̂ᵀ)|``, is the rotation to the nearest orientation
with the desired controlled angles (yaw free: a roll error δ counts ``δ·cos β``).

**The QP** in the step ``x = Δθ``::

    minimise ½‖A x − b‖² + ½λ²‖x − g‖²      s.t.  l ≤ x ≤ u

- ``λ² = λ0² + λ1²·clip(1 − σ²_min/ε², 0, 1)`` (σ of ``A``, all scaled by ℓ), as
  :mod:`kinlearn.execute.ik`: damped least squares, bounded at singularities.
- The redundancy: unconstrained, the minimiser is ``x = A⁺_λ b + P_N g`` exactly, with
  ``A⁺_λ = Aᵀ(AAᵀ + λ²I)⁻¹`` and ``P_N = I − A⁺_λ A`` (since ``λ²(AᵀA + λ²I)⁻¹ = P_N``):
  the posture ``g`` moves the joints in the task's null space only. ``g = h·θ̇_p``: per
  joint, with ``u = (θ − mid)/half`` over the IK's box, ``θ̇_p = −k_p·half·sign(u)·
  s²/(1 − |u|)``, ``s = max(0, (|u| − u₀)/(1 − u₀))`` (``u₀ = posture_start``): nothing
  near the middle — the minimum-norm step keeps the joint speeds lowest, which matters near
  the velocity limits — and a pull growing without bound towards a limit; optionally
  ``k_s·∇ log det(AAᵀ/ℓ² + δ²I)`` away from the task's singularities (finite differences,
  every ``singularity_every`` steps; off by default: it did not help on the paths that
  failed). ``‖g‖`` stays within ``posture_speed`` × the smallest velocity limit × ``h``.
  A planner may add a constant self-motion ``drift``: ``drift × h`` along a null-space
  direction carried from step to step (each step's ``P_N`` of the last one).
- Bounds, per joint (``f`` = ``limit_fraction``; ``v``, ``a``, ``j`` the velocity,
  acceleration and jerk limits; ``x₁``, ``x₂`` the last two steps), each clipped into the
  ones before it so the box is never empty (a start outside the limits comes back at the
  velocity limit; the jerk bounds yield first): position ``lo − θ ≤ x ≤ hi − θ``; braking
  room ``x ≤ −f a h² + √((f a h²)² + 2 f a h² (hi − θ))`` and its mirror (the next state
  can still stop before the limit, Flacco et al. 2015); velocity ``|x| ≤ f v h``;
  acceleration ``|x − x₁| ≤ f a h²``; while accelerating, ``x ≤ f v h − A²/2J``
  (``A = x₁ − x₂``, ``J = f j h³``: what ramping the acceleration down at the jerk limit
  still adds); jerk on average over ``W`` steps (``jerk_window``, the time warp's grid,
  where the smoother measures it; a one-step jerk bound made multi-joint tracking
  infeasible): ``|(x − x₁) − (x_W − x_{W+1})| ≤ W·J``.

The QP is solved by DAQP (dual active set), through its direct API (the ``qpsolvers``
wrapper costs about 5× more per solve). Like an active-set solver's first iterate, the
unconstrained minimiser is computed first: when it is inside the bounds it *is* the QP's
solution; otherwise DAQP solves the QP (``solver_steps`` counts those steps).

**The paper's scheme** (``θ̇ = Ĵ⁺Ṗ_d``, ``K = 0``) stays :class:`kinlearn.execute.ik.PathTracker`.

**Regulation** (:class:`QPRegulator`): the same rows with ``κ = 1`` and no feed-forward,
Levenberg–Marquardt damping ``λ²`` per target (÷3 when a step lowers the model's error,
×4 when not), the position limits and a per-iteration step bound as QP bounds (and, if
``regulation_posture > 0``, the posture projected into the null space with ``λ0``); a
whole batch of targets at once.
"""

from __future__ import annotations

import copy
import logging
import math
from collections import deque
from dataclasses import dataclass, field

import daqp
import numpy as np

from kinlearn.errors import IKError
from kinlearn.execute.ik import (
    IKSettings,
    RegulationResult,
    TrackingResult,
    gimbal_lock,
    length_scale,
)
from kinlearn.geometry import so3
from kinlearn.geometry.rotations import (
    matrix_from_rpy,
    rpy_from_matrix,
    rpy_rate_matrix,
    wrap_angle,
)
from kinlearn.model.pose_model import PoseModel

try:  # LAPACK without numpy.linalg's per-call overhead (the one-configuration step)
    from scipy.linalg.lapack import dposv, dpotrf
except ImportError:  # pragma: no cover - scipy is a kinlearn dependency
    dposv = dpotrf = None

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class QPSettings(IKSettings):
    """:class:`~kinlearn.execute.ik.IKSettings` plus what the QP adds (working defaults)."""

    limit_fraction: float = 0.94  # of the rate limits a step may use (inside the smoother's 0.95)
    curvature: bool = True  # feed the last step's second-order residual forward
    jerk_window: float = 0.02  # s: the jerk bound holds on average over this (the warp's grid)
    posture_gain: float = 0.5  # k_p, 1/s: null-space pull away from the position limits
    posture_start: float = 0.7  # |u| (fraction of the half range from the middle) where it starts
    posture_speed: float = 0.3  # largest null-space motion, fraction of the velocity limit
    singularity_gain: float = 0.0  # k_s, rad²/s: null-space push away from singularities
    singularity_every: int = 20  # IK steps between refreshes of its gradient
    singularity_floor: float = 1e-3  # δ in log det(AAᵀ/ℓ² + δ²I)
    regulation_posture: float = 0.0  # regulation: fraction of the posture flow per iteration
    # the track starts at rest, as the robot does after the approach: the first steps are
    # bounded by the acceleration and jerk limits from zero velocity (the smoother follows
    # the track from rest; a jump in velocity there is rounded off, off the path)
    from_rest: bool = True
    # s: from rest, the posture term is faded in over this, and a repair's self-motion from
    # where it begins (a quintic ramp: the self-motion starts with bounded acceleration and
    # jerk instead of a bang-bang ramp at the limits, which the smoother's spline cannot
    # follow exactly); 0: at once
    posture_ramp: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.posture_start < 1.0:
            raise ValueError(f"posture_start: in [0, 1), not {self.posture_start!r}")
        if not 0.0 < self.limit_fraction <= 1.0:
            raise ValueError(f"limit_fraction: in (0, 1], not {self.limit_fraction!r}")


# -- frames, task rows, bounds -----------------------------------------------------------------


def frame_and_jacobian(model: PoseModel, theta: np.ndarray):
    """``(p (…,3), R (…,3,3), J_p (…,3,n), J_ω (…,3,n), pose (…,6))`` at ``theta``.

    From ``model.frame_and_jacobian`` when the model has it, else from its RPY pose and
    Jacobian (``R = R(rpy)``, ``J_ω = E(rpy) J_rpy``).
    """
    direct = getattr(model, "frame_and_jacobian", None)
    if direct is not None:
        p, R, Jp, Jw = direct(theta)
        return p, R, Jp, Jw, np.concatenate([p, rpy_from_matrix(R)], axis=-1)
    P, J = model.pose_and_jacobian(theta)
    rpy = P[..., 3:]
    return P[..., :3], matrix_from_rpy(rpy), J[..., :3, :], rpy_rate_matrix(rpy) @ J[..., 3:, :], P


def free_axes_rows(R: np.ndarray, rpy: np.ndarray, mask3) -> np.ndarray:
    """``C (…, k, 3)``: orthonormal rows spanning the angular velocities that change the
    controlled angles (``mask3``) and not the free ones (see the module docstring)."""
    mask3 = np.asarray(mask3, dtype=bool)
    lead = rpy.shape[:-1]
    k = int(mask3.sum())
    if k == 3:
        return np.broadcast_to(np.eye(3), (*lead, 3, 3))
    b, g = rpy[..., 1], rpy[..., 2]
    cb, sb, cg, sg = np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    zero, one = np.zeros_like(b), np.ones_like(b)
    if k == 1:
        i = int(np.flatnonzero(mask3)[0])
        row = ([cg, sg, zero], [-sg, cg, zero], [sb * cg, sb * sg, cb])[i]
        return np.stack(row, axis=-1)[..., None, :]
    free = int(np.flatnonzero(~mask3)[0])
    if free == 0:  # roll free, about the tool's x axis: the tool's y and z axes
        return np.swapaxes(R[..., :, 1:], -1, -2)
    if free == 1:  # pitch free, about Rz(γ)·y: Rz(γ)·x and z
        return np.stack([np.stack([cg, sg, zero], -1), np.stack([zero, zero, one], -1)], -2)
    return np.broadcast_to(np.eye(3)[:2], (*lead, 2, 3))  # yaw free, about base z


def target_rotation(desired_rpy: np.ndarray, current_rpy: np.ndarray, mask3) -> np.ndarray:
    """``R*``: the desired angles where controlled, the current ones where free."""
    mask3 = np.asarray(mask3, dtype=bool)
    if mask3.all():
        return matrix_from_rpy(desired_rpy)
    return matrix_from_rpy(np.where(mask3, desired_rpy, current_rpy))


def masked_angle_error(desired_rpy, actual_rpy, mask3) -> np.ndarray:
    """For reports: the geodesic angle when all three angles are controlled, else the
    largest wrapped error of a controlled angle (rad)."""
    mask3 = np.asarray(mask3, dtype=bool)
    d = np.asarray(desired_rpy, dtype=float)
    a = np.asarray(actual_rpy, dtype=float)
    if not mask3.any():
        return np.zeros(d.shape[:-1])
    if mask3.all():
        Rd, Ra = matrix_from_rpy(d), matrix_from_rpy(a)
        return np.linalg.norm(so3.log(Rd @ np.swapaxes(Ra, -1, -2)), axis=-1)
    return np.max(np.abs(wrap_angle(d - a)[..., mask3]), axis=-1)


def position_error(desired, actual, mask3) -> np.ndarray:
    """Norm of the controlled position components' error (m)."""
    mask3 = np.asarray(mask3, dtype=bool)
    d = np.asarray(desired, dtype=float)[..., :3] - np.asarray(actual, dtype=float)[..., :3]
    return np.linalg.norm(d[..., mask3], axis=-1)


def row_weights(mask: np.ndarray, angle_weight: float) -> np.ndarray:
    """``W``'s diagonal over the controlled rows: 1 per position row, ``angle_weight`` per
    orientation row (as many as controlled angles)."""
    mask = np.asarray(mask, dtype=bool)
    return np.concatenate(
        [np.ones(int(mask[:3].sum())), np.full(int(mask[3:].sum()), angle_weight)]
    )


@dataclass
class TaskRows:
    """Weighted task rows of a batch: ``A (B, m, n)``, ``b (B, m)``, and the model errors."""

    A: np.ndarray | None
    b: np.ndarray
    pose: np.ndarray  # (B, 6) model pose
    position_error: np.ndarray  # (B,) m, controlled position components
    angle_error: np.ndarray  # (B,) rad, |C log(R* R̂ᵀ)|


def task_rows(
    model: PoseModel,
    theta: np.ndarray,
    desired: np.ndarray,
    desired_next: np.ndarray | None,
    mask: np.ndarray,
    kappa: float,
    w: np.ndarray,
    *,
    jacobian: bool = True,
) -> TaskRows:
    """Rows for ``theta (B, n)`` towards ``desired (B|1, 6)`` with the feed-forward to
    ``desired_next`` (or none); ``jacobian=False``: ``b`` and the errors from one pose call."""
    if jacobian:
        p, R, Jp, Jw, pose = frame_and_jacobian(model, theta)
    else:
        pose = model.pose(theta)
        p, R, Jp, Jw = pose[..., :3], matrix_from_rpy(pose[..., 3:]), None, None
    mask = np.asarray(mask, dtype=bool)
    pm, am = mask[:3], mask[3:]
    parts_A, parts_b = [], []
    ep = desired[..., :3] - p
    pos_err = np.linalg.norm(ep[..., pm], axis=-1)
    if pm.any():
        bp = kappa * ep
        if desired_next is not None:
            bp = bp + (desired_next[..., :3] - desired[..., :3])
        parts_A.append(None if Jp is None else Jp[..., pm, :])
        parts_b.append(bp[..., pm])
    ang_err = np.zeros(pose.shape[0])
    if am.any():
        rpy = pose[..., 3:]
        Rt = target_rotation(desired[..., 3:], rpy, am)
        er = so3.log(Rt @ np.swapaxes(R, -1, -2))
        er_b = kappa * er
        if desired_next is not None:
            Rn = target_rotation(desired_next[..., 3:], rpy, am)
            er_b = er_b + so3.log(Rn @ np.swapaxes(Rt, -1, -2))
        C = free_axes_rows(R, rpy, am)
        ang_err = np.linalg.norm(np.einsum("...ij,...j->...i", C, er), axis=-1)
        parts_A.append(None if Jw is None else C @ Jw)
        parts_b.append(np.einsum("...ij,...j->...i", C, er_b))
    A = None if Jp is None else np.concatenate(parts_A, axis=-2) * w[:, None]
    b = np.concatenate(parts_b, axis=-1) * w
    return TaskRows(A, b, pose, pos_err, ang_err)


@dataclass(frozen=True)
class JointLimits:
    """The IK's position box and, for path tracking, the rate limits."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    jerk: np.ndarray | None = None

    def __post_init__(self) -> None:
        for key in ("lower", "upper", "velocity", "acceleration", "jerk"):  # copies
            v = getattr(self, key)
            if v is not None:
                object.__setattr__(self, key, np.array(v, dtype=np.float64))
        object.__setattr__(self, "mid", 0.5 * (self.upper + self.lower))
        object.__setattr__(self, "half", np.maximum(0.5 * (self.upper - self.lower), 1e-9))

    def margin(self, theta: np.ndarray) -> np.ndarray:
        """Distance to the nearer position limit as a fraction of each range, ``(…, n)``."""
        return np.minimum(theta - self.lower, self.upper - theta) / (2.0 * self.half)

    def positions(self) -> JointLimits:
        """The position box alone (no rate limits)."""
        return JointLimits(self.lower, self.upper)

    def inset(self, margin: float) -> JointLimits:
        """The box less ``margin`` (at most a tenth of each half range: never inverted)."""
        m = np.minimum(margin, 0.1 * (self.upper - self.lower) / 2)
        return JointLimits(
            self.lower + m, self.upper - m, self.velocity, self.acceleration, self.jerk
        )


def posture_flow(theta: np.ndarray, limits: JointLimits, gain: float, start: float) -> np.ndarray:
    """``θ̇_p = −k_p·half·φ'(u)`` with ``u = (θ − mid)/half`` (clipped to ±0.999) and
    ``φ'(u) = sign(u)·s²/(1 − |u|)``, ``s = max(0, (|u| − u₀)/(1 − u₀))``: nothing within
    ``u₀`` of the middle, a pull growing without bound towards a limit."""
    u = np.minimum(np.maximum((theta - limits.mid) / limits.half, -0.999), 0.999)
    a = np.abs(u)
    sq = np.maximum(a - start, 0.0) / (1.0 - start)
    return (-gain * limits.half) * np.sign(u) * sq * sq / (1.0 - a)


def solve_box_qp(H: np.ndarray, f: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``argmin ½xᵀHx + fᵀx`` s.t. ``lo ≤ x ≤ hi`` by DAQP (``H`` positive definite)."""
    n = f.shape[0]
    x, _, flag, _ = daqp.solve(
        np.ascontiguousarray(H), np.ascontiguousarray(f), _no_rows(n),
        np.ascontiguousarray(hi), np.ascontiguousarray(lo), _sense(n),
    )  # fmt: skip
    if flag < 1:
        raise IKError(f"the IK's QP solver failed (DAQP exit flag {flag})")
    return np.asarray(x)


_NO_ROWS: dict[int, np.ndarray] = {}
_SENSES: dict[int, np.ndarray] = {}


def _no_rows(n: int) -> np.ndarray:
    """DAQP's constraint matrix when every constraint is a simple bound: no rows."""
    if n not in _NO_ROWS:
        _NO_ROWS[n] = np.zeros((0, n))
    return _NO_ROWS[n]


def _sense(n: int) -> np.ndarray:
    if n not in _SENSES:
        _SENSES[n] = np.zeros(n, dtype=np.int32)
    return _SENSES[n]


def _damping2(s2_min, settings: IKSettings, scale: float):
    eps2 = (settings.singular_value * scale) ** 2
    ramp = np.clip(1.0 - np.maximum(s2_min, 0.0) / eps2, 0.0, 1.0)
    return (settings.damping * scale) ** 2 + (settings.max_damping * scale) ** 2 * ramp


def singularity_gradient(model, theta, mask, w, scale, floor) -> np.ndarray:
    """``∇ log det(AAᵀ/ℓ² + δ²I)`` at each row of ``theta (B, n)``, by forward differences
    (one batched model call of ``B·(n + 1)`` configurations)."""
    B, n = theta.shape
    eps = 1e-5
    pts = np.concatenate([theta, (theta[:, None, :] + eps * np.eye(n)).reshape(-1, n)])
    t = task_rows(model, pts, np.zeros((1, 6)), None, mask, 0.0, w)
    A = t.A / scale
    M = A @ np.swapaxes(A, -1, -2) + floor**2 * np.eye(A.shape[-2])
    ld = np.linalg.slogdet(M)[1]
    return (ld[B:].reshape(B, n) - ld[:B, None]) / eps


# -- one configuration: the control loop's step ----------------------------------------------------


def _rot_one(r: float, p: float, y: float) -> list[float]:
    """``R(rpy)`` row-major as nine floats (ZYX)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return [
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    ]  # fmt: skip


def _log_rel(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """``log(A Bᵀ)`` for two rotations given as nine floats each (row-major)."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    m01 = a0 * b3 + a1 * b4 + a2 * b5
    m02 = a0 * b6 + a1 * b7 + a2 * b8
    m10 = a3 * b0 + a4 * b1 + a5 * b2
    m12 = a3 * b6 + a4 * b7 + a5 * b8
    m20 = a6 * b0 + a7 * b1 + a8 * b2
    m21 = a6 * b3 + a7 * b4 + a8 * b5
    tr = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3 + a4 * b4 + a5 * b5 + a6 * b6 + a7 * b7 + a8 * b8
    c = 0.5 * (tr - 1.0)
    if c < -0.99:  # near π: the batched map's symmetric-part branch
        A = np.array(a).reshape(3, 3)
        return tuple(so3.log(A @ np.array(b).reshape(3, 3).T).tolist())
    sx, sy, sz = 0.5 * (m21 - m12), 0.5 * (m02 - m20), 0.5 * (m10 - m01)
    phi = math.atan2(math.sqrt(sx * sx + sy * sy + sz * sz), c)
    k = 1.0 + phi * phi / 6.0 if phi < 1e-4 else phi / math.sin(phi)
    return sx * k, sy * k, sz * k


def _free_rows_one(am: tuple[bool, bool, bool], R: list[float], pitch: float, yaw: float):
    """:func:`free_axes_rows` of one rotation as lists of floats (``None``: all three)."""
    k = sum(am)
    if k == 3:
        return None
    cb, sb, cg, sg = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    if k == 1:
        i = am.index(True)
        return [([cg, sg, 0.0], [-sg, cg, 0.0], [sb * cg, sb * sg, cb])[i]]
    free = am.index(False)
    if free == 0:  # the tool's y and z axes (columns 1 and 2 of R)
        return [[R[1], R[4], R[7]], [R[2], R[5], R[8]]]
    if free == 1:
        return [[cg, sg, 0.0], [0.0, 0.0, 1.0]]
    return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]


class _Rows:
    """Task rows of one configuration: the maths of :func:`task_rows` in floats, with a
    handful of numpy calls."""

    def __init__(self, model: PoseModel, mask: np.ndarray, w: np.ndarray, n: int) -> None:
        self.model = model
        mask = np.asarray(mask, dtype=bool)
        self.pidx = [i for i in range(3) if mask[i]]
        self.am = tuple(bool(v) for v in mask[3:])
        self.na = sum(self.am)
        self.np_ = len(self.pidx)
        self.wa = float(w[-1]) if self.na else 1.0
        self.m = self.np_ + self.na
        self.A = np.empty((self.m, n))
        self.direct = getattr(model, "frame_and_jacobian", None)
        # the common case of a learned model: all six components, RPY pose and Jacobian
        self.full_rpy = self.direct is None and self.m == 6
        self.E6 = np.eye(6)
        self.E6[5, 5] = self.wa
        self.e_idx = np.array([21, 22, 27, 28, 33])  # (3,3) (3,4) (4,3) (4,4) (5,3)

    def _full_rpy(self, theta, d, dn, kappa, Rd, ff, frame):
        """:meth:`build` for all six components of an RPY model: ``A = blkdiag(I, w E) J``."""
        P, J = self.model.pose_and_jacobian(theta) if frame is None else frame
        pose = P.tolist()
        x, y, z, r, pc, yw = pose
        cr, sr, cp, sp = math.cos(r), math.sin(r), math.cos(pc), math.sin(pc)
        cy, sy = math.cos(yw), math.sin(yw)
        wa = self.wa
        E = self.E6  # blkdiag(I, w E(rpy)): its five varying entries, then one matmul
        E.flat[self.e_idx] = (wa * cy * cp, -wa * sy, wa * sy * cp, wa * cy, -wa * sp)
        A = np.dot(E, J)
        Rf = [
            cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
            sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
            -sp, cp * sr, cp * cr,
        ]  # fmt: skip
        ex, ey, ez = d[0] - x, d[1] - y, d[2] - z
        Rt = Rd if Rd is not None else _rot_one(*d[3:])
        e0, e1, e2 = _log_rel(Rt, Rf)
        if dn is None:
            f0 = f1 = f2 = g0 = g1 = g2 = 0.0
        else:
            f0, f1, f2 = dn[0] - d[0], dn[1] - d[1], dn[2] - d[2]
            g0, g1, g2 = ff if ff is not None else _log_rel(_rot_one(*dn[3:]), Rt)
        ka = wa * kappa
        b = [
            kappa * ex + f0, kappa * ey + f1, kappa * ez + f2,
            ka * e0 + wa * g0, ka * e1 + wa * g1, ka * e2 + wa * g2,
        ]  # fmt: skip
        self.ew = [ex, ey, ez, wa * e0, wa * e1, wa * e2]
        pos_err = math.sqrt(ex * ex + ey * ey + ez * ez)
        return A, b, pose, pos_err, math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)

    def frames(self, theta: np.ndarray) -> list:
        """The model's frame of each row of ``theta (B, n)``, one batched call, as
        :meth:`build` takes it."""
        if self.direct is not None:
            p, R, Jp, Jw = self.direct(theta)
            return list(zip(p, R, Jp, Jw, strict=True))
        P, J = self.model.pose_and_jacobian(theta)
        return list(zip(P, J, strict=True))

    def build(self, theta, desired, desired_next, kappa, Rd=None, ff_rot=None, frame=None):
        """``(A, b, pose, position error, angle error)``, ``b`` and ``pose`` as lists (and the
        weighted error rows in ``self.ew``); ``desired``/``desired_next`` as lists; ``Rd``
        (nine floats) and ``ff_rot`` (three) precomputed for a full mask; ``frame``: the
        model's output at ``theta`` if already evaluated (:meth:`frames`)."""
        if self.full_rpy:
            return self._full_rpy(theta, desired, desired_next, kappa, Rd, ff_rot, frame)
        A, np_, na = self.A, self.np_, self.na
        E = None
        if self.direct is not None:
            p, R, Jp, Jw = self.direct(theta) if frame is None else frame
            Rf = R.ravel().tolist()
            pose = [*p.tolist(), *_rpy_one(Rf)]
        else:
            P, J = self.model.pose_and_jacobian(theta) if frame is None else frame
            pose = P.tolist()
            Jp, Jr = J[:3], J[3:]
            if na:
                Rf = _rot_one(*pose[3:])
                cp, sp, cy, sy = (
                    math.cos(pose[4]),
                    math.sin(pose[4]),
                    math.cos(pose[5]),
                    math.sin(pose[5]),
                )
                E = [[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]]
        if np_ == 3:
            A[:3] = Jp
        elif np_:
            A[:np_] = Jp[self.pidx]
        d = desired
        dn = desired_next
        b = []
        ew = []  # the weighted error rows (position weights are 1)
        pos_err = 0.0
        for i in self.pidx:
            e = d[i] - pose[i]
            pos_err += e * e
            ew.append(e)
            b.append(kappa * e if dn is None else kappa * e + dn[i] - d[i])
        pos_err = math.sqrt(pos_err)
        ang_err = 0.0
        if na:
            am = self.am
            if na == 3:
                Rt = Rd if Rd is not None else _rot_one(*d[3:])
                C = None
            else:
                Rt = _rot_one(*[d[3 + i] if am[i] else pose[3 + i] for i in range(3)])
                C = _free_rows_one(am, Rf, pose[4], pose[5])
            er = _log_rel(Rt, Rf)
            ff = ff_rot
            if ff is None and dn is not None:
                if C is None:
                    Rn = _rot_one(*dn[3:])
                else:
                    Rn = _rot_one(*[dn[3 + i] if am[i] else pose[3 + i] for i in range(3)])
                ff = _log_rel(Rn, Rt)
            v = (
                [kappa * e for e in er]
                if ff is None
                else [kappa * e + f for e, f in zip(er, ff, strict=True)]
            )
            wa = self.wa
            if C is None:
                ang_err = math.sqrt(er[0] * er[0] + er[1] * er[1] + er[2] * er[2])
                b += [wa * v[0], wa * v[1], wa * v[2]]
                ew += [wa * er[0], wa * er[1], wa * er[2]]
                rows = [[wa * c for c in row] for row in E] if E is not None else None
            else:
                ce = [r[0] * er[0] + r[1] * er[1] + r[2] * er[2] for r in C]
                ang_err = math.sqrt(sum(c * c for c in ce))
                ew += [wa * c for c in ce]
                b += [wa * (r[0] * v[0] + r[1] * v[1] + r[2] * v[2]) for r in C]
                if E is not None:  # (C E) J_rpy
                    rows = [
                        [wa * (r[0] * E[0][j] + r[1] * E[1][j] + r[2] * E[2][j]) for j in range(3)]
                        for r in C
                    ]
                else:
                    rows = [[wa * c for c in r] for r in C]
            if E is not None:
                np.dot(np.array(rows), Jr, out=A[np_:])
            elif C is None:
                np.multiply(Jw, wa, out=A[np_:])
            else:
                np.dot(np.array(rows), Jw, out=A[np_:])
        self.ew = ew
        return A, b, pose, pos_err, ang_err


def _rpy_one(R: list[float]) -> tuple[float, float, float]:
    """ZYX angles of nine floats (as :func:`kinlearn.geometry.rotations.rpy_from_matrix`)."""
    return (
        math.atan2(R[7], R[8]),
        math.atan2(-R[6], math.hypot(R[0], R[3])),
        math.atan2(R[3], R[0]),
    )


class _StepSolver:
    """The QP of one configuration (module docstring): LAPACK for the unconstrained
    minimiser ``g + A⁺_λ (b − A g)``, DAQP when a bound is active."""

    def __init__(self, settings: IKSettings, scale: float, m: int, n: int) -> None:
        s = settings
        self.eps2 = (s.singular_value * scale) ** 2
        self.lam0 = (s.damping * scale) ** 2
        self.lam1 = (s.max_damping * scale) ** 2
        self.eps_I = self.eps2 * np.eye(m)
        self.lam0_I = self.lam0 * np.eye(m)
        self.m, self.n = m, n
        self.ramped = False  # the last step needed the damping ramp
        self.always_daqp = False  # benchmarks: solve every step's QP by DAQP

    def damping(self, M: np.ndarray) -> float:
        """``λ²`` from ``M = AAᵀ``: one Cholesky of ``M − ε²I`` decides whether
        ``σ²_min < ε²``; only then are the eigenvalues needed."""
        if not self.ramped and dpotrf(M - self.eps_I, clean=0)[1] == 0:
            return self.lam0
        s2 = float(np.linalg.eigvalsh(M)[0])
        ramp = min(max(1.0 - max(s2, 0.0) / self.eps2, 0.0), 1.0)
        self.ramped = ramp > 0.0
        return self.lam0 + self.lam1 * ramp

    def solve(self, A, b, g, lo, hi, transport=None):
        """``argmin ½‖Ax − b‖² + ½λ²‖x − g‖²`` within ``[lo, hi]`` (lists). Returns
        ``(x, DAQP used, P_N·transport or None)``."""
        M = np.dot(A, A.T)
        lam2 = self.damping(M)
        if lam2 == self.lam0:
            np.add(M, self.lam0_I, out=M)
        else:
            M.flat[:: self.m + 1] += lam2
        if g is None:
            _, y, info = dposv(M, b)
            if info != 0:
                y = np.linalg.lstsq(M, b, rcond=None)[0]
            x = np.dot(A.T, y)
            Nt = None
        else:
            k = 2 if transport is None else 3
            rhs = np.empty((k, self.m))  # columns [b, A g, A t], Fortran order for LAPACK
            rhs[0] = b
            np.dot(A, g, out=rhs[1])
            if transport is not None:
                np.dot(A, transport, out=rhs[2])
            _, y, info = dposv(M, rhs.T)
            if info != 0:
                y = np.linalg.lstsq(M, rhs.T, rcond=None)[0]
            Aty = np.dot(A.T, y)  # (n, k)
            x = Aty[:, 0] + g - Aty[:, 1]  # A⁺b + P_N g
            Nt = None if transport is None else transport - Aty[:, 2]
        xs = x.tolist()
        if not self.always_daqp and all(a <= v <= c for a, v, c in zip(lo, xs, hi, strict=True)):
            return x, False, Nt
        H = np.dot(A.T, A)
        H.flat[:: self.n + 1] += lam2
        f = -np.dot(A.T, b)
        if g is not None:
            f -= lam2 * g
        return solve_box_qp(H, f, np.array(lo, dtype=float), np.array(hi, dtype=float)), True, Nt


# -- path tracking ---------------------------------------------------------------------------------


@dataclass
class QPTrack(TrackingResult):
    """A path tracked on the model, per IK step, with what the QP saw (model space)."""

    position_error: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,) m
    angle_error: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,) rad
    solver_steps: int = 0  # steps in which a bound was active (DAQP solved the QP)
    margin: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (M,) worst joint
    complete: bool = True  # False: stopped early (pruned by the planner)

    def summary(self) -> dict:
        return {
            "steps": int(self.times.size - 1),
            "max_position_error_mm": float(np.max(self.position_error) * 1e3),
            "max_angle_error_deg": float(np.degrees(np.max(self.angle_error))),
            "bound_active_steps": int(self.solver_steps),
            "min_limit_margin": float(np.min(self.margin)) if self.margin.size else None,
            "complete": self.complete,
        }


class QPTracker:
    """Path tracking on the model, one QP per IK step (see the module docstring).

    ``limits``: the IK's box (the joint limits, or the training range within them) and the
    rate limits; the box is narrowed by ``limit_margin``. :meth:`step` is one step of one
    configuration; :meth:`track` a whole path from one start; :meth:`track_many` the same
    path from several starts (the planner's use).
    """

    def __init__(
        self, model: PoseModel, *, limits: JointLimits, settings: QPSettings | None = None
    ) -> None:
        self.model = model
        self.settings = settings or QPSettings()
        as_array = lambda a: None if a is None else np.asarray(a, dtype=float)  # noqa: E731
        self.limits = JointLimits(
            as_array(limits.lower), as_array(limits.upper), as_array(limits.velocity),
            as_array(limits.acceleration), as_array(limits.jerk),
        ).inset(self.settings.limit_margin)  # fmt: skip
        self.n = self.limits.lower.size

    def prepare(self, mask: np.ndarray, h: float, scale: float, drift: float = 0.0) -> _Stepper:
        """A stepper for one mask, IK step ``h``, length scale ``scale`` and self-motion
        ``drift`` (a fraction of the velocity limits; 0: none)."""
        return _Stepper(self, np.asarray(mask, dtype=bool), h, scale, drift)

    def track(self, path, theta0: np.ndarray, *, dt: float) -> QPTrack:
        """Track ``path`` (a :class:`~kinlearn.execute.tasks.DesiredPath`) from ``θ0``."""
        return self.track_many(path, np.asarray(theta0, dtype=float)[None], dt=dt)[0]

    def track_many(
        self,
        path,
        starts: np.ndarray,
        *,
        dt: float,
        drifts=None,
        prune: tuple[float, float] | None = None,
    ) -> list[QPTrack]:
        """Track ``path`` from each row of ``starts (B, n)``, all in step; ``drifts (B,)``:
        each track's self-motion rate (see :meth:`prepare`; default none).

        ``prune = (position, angle)``: once some track is still within these errors, a track
        that has left them stops there (``complete = False``): it can no longer be chosen by
        :func:`kinlearn.execute.ik_plan.plan_path`, whatever its margins.
        """
        data = _PathData(path, dt)
        starts = np.atleast_2d(np.asarray(starts, dtype=float))
        drifts = np.zeros(len(starts)) if drifts is None else np.asarray(drifts, dtype=float)
        runs = [
            _Run(self.prepare(data.mask, data.h, length_scale(self.model, th0), c), data, th0)
            for th0, c in zip(starts, drifts, strict=True)
        ]
        alive = list(range(len(runs)))
        rows = runs[0].stepper.rows if runs else None
        for k in range(data.steps):
            if len(alive) > 1:  # the model once for every track (its batched evaluation)
                frames = rows.frames(np.stack([runs[i].theta[k] for i in alive]))
                for i, fr in zip(alive, frames, strict=True):
                    runs[i].advance(k, fr)
            else:
                for i in alive:
                    runs[i].advance(k)
            if prune is not None and len(alive) > 1:
                within = [i for i in alive if runs[i].within(*prune)]
                if within and len(within) < len(alive):
                    alive = within
        return [self._result(r.finish(complete=i in alive), data) for i, r in enumerate(runs)]

    def repair(
        self,
        path,
        track: QPTrack,
        *,
        dt: float,
        tolerance: tuple[float, float],
        drifts=(-0.15, 0.15, -0.3, 0.3),
        back: float = 1.0,
        attempts: int = 6,
    ) -> tuple[QPTrack, list[tuple[float, float]]]:
        """Track the rest of ``path`` again where ``track`` left the ``tolerance``: from
        ``back`` s before that point, with each self-motion rate of ``drifts``; the one that
        gets furthest is kept and, if it fails later, repaired in turn (up to ``attempts``
        times, while each gets further). Returns the track and its ``(from t, drift)`` changes.
        """
        data = _PathData(path, dt)
        back_steps = max(1, int(round(back / data.h)))
        scale = length_scale(self.model, track.theta[0])
        best, changes = track, []
        for _ in range(attempts):
            fail = _first_bad(best, tolerance)
            if fail is None:
                break
            k0 = max(0, fail - back_steps)
            tried = []
            for c in drifts:
                r = _Run.resume(self.prepare(data.mask, data.h, scale, c), data, best, k0)
                for k in range(k0, data.steps):
                    r.advance(k)
                    if not r.within(*tolerance):
                        break
                tried.append((r.k, c, r))
            k_best, c, r = max(tried, key=lambda item: item[0])
            if k_best <= fail:
                break  # no self-motion got further
            for k in range(r.k, data.steps):  # finish it (its errors then tell)
                r.advance(k)
            best = self._result(r.finish(), data)
            changes.append((float(data.times[k0]), float(c)))
        return best, changes

    def _result(self, t: QPTrack, data: _PathData) -> QPTrack:
        if data.gimbal is not None:
            t.gimbal_desired = data.gimbal
            t.gimbal_predicted = np.flatnonzero(
                gimbal_lock(t.predicted[:, 3:], within_deg=self.settings.gimbal_deg)
            )
        return t


def _first_bad(track: QPTrack, tolerance: tuple[float, float]) -> int | None:
    """The first IK step whose error leaves ``tolerance``, or None."""
    bad = (track.position_error > tolerance[0]) | (track.angle_error > tolerance[1])
    if bad.any():
        return int(np.argmax(bad))
    return None if track.complete else track.times.size - 1


class _PathData:
    """What every track of one path shares: the IK grid, the desired poses (as lists), the
    desired rotations and their increments (full orientation masks)."""

    def __init__(self, path, dt: float) -> None:
        self.steps = max(1, int(np.ceil(path.duration / dt - 1e-9)))
        self.times = np.linspace(0.0, path.duration, self.steps + 1)
        self.h = float(self.times[1] - self.times[0])
        self.desired = path.pose_at(self.times)
        self.mask = np.asarray(path.mask, dtype=bool)
        self.dl = self.desired.tolist()
        self.Rl = self.fl = None
        if self.mask[3:].all():
            Rd = matrix_from_rpy(self.desired[:, 3:])
            self.Rl = Rd.reshape(-1, 9).tolist()
            self.fl = so3.log(Rd[1:] @ np.swapaxes(Rd[:-1], -1, -2)).tolist()
        self.gimbal = None
        if self.mask[3:].any():
            self.gimbal = np.flatnonzero(gimbal_lock(path.poses[:, 3:], within_deg=5.0))


class _Stepper:
    """The steps of one tracked path: one mask, IK step ``h`` and length scale.

    Per-joint work (posture, bounds) is in Python floats: for 7 joints that is cheaper than
    a dozen numpy calls.
    """

    def __init__(
        self, tracker: QPTracker, mask: np.ndarray, h: float, scale: float, drift: float = 0.0
    ) -> None:
        s = tracker.settings
        lim = tracker.limits
        # self-motion at a constant rate: ``drift`` × the velocity limit of the most used joint,
        # along a null-space direction carried from step to step (projected by each step's P_N)
        self.drift = float(drift)
        self.v = None if lim.velocity is None else lim.velocity
        self.drift_step = self.drift * h
        self.drift_k0: int | None = None  # the step the drift began (it fades in from there)
        self.drift_from = 0.0  # × h: the rate it fades from (a search's change of rate)
        self.ndir = None
        self.curvature = s.curvature
        self.pred = None
        self.model = tracker.model
        self.settings = s
        self.limits = lim
        self.h = h
        self.scale = scale
        self.mask = mask
        self.w = row_weights(mask, s.angle_weight * scale)
        self.rows = _Rows(tracker.model, mask, self.w, tracker.n)
        self.solver = _StepSolver(s, scale, self.rows.m, tracker.n)
        self.kappa = min(s.gain * h, 1.0)
        self.posture = s.posture_gain > 0 or s.singularity_gain > 0
        self.sing = None
        self.k = 0
        # per joint, as floats
        self.lower, self.upper = lim.lower.tolist(), lim.upper.tolist()
        self.mid, self.half = lim.mid.tolist(), lim.half.tolist()
        self.pk = [-s.posture_gain * h * v for v in self.half]  # posture: g = pk·φ'(u)
        self.quiet_lo = [m - s.posture_start * v for m, v in zip(self.mid, self.half, strict=True)]
        self.quiet_hi = [m + s.posture_start * v for m, v in zip(self.mid, self.half, strict=True)]
        self.u0 = s.posture_start
        f = s.limit_fraction
        self.vh = None if lim.velocity is None else [f * h * v for v in lim.velocity.tolist()]
        self.ah2 = (
            None if lim.acceleration is None else [f * h * h * a for a in lim.acceleration.tolist()]
        )
        self.jh3 = None if lim.jerk is None else [f * h**3 * j for j in lim.jerk.tolist()]
        self.window = max(1, int(round(s.jerk_window / h)))  # W: IK steps of the jerk window
        # the null-space motion stays within posture_speed of the smallest velocity limit
        self.cap = None if self.vh is None else s.posture_speed / f * min(self.vh)
        # beyond this distance to a limit the braking room exceeds the velocity bound
        n = len(self.lower)
        self.far = [math.inf] * n
        if self.ah2 is not None and self.vh is not None:
            self.far = [v * v / (2.0 * a) + v for v, a in zip(self.vh, self.ah2, strict=True)]
        self.per_joint = None  # every limit known: the constants of the fast bounds
        if self.vh is not None and self.ah2 is not None and self.jh3 is not None:
            W = self.window
            self.per_joint = [
                (lw, up, vh, ah2, ah2 * ah2, 2.0 * ah2, jh3, 1.0 / (2.0 * jh3), far, W * jh3)
                for lw, up, vh, ah2, jh3, far in zip(
                    self.lower, self.upper, self.vh, self.ah2, self.jh3, self.far, strict=True
                )
            ]

    def _posture_step(self, theta: np.ndarray, th: list[float]):
        s = self.settings
        if s.singularity_gain == 0 and all(
            a < t < c for a, t, c in zip(self.quiet_lo, th, self.quiet_hi, strict=True)
        ):
            return None  # no joint beyond posture_start: the minimum-norm step
        if s.posture_gain > 0:
            g = []
            u0 = self.u0
            r0 = 1.0 / (1.0 - u0)
            for t, m, hf, k in zip(th, self.mid, self.half, self.pk, strict=True):
                u = (t - m) / hf
                a = u if u >= 0.0 else -u
                if a <= u0:
                    g.append(0.0)
                    continue
                a = 0.999 if a > 0.999 else a
                q = (a - u0) * r0
                g.append((k if u > 0 else -k) * q * q / (1.0 - a))
        else:
            g = [0.0] * len(th)
        if s.singularity_gain > 0:
            if self.sing is None or self.k % max(1, s.singularity_every) == 0:
                self.sing = (
                    self.h * s.singularity_gain * singularity_gradient(
                        self.model, theta[None], self.mask, self.w, self.scale,
                        s.singularity_floor,
                    )[0]
                ).tolist()  # fmt: skip
            g = [a + b for a, b in zip(g, self.sing, strict=True)]
        norm = math.sqrt(sum(v * v for v in g))
        if norm == 0.0:
            return None  # no joint near a limit: the minimum-norm step
        if self.cap is not None and norm > self.cap:
            g = [v * (self.cap / norm) for v in g]
        if s.from_rest and self.k * self.h < s.posture_ramp:
            f = _fade(self.k * self.h, s)
            g = [v * f for v in g]
        return np.array(g)

    def _bounds(self, th: list[float], prev, prev2, accw=None):
        """``(l, u)`` per joint (module docstring), as lists; ``prev``, ``prev2``: the last two
        steps, ``accw``: the step-to-step change ``W`` steps back (the jerk window)."""
        if prev2 is None or accw is None or self.per_joint is None:
            return self._bounds_any(th, prev, prev2, accw)
        lo, hi = [], []
        sqrt = math.sqrt
        for t, (lw, up, vh, ah2, q, two, _, inv2j, far, jw), p1, p2, aw in zip(
            th, self.per_joint, prev, prev2, accw, strict=True
        ):
            l, u = lw - t, up - t
            if 0.0 < u < far:
                v = sqrt(q + two * u) - ah2
                u = v if v < u else u
            if -far < l < 0.0:
                v = ah2 - sqrt(q - two * l)
                l = v if v > l else l
            l = -vh if l < -vh else vh if l > vh else l
            u = -vh if u < -vh else vh if u > vh else u
            if l > u:
                l = u
            a, b = p1 - ah2, p1 + ah2
            l, u = (l if a < l else u if a > u else a), (l if b < l else u if b > u else b)
            acc = p1 - p2  # accelerating: the jerk-limited ramp-down still adds A²/2J
            if acc > 0.0:
                c = vh - acc * acc * inv2j
                u = l if c < l else u if c > u else c
            else:
                c = acc * acc * inv2j - vh
                l = l if c < l else u if c > u else c
            c = p1 + aw
            a, b = c - jw, c + jw
            l, u = (l if a < l else u if a > u else a), (l if b < l else u if b > u else b)
            lo.append(l)
            hi.append(u)
        return lo, hi

    def _bounds_any(self, th: list[float], prev, prev2, accw=None):
        """:meth:`_bounds` when a rate limit or the last steps are missing."""
        lo, hi = [], []
        vh_all, ah2_all, jh3_all = self.vh, self.ah2, self.jh3
        for j, t in enumerate(th):
            l, u = self.lower[j] - t, self.upper[j] - t
            if ah2_all is not None:
                ah2, far = ah2_all[j], self.far[j]
                if 0.0 < u < far:
                    u = min(u, math.sqrt(ah2 * ah2 + 2.0 * ah2 * u) - ah2)
                if -far < l < 0.0:
                    l = max(l, ah2 - math.sqrt(ah2 * ah2 - 2.0 * ah2 * l))
            if vh_all is not None:
                vh = vh_all[j]
                l = -vh if l < -vh else vh if l > vh else l
                u = -vh if u < -vh else vh if u > vh else u
            if l > u:
                l = u
            if prev is not None and ah2_all is not None:
                a, b = prev[j] - ah2_all[j], prev[j] + ah2_all[j]
                a = l if a < l else u if a > u else a
                b = l if b < l else u if b > u else b
                l, u = a, b
                if prev2 is not None and jh3_all is not None and vh_all is not None:
                    # ramping the acceleration A to 0 at the jerk limit J still adds A²/2J
                    acc = prev[j] - prev2[j]
                    room = acc * acc / (2.0 * jh3_all[j])
                    if acc > 0.0:
                        c = vh_all[j] - room
                        u = l if c < l else u if c > u else c
                    else:
                        c = room - vh_all[j]
                        l = l if c < l else u if c > u else c
                if accw is not None and jh3_all is not None:
                    c = prev[j] + accw[j]
                    a, b = c - self.window * jh3_all[j], c + self.window * jh3_all[j]
                    a = l if a < l else u if a > u else a
                    b = l if b < l else u if b > u else b
                    l, u = a, b
            lo.append(l)
            hi.append(u)
        return lo, hi

    def step(
        self, theta, desired, desired_next, previous=None, Rd=None, ff_rot=None, previous2=None,
        frame=None, accw=None,
    ):  # fmt: skip
        """``(Δθ, pose, position error, angle error, DAQP used)`` of one IK step;
        ``desired``, ``desired_next``, ``previous`` and ``previous2`` (the last two steps) and
        ``accw`` (the change between the steps ``W`` and ``W + 1`` back) as lists."""
        A, b, pose, pe, ae = self.rows.build(
            theta, desired, desired_next, self.kappa, Rd, ff_rot, frame
        )
        th = theta.tolist()
        if self.curvature:
            ew = self.rows.ew
            b_lin = b
            if self.pred is not None:  # the last step's second-order residual, once more
                b = [bi - (pi - ei) for bi, pi, ei in zip(b, self.pred, ew, strict=True)]
        b = np.array(b)
        g = self._posture_step(theta, th) if self.posture else None
        self.k += 1
        lo, hi = self._bounds(th, previous, previous2, accw)
        if self.drift or self.drift_from:
            t = self._drift_direction(theta) if self.ndir is None else self.ndir
            if self.drift_k0 is None:
                self.drift_k0 = self.k - 1
            f = _fade((self.k - 1 - self.drift_k0) * self.h, self.settings)
            c = self.drift_from + (self.drift_step - self.drift_from) * f
            g = c * t if g is None else g + c * t
            x, used, Nt = self.solver.solve(A, b, g, lo, hi, transport=t)
            den = np.abs(Nt) / self.v if self.v is not None else np.abs(Nt)
            big = float(np.max(den))
            if big > 0.0:
                self.ndir = Nt / big
        else:
            x, used, _ = self.solver.solve(A, b, g, lo, hi)
        if self.curvature:  # the error the linear model predicts after this step
            q = 1.0 - self.kappa
            ax = np.dot(A, x).tolist()
            self.pred = [bl + q * e - a for bl, e, a in zip(b_lin, ew, ax, strict=True)]
        return x, pose, pe, ae, used

    def _drift_direction(self, theta: np.ndarray) -> np.ndarray:
        """The first drift direction: towards the middle of the box (projected into the null
        space by the first solve), or all ones at the middle."""
        u = (self.limits.mid - theta) / self.limits.half
        return u if float(np.max(np.abs(u))) > 1e-6 else np.ones_like(theta)


def _fade(t: float, s: QPSettings) -> float:
    """The quintic fade-in ``10r³ − 15r⁴ + 6r⁵`` of ``r = t/posture_ramp`` (1 beyond it)."""
    if s.posture_ramp <= 0 or t >= s.posture_ramp:
        return 1.0
    r = t / s.posture_ramp
    return r * r * r * (10.0 + r * (6.0 * r - 15.0))


class _Run:
    """One track in progress: its arrays and the state carried from step to step."""

    def __init__(self, stepper: _Stepper, data: _PathData, theta0) -> None:
        self.stepper = stepper
        self.data = data
        n = theta0.size
        self.theta = np.empty((data.steps + 1, n))
        self.pose = np.empty((data.steps + 1, 6))
        self.pe = np.empty(data.steps + 1)
        self.ae = np.empty(data.steps + 1)
        self.theta[0] = theta0
        self.dl, self.Rl, self.fl = data.dl, data.Rl, data.fl
        self.used = 0
        self.prev = self.prev2 = None
        self.hist: deque = deque(maxlen=stepper.window + 1)  # the last W + 1 steps
        if stepper.settings.from_rest:  # the acceleration and jerk bounds from the first step
            self.prev, self.prev2 = [0.0] * n, [0.0] * n
            self.hist.extend([[0.0] * n] * self.hist.maxlen)
        self.k = 0  # steps done
        self.worst = (0.0, 0.0)

    @classmethod
    def resume(cls, stepper: _Stepper, data: _PathData, track: QPTrack, k: int) -> _Run:
        """A run that repeats ``track`` up to step ``k`` and goes on from there."""
        r = cls(stepper, data, track.theta[0])
        r.theta[: k + 1] = track.theta[: k + 1]
        r.pose[:k], r.pe[:k], r.ae[:k] = (
            track.predicted[:k],
            track.position_error[:k],
            track.angle_error[:k],
        )
        r.prev = (track.theta[k] - track.theta[k - 1]).tolist() if k > 0 else None
        r.prev2 = (track.theta[k - 1] - track.theta[k - 2]).tolist() if k > 1 else None
        steps = np.diff(track.theta[max(0, k - r.hist.maxlen) : k + 1], axis=0)
        r.hist.extend(steps.tolist())
        r.k = k
        stepper.k = k  # the posture's fade-in from rest is over (as in the track resumed)
        if k > 0:
            r.worst = (float(np.max(r.pe[:k])), float(np.max(r.ae[:k])))
        r.used = track.solver_steps  # an upper bound: the steps of the part repeated and after
        return r

    def fork(self, drift: float) -> _Run:
        """A copy of this run that goes on with the self-motion rate ``drift`` (fraction of
        the velocity limits), faded in from the current rate along the carried direction."""
        sp = copy.copy(self.stepper)
        sp.solver = copy.copy(sp.solver)
        f = 0.0 if sp.drift_k0 is None else _fade((sp.k - 1 - sp.drift_k0) * sp.h, sp.settings)
        sp.drift_from = sp.drift_from + (sp.drift_step - sp.drift_from) * f  # the current rate
        sp.drift = float(drift)
        sp.drift_step = sp.drift * sp.h
        sp.drift_k0 = None
        r = copy.copy(self)
        r.stepper = sp
        r.theta, r.pose, r.pe, r.ae = (a.copy() for a in (self.theta, self.pose, self.pe, self.ae))
        r.hist = deque(self.hist, maxlen=self.hist.maxlen)
        return r

    def advance(self, k: int, frame=None) -> None:
        th = self.theta
        hist = self.hist
        accw = None
        if len(hist) == hist.maxlen:
            accw = [a - b for a, b in zip(hist[1], hist[0], strict=True)]
        x, self.pose[k], pe, ae, u = self.stepper.step(
            th[k], self.dl[k], self.dl[k + 1], self.prev,
            None if self.Rl is None else self.Rl[k], None if self.fl is None else self.fl[k],
            self.prev2, frame, accw,
        )  # fmt: skip
        self.pe[k], self.ae[k] = pe, ae
        np.add(th[k], x, out=th[k + 1])
        self.used += u
        self.prev2 = self.prev
        self.prev = x.tolist()
        hist.append(self.prev)
        self.k = k + 1
        if pe > self.worst[0] or ae > self.worst[1]:
            self.worst = (max(pe, self.worst[0]), max(ae, self.worst[1]))

    def within(self, position: float, angle: float) -> bool:
        return self.worst[0] <= position and self.worst[1] <= angle

    def finish(self, complete: bool = True) -> QPTrack:
        sp = self.stepper
        k = self.k
        data = self.data
        theta, pose, pe, ae = (
            self.theta[: k + 1],
            self.pose[: k + 1],
            self.pe[: k + 1],
            self.ae[: k + 1],
        )
        last = task_rows(
            sp.model, theta[-1:], data.desired[k : k + 1], None, sp.mask, 0.0, sp.w, jacobian=False
        )
        pose[-1], pe[-1], ae[-1] = last.pose[0], last.position_error[0], last.angle_error[0]
        if not np.all(np.isfinite(theta)):
            raise IKError("path tracking diverged (non-finite joint values)")
        err = data.desired[: k + 1] - pose
        err[:, 3:] = wrap_angle(err[:, 3:])
        return QPTrack(
            times=data.times[: k + 1],
            theta=theta,
            predicted=pose,
            error=err,
            limit_steps=self.used,
            position_error=pe,
            angle_error=ae,
            solver_steps=self.used,
            margin=sp.limits.margin(theta).min(axis=1),
            complete=complete and k == data.steps,
        )


# -- regulation ---------------------------------------------------------------------------------


class QPRegulator:
    """Batched regulation with the step QP (module docstring). It has the interface of
    :class:`kinlearn.execute.ik.Regulator`, so :func:`kinlearn.execute.ik.solve_within` runs
    it too."""

    def __init__(
        self,
        model: PoseModel,
        *,
        lower: np.ndarray,
        upper: np.ndarray,
        settings: IKSettings | None = None,
    ) -> None:
        self.model = model
        s = settings or QPSettings()
        self.settings = s if isinstance(s, QPSettings) else QPSettings(**s.__dict__)
        self.limits = JointLimits(*self.settings.limit_box(lower, upper))

    @property
    def lower(self) -> np.ndarray:  # the box less the margin, as Regulator's
        return self.limits.lower

    @property
    def upper(self) -> np.ndarray:
        return self.limits.upper

    def solve(self, targets: np.ndarray, mask: np.ndarray, theta0: np.ndarray) -> RegulationResult:
        """All ``targets (N, 6)`` from ``theta0`` (one start for all, or one row each)."""
        s = self.settings
        lim = self.limits
        targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
        mask = np.asarray(mask, dtype=bool)
        theta0 = np.clip(np.asarray(theta0, dtype=np.float64), lim.lower, lim.upper)
        scale = length_scale(self.model, theta0 if theta0.ndim == 1 else theta0[0])
        w = row_weights(mask, s.angle_weight * scale)
        N, n = targets.shape[0], lim.lower.size
        theta = np.tile(theta0, (N, 1)) if theta0.ndim == 1 else theta0.copy()
        lm = np.full(N, (0.01 * scale) ** 2)
        lm_max, lm_min = (10.0 * scale) ** 2, (s.damping * scale) ** 2
        tol = s.tolerance * scale
        err = np.linalg.norm(
            task_rows(self.model, theta, targets, None, mask, 1.0, w, jacobian=False).b, axis=1
        )
        best = err.copy()
        since = np.zeros(N, dtype=int)
        active = err >= tol
        iterations = 0
        eye = np.eye(n)
        for iterations in range(1, s.max_iterations + 1):  # noqa: B007 (reported below)
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            th = theta[idx]
            t = task_rows(self.model, th, targets[idx], None, mask, 1.0, w)
            A, At = t.A, np.swapaxes(t.A, -1, -2)
            Atb = np.einsum("...ij,...j->...i", At, t.b)
            H = At @ A
            g = s.regulation_posture * posture_flow(th, lim, 1.0, s.posture_start)
            if s.regulation_posture > 0:  # projected with λ0: the null space of A
                M = A @ At + lm_min * np.eye(A.shape[-2])
                Ag = np.einsum("...ij,...j->...i", A, g)
                g = g - np.einsum("...ij,...j->...i", At, np.linalg.solve(M, Ag[..., None])[..., 0])
            lam = lm[idx]
            H = H + lam[:, None, None] * eye
            f = -Atb - lam[:, None] * g
            lo = np.maximum(lim.lower - th, -s.max_step)
            hi = np.minimum(lim.upper - th, s.max_step)
            x, _ = solve_rows(H, f, lo, hi)
            trial = np.clip(th + x, lim.lower, lim.upper)  # rounding only: x is within
            tt = task_rows(self.model, trial, targets[idx], None, mask, 1.0, w, jacobian=False)
            n_trial = np.linalg.norm(tt.b, axis=1)
            ok = n_trial < err[idx]
            theta[idx[ok]] = trial[ok]
            err[idx[ok]] = n_trial[ok]
            lm[idx] = np.where(ok, np.maximum(lam / 3.0, lm_min), lam * 4.0)
            better = err[idx] < 0.99 * best[idx]
            best[idx] = np.where(better, err[idx], best[idx])
            since[idx] = np.where(better, 0, since[idx] + 1)
            stop = (err[idx] < tol) | (lm[idx] > lm_max) | (since[idx] > s.stall_iterations)
            active[idx[stop]] = False
        P = self.model.pose(theta)
        pos = position_error(targets, P, mask[:3])
        ang = masked_angle_error(targets[:, 3:], P[:, 3:], mask[3:])
        converged = err < max(s.tolerance, 1e-6) * scale
        return RegulationResult(theta, P, pos, ang, iterations, converged)


def solve_rows(H, f, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """The box QP of every row of a batch: the unconstrained minimiser where it is inside
    the bounds, DAQP where a bound is active. Returns ``(x (B, n), DAQP used (B,))``."""
    x = np.linalg.solve(H, -f[..., None])[..., 0]
    out = np.any((x < lo) | (x > hi), axis=-1)
    for i in np.flatnonzero(out):
        x[i] = solve_box_qp(H[i], f[i], lo[i], hi[i])
    return x, out
