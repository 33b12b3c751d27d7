"""Estimate measurement noise from a stationary hold (``kinlearn calibrate``).

The robot is activated where it stands and commanded to hold that position for
``samples`` sample periods (lockstep backends advance one control period per
command; real-time ones are paced at the control period). At each sample instant
the joint and the pose readings are taken; σ per channel is the sample standard
deviation of the valid readings about their mean (angles: of the wrapped
difference to their circular mean, so a hold near ±π is not a 2π spread; the
rotation: of the rotation vectors ``log(R_i R̄ᵀ)`` about the base axes).
The robot does not move, so any spread is measurement noise (plus vibration).

A tracker with its own clock (``PoseSensor.own_clock``, motion capture) is read frame by
frame (``read_since``) at its own rate, and its σ is robust — 1.4826 × the median absolute
deviation — so its outliers (marker swaps) do not count as noise; occluded frames are
invalid and skipped.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from kinlearn.calibration.noise_calibration import NoiseCalibration
from kinlearn.errors import RuntimeFailure
from kinlearn.geometry.rotations import rpy_from_matrix, wrap_angle
from kinlearn.hal.registry import RobotHandle

log = logging.getLogger(__name__)


def _circular_std(angles: np.ndarray) -> np.ndarray:
    mean = np.arctan2(np.mean(np.sin(angles), axis=0), np.mean(np.cos(angles), axis=0))
    return np.std(wrap_angle(angles - mean), axis=0, ddof=1)


def _robust_std(x: np.ndarray) -> np.ndarray:
    """1.4826 × the median absolute deviation: σ for Gaussian noise, blind to outliers."""
    return 1.4826 * np.median(np.abs(x - np.median(x, axis=0)), axis=0)


def _rotation_std(Rs: np.ndarray, *, robust: bool = False) -> np.ndarray:
    """σ per base axis of the rotation vectors ``log(R_i R̄ᵀ)`` (small-angle ``vee`` form)."""
    U, _, Vt = np.linalg.svd(np.median(Rs, axis=0) if robust else Rs.mean(axis=0))
    mean = U @ Vt  # the rotation nearest the mean (median) matrix
    D = Rs @ mean.T
    w = 0.5 * np.stack(
        [D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], axis=1
    )
    return _robust_std(w) if robust else np.std(w, axis=0, ddof=1)


def estimate_noise(handle: RobotHandle, *, samples: int = 400, progress=None) -> NoiseCalibration:
    """Hold still, read ``samples`` times, return σ per channel. Opens and closes nothing."""
    if samples < 10:
        raise ValueError("need at least 10 samples")
    config = handle.config
    robot, sensor = handle.robot, handle.sensor
    desc = robot.configure()
    sensor.configure()
    robot.activate()
    hold = robot.last_command
    ticks = round(config.sample_period / config.control_period)
    thetas, poses_p, poses_r = [], [], []
    total = frames = 0
    own = sensor.own_clock
    seen = sensor.read_since(0)[-1].seq if own else 0  # frames from the hold on
    next_time = time.monotonic()
    for i in range(samples):
        for _ in range(ticks):
            if robot.realtime:
                next_time += config.control_period
                time.sleep(max(0.0, next_time - time.monotonic()))
            robot.write(hold)
        js = robot.read()
        total += 1
        if own:
            poses = sensor.read_since(seen)
            seen = poses[-1].seq if poses else seen
        else:
            poses = [sensor.read()]
        frames += len(poses)
        if js.valid and np.all(np.isfinite(js.theta)):
            thetas.append(np.asarray(js.theta))
        for ps in poses:
            if ps.valid and np.all(np.isfinite(ps.position)) and np.all(np.isfinite(ps.rotation)):
                poses_p.append(np.asarray(ps.position))
                poses_r.append(np.asarray(ps.rotation))
        if progress is not None:
            progress(i + 1, samples)
    robot.deactivate()
    if len(thetas) < 10 or len(poses_p) < 10:
        raise RuntimeFailure(
            f"only {len(thetas)} valid joint and {len(poses_p)} valid pose readings of {total}"
        )
    theta_sigma = np.std(np.array(thetas), axis=0, ddof=1)
    Rs = np.array(poses_r)
    if own:
        pos_sigma = _robust_std(np.array(poses_p))
        rpy = rpy_from_matrix(Rs)
        mean = np.arctan2(np.median(np.sin(rpy), 0), np.median(np.cos(rpy), 0))
        rpy_sigma = _robust_std(wrap_angle(rpy - mean))
        rot_sigma = _rotation_std(Rs, robust=True)
    else:
        pos_sigma = np.std(np.array(poses_p), axis=0, ddof=1)
        rpy_sigma = _circular_std(rpy_from_matrix(Rs))
        rot_sigma = _rotation_std(Rs)
    drops = 1.0 - 0.5 * (len(thetas) / total + len(poses_p) / max(frames, 1))
    log.info("calibrated %s from %d samples", desc.name, total)
    return NoiseCalibration(
        robot=desc.name,
        robot_identity=desc.identity(),
        theta_sigma=[float(v) for v in theta_sigma],
        position_sigma=[float(v) for v in pos_sigma],
        rpy_sigma=[float(v) for v in rpy_sigma],
        rotation_sigma=[float(v) for v in rot_sigma],
        samples=total,
        drop_fraction=float(drops),
        method="stationary hold at the activation pose, "
        + (
            "robust sigma (1.4826 MAD) of every tracker frame (own-clock tracker)"
            if own
            else "sample standard deviation"
        ),
    )
