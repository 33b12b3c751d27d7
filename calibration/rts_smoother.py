"""Kalman filter + Rauch–Tung–Striebel smoother for recorded channels.

Model, per channel, with ``d`` states ``x = [y, ẏ, ÿ, …]`` and step ``h``: the
``(d−1)``-th derivative is constant between steps, driven by continuous white noise
of spectral density ``q`` on the ``d``-th derivative. ``d = 4`` (default) is the
*constant-jerk* model (white snap), ``d = 3`` the constant-acceleration model
(white jerk)::

    F_ij = h^(j−i) / (j−i)!                           (j ≥ i)
    Q_ij = q · h^(a+b+1) / (a! b! (a+b+1)),  a = d−1−i, b = d−1−j
    H = [1, 0, …],   R = σ²  (σ from the calibration file, floored at ``sigma_floor``)

The constant-jerk model is the default because the excitation is made of Ruckig
profiles whose jerk is piecewise constant: on the iiwa14 benchmark it gave smaller
rate errors than the constant-acceleration model at the same data.

**How Q is chosen:** by maximum likelihood, per channel and per motion, over a
log-spaced grid of ``q`` (``q_grid``): the innovations' Gaussian log-likelihood of the
forward filter is evaluated for every grid value at once. ``q`` is a continuous-time
density, so it is fitted on every ``q_stride``-th reading (the dataset's sample grid)
to save time and used at the full reading rate. The joint jerk bound of the
excitation does not carry over to the tip position or the RPY angles (their
derivatives depend on the configuration), which is why Q is fitted, not derived.
``fixed_q`` overrides the fit.

An invalid reading is the filter's missing-measurement step (predict only). Angles
(``angular``) are unwrapped over the valid readings before smoothing and wrapped back
to (−π, π] after, so a ±π crossing is neither a spike in the value nor in the rate.
Readings before a channel's first valid one have no estimate (NaN).

The implementation is vectorised over channels (numpy, one loop over time), since
filterpy's ``KalmanFilter`` runs one Python-level filter at a time and was the
bottleneck of a paper-size collection; ``tests/calibration/test_rts_smoother.py`` checks that both
give the same result to 1e-9 on the same data (:func:`filterpy_reference`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kinlearn.geometry.rotations import wrap_angle


def _default_grid() -> tuple[float, ...]:
    return tuple(float(q) for q in np.logspace(-4, 8, 25))


@dataclass(frozen=True)
class SmootherSettings:
    order: int = 4
    q_method: str = "ml"
    q_grid: tuple[float, ...] = field(default_factory=_default_grid)
    sigma_floor: float = 1e-6
    initial_sigma: tuple[float, ...] = (10.0, 100.0, 1000.0)
    #: ``"numpy"`` (vectorised over channels, the default) or ``"filterpy"``
    #: (one ``KalmanFilter.batch_filter`` + ``rts_smoother`` per channel: slower, same result).
    engine: str = "numpy"

    def __post_init__(self):
        if self.engine not in ("numpy", "filterpy"):
            raise ValueError(f"unknown smoother engine {self.engine!r} (numpy, filterpy)")

    @property
    def model(self) -> str:
        return {3: "constant_acceleration", 4: "constant_jerk"}.get(
            self.order, f"order{self.order}"
        )

    def to_dict(self) -> dict:
        return {
            "model": self.model,
            "order": self.order,
            "q_method": self.q_method,
            "q_grid": [float(self.q_grid[0]), float(self.q_grid[-1]), len(self.q_grid)],
            "sigma_floor": self.sigma_floor,
            "initial_sigma": list(self.initial_sigma),
            "engine": self.engine,
        }


@dataclass(frozen=True)
class SmoothedSignal:
    """Smoothed values ``(N, C)``, rates ``(N, C)`` (per second) and the ``q`` used ``(C,)``."""

    value: np.ndarray
    rate: np.ndarray
    q: np.ndarray


def transition(h: float, order: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """``F`` and ``Q / q`` of the model of ``order`` states for one step ``h``."""
    d = int(order)
    F = np.zeros((d, d))
    Q = np.zeros((d, d))
    for i in range(d):
        for j in range(i, d):
            F[i, j] = h ** (j - i) / math.factorial(j - i)
        for j in range(d):
            a, b = d - 1 - i, d - 1 - j
            Q[i, j] = h ** (a + b + 1) / (math.factorial(a) * math.factorial(b) * (a + b + 1))
    return F, Q


class RtsSmoother:
    """Smooths the channels of one motion; see the module docstring for the model."""

    def __init__(self, reading_period: float, settings: SmootherSettings | None = None) -> None:
        self.h = float(reading_period)
        self.settings = settings or SmootherSettings()
        self.d = int(self.settings.order)
        if self.d < 2:
            raise ValueError("order must be at least 2 (value and rate)")
        self.F, self.Q1 = transition(self.h, self.d)

    # -- pieces ----------------------------------------------------------------------
    def _prior(self, z0: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Initial state ``(C, d)`` and covariance ``(C, d, d)``: the first reading, at rest-ish."""
        C, d = z0.shape[0], self.d
        x0 = np.zeros((C, d))
        x0[:, 0] = z0
        P0 = np.zeros((C, d, d))
        P0[:, 0, 0] = np.maximum(r, self.settings.sigma_floor**2) * 1e2
        init = list(self.settings.initial_sigma) + [self.settings.initial_sigma[-1]] * d
        for i in range(1, d):
            P0[:, i, i] = init[i - 1] ** 2
        return x0, P0

    @staticmethod
    def _starts(valid: np.ndarray) -> np.ndarray:
        """Index of each channel's first valid reading (N if none)."""
        any_valid = valid.any(axis=0)
        return np.where(any_valid, np.argmax(valid, axis=0), valid.shape[0])

    def filter(
        self, z: np.ndarray, valid: np.ndarray, r: np.ndarray, q: np.ndarray, *, keep: bool = True
    ) -> tuple:
        """Forward pass over ``z`` ``(N, C)``; ``valid`` ``(N, C)``; ``r``, ``q`` ``(C,)``.

        Each channel starts at its first valid reading (its prior is that reading).
        Returns ``(xf, Pf, xp, Pp, nll, start)``: filtered and predicted means and
        covariances (``None`` unless ``keep``), the innovations' negative
        log-likelihood per channel (without the first update) and the start indices.
        """
        N, C = z.shape
        d, F, Ft = self.d, self.F, self.F.T
        Q = q[:, None, None] * self.Q1
        start = self._starts(valid)
        x0, P0 = self._prior(z[np.minimum(start, N - 1), np.arange(C)], r)
        x, P = x0, P0
        if keep:
            xf = np.empty((N, C, d))
            Pf = np.empty((N, C, d, d))
            xp = np.empty((N, C, d))
            Pp = np.empty((N, C, d, d))
        nll = np.zeros(C)
        zz = np.where(valid, z, 0.0)
        first = int(start.min()) if C else N
        last_start = int(start.max()) if C else N
        all_valid = valid.all(axis=1)
        score = not keep  # the likelihood is only wanted when fitting q
        for k in range(N):
            if k > first:
                xn = x @ Ft
                Pn = F @ P @ Ft + Q
                if k > last_start:
                    x, P = xn, Pn
                else:  # channels that have not started keep their prior
                    live = k > start
                    x = np.where(live[:, None], xn, x)
                    P = np.where(live[:, None, None], Pn, P)
            if keep:
                xp[k], Pp[k] = x, P
            if all_valid[k] and k > last_start:  # the common case, without masks
                S = P[:, 0, 0] + r
                y = zz[k] - x[:, 0]
                K = P[:, :, 0] / S[:, None]
                x = x + K * y[:, None]
                P = P - K[:, :, None] * P[:, None, 0, :]
                if score:
                    nll += np.log(S) + y * y / S
            else:
                upd = valid[k] & (k >= start)
                if upd.any():
                    S = P[:, 0, 0] + r
                    y = (zz[k] - x[:, 0]) * upd
                    K = P[:, :, 0] * (upd / S)[:, None]
                    x = x + K * y[:, None]
                    P = P - K[:, :, None] * P[:, None, 0, :]
                    if score:
                        nll += (upd & (k > start)) * (np.log(S) + y * y / S)
            if keep:
                xf[k], Pf[k] = x, P
        if not keep:
            return None, None, None, None, nll, start
        return xf, Pf, xp, Pp, nll, start

    def rts(self, xf, Pf, xp, Pp, start) -> np.ndarray:
        """Backward RTS pass; returns smoothed means ``(N, C, d)`` (NaN before ``start``).

        The gains ``G_k = Pf_k Fᵀ Pp_{k+1}⁻¹`` need no data, so they are computed for all
        steps in one batched solve; the loop over time only applies them to the means.
        """
        N, C, d = xf.shape
        # G_k = (Pp_{k+1}⁻¹ F Pf_k)ᵀ, all symmetric covariances
        A = self.F @ Pf[:-1]
        G = np.linalg.solve(Pp[1:], A).transpose(0, 1, 3, 2)
        xs = np.empty_like(xf)
        xs[-1] = xf[-1]
        dx_pred = xp[1:]
        for k in range(N - 2, -1, -1):
            xs[k] = xf[k] + np.einsum("cij,cj->ci", G[k], xs[k + 1] - dx_pred[k])
        before = np.arange(N)[:, None] < start[None, :]
        xs[before] = np.nan
        return xs

    def fit_q(self, z: np.ndarray, valid: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Maximum-likelihood ``q`` per channel over ``q_grid``, ``(C,)``."""
        grid = np.asarray(self.settings.q_grid, dtype=np.float64)
        N, C = z.shape
        G = grid.size
        # channels × grid as one batch of C·G filters
        zb = np.repeat(z, G, axis=1)
        vb = np.repeat(valid, G, axis=1)
        rb = np.repeat(r, G)
        qb = np.tile(grid, C)
        nll = self.filter(zb, vb, rb, qb, keep=False)[4].reshape(C, G)
        return grid[np.argmin(nll, axis=1)]

    # -- the one call ----------------------------------------------------------------------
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
        """Smooth ``z`` ``(N, C)``; ``valid`` ``(N,)`` or ``(N, C)``; ``sigma`` ``(C,)``."""
        z = np.asarray(z, dtype=np.float64)
        N, C = z.shape
        valid = np.asarray(valid, dtype=bool)
        if valid.ndim == 1:
            valid = np.repeat(valid[:, None], C, axis=1)
        valid = valid & np.isfinite(z)
        angular = np.broadcast_to(np.asarray(angular, dtype=bool), (C,))
        z = z.copy()
        for c in np.flatnonzero(angular):
            rows = np.flatnonzero(valid[:, c])
            z[rows, c] = np.unwrap(z[rows, c])
        sig = np.maximum(np.asarray(sigma, dtype=np.float64), self.settings.sigma_floor)
        r = sig**2
        if fixed_q is not None:
            q = np.broadcast_to(np.asarray(fixed_q, dtype=np.float64), (C,)).copy()
        elif q_stride > 1:
            coarse = RtsSmoother(self.h * q_stride, self.settings)
            q = coarse.fit_q(z[::q_stride], valid[::q_stride], r)
        else:
            q = self.fit_q(z, valid, r)
        if self.settings.engine == "filterpy":
            xs = filterpy_reference(z, valid, sig, q, smoother=self)
        else:
            xf, Pf, xp, Pp, _, start = self.filter(z, valid, r, q)
            xs = self.rts(xf, Pf, xp, Pp, start)
        value = xs[..., 0]
        rate = xs[..., 1]
        for c in np.flatnonzero(angular):
            value[:, c] = wrap_angle(value[:, c])
        return SmoothedSignal(value=value, rate=rate, q=q)


def filterpy_reference(
    z: np.ndarray, valid: np.ndarray, sigma: np.ndarray, q: np.ndarray, *, smoother: RtsSmoother
) -> np.ndarray:
    """The same filter + smoother with filterpy (``batch_filter`` + ``rts_smoother``).

    One ``KalmanFilter`` per channel; ``valid`` ``(N, C)``. Readings before a channel's
    first valid one have no estimate (NaN), as in the numpy engine. Returns smoothed
    means ``(N, C, d)``. The engine behind ``SmootherSettings(engine="filterpy")``.
    """
    from filterpy.kalman import KalmanFilter

    N, C = z.shape
    d = smoother.d
    out = np.empty((N, C, d))
    sig = np.maximum(np.asarray(sigma, dtype=np.float64), smoother.settings.sigma_floor)
    out[:] = np.nan
    starts = RtsSmoother._starts(np.asarray(valid, dtype=bool))
    for c in range(C):
        s0 = int(starts[c])
        if s0 >= N:
            continue
        x0, P0 = smoother._prior(z[s0 : s0 + 1, c], sig[c : c + 1] ** 2)
        kf = KalmanFilter(dim_x=d, dim_z=1)
        kf.F = smoother.F.copy()
        kf.H = np.eye(1, d)
        kf.Q = q[c] * smoother.Q1
        kf.R = np.array([[sig[c] ** 2]])
        kf.x = x0[0].reshape(d, 1)
        kf.P = P0[0].copy()
        zs = [np.array([[z[k, c]]]) if valid[k, c] else None for k in range(s0, N)]
        means, covs, _, _ = kf.batch_filter(zs, update_first=True)
        xs, _, _, _ = kf.rts_smoother(means, covs)
        out[s0:, c, :] = xs[:, :, 0]
    return out
