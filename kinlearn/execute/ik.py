"""Inverse kinematics on a :class:`~kinlearn.model.pose_model.PoseModel` (the learned one).

Nothing here touches a simulator: the IK sees only the model's pose ``P̂(θ)`` and
its 6×n Jacobian ``Ĵ(θ)`` (eq. 6), so the commands it makes are open loop with
respect to the robot.

**Path tracking** (velocity level, the paper's section II-D), at step ``dt``::

    θ_{k+1} = θ_k + dt · Ĵ⁺ (Ṗ_d,k + K · (P_d(t_k) − P̂(θ_k)))

with ``Ṗ_d,k = (P_d(t_{k+1}) − P_d(t_k)) / dt`` (angles differenced on the circle).
``K = 0`` is the paper's scheme; ``K > 0`` (default) feeds back the error of the
*model's own* prediction, which removes the integration drift and is still open
loop for the robot. ``K·dt`` is capped at 1 (a full Newton step).

**Regulation** (eq. 1): ``θ* = argmin ½‖W (P_d − P̂(θ))‖²`` from home, by damped
Gauss-Newton (Levenberg-Marquardt) iterations, for a whole batch of targets at once.

Details shared by both:

- Errors on roll, pitch and yaw are wrapped to (−π, π]: never raw differences across ±π.
- Only the controlled components (the path's mask) enter; angle rows are weighted
  by ``angle_weight·ℓ`` (m per rad) so that metres and radians are comparable, ℓ
  the model's length scale (:func:`length_scale`); damping thresholds scale with ℓ too.
- ``Ĵ⁺`` is the damped least-squares inverse ``Ĵᵀ(ĴĴᵀ + λ²I)⁻¹`` with
  ``λ² = λ0² + λ1²·(1 − σ²_min/ε²)`` when the smallest singular value ``σ_min < ε``
  (Nakamura–Maciejewski): the step stays bounded near singularities, including the
  RPY map's gimbal lock at pitch ±90° (``det E = cos β``), where the RPY rows blow up.
- Joint limits: a step that would leave ``[lower + margin, upper − margin]``
  puts the offending joints on their bound and re-solves the task with the rest
  (a saturation-in-the-null-space step); regulation clips and bounds each step.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from kinlearn.geometry.rotations import wrap_angle
from kinlearn.model.pose_model import PoseModel

try:  # LAPACK without numpy.linalg's per-call overhead (≈ 1 µs instead of 4–7 µs for 6 × 6)
    from scipy.linalg.lapack import dposv, dpotrf, dsyev
except ImportError:  # pragma: no cover - scipy is installed with kinlearn's dependencies
    dposv = dpotrf = dsyev = None

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IKSettings:
    """Tuning of the IK (all have working defaults)."""

    gain: float = 100.0  # K, 1/s: feedback on the model's own pose error; 0 = the paper
    # The next four are relative to the model's length scale ℓ (see ``length_scale``),
    # so one setting fits a 1.6 m arm and an 80 mm soft robot.
    damping: float = 2e-4  # λ0/ℓ, always-on damping
    max_damping: float = 0.1  # λ1/ℓ, added as σ_min → 0
    singular_value: float = 0.04  # ε/ℓ: σ_min below which the damping grows
    angle_weight: float = 0.6  # ℓ per rad for the angle rows
    limit_margin: float = 0.01  # kept from the position limits (control units)
    gimbal_deg: float = 5.0  # |pitch| within this of 90° counts as gimbal lock
    max_iterations: int = 400  # regulation
    stall_iterations: int = 30  # regulation: stop a target whose error stopped improving
    max_step: float = 0.5  # regulation: largest change of one control per iteration
    tolerance: float = 1e-7  # regulation: stop when the weighted error is below (m)

    def limit_box(self, lower, upper) -> tuple[np.ndarray, np.ndarray]:
        """The joint range the IK may use: the limits less ``limit_margin`` (at most a tenth
        of each half range, so a narrow training range never inverts the box)."""
        lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
        m = np.minimum(self.limit_margin, 0.1 * (upper - lower) / 2)
        return lower + m, upper - m


def pose_error(desired: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """``desired − predicted`` with the three angles wrapped to (−π, π]."""
    e = np.asarray(desired, dtype=np.float64) - np.asarray(predicted, dtype=np.float64)
    e[..., 3:] = wrap_angle(e[..., 3:])
    return e


def gimbal_lock(rpy: np.ndarray, *, within_deg: float = 5.0) -> np.ndarray:
    """True where pitch is within ``within_deg`` of ±90° (RPY singular there)."""
    pitch = np.asarray(rpy, dtype=np.float64)[..., 1]
    return np.abs(pitch) > np.radians(90.0 - within_deg)


def row_weights(mask: np.ndarray, angle_weight: float) -> np.ndarray:
    """Weights of the controlled rows, in the order of ``COMPONENTS``."""
    w = np.array([1.0, 1.0, 1.0, angle_weight, angle_weight, angle_weight])
    return w[np.asarray(mask, dtype=bool)]


def length_scale(model: PoseModel, theta: np.ndarray) -> float:
    """ℓ: median norm of the position Jacobian's columns at ``theta`` (m per control unit).

    About the distance from the joints to the tip for an arm (≈ 0.5 m for the iiwa14)
    and tens of mm for the soft robot; the damping and angle weights scale with it.
    """
    _, J = model.pose_and_jacobian(np.asarray(theta, dtype=np.float64))
    norms = np.linalg.norm(J[:3], axis=0)
    scale = float(np.median(norms))
    return scale if np.isfinite(scale) and scale > 0 else 1.0


def damped_pinv_solve(
    J: np.ndarray, e: np.ndarray, settings: IKSettings, *, scale: float = 1.0
) -> np.ndarray:
    """``Jᵀ(JJᵀ + λ²I)⁻¹ e`` for ``J (..., m, n)``, ``e (..., m)``, adaptive ``λ``."""
    if J.ndim == 2 and dposv is not None:
        return _dls_single(J, e, settings, scale)[0]
    return _dls_eigh(J, e, settings, scale)


def _inside(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    """``lower ≤ x ≤ upper`` everywhere (``tolist`` + ``all``: faster than ``.all()`` on 7)."""
    return all(((x <= upper) & (x >= lower)).tolist())


def _damping(s2_min, settings: IKSettings, scale: float):
    """``λ² = λ0² + λ1²·clip(1 − σ²_min/ε², 0, 1)`` (all relative to the length scale ℓ)."""
    eps2 = (settings.singular_value * scale) ** 2
    ramp = np.clip(1.0 - np.maximum(s2_min, 0.0) / eps2, 0.0, 1.0)
    return (settings.damping * scale) ** 2 + (settings.max_damping * scale) ** 2 * ramp


def _dls_eigh(J: np.ndarray, e: np.ndarray, settings: IKSettings, scale: float) -> np.ndarray:
    """The reference (and batched) way: one eigendecomposition ``JJᵀ = Q diag(σ²) Qᵀ``."""
    Jt = np.swapaxes(J, -1, -2)
    s2, Q = np.linalg.eigh(J @ Jt)
    lam2 = _damping(s2[..., 0], settings, scale)
    if J.ndim == 2:
        return Jt @ (Q @ ((Q.T @ e) / (np.maximum(s2, 0.0) + lam2)))
    c = (np.swapaxes(Q, -1, -2) @ e[..., None])[..., 0] / (np.maximum(s2, 0.0) + lam2[..., None])
    return (Jt @ (Q @ c[..., None]))[..., 0]


_DIAG_CACHE: dict[tuple[int, float, float], tuple[np.ndarray, np.ndarray]] = {}


def _dls_single(
    J: np.ndarray, e: np.ndarray, settings: IKSettings, scale: float, *, cholesky_first=True
) -> tuple[np.ndarray, bool]:
    """One ``J (m, n)``: the same ``λ`` and solve as :func:`_dls_eigh`, by Cholesky.

    ``σ²_min > ε²`` ⇔ ``JJᵀ − ε²I`` is positive definite, so one Cholesky factorisation
    decides whether the damping ramp is active; only then are the eigenvalues needed. The
    system ``(JJᵀ + λ²I) y = e`` is symmetric positive definite (``λ > 0``): Cholesky again.
    ``cholesky_first=False`` (the previous step needed the ramp) goes to the eigenvalues at
    once; the result is the same. Returns ``(Jᵀy, ramp active)``.
    """
    m = J.shape[0]
    eps2 = (settings.singular_value * scale) ** 2
    lam2 = (settings.damping * scale) ** 2
    key = (m, eps2, lam2)
    diag = _DIAG_CACHE.get(key)
    if diag is None:
        if len(_DIAG_CACHE) > 64:
            _DIAG_CACHE.clear()
        diag = _DIAG_CACHE[key] = (eps2 * np.eye(m), lam2 * np.eye(m))
    A = np.dot(J, J.T)
    ramp = 0.0
    if cholesky_first and dpotrf(A - diag[0], clean=0)[1] == 0:
        A += diag[1]  # σ²_min > ε²: the constant damping λ0
    else:
        w, _, info = dsyev(A, compute_v=0)
        if info != 0:
            return _dls_eigh(J, e, settings, scale), True
        ramp = min(max(1.0 - max(float(w[0]), 0.0) / eps2, 0.0), 1.0)  # as in _damping
        A.reshape(-1)[:: m + 1] += lam2 + (settings.max_damping * scale) ** 2 * ramp
    _, y, info = dposv(A, e)
    if info != 0:  # not positive definite after all (non-finite J): the reference path
        return _dls_eigh(J, e, settings, scale), True
    return np.dot(J.T, y), ramp > 0.0


def limit_aware_step(
    theta: np.ndarray,
    J: np.ndarray,
    v: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    settings: IKSettings,
    *,
    scale: float = 1.0,
) -> tuple[np.ndarray, bool]:
    """One DLS step ``Δθ ≈ J⁺v`` that keeps ``θ + Δθ`` in ``[lower, upper]``.

    Joints that would leave the box are set onto their bound and the remaining task
    ``v − J_fixed Δθ_fixed`` is re-solved with the other joints. Returns ``(Δθ, hit)``.
    """
    step = damped_pinv_solve(J, v, settings, scale=scale)
    new = theta + step
    if _inside(new, lower, upper):  # the usual case: no limit in the way
        return step, False
    return _saturate(theta, J, v, lower, upper, settings, scale)


def _saturate(theta, J, v, lower, upper, settings: IKSettings, scale: float):
    """The joints that would leave the box go onto their bound; the rest re-solve the task."""
    n = theta.shape[0]
    free = np.ones(n, dtype=bool)
    step = np.zeros(n)
    hit = False
    for _ in range(n):
        rest = v - J[:, ~free] @ step[~free]
        step[free] = damped_pinv_solve(J[:, free], rest, settings, scale=scale)
        new = theta + step
        over = free & ((new > upper) | (new < lower))
        if not over.any():
            break
        hit = True
        step[over] = np.clip(new, lower, upper)[over] - theta[over]
        free &= ~over
        if not free.any():
            break
    return step, hit


@dataclass
class TrackingResult:
    """Joint solution of a tracked path on the model (before any time scaling)."""

    times: np.ndarray  # (M,) s, IK steps, path time
    theta: np.ndarray  # (M, n)
    predicted: np.ndarray  # (M, 6) model pose P̂(θ_k)
    error: np.ndarray  # (M, 6) P_d(t_k) − P̂(θ_k), angles wrapped (model space)
    limit_steps: int = 0  # steps in which a joint was held on its limit margin
    gimbal_desired: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    gimbal_predicted: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))


@dataclass
class RegulationResult:
    theta: np.ndarray  # (N, n)
    predicted: np.ndarray  # (N, 6)
    position_error: np.ndarray  # (N,) m, over controlled position components (model space)
    angle_error: np.ndarray  # (N,) rad, largest controlled angle error (model space)
    iterations: int
    converged: np.ndarray  # (N,) bool: weighted error below tolerance
    solver: dict = field(default_factory=dict)  # how it was solved (metrics; may be empty)


class Regulator:
    """Batched regulation: every target solved from the same start, as one batch."""

    def __init__(
        self,
        model: PoseModel,
        *,
        lower: np.ndarray,
        upper: np.ndarray,
        settings: IKSettings | None = None,
    ) -> None:
        self.model = model
        self.settings = settings or IKSettings()
        self.lower, self.upper = self.settings.limit_box(lower, upper)

    def solve(self, targets: np.ndarray, mask: np.ndarray, theta0: np.ndarray) -> RegulationResult:
        """Levenberg–Marquardt on every target at once, from ``theta0`` (one start for all,
        or one row per target; ℓ is taken at the first).

        Per target: ``Δθ = Ĵᵀ(ĴĴᵀ + μI)⁻¹ W e``, bounded by ``max_step`` and the limits;
        accepted (μ ÷ 3) if the model's error falls, else rejected (μ × 4). A target stops
        when its error is below ``tolerance``, when μ has grown past any use, or when it has
        not improved by 1 % in ``stall_iterations`` iterations.
        """
        s = self.settings
        targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
        mask = np.asarray(mask, dtype=bool)
        theta0 = np.clip(np.asarray(theta0, dtype=np.float64), self.lower, self.upper)
        scale = length_scale(self.model, theta0 if theta0.ndim == 1 else theta0[0])
        w = row_weights(mask, s.angle_weight * scale)
        N = targets.shape[0]
        theta = np.tile(theta0, (N, 1)) if theta0.ndim == 1 else theta0.copy()
        mu = np.full(N, (0.01 * scale) ** 2)
        mu_max = (10.0 * scale) ** 2
        tol = s.tolerance * scale
        err = np.linalg.norm(pose_error(targets, self.model.pose(theta))[:, mask] * w, axis=1)
        best = err.copy()
        since = np.zeros(N, dtype=int)
        active = err >= tol
        iterations = 0
        for iterations in range(1, s.max_iterations + 1):  # noqa: B007 (reported below)
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            P, J = self.model.pose_and_jacobian(theta[idx])
            e = pose_error(targets[idx], P)[:, mask] * w
            Jw = J[:, mask, :] * w[None, :, None]
            step = self._bounded(_dls_fixed(Jw, e, mu[idx]))
            trial = np.clip(theta[idx] + step, self.lower, self.upper)
            e_trial = pose_error(targets[idx], self.model.pose(trial))[:, mask] * w
            n_trial = np.linalg.norm(e_trial, axis=1)
            ok = n_trial < err[idx]
            theta[idx[ok]] = trial[ok]
            err[idx[ok]] = n_trial[ok]
            mu[idx] = np.where(ok, np.maximum(mu[idx] / 3.0, (s.damping * scale) ** 2), mu[idx] * 4)
            better = err[idx] < 0.99 * best[idx]
            best[idx] = np.where(better, err[idx], best[idx])
            since[idx] = np.where(better, 0, since[idx] + 1)
            stop = (err[idx] < tol) | (mu[idx] > mu_max) | (since[idx] > s.stall_iterations)
            active[idx[stop]] = False
        P = self.model.pose(theta)
        e = pose_error(targets, P)
        pos_rows = mask[:3]
        ang_rows = mask[3:]
        pos_err = np.linalg.norm(e[:, :3][:, pos_rows], axis=1) if pos_rows.any() else np.zeros(N)
        ang_err = np.max(np.abs(e[:, 3:][:, ang_rows]), axis=1) if ang_rows.any() else np.zeros(N)
        converged = np.linalg.norm(e[:, mask] * w, axis=1) < max(s.tolerance, 1e-6) * scale
        return RegulationResult(theta, P, pos_err, ang_err, iterations, converged)

    def _bounded(self, step: np.ndarray) -> np.ndarray:
        """``step`` scaled per row so no joint moves more than ``max_step``."""
        big = np.max(np.abs(step), axis=1, keepdims=True)
        return step * np.minimum(1.0, self.settings.max_step / np.maximum(big, 1e-300))


def solve_within(
    model: PoseModel,
    targets: np.ndarray,
    mask: np.ndarray,
    theta0: np.ndarray,
    *,
    box: tuple[np.ndarray, np.ndarray],
    limits: tuple[np.ndarray, np.ndarray],
    settings: IKSettings | None = None,
    restarts: int = 8,
    seed: int = 0,
    regulator: type | None = None,
) -> RegulationResult:
    """Regulation inside ``box`` (e.g. the model's training range), a sub-box of ``limits``.

    From ``theta0`` first. A local solver that starts at home can stall on the box's faces
    although a solution inside exists: on the iiwa14, targets made from controls well
    inside the box led it to joints 3 and 5 near their limits, another branch of the
    arm's inverse. The targets it leaves unreached are solved again from more starts, all
    at once: the solution within the limits clipped into the box, and ``restarts`` seeded
    random points of the box. Per target the best is kept (converged first, then the
    smaller residual). ``regulator``: the class that solves a batch (default
    :class:`Regulator`; :class:`kinlearn.ik_qp.QPRegulator` has the same interface).
    """
    regulator = regulator or Regulator
    inner = regulator(model, lower=box[0], upper=box[1], settings=settings)
    first = inner.solve(targets, mask, theta0)
    miss = np.flatnonzero(~first.converged)
    if miss.size == 0 or all(np.array_equal(a, b) for a, b in zip(box, limits, strict=True)):
        return first
    outer = regulator(model, lower=limits[0], upper=limits[1], settings=settings)
    wide = outer.solve(targets[miss], mask, theta0)
    rng = np.random.default_rng(seed)
    lo, hi = inner.lower, inner.upper
    starts = [wide.theta] + [rng.uniform(lo, hi, (miss.size, lo.size)) for _ in range(restarts)]
    again = inner.solve(np.tile(targets[miss], (len(starts), 1)), mask, np.concatenate(starts))
    # residual in metres + radians: a tie-break between unconverged solutions only
    cand_err = (again.position_error + again.angle_error).reshape(len(starts), miss.size)
    cand_ok = again.converged.reshape(len(starts), miss.size)
    pick = np.argmin(np.where(cand_ok, -1.0, cand_err), axis=0)  # any converged, else best
    rows = pick * miss.size + np.arange(miss.size)
    err0 = first.position_error[miss] + first.angle_error[miss]
    better = (again.converged[rows] & ~first.converged[miss]) | (
        cand_err[pick, range(miss.size)] < err0
    )
    k, rows = miss[better], rows[better]
    for name in ("theta", "predicted", "position_error", "angle_error", "converged"):
        getattr(first, name)[k] = getattr(again, name)[rows]
    first.iterations += wide.iterations + again.iterations
    return first


def _dls_fixed(J: np.ndarray, e: np.ndarray, lam2: np.ndarray) -> np.ndarray:
    """Batched ``Jᵀ(JJᵀ + λ²I)⁻¹ e`` with a given ``λ²`` per row."""
    m = J.shape[-2]
    A = J @ np.swapaxes(J, -1, -2) + lam2[:, None, None] * np.eye(m)
    y = np.linalg.solve(A, e[..., None])
    return (np.swapaxes(J, -1, -2) @ y)[..., 0]


@dataclass
class _StepCache:
    """What one tracking step needs that only changes with the mask, ``ℓ`` or ``K·dt``."""

    key: tuple  # (mask bytes, ℓ, K·dt)
    mask: np.ndarray
    w: np.ndarray  # weights of the controlled rows

    def __post_init__(self) -> None:
        mask = np.asarray(self.mask, dtype=bool)
        self.rows = None if mask.all() else np.flatnonzero(mask)
        self.w_col = self.w[:, None].copy()
        self.coef = np.stack([self.key[2] * self.w, self.w], 1) if self.rows is None else None


class PathTracker:
    """Velocity-level path tracking on the model (see the module docstring)."""

    def __init__(
        self,
        model: PoseModel,
        *,
        lower: np.ndarray,
        upper: np.ndarray,
        settings: IKSettings | None = None,
    ) -> None:
        self.model = model
        self.settings = settings or IKSettings()
        self.lower, self.upper = self.settings.limit_box(lower, upper)
        self._rows = None  # _StepCache of the last mask, ℓ and K·dt
        self._ramped = False  # the last step needed the singularity damping ramp

    def step(
        self,
        theta: np.ndarray,
        desired: np.ndarray,
        desired_next: np.ndarray,
        mask: np.ndarray,
        dt: float,
        *,
        scale: float = 1.0,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """One IK step: ``(θ_next, P̂(θ), error, limit hit)`` for one sample."""
        s = self.settings
        P, J = self.model.pose_and_jacobian(theta)
        k = min(s.gain, 1.0 / dt)
        key = (mask.tobytes(), scale, k * dt)
        c = self._rows
        if c is None or c.key != key:
            c = self._rows = _StepCache(key, mask, row_weights(mask, s.angle_weight * scale))
        # columns [error, increment]: the six angle entries are one contiguous block,
        # wrapped to (−π, π] at once
        E = np.empty((6, 2))
        np.subtract(desired, P, E[:, 0])
        np.subtract(desired_next, desired, E[:, 1])
        a = E[3:].reshape(-1)
        np.arctan2(np.sin(a), np.cos(a), a)
        err = E[:, 0]
        if c.rows is None:  # all six components: v = w·(inc + k·dt·err) as one product
            Ew = E * c.coef
            v = np.add(Ew[:, 0], Ew[:, 1])
            Jw = J * c.w_col
        else:
            v = (E[:, 1] + (k * dt) * err)[c.rows] * c.w
            Jw = J[c.rows] * c.w_col
        if dposv is not None:
            step, self._ramped = _dls_single(Jw, v, s, scale, cholesky_first=not self._ramped)
        else:
            step = _dls_eigh(Jw, v, s, scale)
        new = theta + step
        if _inside(new, self.lower, self.upper):  # no limit in the way
            return new, P, err, False
        step, hit = _saturate(theta, Jw, v, self.lower, self.upper, s, scale)
        return theta + step, P, err, hit

    def track(self, path, theta0: np.ndarray, *, dt: float) -> TrackingResult:
        """Track ``path`` (a :class:`~kinlearn.execute.tasks.DesiredPath`) from ``θ0``."""
        steps = max(1, int(np.ceil(path.duration / dt - 1e-9)))
        times = np.linspace(0.0, path.duration, steps + 1)
        h = times[1] - times[0]
        desired = path.pose_at(times)
        mask = np.asarray(path.mask, dtype=bool)
        n = len(theta0)
        theta = np.empty((steps + 1, n))
        predicted = np.empty((steps + 1, 6))
        error = np.empty((steps + 1, 6))
        theta[0] = np.asarray(theta0, dtype=np.float64)
        limit_steps = 0
        scale = length_scale(self.model, theta[0])
        for k in range(steps):
            theta[k + 1], predicted[k], error[k], hit = self.step(
                theta[k], desired[k], desired[k + 1], mask, h, scale=scale
            )
            limit_steps += int(hit)
        predicted[-1] = self.model.pose(theta[-1])
        error[-1] = pose_error(desired[-1], predicted[-1])
        result = TrackingResult(times, theta, predicted, error, limit_steps)
        if mask[3:].any():
            result.gimbal_desired = np.flatnonzero(
                gimbal_lock(path.poses[:, 3:], within_deg=self.settings.gimbal_deg)
            )
            result.gimbal_predicted = np.flatnonzero(
                gimbal_lock(predicted[:, 3:], within_deg=self.settings.gimbal_deg)
            )
        return result
