"""A simulated tip tracker: the simulator's ground-truth tip pose plus seeded noise.

It reads the same simulation as the robot it belongs to (through a callable that
returns ``(t, position, rotation)`` of the current simulated state), so its time
stamps are simulated time, like the robot's joint samples.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.samples import PoseSample
from kinlearn.robots.measurement_noise import MeasurementNoise

TruthSource = Callable[[], tuple[float, np.ndarray, np.ndarray]]


class SimulatedPoseSensor(PoseSensor):
    """``PoseSensor`` over a simulator: ``read()`` = ground truth + :class:`MeasurementNoise`."""

    def __init__(self, truth: TruthSource, noise: MeasurementNoise) -> None:
        super().__init__()
        self._truth = truth
        self._noise = noise
        self._seq = 0

    def _read(self) -> PoseSample:
        t, position, rotation = self._truth()
        p, R, valid = self._noise.pose(position, rotation)
        self._seq += 1
        return PoseSample(t=t, position=p, rotation=R, valid=valid, seq=self._seq)
