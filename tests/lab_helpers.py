"""Shared set-ups of the iiwa14-lab tests: the shipped config with options replaced."""

from __future__ import annotations

from kinlearn.hal.config import NoiseConfig
from kinlearn.hal.registry import load_robot_config, open_robot

QUIET = NoiseConfig(theta_sigma=0.0, position_sigma=0.0, orientation_sigma=0.0, seed=0)


def lab_config(noise: NoiseConfig | None = None, **backend):
    """The shipped iiwa14-lab config with ``backend_options`` keys replaced."""
    config = load_robot_config("iiwa14-lab")
    options = {**config.backend_options, **backend}
    update = {"backend_options": options}
    if noise is not None:
        update["noise"] = noise
    return config.model_copy(update=update)


def lab_robot(noise: NoiseConfig | None = QUIET, **backend):
    """A configured (not activated) iiwa14-lab, noise-free by default."""
    robot = open_robot(lab_config(noise, **backend)).robot
    robot.configure()
    return robot
