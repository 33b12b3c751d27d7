"""Typed, timestamped samples that cross the HAL.

``JointSample`` times are seconds on the robot's clock (simulated time for simulated
backends, the driver's monotonic clock for real ones). ``PoseSample`` times are seconds
on the *pose sensor's* clock: the robot's for a tracker read with the robot's state
(the simulated ideal trackers), its own for a motion-capture system
(``PoseSensor.own_clock``), whose offset, drift and latency ``kinlearn collect``
estimates. Control values are in the units of the robot's description (rad for
revolute joints, see ``RobotDescription.units``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _frozen_array(values, shape: tuple[int, ...] | None = None) -> np.ndarray:
    array = np.array(values, dtype=np.float64, copy=True)
    if shape is not None and array.shape != shape:
        raise ValueError(f"expected shape {shape}, got {array.shape}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, slots=True)
class JointSample:
    """What ``Robot.read()`` returns: measured control values at time ``t``.

    ``valid`` is False for a dropped or flagged sample; its ``theta`` may then be NaN.
    ``seq`` counts samples from the source, so gaps and reordering can be detected.
    """

    t: float
    theta: np.ndarray
    valid: bool = True
    seq: int = 0

    def __post_init__(self):
        object.__setattr__(self, "theta", _frozen_array(self.theta))


@dataclass(frozen=True, slots=True)
class PoseSample:
    """What ``PoseSensor.read()`` returns: the measured pose at time ``t``.

    ``t`` on the sensor's own clock (see the module docstring); ``position`` in metres
    (3,) and ``rotation`` a 3x3 rotation matrix of the tracked body in ``frame``, the id of
    the sensor's frame: ``"base"`` for the robot's base frame, or the tracker's own world
    frame (e.g. ``"tracker"``), which a model then learns in. ``seq`` counts the sensor's
    samples (a motion-capture system's frame number).
    """

    t: float
    position: np.ndarray
    rotation: np.ndarray
    valid: bool = True
    seq: int = 0
    frame: str = "base"

    def __post_init__(self):
        object.__setattr__(self, "position", _frozen_array(self.position, (3,)))
        object.__setattr__(self, "rotation", _frozen_array(self.rotation, (3, 3)))


@dataclass(frozen=True, slots=True)
class Command:
    """What ``Robot.write()`` takes: target control values (position command)."""

    theta: np.ndarray
    t: float | None = field(default=None)

    def __post_init__(self):
        object.__setattr__(self, "theta", _frozen_array(self.theta))
