"""Puts joint and pose readings onto the dataset's sample grid by their timestamps.

Sample ``k`` of a motion is the instant ``t_k = t_0 + k·T_s`` on the robot's clock.
Each reading (``JointSample`` or ``PoseSample``) goes to the nearest instant,
``k = round((t − t_0) / T_s)``, if it lies within ``tolerance`` of it (default: half a
control period); of several readings for one instant the valid one closest in time
wins. The reading is used as it is (nearest neighbour, no interpolation), so the
*alignment error* is ``t − t_k``, stored per sample: 0 for the lockstep simulators
(they read exactly at the instants), at most ``tolerance`` for real-time backends.

A sample with no valid reading stays invalid (values NaN): nothing is filled in.
A reading marked valid that holds NaN or inf is a :class:`MeasurementError`;
one marked invalid is recorded as invalid, whatever it holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinlearn.errors import RuntimeFailure
from kinlearn.geometry.rotations import rpy_from_matrix
from kinlearn.hal.samples import JointSample, PoseSample


class MeasurementError(RuntimeFailure):
    """The robot or sensor reported a reading marked valid that is not finite."""


@dataclass(frozen=True)
class MergedSamples:
    theta: np.ndarray  # (N, n), NaN where invalid
    theta_valid: np.ndarray  # (N,) bool
    align_theta: np.ndarray  # (N,) s, NaN where no reading
    position: np.ndarray  # (N, 3)
    rpy: np.ndarray  # (N, 3)
    rotation: np.ndarray  # (N, 3, 3)
    pose_valid: np.ndarray
    align_pose: np.ndarray


class SampleMerger:
    """Collects readings of one motion and merges them onto ``num_samples`` instants."""

    def __init__(
        self, dof: int, *, t0: float, sample_period: float, num_samples: int, tolerance: float
    ) -> None:
        self.t0 = float(t0)
        self.h = float(sample_period)
        self.num = int(num_samples)
        self.tol = float(tolerance)
        N = self.num
        self.theta = np.full((N, dof), np.nan)
        self.theta_valid = np.zeros(N, dtype=bool)
        self.align_theta = np.full(N, np.nan)
        self.position = np.full((N, 3), np.nan)
        self.rotation = np.full((N, 3, 3), np.nan)
        self.pose_valid = np.zeros(N, dtype=bool)
        self.align_pose = np.full(N, np.nan)
        self.context = ""

    def _slot(self, t: float, valid: bool, have_valid: np.ndarray, align: np.ndarray) -> int | None:
        k = round((t - self.t0) / self.h)
        if k < 0 or k >= self.num:
            return None
        err = t - (self.t0 + k * self.h)
        if abs(err) > self.tol + 1e-12:
            return None
        had_valid = bool(have_valid[k])
        if had_valid and not valid:
            return None  # a valid reading is already there
        old = float(align[k])
        if old == old and had_valid == valid and abs(err) >= abs(old):
            return None  # an equally valid reading closer in time is already there
        align[k] = err
        return k

    def add_joint(self, sample: JointSample) -> int | None:
        """Merge one joint reading; returns the sample index it went to (or None)."""
        valid = bool(sample.valid)
        if valid and not np.isfinite(sample.theta).all():
            raise MeasurementError(
                f"{self.context}joint reading at t={sample.t:.6g} s is marked valid but holds "
                f"NaN or inf: {np.array2string(np.asarray(sample.theta), precision=4)}"
            )
        k = self._slot(sample.t, valid, self.theta_valid, self.align_theta)
        if k is not None:
            self.theta[k] = sample.theta if valid else np.nan
            self.theta_valid[k] = valid
        return k

    def add_pose(self, sample: PoseSample) -> int | None:
        valid = bool(sample.valid)
        if valid and not (
            np.isfinite(sample.position).all() and np.isfinite(sample.rotation).all()
        ):
            raise MeasurementError(
                f"{self.context}pose reading at t={sample.t:.6g} s is marked valid but holds "
                "NaN or inf"
            )
        k = self._slot(sample.t, valid, self.pose_valid, self.align_pose)
        if k is not None:
            self.position[k] = sample.position if valid else np.nan
            self.rotation[k] = sample.rotation if valid else np.nan
            self.pose_valid[k] = valid
        return k

    def result(self) -> MergedSamples:
        rpy = np.full((self.num, 3), np.nan)
        if self.pose_valid.any():
            rpy[self.pose_valid] = rpy_from_matrix(self.rotation[self.pose_valid])
        return MergedSamples(
            theta=self.theta.copy(),
            theta_valid=self.theta_valid.copy(),
            align_theta=self.align_theta.copy(),
            position=self.position.copy(),
            rpy=rpy,
            rotation=self.rotation.copy(),
            pose_valid=self.pose_valid.copy(),
            align_pose=self.align_pose.copy(),
        )
