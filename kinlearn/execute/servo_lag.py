"""The servos' lag, identified from command against measured joint angles, and compensated.

A position servo follows its command late: on a real arm (and on ``iiwa14-lab``) the
measured motor angle is close to the command of a fixed time ``τ`` earlier, tens of
milliseconds while moving, which moves the tip by millimetres from where the command
says. ``execute`` identifies ``τ`` on a short excursion at the robot's start (no tracker
needed: both signals are the robot's own) and then streams the path ``τ`` early.

Identification (:func:`identify`): over the samples where the command moves, the delay
minimising ``Σ ‖θ_meas(t) − θ_cmd(t − τ)‖²`` (the command linearly interpolated), on a
0.5 ms grid up to ``max_delay`` then refined by a parabola through the best three.

Compensation (:func:`advance`): the command at ``t`` is the planned trajectory at ``t + τ``
(the last planned pose held at the end). It is the same trajectory, earlier, so its
velocity, acceleration and jerk are the planned ones; only the first step grows, by the
distance the plan covers in ``τ`` from rest, which the caller checks against the limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ServoLag:
    delay: float  # s
    rms_at_zero: float  # rad, measured against the command of the same instant
    rms_at_delay: float  # rad, against the command ``delay`` earlier
    samples: int  # moving samples used

    def to_dict(self) -> dict:
        return {
            "delay_s": self.delay,
            "rms_rad_against_command_now": self.rms_at_zero,
            "rms_rad_against_command_delay_earlier": self.rms_at_delay,
            "samples": self.samples,
            "method": "least squares of measured vs delayed command on moving samples",
        }


def _shifted(t: np.ndarray, cmd: np.ndarray, delay: float) -> np.ndarray:
    return np.stack([np.interp(t - delay, t, cmd[:, j]) for j in range(cmd.shape[1])], axis=1)


def identify(
    t: np.ndarray,
    commanded: np.ndarray,
    measured: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    max_delay: float = 0.1,
    min_speed: float = 1e-3,
) -> ServoLag | None:
    """The delay of the measured angles behind the commands (None: too little motion)."""
    t = np.asarray(t, dtype=np.float64)
    cmd = np.asarray(commanded, dtype=np.float64)
    meas = np.asarray(measured, dtype=np.float64)
    ok = np.all(np.isfinite(meas), axis=1) if valid is None else np.asarray(valid, bool)
    ok &= np.all(np.isfinite(meas), axis=1)
    speed = np.linalg.norm(np.gradient(cmd, t, axis=0), axis=1)
    use = ok & (speed > min_speed) & (t - t[0] > max_delay)
    if use.sum() < 10:
        return None
    grid = np.arange(0.0, max_delay + 1e-12, 0.0005)
    cost = np.array([np.mean((meas[use] - _shifted(t, cmd, d)[use]) ** 2) for d in grid])
    k = int(np.argmin(cost))
    delay = float(grid[k])
    if 0 < k < len(grid) - 1:
        y0, y1, y2 = cost[k - 1], cost[k], cost[k + 1]
        den = y0 - 2 * y1 + y2
        if den > 0:
            delay += 0.5 * (y0 - y2) / den * (grid[1] - grid[0])
    at = float(np.sqrt(np.mean((meas[use] - _shifted(t, cmd, delay)[use]) ** 2)))
    return ServoLag(delay, float(np.sqrt(cost[0])), at, int(use.sum()))


def excursion(
    hold: np.ndarray,
    *,
    lower: np.ndarray,
    upper: np.ndarray,
    velocity: np.ndarray,
    dt: float,
    duration: float = 2.0,
    amplitude: float = 0.03,
) -> np.ndarray:
    """Commands ``(K, n)`` of a small smooth excursion from ``hold`` and back (rest at both
    ends): per joint ``A·w(t)·sin(2π f t)`` with a smoothstep envelope ``w``, within the
    position limits and at most a quarter of the velocity limits."""
    n = len(hold)
    t = np.arange(0.0, duration + 1e-12, dt)
    tau = t / duration
    w = np.sin(np.pi * tau) ** 2  # 0 with zero slope at both ends
    f = 1.0 + 0.37 * np.arange(n)  # distinct frequencies per joint, Hz
    amp = np.minimum(amplitude, 0.25 * velocity / (2 * np.pi * f.max() + 4 / duration))
    room = np.minimum(upper - hold, hold - lower)
    amp = np.minimum(amp, 0.5 * np.maximum(room, 0.0))
    q = hold + amp * w[:, None] * np.sin(2 * np.pi * f * t[:, None])
    return np.clip(q, lower, upper)


def advance(position: np.ndarray, delay: float, dt: float) -> np.ndarray:
    """The planned commands ``(K, n)`` at the control period, ``delay`` s early."""
    K = position.shape[0]
    t = np.arange(K) * dt
    return np.stack(
        [np.interp(t + delay, t, position[:, j]) for j in range(position.shape[1])], axis=1
    )
