"""Hardware abstraction layer: the robot/sensor interfaces and their typed samples."""

from kinlearn.hal.description import RobotDescription, check_identity
from kinlearn.hal.ground_truth import GroundTruth, SimulatedRobot, ground_truth_of
from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.robot import LifecycleState, Robot
from kinlearn.hal.samples import Command, JointSample, PoseSample

__all__ = [
    "Command",
    "GroundTruth",
    "JointSample",
    "LifecycleState",
    "PoseSample",
    "PoseSensor",
    "Robot",
    "RobotDescription",
    "SimulatedRobot",
    "check_identity",
    "ground_truth_of",
]
