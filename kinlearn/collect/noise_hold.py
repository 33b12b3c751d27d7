"""Estimate measurement noise from a stationary hold (``kinlearn calibrate``).

The robot is activated where it stands and commanded to hold that position for
``samples`` sample periods (lockstep backends advance one control period per
command; real-time ones are paced at the control period). At each sample instant
the joint and the pose readings are taken; σ per channel is the sample standard
deviation of the valid readings about their mean (angles: of the wrapped
difference to their circular mean, so a hold near ±π is not a 2π spread; the
rotation: of the rotation vectors ``log(R_i R̄ᵀ)`` about the base axes).
The robot does not move, so any spread is measurement noise (plus vibration).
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


def _rotation_std(Rs: np.ndarray) -> np.ndarray:
    """σ per base axis of the rotation vectors ``log(R_i R̄ᵀ)`` (small-angle ``vee`` form)."""
    U, _, Vt = np.linalg.svd(Rs.mean(axis=0))
    mean = U @ Vt  # the rotation nearest the mean matrix
    D = Rs @ mean.T
    w = 0.5 * np.stack(
        [D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], axis=1
    )
    return np.std(w, axis=0, ddof=1)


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
    total = 0
    next_time = time.monotonic()
    for i in range(samples):
        for _ in range(ticks):
            if robot.realtime:
                next_time += config.control_period
                time.sleep(max(0.0, next_time - time.monotonic()))
            robot.write(hold)
        js, ps = robot.read(), sensor.read()
        total += 1
        if js.valid and np.all(np.isfinite(js.theta)):
            thetas.append(np.asarray(js.theta))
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
    pos_sigma = np.std(np.array(poses_p), axis=0, ddof=1)
    Rs = np.array(poses_r)
    rpy_sigma = _circular_std(rpy_from_matrix(Rs))
    rot_sigma = _rotation_std(Rs)
    drops = 1.0 - 0.5 * (len(thetas) + len(poses_p)) / total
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
        method="stationary hold at the activation pose, sample standard deviation",
    )
