"""Seeded measurement noise for the simulated backends.

What a simulated device reports is the ground truth plus noise:

- control values: ``θ_m = θ + n``, ``n ~ N(0, σ_θ² I)``,
- tip position: ``p_m = p + n``, ``n ~ N(0, σ_p² I)`` (m),
- tip rotation: ``R_m = exp([ω]×) · R`` with a rotation vector ``ω ~ N(0, σ_R² I₃)``
  (rad, base frame), i.e. a random small rotation applied on the left,
- a sample is dropped with probability ``drop_rate``: it is marked invalid and its
  values are NaN, as a real driver reports a missed or flagged reading.

Each device draws from its own stream of one seed (``numpy.random.SeedSequence``
with ``spawn_key=(stream,)``), so the joint and pose noise are independent and
the same seed always gives the same sequence.
"""

from __future__ import annotations

import math

import numpy as np

from kinlearn.hal.config import NoiseConfig

#: Stream numbers of the simulated devices of one robot.
JOINT_STREAM = 0
POSE_STREAM = 1


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """Rodrigues: ``exp([w]×)`` for one rotation vector ``w`` (3,), rad."""
    angle = math.sqrt(float(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))
    # Series for sin(a)/a and (1 - cos a)/a² keep small angles exact without dividing by a.
    if angle < 1e-4:
        a2 = angle * angle
        s = 1.0 - a2 / 6.0
        c = 0.5 - a2 / 24.0
    else:
        s = math.sin(angle) / angle
        c = (1.0 - math.cos(angle)) / (angle * angle)
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    return np.array(
        [
            [1.0 - c * (y * y + z * z), c * x * y - s * z, c * x * z + s * y],
            [c * x * y + s * z, 1.0 - c * (x * x + z * z), c * y * z - s * x],
            [c * x * z - s * y, c * y * z + s * x, 1.0 - c * (x * x + y * y)],
        ]
    )


class MeasurementNoise:
    """Noise of one simulated device, drawn from a seeded ``numpy.random.Generator``."""

    def __init__(self, config: NoiseConfig, *, stream: int) -> None:
        self.config = config
        self.stream = stream
        seq = np.random.SeedSequence(config.seed, spawn_key=(stream,))
        self._rng = np.random.Generator(np.random.PCG64(seq))

    def dropped(self) -> bool:
        """Whether the next sample is dropped (always draws, so streams stay aligned)."""
        return bool(self._rng.random() < self.config.drop_rate)

    def joints(self, theta: np.ndarray) -> tuple[np.ndarray, bool]:
        """``(θ_m, valid)``; ``θ_m`` is all NaN when the sample is dropped."""
        drop = self.dropped()
        noise = self._rng.standard_normal(theta.shape[0])
        if drop:
            return np.full(theta.shape[0], np.nan), False
        sigma = self.config.theta_sigma
        return (theta + sigma * noise if sigma else theta.copy()), True

    def pose(
        self, position: np.ndarray, rotation: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """``(p_m, R_m, valid)``; NaN values when the sample is dropped."""
        drop = self.dropped()
        noise = self._rng.standard_normal(6)
        if drop:
            return np.full(3, np.nan), np.full((3, 3), np.nan), False
        p = position + self.config.position_sigma * noise[:3]
        sigma = self.config.orientation_sigma
        R = rotation_from_vector(sigma * noise[3:]) @ rotation if sigma else rotation.copy()
        return p, R, True
