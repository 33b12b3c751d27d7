"""``TrainingSet``: the paper's training quantities, the contract between dataset and fit.

One row per usable sample (raw measurement valid). ``d*`` are per-sample
increments, i.e. a rate × the dataset's sample period, paired at the same
instant so that ``Δy ≈ J(θ)·Δθ`` (see ``kinlearn.data.dataset``). For each RPY angle
``ψ``: ``sincos[..., k, :] = [sin ψ_k, cos ψ_k]`` and
``dsincos = [cos ψ_k · Δψ_k, −sin ψ_k · Δψ_k]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class TrainingSet:
    theta: np.ndarray  # (N, n)
    dtheta: np.ndarray  # (N, n)
    position: np.ndarray  # (N, 3) m
    dposition: np.ndarray  # (N, 3) m
    rpy: np.ndarray  # (N, 3) rad, ZYX
    drpy: np.ndarray  # (N, 3) rad
    motion: np.ndarray  # (N,) int, motion index of each row
    sample_period: float
    robot_identity: dict
    control_names: tuple[str, ...]
    revolute: tuple[bool, ...]
    checksum: str = ""
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.theta.shape[0])

    @property
    def sincos(self) -> np.ndarray:
        """(N, 3, 2): [sin, cos] of roll, pitch, yaw."""
        return np.stack([np.sin(self.rpy), np.cos(self.rpy)], axis=-1)

    @property
    def dsincos(self) -> np.ndarray:
        """(N, 3, 2): increments of [sin, cos], paired with ``dtheta``."""
        return np.stack([np.cos(self.rpy) * self.drpy, -np.sin(self.rpy) * self.drpy], axis=-1)

    def subset(self, index: np.ndarray) -> TrainingSet:
        index = np.asarray(index)
        return replace(
            self,
            theta=self.theta[index],
            dtheta=self.dtheta[index],
            position=self.position[index],
            dposition=self.dposition[index],
            rpy=self.rpy[index],
            drpy=self.drpy[index],
            motion=self.motion[index],
        )

    def motions(self) -> np.ndarray:
        return np.unique(self.motion)


def pitch_rate_mask(ts: TrainingSet, limit_deg: float | None) -> np.ndarray:
    """``(N,)`` bool: rows whose angle rate term is kept (``|pitch| ≤ limit``).

    Near ``|pitch| = 90°`` the ZYX roll and yaw are singular: their increments
    ``Δα, Δγ ∝ 1 / cos β`` reach radians per sample and would dominate the squared
    rate loss. ``None`` keeps every row (the paper).
    """
    if limit_deg is None:
        return np.ones(len(ts), dtype=bool)
    return np.abs(ts.rpy[:, 1]) <= np.deg2rad(limit_deg)
