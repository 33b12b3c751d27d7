"""Robust gating of a measured track: which readings are outliers (marker swaps, glitches).

A reading ``y_k`` (a vector: several channels, each with its noise σ) is judged against a
local quadratic in time fitted to its valid neighbours within ``±half_window`` readings,
itself left out:

    ŷ_k = argmin Σ_j w_j ‖(y_j − a − b (t_j − t_k) − c (t_j − t_k)²) / σ‖²,  j ≠ k

with Huber weights ``w_j`` (two reweighting passes), so a second outlier in the window
does not drag the fit. The reading is an outlier when its normalised residual
``r_k = ‖(y_k − ŷ_k)/σ‖² / (1 + h_k)`` (``h_k`` the prediction's leverage) exceeds the
chi-square quantile of ``1 − false_alarm`` for the number of channels. ``σ`` per channel
is the larger of the given one and a robust estimate from the data (1.4826 × the median
absolute residual), so a calibration that is too optimistic does not flag good readings.
A reading with fewer than ``min_neighbours`` valid neighbours, or neighbours only on one
side, is judged by extrapolation (larger ``h_k``), never dropped for want of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2


@dataclass(frozen=True)
class GatingSettings:
    half_window: int = 6
    false_alarm: float = 1e-6  # per reading, for Gaussian noise
    huber: float = 3.0  # σ, down-weighting of neighbours
    min_neighbours: int = 4

    def to_dict(self) -> dict:
        return {
            "method": "leave-one-out local quadratic (Huber-reweighted), chi-square gate",
            "half_window": self.half_window,
            "false_alarm": self.false_alarm,
            "huber": self.huber,
            "min_neighbours": self.min_neighbours,
        }


@dataclass(frozen=True)
class GatingResult:
    outlier: np.ndarray  # (N,) bool, among the valid readings
    statistic: np.ndarray  # (N,) normalised residual (NaN where not judged)
    sigma: np.ndarray  # (C,) σ used per channel
    threshold: float


def _local_fit(t, y, w, k_idx, half):
    """Weighted quadratic fits around each ``k`` (leaving ``k`` out) and their predictions."""
    N, C = y.shape
    offsets = np.concatenate([np.arange(-half, 0), np.arange(1, half + 1)])
    j = k_idx[:, None] + offsets[None, :]  # (K, 2h)
    inside = (j >= 0) & (j < N)
    jc = np.clip(j, 0, N - 1)
    dt = np.where(inside, t[jc] - t[k_idx][:, None], 0.0)
    ww = np.where(inside, w[jc], 0.0)  # (K, 2h) and (K, 2h) per channel? weights shared
    scale = np.maximum(np.max(np.abs(dt), axis=1, keepdims=True), 1e-12)
    x = dt / scale
    X = np.stack([np.ones_like(x), x, x * x], axis=-1)  # (K, 2h, 3)
    A = np.einsum("kj,kja,kjb->kab", ww, X, X) + 1e-9 * np.eye(3)
    b = np.einsum("kj,kja,kjc->kac", ww, X, y[jc])  # (K, 3, C)
    coef = np.linalg.solve(A, b)
    pred = coef[:, 0, :]  # at dt = 0
    # leverage of the prediction at x = 0: e0ᵀ A⁻¹ e0 (unit-weight neighbours)
    e0 = np.zeros((len(k_idx), 3, 1))
    e0[:, 0, 0] = 1.0
    lev = np.linalg.solve(A, e0)[:, 0, 0]
    resid_nb = y[jc] - np.einsum("kja,kac->kjc", X, coef)  # neighbours' own residuals
    count = np.sum(ww > 0, axis=1)
    both = np.any((dt < 0) & (ww > 0), axis=1) & np.any((dt > 0) & (ww > 0), axis=1)
    return pred, lev, resid_nb, jc, inside, count, both


def gate(
    t: np.ndarray,
    y: np.ndarray,
    valid: np.ndarray,
    sigma: np.ndarray,
    settings: GatingSettings | None = None,
) -> GatingResult:
    """Outliers among the valid readings of one track (see the module docstring)."""
    s = settings or GatingSettings()
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if y.ndim == 1:
        y = y[:, None]
    valid = np.asarray(valid, dtype=bool) & np.all(np.isfinite(y), axis=1)
    N, C = y.shape
    sig_given = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (C,)).copy()
    threshold = float(chi2.isf(s.false_alarm, C))
    outlier = np.zeros(N, dtype=bool)
    stat = np.full(N, np.nan)
    k = np.flatnonzero(valid)
    if len(k) < s.min_neighbours + 1:
        return GatingResult(outlier, stat, sig_given, threshold)
    yz = np.where(valid[:, None], y, 0.0)
    w = valid.astype(np.float64)
    sig = sig_given
    for _ in range(3):  # fit, reweight neighbours (Huber), refit
        pred, lev, resid_nb, jc, inside, count, both = _local_fit(t, yz, w, k, s.half_window)
        r = (y[k] - pred) / sig
        # robust σ from the data (leave-one-out residuals, corrected for the leverage)
        mad = 1.4826 * np.median(np.abs(y[k] - pred), axis=0) / np.sqrt(1 + np.median(lev))
        sig = np.maximum(sig_given, mad)
        d2 = np.sum(((y[k] - pred) / sig) ** 2, axis=1) / (1.0 + lev)
        # Huber weights for the next pass: readings far from their own local fit count less
        z = np.sqrt(d2 / C)
        w_new = np.where(z <= s.huber, 1.0, s.huber / np.maximum(z, 1e-12))
        w = np.zeros(N)
        w[k] = w_new
        del r, resid_nb, jc, inside
    stat[k] = d2
    outlier[k] = d2 > threshold
    del count, both
    return GatingResult(outlier, stat, sig, threshold)
