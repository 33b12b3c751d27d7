"""Shared behaviour of the in-process simulated robots (MuJoCo arm, soft robot).

*Lockstep*: ``realtime = False``; each ``write()`` sets the simulated controls to
the command (an ideal position servo: the commands are already limit-checked by
:class:`~kinlearn.hal.Robot` and jerk-limited by whoever streams them) and
advances simulated time by one control period. ``read()`` returns the current
controls plus seeded encoder noise, time-stamped with simulated time; the pose
sensor (:meth:`pose_sensor`) reads the same state at the same clock.

The simulated robot starts at its home configuration (or ``initial``).
``activate()`` moves the servo target to the measured state, as a real
controller does, so the first command cannot jump.
"""

from __future__ import annotations

from abc import abstractmethod

import numpy as np

from kinlearn.errors import LifecycleError
from kinlearn.hal.config import RobotConfig
from kinlearn.hal.description import RobotDescription
from kinlearn.hal.ground_truth import SimulatedRobot
from kinlearn.hal.robot import LifecycleState, Robot
from kinlearn.hal.samples import JointSample
from kinlearn.robots.measurement_noise import JOINT_STREAM, POSE_STREAM, MeasurementNoise
from kinlearn.robots.simulated_pose_sensor import SimulatedPoseSensor


class LockstepRobot(Robot, SimulatedRobot):
    """Base of the simulated backends; subclasses compute the tip pose of ``theta``."""

    realtime = False

    def __init__(self, config: RobotConfig, *, initial=None) -> None:
        super().__init__()
        self.config = config
        self._spec = config.robot_description()
        self._theta = np.array(self._spec.home if initial is None else initial, dtype=np.float64)
        if self._theta.shape != (self._spec.dof,):
            raise ValueError(f"initial configuration must have {self._spec.dof} values")
        self._period = float(self._spec.control_period)
        self._t = 0.0
        self._seq = 0
        self._tip_dirty = True
        self._joint_noise = MeasurementNoise(config.noise, stream=JOINT_STREAM)

    # -- subclass hooks -----------------------------------------------------------
    @abstractmethod
    def _tip_pose(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True tip position (3,) and rotation (3, 3) of the current state."""

    # -- Robot hooks ----------------------------------------------------------------
    def _configure(self) -> RobotDescription:
        return self._spec

    def _activate(self, hold: np.ndarray) -> None:
        self._set_theta(hold)

    def _read(self) -> JointSample:
        theta, valid = self._joint_noise.joints(self._theta)
        self._seq += 1
        return JointSample(self._t, theta, valid, self._seq)

    def _write(self, theta: np.ndarray) -> None:
        self._set_theta(theta)
        self._t += self._period

    def _set_theta(self, theta: np.ndarray) -> None:
        self._theta[:] = theta
        self._tip_dirty = True

    # -- simulation -------------------------------------------------------------------
    @property
    def sim_time(self) -> float:
        """Simulated time, s (advances one control period per ``write()``)."""
        return self._t

    def true_theta(self) -> np.ndarray:
        """The simulated controls without noise (ground truth, for evaluation only)."""
        return self._theta.copy()

    def reset(self, theta=None) -> None:
        """Simulator only: put the robot at ``theta`` (default home) while not active."""
        if self.state is LifecycleState.ACTIVE:
            raise LifecycleError("reset() refused while active: deactivate() first")
        theta = self._spec.home if theta is None else np.asarray(theta, dtype=np.float64)
        if not self._spec.within_limits(theta):
            raise ValueError("reset(): configuration outside the position limits")
        self._set_theta(theta)

    def set_clock(self, t: float) -> None:
        """Simulator only: set the robot clock to ``t`` s while not active (a collector that
        opens the robot per motion sets it so the clock runs on across motions)."""
        if self.state is LifecycleState.ACTIVE:
            raise LifecycleError("set_clock() refused while active: deactivate() first")
        self._t = float(t)

    def true_tip(self) -> tuple[float, np.ndarray, np.ndarray]:
        """``(t, position, rotation)`` of the simulated tip now, without noise."""
        if self._tip_dirty:
            self._tip_p, self._tip_R = self._tip_pose(self._theta)
            self._tip_dirty = False
        return self._t, self._tip_p.copy(), self._tip_R.copy()

    def pose_sensor(self) -> SimulatedPoseSensor:
        """A simulated tip tracker reading this simulation (ground truth + seeded noise)."""
        return SimulatedPoseSensor(
            self.true_tip, MeasurementNoise(self.config.noise, stream=POSE_STREAM)
        )
