"""Kalman filter + Rauch–Tung–Striebel smoother for recorded channels (filterpy).

Model, per channel (state ``x = [y, ẏ, ÿ]``, one sample period ``h``): constant
acceleration driven by continuous white jerk of spectral density ``q``::

    F = [[1, h, h²/2], [0, 1, h], [0, 0, 1]]        H = [1, 0, 0]
    Q = q · [[h⁵/20, h⁴/8, h³/6], [h⁴/8, h³/3, h²/2], [h³/6, h²/2, h]]
    R = σ²  (σ from the calibration file, floored at ``sigma_floor``)

**How Q is chosen:** by maximum likelihood, per channel and per motion, over a
log-spaced grid of ``q`` (``q_grid``): the innovations' Gaussian log-likelihood of a
forward filter is evaluated for every grid value at once (a vectorised filter over
channels × grid), and the best ``q`` is used for the filterpy pass. The excitation's
joint jerk bound does not carry over to the tip position or the RPY angles (their
jerk depends on the configuration), which is why Q is fitted rather than derived.
``fixed_q`` overrides the fit (used by the benchmark to compare).

Channels that share a sensor (all joints; the 6 pose channels) are missing together,
so they are filtered as one block-diagonal filterpy ``KalmanFilter`` (the blocks do
not interact, so this equals channel-by-channel filtering, only faster). An invalid
sample is the filter's missing-measurement step: predict only (``z = None``).

Angles (``angular=True``) are unwrapped over the valid samples before smoothing and
the smoothed values wrapped back to (−π, π], so a ±π crossing is neither a spike in
the value nor in the rate. Samples before the first valid one have no estimate (NaN).

The smoothed rate at sample ``k`` is the smoothed ``ẏ_k``; the dataset stores the
increment ``ẏ_k · h``, so every channel's increment refers to the same instant ``k``
and ``ΔP_k ≈ J(θ_k) Δθ_k`` holds up to the smoother's error.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import KalmanFilter

from kinlearn.rotations import wrap_angle


def _default_grid() -> tuple[float, ...]:
    return tuple(float(q) for q in np.logspace(-6, 6, 25))


@dataclass(frozen=True)
class SmootherSettings:
    model: str = "constant_acceleration"
    q_method: str = "ml"
    q_grid: tuple[float, ...] = field(default_factory=_default_grid)
    sigma_floor: float = 1e-6
    initial_rate_sigma: float = 10.0
    initial_accel_sigma: float = 100.0

    def to_dict(self) -> dict:
        return {
            "model": self.model + " (continuous white jerk)",
            "q_method": self.q_method,
            "q_grid": [float(self.q_grid[0]), float(self.q_grid[-1]), len(self.q_grid)],
            "sigma_floor": self.sigma_floor,
            "initial_rate_sigma": self.initial_rate_sigma,
            "initial_accel_sigma": self.initial_accel_sigma,
        }


@dataclass(frozen=True)
class SmoothedSignal:
    """Smoothed values ``(N, C)``, rates ``(N, C)`` (per second) and the ``q`` used ``(C,)``."""

    value: np.ndarray
    rate: np.ndarray
    q: np.ndarray


def transition(h: float) -> tuple[np.ndarray, np.ndarray]:
    """``F`` and ``Q / q`` of the white-jerk model for one step ``h``."""
    F = np.array([[1.0, h, h * h / 2], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    Q = np.array(
        [
            [h**5 / 20, h**4 / 8, h**3 / 6],
            [h**4 / 8, h**3 / 3, h**2 / 2],
            [h**3 / 6, h**2 / 2, h],
        ]
    )
    return F, Q


class RtsSmoother:
    """Smooths the channels of one motion; see the module docstring for the model."""

    def __init__(self, sample_period: float, settings: SmootherSettings | None = None) -> None:
        self.h = float(sample_period)
        self.settings = settings or SmootherSettings()
        self.F, self.Q1 = transition(self.h)

    def _prior(self, z0: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = self.settings
        x0 = np.stack([z0, np.zeros_like(z0), np.zeros_like(z0)], axis=-1)
        p0 = np.stack(
            [
                np.maximum(r, s.sigma_floor**2) * 1e2,
                np.full_like(z0, s.initial_rate_sigma**2),
                np.full_like(z0, s.initial_accel_sigma**2),
            ],
            axis=-1,
        )
        return x0, p0

    def fit_q(self, z: np.ndarray, valid: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Maximum-likelihood ``q`` per channel over the grid, ``(C,)``.

        ``z`` ``(N, C)`` starts with a valid sample. A forward filter for every
        channel × grid value at once; the first update (prior-dominated) is not scored.
        """
        grid = np.asarray(self.settings.q_grid)
        C, G = z.shape[1], grid.size
        x0, p0 = self._prior(z[0], r)
        x = np.broadcast_to(x0[:, None, :], (C, G, 3)).copy()
        P = np.zeros((C, G, 3, 3))
        P[..., [0, 1, 2], [0, 1, 2]] = p0[:, None, :]
        Qg = grid[:, None, None] * self.Q1  # (G, 3, 3)
        F = self.F
        rr = r[:, None]
        nll = np.zeros((C, G))
        for k in range(z.shape[0]):
            if k > 0:
                x = x @ F.T
                P = F @ P @ F.T + Qg
            if not valid[k]:
                continue
            S = P[..., 0, 0] + rr
            y = z[k][:, None] - x[..., 0]
            K = P[..., :, 0] / S[..., None]
            x = x + K * y[..., None]
            P = P - K[..., :, None] * P[..., None, 0, :]
            if k > 0:
                nll += np.log(S) + y * y / S
        best = np.argmin(nll, axis=1)
        return grid[best]

    def _fit_strided(self, z, valid, r, stride: int) -> np.ndarray:
        """ML ``q`` on every ``stride``-th sample (``q`` is a continuous-time density, so it
        does not depend on the sampling; fitting on fewer samples is cheaper)."""
        if stride <= 1:
            return self.fit_q(z, valid, r)
        sub_idx = np.flatnonzero(valid[::stride])
        if sub_idx.size < 4:
            return self.fit_q(z, valid, r)
        start = sub_idx[0] * stride
        coarse = RtsSmoother(self.h * stride, self.settings)
        return coarse.fit_q(z[start::stride], valid[start::stride], r)

    def smooth(
        self,
        z: np.ndarray,
        valid: np.ndarray,
        sigma: np.ndarray,
        *,
        angular: np.ndarray | bool = False,
        fixed_q: np.ndarray | None = None,
        q_stride: int = 1,
    ) -> SmoothedSignal:
        """Smooth ``z`` ``(N, C)``; ``valid`` ``(N,)``; ``sigma`` ``(C,)`` measurement σ."""
        z = np.asarray(z, dtype=np.float64)
        valid = np.asarray(valid, dtype=bool)
        N, C = z.shape
        angular = np.broadcast_to(np.asarray(angular, dtype=bool), (C,))
        value = np.full((N, C), np.nan)
        rate = np.full((N, C), np.nan)
        idx = np.flatnonzero(valid)
        if idx.size == 0:
            return SmoothedSignal(value, rate, np.full(C, np.nan))
        z = z.copy()
        for c in np.flatnonzero(angular):
            z[idx, c] = np.unwrap(z[idx, c])
        k0 = int(idx[0])
        zs_arr, vs = z[k0:], valid[k0:]
        sig = np.maximum(np.asarray(sigma, dtype=np.float64), self.settings.sigma_floor)
        r = sig**2
        q = np.asarray(fixed_q, dtype=np.float64) if fixed_q is not None else None
        if q is None:
            q = self._fit_strided(zs_arr, vs, r, q_stride)
        kf = KalmanFilter(dim_x=3 * C, dim_z=C)
        eye = np.eye(C)
        kf.F = np.kron(eye, self.F)
        kf.H = np.kron(eye, np.array([[1.0, 0.0, 0.0]]))
        kf.Q = np.kron(np.diag(q), self.Q1)
        kf.R = np.diag(r)
        x0, p0 = self._prior(zs_arr[0], r)
        kf.x = x0.reshape(3 * C, 1)
        kf.P = np.diag(p0.reshape(-1))
        zs = [zs_arr[k].reshape(C, 1) if vs[k] else None for k in range(zs_arr.shape[0])]
        means, covs, _, _ = kf.batch_filter(zs, update_first=True)
        xs, _, _, _ = kf.rts_smoother(means, covs)
        xs = xs.reshape(-1, C, 3)
        value[k0:] = xs[..., 0]
        rate[k0:] = xs[..., 1]
        for c in np.flatnonzero(angular):
            value[:, c] = wrap_angle(value[:, c])
        return SmoothedSignal(value=value, rate=rate, q=q)
