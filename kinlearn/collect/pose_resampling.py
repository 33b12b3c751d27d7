"""A tracker's frames onto the joint readings' instants: gating, interpolation, validity.

The frames of an own-clock tracker come at its own rate; their capture instants on the
robot clock follow from the estimated clock model (:mod:`kinlearn.collect.time_alignment`).
Per motion:

1. **Gating** (:mod:`kinlearn.calibration.robust_gating`): the position and the
   sign-continuous quaternion of each valid frame, scaled by their noise σ, against a
   leave-one-out local quadratic of its neighbours; an outlier (a marker swap) is dropped.
2. **Interpolation** at each joint reading's instant ``t``: the position by a cubic
   Hermite (Catmull-Rom) through the four frames around ``t``, the rotation by slerp
   between the two frames around ``t`` (never the nearest frame: at 120 Hz the nearest
   is up to 4 ms away, 2 mm at 0.5 m/s). A value needs all four frames usable.
3. **Labels**: an instant is a label only if every frame within ``margin`` of it is
   usable, so no label lies in a gap, next to an outlier, or has a rate estimated across
   a gap (the smoother's rate there would rest on one side only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinlearn.calibration.robust_gating import GatingSettings, gate
from kinlearn.geometry.quaternions import make_continuous, matrix_from_quat, quat_from_matrix, slerp


@dataclass(frozen=True)
class ResampledPoses:
    position: np.ndarray  # (N, 3), NaN where no value
    quaternion: np.ndarray  # (N, 4) unit, sign-continuous over valid rows
    rotation: np.ndarray  # (N, 3, 3)
    valid: np.ndarray  # (N,) bool: interpolated from four usable frames
    label: np.ndarray  # (N,) bool: valid and every frame within the margin usable
    outlier: np.ndarray  # (M,) bool per frame: rejected by the gate
    usable: np.ndarray  # (M,) bool per frame: valid and not an outlier


def gate_frames(
    t: np.ndarray,
    position: np.ndarray,
    rotation: np.ndarray,
    valid: np.ndarray,
    *,
    position_sigma: float,
    quaternion_sigma: float,
    settings: GatingSettings | None = None,
) -> np.ndarray:
    """Outlier flags of the frames (position and quaternion gated together)."""
    q = make_continuous(quat_from_matrix(rotation), valid)
    y = np.concatenate([position, q], axis=1)
    sigma = np.r_[np.full(3, max(position_sigma, 1e-9)), np.full(4, max(quaternion_sigma, 1e-9))]
    return gate(t, y, valid, sigma, settings).outlier


def frames_clear(t: np.ndarray, usable: np.ndarray, at: np.ndarray, margin: float) -> np.ndarray:
    """``(N,)`` bool: every frame within ``margin`` of each instant is usable, and there is
    a frame on both sides of it within ``margin`` (no instant at the edge of the data)."""
    bad = t[~usable]
    lo = np.searchsorted(bad, at - margin, side="left")
    hi = np.searchsorted(bad, at + margin, side="right")
    none_bad = hi == lo
    good = t[usable]
    if good.size == 0:
        return np.zeros(len(at), dtype=bool)
    i = np.searchsorted(good, at)
    before = (i > 0) & (at - good[np.maximum(i - 1, 0)] <= margin)
    after = (i < len(good)) & (good[np.minimum(i, len(good) - 1)] - at <= margin)
    return none_bad & before & after


def resample(
    t: np.ndarray,
    position: np.ndarray,
    rotation: np.ndarray,
    usable: np.ndarray,
    at: np.ndarray,
    *,
    margin: float,
    outlier: np.ndarray | None = None,
) -> ResampledPoses:
    """Frames at robot-clock instants ``t`` (sorted) onto the instants ``at``."""
    M, N = len(t), len(at)
    q = make_continuous(quat_from_matrix(rotation), usable)
    pos = np.full((N, 3), np.nan)
    quat = np.full((N, 4), np.nan)
    i = np.searchsorted(t, at, side="right") - 1  # t[i] <= at < t[i+1]
    inside = (i >= 1) & (i < M - 2)
    ii = np.clip(i, 1, max(M - 3, 1))
    stencil_ok = (
        inside & usable[ii - 1] & usable[ii] & usable[np.minimum(ii + 1, M - 1)]
        & usable[np.minimum(ii + 2, M - 1)]
    )  # fmt: skip
    k = np.flatnonzero(stencil_ok)
    if k.size:
        j = ii[k]
        t0, t1 = t[j], t[j + 1]
        h = (t1 - t0)[:, None]
        u = (at[k] - t0)[:, None] / h
        m0 = (position[j + 1] - position[j - 1]) / (t[j + 1] - t[j - 1])[:, None]
        m1 = (position[j + 2] - position[j]) / (t[j + 2] - t[j])[:, None]
        u2, u3 = u * u, u * u * u
        pos[k] = (
            (2 * u3 - 3 * u2 + 1) * position[j] + (u3 - 2 * u2 + u) * h * m0
            + (-2 * u3 + 3 * u2) * position[j + 1] + (u3 - u2) * h * m1
        )  # fmt: skip
        quat[k] = slerp(q[j], q[j + 1], u[:, 0])
    quat = make_continuous(quat, stencil_ok)
    R = np.full((N, 3, 3), np.nan)
    if k.size:
        R[k] = matrix_from_quat(quat[k])
    label = stencil_ok & frames_clear(t, usable, at, margin)
    return ResampledPoses(
        position=pos,
        quaternion=quat,
        rotation=R,
        valid=stencil_ok,
        label=label,
        outlier=np.zeros(M, dtype=bool) if outlier is None else outlier,
        usable=usable.copy(),
    )
