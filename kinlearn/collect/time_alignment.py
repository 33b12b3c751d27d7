"""The tracker's clock against the robot's, estimated from the recorded data alone.

A tracker stamps frame ``k`` at ``τ_k`` on its own clock; the pose it reports was captured
at robot-clock instant ``t_k``. One linear clock model over the whole collection,

    τ = a + (1 + d) · t              shift s(t) = τ − t = a + d·t,

with ``a`` the clock offset plus the mean latency (the data cannot tell them apart) and
``d`` the drift. It is found without kinematics or ground truth in three steps:

1. **Frame times.** A periodic tracker numbers its frames: a robust line ``τ ≈ c + P·seq``
   over the collection replaces the stamps by regular frame times (the per-frame latency
   jitter goes, its mean stays in ``a``). Stamps that do not follow their frame numbers
   (residuals above a quarter period) are used as they are.
2. **Coarse shift per motion.** Frame-invariant speeds: the joints' speed norm ``|θ̇|``
   against the marker's linear and angular speed norms ``|v| + |ω|`` (z-scored; invariant to
   the tracker's frame), cross-correlated on a 10 ms grid; the peak within ``search`` s of
   the streams' own start offset is the motion's shift. A robust line through the motions'
   shifts gives ``(a, d)`` to tens of ms.
3. **Joint fit.** At each joint reading ``t_j`` the tracker's position is interpolated at
   ``τ_j = a + (1 + d) t_j`` (cubic Hermite, outliers gated out by
   :mod:`kinlearn.calibration.robust_gating`, no value across a gap) and regressed on a
   kinematic basis together with the shift error of each motion:

       p(τ_j) = Wᵀ Φ(θ_j) − δ_m ṗ(τ_j)

   ``Φ`` = products of per-control ``[1, cos θ_i, sin θ_i]`` (revolute; ``[1, u, u²]`` else)
   over at most ``interaction`` controls: a revolute chain's marker position is exactly
   such a polynomial when every control may appear (3^n terms), so no kinematics is
   assumed. ``ṗ`` is the tracker's own (Savitzky–Golay) rate. ``W`` is eliminated through
   the normal equations; a line through the ``δ_m`` updates ``(a, d)``; repeated until the
   update is below a microsecond. The shift is identifiable because a pose depends on θ
   alone while ``ṗ`` depends on θ̇ too (the motions pass the same configurations at
   different velocities).

The uncertainty is that of the line through the motions' own shifts (their scatter about
it, not only the noise), at any instant. :class:`AlignmentError` says why an estimate
cannot be trusted: speeds that do not correlate, motions that disagree, no convergence.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from kinlearn.calibration.robust_gating import GatingSettings, gate
from kinlearn.errors import RuntimeFailure

log = logging.getLogger(__name__)


class AlignmentError(RuntimeFailure):
    """The tracker's clock could not be estimated with confidence (the message says why)."""


@dataclass(frozen=True)
class JointTrack:
    """One motion's joint readings: robot-clock times ``t`` (N,), ``theta`` (N, n), ``valid``."""

    t: np.ndarray
    theta: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class TrackerTrack:
    """One motion's tracker frames: stamps (tracker clock), frame numbers, poses, validity."""

    stamp: np.ndarray
    seq: np.ndarray
    position: np.ndarray
    rotation: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class AlignmentSettings:
    search: float = 5.0  # s around the streams' start offset, coarse step
    grid: float = 0.01  # s, coarse correlation grid
    interaction: int | None = None  # controls per basis product (None: all, up to max_basis)
    max_basis: int = 2500
    max_rows: int = 14000  # joint readings used by the joint fit (evenly thinned)
    iterations: int = 20
    tolerance: float = 1e-6  # s, update of the shift at which the fit has converged
    min_correlation: float = 0.3  # coarse peak below this: the streams do not match
    max_scatter: float = 1e-3  # s, rms of the motions about the line above this: no trust
    max_sigma: float = 0.5e-3  # s, 1σ of the shift at any sample above this: no trust
    frame_numbers: bool = True  # regular frame times from the frame numbers (else stamps)
    # A quasi-static robot (held at every sample, kinlearn.collect.sample_schedule): its pose
    # is a function of the joints only when settled, so the joint fit's model does not hold
    # while it moves (joint_fit False: the coarse line is the estimate), and its speeds pulse
    # once per sample (smooth: a boxcar of this many s over both speed norms before the
    # correlation, so the pulses' envelope, not their period, sets the peak).
    joint_fit: bool = True
    smooth: float = 0.0
    # frames between the poses differenced for the marker's speeds (1: neighbours); a slow
    # robot's speed is buried in the tracker's noise at one frame
    speed_frames: int = 1

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class ClockEstimate:
    """``τ = a + (1 + d)·t``; ``cov`` of (shift at ``t_ref``, ``d``); per-motion diagnostics."""

    a: float
    d: float
    t_ref: float
    cov: np.ndarray
    frame_period: float | None  # tracker-clock s per frame number; None: stamps used raw
    frame_jitter: float  # s, rms of the stamps about the frame-number line
    coarse: np.ndarray  # (motions,) coarse shift at each motion's mid instant
    correlation: np.ndarray  # (motions,) coarse peak
    motion_shift: np.ndarray  # (motions,) each motion's own shift at its mid instant
    motion_t: np.ndarray  # (motions,) mid instants (robot clock)
    scatter: float  # s, rms of the motions about the line
    iterations: int
    rows: int  # joint readings in the joint fit
    basis_size: int
    method: str = field(default="estimated")

    def shift(self, t) -> np.ndarray:
        return self.a + self.d * np.asarray(t, dtype=np.float64)

    def shift_sigma(self, t) -> np.ndarray:
        """1σ of the shift at robot-clock instants ``t``."""
        x = np.asarray(t, dtype=np.float64) - self.t_ref
        c = self.cov
        return np.sqrt(np.maximum(c[0, 0] + 2 * x * c[0, 1] + x * x * c[1, 1], 0.0))

    def to_tracker(self, t) -> np.ndarray:
        return self.a + (1.0 + self.d) * np.asarray(t, dtype=np.float64)

    def to_robot(self, tau) -> np.ndarray:
        return (np.asarray(tau, dtype=np.float64) - self.a) / (1.0 + self.d)

    def to_dict(self) -> dict:
        return {
            "model": "tau = a + (1 + d) t; shift(t) = tau - t = a + d t "
            "(clock offset + mean latency, and drift)",
            "method": self.method,
            "a": self.a,
            "d": self.d,
            "t_ref": self.t_ref,
            "shift_at_t_ref": self.a + self.d * self.t_ref,
            "sigma_shift_at_t_ref": float(math.sqrt(max(self.cov[0, 0], 0.0))),
            "sigma_d": float(math.sqrt(max(self.cov[1, 1], 0.0))),
            "cov": np.asarray(self.cov).tolist(),
            "frame_period": self.frame_period,
            "frame_jitter": self.frame_jitter,
            "scatter": self.scatter,
            "iterations": self.iterations,
            "rows": self.rows,
            "basis_size": self.basis_size,
            "motion_shift": np.asarray(self.motion_shift).tolist(),
            "motion_t": np.asarray(self.motion_t).tolist(),
            "coarse": np.asarray(self.coarse).tolist(),
            "correlation": np.asarray(self.correlation).tolist(),
        }


def fixed_clock(shift: float, drift: float = 0.0, *, t_ref: float = 0.0) -> ClockEstimate:
    """A clock model given by the user (calibration file or option): ``shift`` at ``t_ref``."""
    return ClockEstimate(
        a=float(shift - drift * t_ref),
        d=float(drift),
        t_ref=float(t_ref),
        cov=np.zeros((2, 2)),
        frame_period=None,
        frame_jitter=float("nan"),
        coarse=np.zeros(0),
        correlation=np.zeros(0),
        motion_shift=np.zeros(0),
        motion_t=np.zeros(0),
        scatter=float("nan"),
        iterations=0,
        rows=0,
        basis_size=0,
        method="given",
    )


def _coarse_estimate(joints, a, d, t_ref, mids, coarse, peaks, period, jitter, s):
    """The coarse line as the estimate (``joint_fit = False``): σ from the motions' scatter."""
    D = len(mids)
    resid = coarse - (a + d * mids)
    scatter = float(np.sqrt(np.mean(resid**2)))
    x = mids - t_ref
    X = np.stack([np.ones(D), x], axis=1) if np.ptp(x) > 0 and D >= 3 else np.ones((D, 1))
    spread = max(float(np.sum(resid**2)) / max(D - X.shape[1], 1), s.grid**2 / 12)
    cov = spread * np.linalg.inv(X.T @ X)
    if X.shape[1] == 1:
        cov = np.diag([cov[0, 0], np.inf])
    est = ClockEstimate(
        a=float(a), d=float(d), t_ref=t_ref, cov=cov, frame_period=period,
        frame_jitter=jitter, coarse=coarse, correlation=peaks, motion_shift=coarse.copy(),
        motion_t=mids, scatter=scatter, iterations=0, rows=0, basis_size=0,
        method="estimated: frame-number line, speed-norm cross-correlation (speeds over "
        f"{s.speed_frames} frames{f', {s.smooth:g} s envelopes' if s.smooth > 0 else ''}; no "
        "joint fit: a quasi-static robot's pose is a function of its joints only when "
        "settled, so the shift includes its response lag)",
    )  # fmt: skip
    if D < 3:
        raise AlignmentError(
            f"{D} motions fit any clock line exactly and cannot check it: record at least 3 "
            "(or give the shift)"
        )
    if scatter > s.max_scatter:
        worst = int(np.argmax(np.abs(resid)))
        raise AlignmentError(
            f"motions disagree on the tracker's time shift (rms {scatter * 1e3:.2f} ms about "
            f"one clock line, above {s.max_scatter * 1e3:.1f} ms; motion {worst} is "
            f"{resid[worst] * 1e3:+.2f} ms off): a clock that jumps, or a tracker not "
            "watching this robot"
        )
    worst_sigma = float(np.max(est.shift_sigma(np.concatenate([js.t for js in joints]))))
    if worst_sigma > s.max_sigma:
        raise AlignmentError(
            f"the tracker's time shift is uncertain by {worst_sigma * 1e3:.2f} ms (1σ) at some "
            f"samples, above {s.max_sigma * 1e3:.2f} ms: record more motions"
        )
    return est


# -- step 1: frame times --------------------------------------------------------------------
def frame_times(tracks: list[TrackerTrack]) -> tuple[list[np.ndarray], float | None, float]:
    """Regular frame times from a robust line of the stamps on the frame numbers."""
    seq = np.concatenate([tr.seq for tr in tracks]).astype(np.float64)
    tau = np.concatenate([tr.stamp for tr in tracks])
    if len(seq) < 10 or np.ptp(seq) <= 0:
        return [tr.stamp.astype(np.float64) for tr in tracks], None, float("nan")
    s0 = seq[0]
    A = np.stack([np.ones_like(seq), seq - s0], axis=1)
    keep = np.ones(len(seq), dtype=bool)
    for _ in range(4):
        coef, *_ = np.linalg.lstsq(A[keep], tau[keep], rcond=None)
        r = tau - A @ coef
        mad = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep])))
        keep = np.abs(r) <= max(5 * mad, 1e-9)
    c, period = float(coef[0]), float(coef[1])
    jitter = float(np.sqrt(np.mean(r[keep] ** 2)))
    if period <= 0 or np.max(np.abs(r)) > 0.25 * period:
        return [tr.stamp.astype(np.float64) for tr in tracks], None, jitter
    return [c + period * (tr.seq - s0) for tr in tracks], period, jitter


# -- step 2: coarse ----------------------------------------------------------------------------
def _median_filter(x: np.ndarray, w: int = 5) -> np.ndarray:
    if len(x) < w:
        return x.copy()
    pad = np.pad(x, (w // 2, w // 2), mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(pad, w), axis=1)


def _zscore(x: np.ndarray) -> np.ndarray:
    s = float(np.std(x))
    return (x - np.mean(x)) / (s if s > 0 else 1.0)


def _angle_rate(R: np.ndarray, t: np.ndarray, k: int = 1) -> np.ndarray:
    D = np.einsum("nij,nkj->nik", R[k:], R[:-k])
    c = np.clip((np.trace(D, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.arccos(c) / (t[k:] - t[:-k])


def coarse_shift(joints: JointTrack, tracker: TrackerTrack, tau: np.ndarray, s: AlignmentSettings):
    """``(shift, peak)`` of one motion: speed norms cross-correlated (see module doc)."""
    ok = joints.valid
    tj, th = joints.t[ok], joints.theta[ok]
    v = tracker.valid
    tt, p, R = tau[v], tracker.position[v], tracker.rotation[v]
    if len(tj) < 10 or len(tt) < 10:
        raise AlignmentError("a motion has fewer than 10 valid joint readings or tracker frames")
    g_j = np.arange(tj[0], tj[-1], s.grid)
    a = _zscore(
        np.interp(g_j, tj, _median_filter(np.linalg.norm(np.gradient(th, tj, axis=0), axis=1)))
    )
    k = max(1, min(int(s.speed_frames), len(tt) // 4))
    mid = 0.5 * (tt[k:] + tt[:-k])
    g_t = np.arange(tt[0], tt[-1], s.grid)
    speed = np.linalg.norm(p[k:] - p[:-k], axis=1) / (tt[k:] - tt[:-k])
    b = _zscore(np.interp(g_t, mid, _median_filter(speed, 7))) + _zscore(
        np.interp(g_t, mid, _median_filter(_angle_rate(R, tt, k), 7))
    )
    b = _zscore(b)
    if s.smooth > 0:
        w = max(1, int(round(s.smooth / s.grid)))
        box = np.ones(w) / w
        a = _zscore(np.convolve(a, box, mode="same"))
        b = _zscore(np.convolve(b, box, mode="same"))
    size = 1 << (len(a) + len(b) - 1).bit_length()
    corr = np.fft.irfft(np.fft.rfft(b, size) * np.conj(np.fft.rfft(a, size)), size)
    lags = np.arange(size)
    lags[lags > size // 2] -= size
    shift = (g_t[0] - g_j[0]) + lags * s.grid
    values = corr / min(len(a), len(b))
    guess = float(tt[0] - tj[0])
    idx = np.flatnonzero(np.abs(shift - guess) <= s.search)
    if not idx.size:
        raise AlignmentError("no shift within the search window of the streams' start offset")
    best = idx[np.argmax(values[idx])]
    y0, y1, y2 = values[best - 1], values[best], values[(best + 1) % size]
    den = y0 - 2 * y1 + y2
    frac = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    return float(shift[best] + frac * s.grid), float(y1)


def _robust_line(x: np.ndarray, y: np.ndarray, floor: float) -> tuple[float, float]:
    """``(intercept, slope)``, refitted without points beyond 3 MAD (at least ``floor``)."""
    if len(x) < 2 or np.ptp(x) == 0:
        return float(np.median(y)), 0.0
    keep = np.ones(len(x), dtype=bool)
    for _ in range(3):
        slope, icpt = np.polyfit(x[keep], y[keep], 1)
        r = y - (icpt + slope * x)
        new = np.abs(r) <= max(3 * 1.4826 * np.median(np.abs(r[keep])), floor)
        if new.sum() < 2 or np.array_equal(new, keep):
            break
        keep = new
    return float(icpt), float(slope)


# -- step 3: joint fit ----------------------------------------------------------------------
def basis(theta: np.ndarray, revolute, lower, upper, interaction: int) -> np.ndarray:
    """Products of per-control ``[cos, sin]`` (revolute) or ``[u, u²]`` (else, ``u`` the control
    scaled to ``[−1, 1]`` over its limits) over at most ``interaction`` controls, with 1."""
    n = theta.shape[1]
    per = []
    for i in range(n):
        if revolute[i]:
            per.append((np.cos(theta[:, i]), np.sin(theta[:, i])))
        else:
            u = (2 * theta[:, i] - lower[i] - upper[i]) / (upper[i] - lower[i])
            per.append((u, u * u))
    cols = [np.ones(theta.shape[0])]
    for k in range(1, min(interaction, n) + 1):
        for subset in itertools.combinations(range(n), k):
            for choice in itertools.product((0, 1), repeat=k):
                col = per[subset[0]][choice[0]].copy()
                for j, c in zip(subset[1:], choice[1:], strict=True):
                    col *= per[j][c]
                cols.append(col)
    return np.stack(cols, axis=1)


def basis_size(n: int, interaction: int) -> int:
    return sum(math.comb(n, k) * 2**k for k in range(min(interaction, n) + 1))


def _interaction(n: int, rows: int, s: AlignmentSettings) -> int:
    """The products' order: as given, else the largest whose basis fits ``max_basis`` and
    leaves at least four readings a term (all ``n`` on a paper-size collection)."""
    if s.interaction is not None:
        return min(s.interaction, n)
    k = n
    while k > 1 and basis_size(n, k) > min(s.max_basis, rows / 4):
        k -= 1
    return k


def _hermite(t: np.ndarray, y: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Catmull-Rom spline through ``y(t)`` at ``at``; NaN where a frame of the 4-frame
    stencil is NaN (a gap, an outlier) or ``at`` is outside."""
    n = len(t)
    out = np.full((len(at), y.shape[1]), np.nan)
    i = np.searchsorted(t, at) - 1
    ok = (i >= 1) & (i < n - 2)
    i = i[ok]
    m0 = (y[i + 1] - y[i - 1]) / (t[i + 1] - t[i - 1])[:, None]
    m1 = (y[i + 2] - y[i]) / (t[i + 2] - t[i])[:, None]
    h = (t[i + 1] - t[i])[:, None]
    u = (at[ok] - t[i])[:, None] / h
    u2, u3 = u * u, u * u * u
    out[ok] = (
        (2 * u3 - 3 * u2 + 1) * y[i] + (u3 - 2 * u2 + u) * h * m0
        + (-2 * u3 + 3 * u2) * y[i + 1] + (u3 - u2) * h * m1
    )  # fmt: skip
    return out


def frame_rates(t: np.ndarray, y: np.ndarray, half: int = 4) -> np.ndarray:
    """``dy/dt`` per frame from a least-squares line over ``±half`` frames (Savitzky–Golay;
    about 5× less noise than a central difference); NaN where the window holds a NaN."""
    n = len(t)
    out = np.full(y.shape, np.nan)
    if n < 2 * half + 1:
        return out
    win_t = np.lib.stride_tricks.sliding_window_view(t, 2 * half + 1)
    win_y = np.lib.stride_tricks.sliding_window_view(y, 2 * half + 1, axis=0)
    dt = win_t - win_t[:, half : half + 1]
    w = dt / np.sum(dt * dt, axis=1, keepdims=True)
    out[half : n - half] = np.einsum("mw,mcw->mc", w, win_y)
    return out


def _shift_regression(Phi, chol, P, Pd, owner, use, D) -> tuple[np.ndarray, np.ndarray]:
    """``c`` of ``p = Wᵀφ + c_m ṗ`` (least squares over W and c, rows in ``use``) and its
    covariance from the residuals.

    With ``G = ΦᵀΦ`` (``chol`` its factor) and ``B_m = Φ_mᵀ Ṗ_m``, eliminating W:
    ``Σ_k c_k (S_m δ_mk − tr(B_kᵀ G⁻¹ B_m)) = ⟨Ṗ_m, P_m⟩ − tr(Pᵀ Φ G⁻¹ B_m)``.
    """
    P0 = np.where(use[:, None], P, 0.0)
    Pd0 = np.where(use[:, None], Pd, 0.0)
    F = Phi.shape[1]
    B = np.zeros((D, F, 3))
    S = np.zeros(D)
    r0 = np.zeros(D)
    for m in range(D):
        sel = owner == m
        B[m] = Phi[sel].T @ Pd0[sel]
        S[m] = float(np.sum(Pd0[sel] ** 2))
        r0[m] = float(np.sum(Pd0[sel] * P0[sel]))
    GiB = cho_solve(chol, B.transpose(1, 0, 2).reshape(F, 3 * D))
    GiB = GiB.reshape(F, D, 3).transpose(1, 0, 2)
    M = np.diag(S) - np.einsum("kfc,mfc->mk", B, GiB)
    PhiP = Phi.T @ P0
    rhs = r0 - np.einsum("fc,mfc->m", PhiP, GiB)
    c = np.linalg.solve(M, rhs)
    W = cho_solve(chol, PhiP - np.einsum("m,mfc->fc", c, B))
    r = P0 - Phi @ W - c[owner][:, None] * Pd0
    dof = max(3 * int(use.sum()) - 3 * F - D, 1)
    sigma2 = float(np.sum(r[use] ** 2)) / dof
    return c, sigma2 * np.linalg.inv(M)


def _factor(G: np.ndarray):
    try:
        return cho_factor(G)
    except np.linalg.LinAlgError:
        raise AlignmentError(
            "the joint fit's normal equations are singular: the motions do not excite every "
            "basis term (record more varied motions, or give the shift)"
        ) from None


def estimate_clock(
    joints: list[JointTrack],
    trackers: list[TrackerTrack],
    *,
    revolute,
    lower,
    upper,
    settings: AlignmentSettings | None = None,
) -> ClockEstimate:
    """The tracker's clock against the robot's (see the module docstring)."""
    s = settings or AlignmentSettings()
    D = len(joints)
    if D == 0 or len(trackers) != D:
        raise AlignmentError("need the joint readings and the tracker frames of every motion")
    if s.frame_numbers:
        taus, period, jitter = frame_times(trackers)
    else:
        taus, period, jitter = [tr.stamp.astype(np.float64) for tr in trackers], None, float("nan")
    # -- coarse, per motion, then one line
    coarse, peaks, mids = np.zeros(D), np.zeros(D), np.zeros(D)
    for m, (js, tr, tau) in enumerate(zip(joints, trackers, taus, strict=True)):
        coarse[m], peaks[m] = coarse_shift(js, tr, tau, s)
        mids[m] = 0.5 * (js.t[0] + js.t[-1])
    weak = np.flatnonzero(peaks < s.min_correlation)
    if weak.size:
        m = int(weak[0])
        raise AlignmentError(
            f"motion {m}: joint and tracker speeds do not correlate (peak {peaks[m]:.2f} < "
            f"{s.min_correlation}): does the tracker watch this robot, and does it move?"
        )
    t_ref = float(np.mean(mids))
    shift_ref, d = _robust_line(mids - t_ref, coarse, floor=0.05)
    a = shift_ref - d * t_ref
    if not s.joint_fit:
        return _coarse_estimate(joints, a, d, t_ref, mids, coarse, peaks, period, jitter, s)
    # -- joint fit: rows are thinned valid joint readings; Φ stays, the tracker side moves
    rows = [np.flatnonzero(js.valid) for js in joints]
    stride = max(1, math.ceil(sum(len(r) for r in rows) / s.max_rows))
    rows = [r[::stride] for r in rows]
    TH = np.concatenate([js.theta[r] for js, r in zip(joints, rows, strict=True)])
    t_rows = np.concatenate([js.t[r] for js, r in zip(joints, rows, strict=True)])
    owner = np.concatenate([np.full(len(r), m) for m, r in enumerate(rows)])
    Phi = basis(TH, revolute, lower, upper, _interaction(TH.shape[1], len(TH), s))
    F = Phi.shape[1]
    if len(TH) < 3 * F:
        raise AlignmentError(
            f"{len(TH)} joint readings are too few for the joint fit's {F} basis terms "
            "(record more or longer motions, or give the shift)"
        )
    gated, rates = [], []
    for tr, tau in zip(trackers, taus, strict=True):
        g = gate(tau, tr.position, tr.valid, np.full(3, 1e-6), GatingSettings())
        p = np.where((tr.valid & ~g.outlier)[:, None], tr.position, np.nan)
        gated.append(p)
        rates.append(frame_rates(tau, p))
    chol = first_use = previous = None
    resid = np.zeros(D)
    converged = False
    it = 0
    for it in range(1, s.iterations + 1):
        P = np.full((len(TH), 3), np.nan)
        Pd = np.full((len(TH), 3), np.nan)
        for m in range(D):
            sel = owner == m
            tau_q = a + (1 + d) * t_rows[sel]
            P[sel] = _hermite(taus[m], gated[m], tau_q)
            Pd[sel] = _hermite(taus[m], rates[m], tau_q) * (1 + d)  # per robot second
        use = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(Pd), axis=1)
        if first_use is not None:
            use &= first_use  # G is of the first rows: a row that comes in later stays out
        if use.sum() < 3 * F:
            raise AlignmentError(
                f"{int(use.sum())} joint readings have tracker frames around them, too few "
                f"for the joint fit's {F} basis terms (does each motion's tracker recording "
                "overlap its joint readings?)"
            )
        if first_use is None:
            first_use = use.copy()
            G = Phi[use].T @ Phi[use]
            G[np.diag_indices(F)] += 1e-9 * np.trace(G) / F
            chol = _factor(G)
        dropped = first_use & ~use
        if dropped.any():
            chol = _factor(G - Phi[dropped].T @ Phi[dropped])
        c, cov_delta = _shift_regression(Phi, chol, P, Pd, owner, use, D)
        delta = -c  # the shift is short by δ_m at motion m
        if D > 1 and np.ptp(mids) > 0:
            slope, icpt = np.polyfit(mids - t_ref, delta, 1)
        else:
            icpt, slope = float(np.mean(delta)), 0.0
        resid = delta - (icpt + slope * (mids - t_ref))
        log.debug("clock fit %d: shift %+.3g s at t_ref, drift %+.3g", it, icpt, slope)
        # Noise in ṗ shrinks each update by a steady factor (regressor noise): once two
        # updates agree on it, take the rest of the geometric series at once.
        step = np.array([icpt, slope])
        applied = step.copy()
        if previous is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = step / previous
            fast = (ratio > 0.2) & (ratio < 0.95)
            applied[fast] = step[fast] / (1.0 - ratio[fast])
        previous = step
        shift_ref = a + d * t_ref + applied[0]
        d += applied[1]
        a = shift_ref - d * t_ref
        # converged: the update is below the tolerance, or well inside the estimate's own
        # noise (1σ of the motions' mean shift from the fit's residuals)
        noise = float(np.sqrt(np.sum(cov_delta)) / D)
        if abs(icpt) + abs(slope) * 0.5 * np.ptp(mids) < max(s.tolerance, 0.05 * noise):
            converged = True
            break
    if not converged:
        raise AlignmentError(
            f"the joint fit of the tracker's clock did not converge in {s.iterations} "
            f"iterations (last update {abs(icpt) * 1e3:.3f} ms)"
        )
    scatter = float(np.sqrt(np.mean(resid**2)))
    # σ of the line: from the motions' scatter about it, or from the fit's own noise
    # (generalised least squares), whichever is larger
    x = mids - t_ref
    X = np.stack([np.ones(D), x], axis=1) if np.ptp(x) > 0 else np.ones((D, 1))
    noise = np.linalg.inv(X.T @ np.linalg.solve(cov_delta, X))
    cov = noise
    if D >= 3 and X.shape[1] == 2:
        spread = max(float(np.sum(resid**2)) / (D - 2), 1e-16) * np.linalg.inv(X.T @ X)
        cov = spread if np.trace(spread) > np.trace(noise) else noise
    if X.shape[1] == 1:  # one instant only: the drift is not observed
        cov = np.diag([cov[0, 0], np.inf])
    est = ClockEstimate(
        a=float(a),
        d=float(d),
        t_ref=t_ref,
        cov=cov,
        frame_period=period,
        frame_jitter=jitter,
        coarse=coarse,
        correlation=peaks,
        motion_shift=a + d * mids + resid,
        motion_t=mids,
        scatter=scatter,
        iterations=it,
        rows=int(use.sum()),
        basis_size=F,
        method="estimated: frame-number line, speed-norm cross-correlation, joint fit "
        f"on {F} cos/sin products",
    )
    if scatter > s.max_scatter:
        worst = int(np.argmax(np.abs(resid)))
        raise AlignmentError(
            f"motions disagree on the tracker's time shift (rms {scatter * 1e3:.2f} ms about "
            f"one clock line, above {s.max_scatter * 1e3:.1f} ms; motion {worst} is "
            f"{resid[worst] * 1e3:+.2f} ms off): a clock that jumps, or a tracker not "
            "watching this robot"
        )
    if D == 2:
        raise AlignmentError(
            "2 motions fit any clock line exactly and cannot check it: record at least 3 "
            "(or give the shift)"
        )
    t_all = np.concatenate([js.t for js in joints])
    # the scatter of D motions about a line has D − 2 degrees of freedom: a few motions
    # vouch for little (3 motions: one), so the trust test widens σ by the Student-t
    # quantile over the normal one (95 %: ×6.5 for 3 motions, ×1.05 for 30)
    from scipy.stats import t as student_t  # here: scipy.stats is slow to import

    widen = float(student_t.ppf(0.975, D - 2) / student_t.ppf(0.975, np.inf)) if D > 2 else 1.0
    worst_sigma = float(np.max(est.shift_sigma(t_all)))
    if widen * worst_sigma > s.max_sigma:
        raise AlignmentError(
            f"the tracker's time shift is uncertain by {worst_sigma * 1e3:.2f} ms (1σ; "
            f"{widen * worst_sigma * 1e3:.2f} ms allowing for {D} motions' scatter) at some "
            f"samples, above {s.max_sigma * 1e3:.2f} ms: record more motions"
        )
    return est
