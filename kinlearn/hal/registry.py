"""The one registry of backends, and loading robots by name or file.

Backends are declared once, here, as ``name -> "module:Class"`` so that a
config can name them and ``kinlearn robots`` can list them without importing
every transport. A backend class provides:

- ``Options``: a pydantic model of its ``backend_options`` (unknown keys are errors),
- ``from_config(config: RobotConfig) -> Robot``,
- ``pose_sensor() -> PoseSensor``: the tip tracker that goes with it, used when the
  config names no separate ``pose_sensor``.

Pose sensor backends (``pose_sensor.backend`` in a config) have ``Options`` and
``from_config(config: RobotConfig, options) -> PoseSensor``.

Shipped robots live in ``kinlearn.robots`` (the repo's ``robots/``): the folder
``robots/<name>/robot.yaml`` is robot ``<name>``; another ``robots/<name>/<variant>.yaml``
is robot ``<name>-<variant>`` (e.g. ``iiwa14-zenoh``). Its shipped path files (tasks for
``kinlearn execute``) are ``robots/<name>/paths/<task>.yaml``, named ``<name>/<task>``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from kinlearn.errors import ConfigError
from kinlearn.hal.config import RobotConfig, load_yaml_model, validate_model
from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.robot import Robot

BACKENDS: dict[str, str] = {
    "mujoco": "kinlearn.robots.mujoco_arm:MujocoArm",
    "constant_curvature": "kinlearn.robots.soft_robot:SoftRobot",
    "zenoh": "kinlearn.drivers.zenoh_robot:ZenohRobot",
    "can": "kinlearn.drivers.can_robot:CanRobot",
}

POSE_SENSORS: dict[str, str] = {
    "zenoh": "kinlearn.drivers.zenoh_pose_sensor:ZenohPoseSensor",
}

BACKEND_SUMMARY: dict[str, str] = {
    "mujoco": "MuJoCo-simulated serial arm (kinematic position servo), in process",
    "constant_curvature": "closed-form constant-curvature soft robot, in process",
    "zenoh": "a robot behind a kinlearn Zenoh driver (another process or machine)",
    "can": "per-joint motor controllers on a CAN bus (python-can)",
}


def _import(target: str):
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def backend_class(name: str, *, file: str | Path | None = None, field: str = "backend"):
    if name not in BACKENDS:
        choices = ", ".join(sorted(BACKENDS))
        raise ConfigError(f"unknown backend {name!r} (known: {choices})", file=file, field=field)
    return _import(BACKENDS[name])


def pose_sensor_class(name: str, *, file: str | Path | None = None):
    if name not in POSE_SENSORS:
        choices = ", ".join(sorted(POSE_SENSORS))
        raise ConfigError(
            f"unknown pose sensor backend {name!r} (known: {choices})",
            file=file,
            field="pose_sensor.backend",
        )
    return _import(POSE_SENSORS[name])


def robots_dir() -> Path:
    return Path(str(resources.files("kinlearn.robots")))


def shipped_robots() -> dict[str, Path]:
    """Shipped robot names → config files."""
    found: dict[str, Path] = {}
    root = robots_dir()
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("_")):
        for file in sorted(folder.glob("*.yaml")):
            name = folder.name if file.stem == "robot" else f"{folder.name}-{file.stem}"
            found[name] = file
    return found


def shipped_paths() -> dict[str, Path]:
    """Shipped path files: ``"<robot>/<task>"`` → ``robots/<robot>/paths/<task>.yaml``."""
    root = robots_dir()
    return {
        f"{file.parent.parent.name}/{file.stem}": file
        for file in sorted(root.glob("*/paths/*.yaml"))
    }


def resolve_robot(name_or_path: str | Path) -> Path:
    """A robot name (shipped) or a path to a robot config file."""
    text = str(name_or_path)
    if text.endswith((".yaml", ".yml")) or "/" in text or Path(text).is_file():
        path = Path(text)
        if not path.is_file():
            raise ConfigError("robot config file not found", file=path)
        return path
    shipped = shipped_robots()
    if text not in shipped:
        raise ConfigError(
            f"unknown robot {text!r} (shipped: {', '.join(shipped)}; or give a .yaml file)",
            field="robot",
        )
    return shipped[text]


def load_robot_config(name_or_path: str | Path) -> RobotConfig:
    """Load and fully validate a robot config, including its backend's options."""
    path = resolve_robot(name_or_path)
    config = load_yaml_model(path, RobotConfig)
    config = config.model_copy(update={"source": path.resolve()})
    cls = backend_class(config.backend, file=path)
    validate_model(cls.Options, config.backend_options, file=path, prefix="backend_options")
    if config.pose_sensor is not None:
        scls = pose_sensor_class(config.pose_sensor.backend, file=path)
        validate_model(
            scls.Options, config.pose_sensor.options, file=path, prefix="pose_sensor.options"
        )
    return config


@dataclass
class RobotHandle:
    """A robot and its tip tracker, opened from one config."""

    config: RobotConfig
    robot: Robot
    sensor: PoseSensor

    def close(self) -> None:
        try:
            self.robot.close()
        finally:
            self.sensor.close()

    def __enter__(self) -> RobotHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_robot(config: RobotConfig | str | Path) -> RobotHandle:
    """Build (not yet configure) the robot and pose sensor a config describes."""
    if not isinstance(config, RobotConfig):
        config = load_robot_config(config)
    cls = backend_class(config.backend, file=config.source)
    robot = cls.from_config(config)
    if config.pose_sensor is None:
        sensor = robot.pose_sensor()
    else:
        scls = pose_sensor_class(config.pose_sensor.backend, file=config.source)
        options = validate_model(scls.Options, config.pose_sensor.options, file=config.source)
        sensor = scls.from_config(config, options)
    return RobotHandle(config=config, robot=robot, sensor=sensor)
