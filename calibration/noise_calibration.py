"""A calibration file: measurement noise σ per channel, the smoother's R.

YAML, written by ``kinlearn calibrate`` (see :mod:`kinlearn.collect.noise_hold`)
or shipped per robot in ``calibration/defaults/<robot>.yaml``::

    robot: iiwa14
    robot_identity: {name: iiwa14, controls: [...], limits_hash: ...}
    theta_sigma: [...]      # one per control, control units
    position_sigma: [x, y, z]   # m
    rpy_sigma: [roll, pitch, yaw]   # rad
    rotation_sigma: [x, y, z]   # rad, rotation-vector noise about the base axes
    samples: 400            # readings the estimate used
    drop_fraction: 0.005    # invalid readings seen
    method: stationary hold, sample standard deviation

A file belongs to a robot by name and control names; a different ``limits_hash``
only logs a warning (noise does not depend on the limits).
"""

from __future__ import annotations

import logging
from importlib import resources
from pathlib import Path

import numpy as np
import yaml
from pydantic import Field

from kinlearn.errors import ConfigError
from kinlearn.hal.config import RobotConfig, StrictModel, load_yaml_model

log = logging.getLogger(__name__)


class NoiseCalibration(StrictModel):
    robot: str
    robot_identity: dict
    theta_sigma: list[float]
    position_sigma: list[float] = Field(min_length=3, max_length=3)
    rpy_sigma: list[float] = Field(min_length=3, max_length=3)
    rotation_sigma: list[float] | None = Field(None, min_length=3, max_length=3)
    samples: int = Field(0, ge=0)
    drop_fraction: float = Field(0.0, ge=0, le=1)
    method: str = ""

    @property
    def quaternion_sigma(self) -> float:
        """σ of each unit-quaternion component: ``δq = ½ δω ⊗ q``, so about σ_rot / 2.

        Without ``rotation_sigma`` (older files) the RMS of the RPY σ stands in for it.
        """
        rot = self.rotation_sigma if self.rotation_sigma is not None else self.rpy_sigma
        return 0.5 * float(np.sqrt(np.mean(np.square(rot))))

    @classmethod
    def load(cls, path: str | Path) -> NoiseCalibration:
        calib = load_yaml_model(path, cls)
        for key in ("theta_sigma", "position_sigma", "rpy_sigma", "rotation_sigma"):
            if any(v < 0 for v in getattr(calib, key) or ()):
                raise ConfigError("σ must be non-negative", file=path, field=key)
        return calib

    def check_robot(self, config: RobotConfig, *, file: str | Path | None) -> None:
        identity = config.robot_description().identity()
        theirs = self.robot_identity
        for key in ("name", "controls"):
            if theirs.get(key) != identity[key]:
                raise ConfigError(
                    f"calibration is for robot {theirs.get(key)!r}, not {identity[key]!r}",
                    file=file,
                    field=f"robot_identity.{key}",
                )
        if len(self.theta_sigma) != len(config.controls):
            raise ConfigError(
                f"{len(self.theta_sigma)} values for {len(config.controls)} controls",
                file=file,
                field="theta_sigma",
            )
        if theirs.get("limits_hash") != identity["limits_hash"]:
            log.warning("calibration %s was made with other limits of %s", file, config.name)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


def default_calibration_path(robot_name: str) -> Path | None:
    """The shipped calibration of a robot, if there is one."""
    path = Path(str(resources.files("kinlearn.calibration"))) / "defaults" / f"{robot_name}.yaml"
    return path if path.is_file() else None
