"""The one registry of backends, and loading robots by name or file.

Backends are declared once, here, as ``name -> "module:Class"`` so that a
config can name them and ``kinlearn robots`` can list them without importing
every transport. A backend class provides:

- ``Options``: a pydantic model of its ``backend_options`` (unknown keys are errors),
- ``from_config(config: RobotConfig, options: Options) -> Robot``,
- ``pose_sensor() -> PoseSensor``: the tip tracker that goes with it, used when the
  config names no separate ``pose_sensor``.

Pose sensor backends (``pose_sensor.backend`` in a config) have ``Options`` and
``from_config(config: RobotConfig, options) -> PoseSensor``. The options are validated
here and only here (:func:`backend_options`, :func:`pose_sensor_options`); a backend
receives them validated.

A backend is simulated if its class is a :class:`~kinlearn.hal.ground_truth.SimulatedRobot`
(:func:`is_simulated`); :func:`shipped_ground_truth` opens the ground truth of the shipped
simulated robot a dataset or model was recorded on, for reports.

Shipped robots live in ``kinlearn.robots`` (the repo's ``robots/``): the folder
``robots/<name>/robot.yaml`` is robot ``<name>``; another ``robots/<name>/<variant>.yaml``
is robot ``<name>-<variant>`` (e.g. ``iiwa14-zenoh``). Its shipped path files (tasks for
``kinlearn execute``) are ``robots/<name>/paths/<task>.yaml``, named ``<name>/<task>``.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from kinlearn.errors import ConfigError
from kinlearn.hal.config import RobotConfig, load_yaml_model, validate_model
from kinlearn.hal.ground_truth import GroundTruth, SimulatedRobot, ground_truth_of
from kinlearn.hal.pose_sensor import PoseSensor
from kinlearn.hal.robot import Robot

log = logging.getLogger(__name__)

BACKENDS: dict[str, str] = {
    "mujoco": "kinlearn.robots.mujoco_arm:MujocoArm",
    "mujoco_lab": "kinlearn.robots.lab_arm:LabArm",
    "constant_curvature": "kinlearn.robots.soft_robot:SoftRobot",
    "tendon": "kinlearn.robots.tendon_robot:TendonRobot",
    "zenoh": "kinlearn.drivers.zenoh_robot:ZenohRobot",
    "can": "kinlearn.drivers.can_robot:CanRobot",
    "ros2": "kinlearn.drivers.ros2_robot:Ros2Robot",
}

POSE_SENSORS: dict[str, str] = {
    "zenoh": "kinlearn.drivers.zenoh_pose_sensor:ZenohPoseSensor",
    "ros2": "kinlearn.drivers.ros2_pose_sensor:Ros2PoseSensor",
}

BACKEND_SUMMARY: dict[str, str] = {
    "mujoco": "MuJoCo-simulated serial arm (kinematic position servo), in process",
    "mujoco_lab": "MuJoCo lab arm: dynamics, elastic joints, servos, kinematic errors, mocap",
    "constant_curvature": "closed-form constant-curvature soft robot, in process",
    "tendon": "MuJoCo tendon-driven continuum robot: NiTi rod, pull-only tendons, gravity, mocap",
    "zenoh": "a robot behind a kinlearn Zenoh driver (another process or machine)",
    "can": "per-joint motor controllers on a CAN bus (python-can)",
    "ros2": "a ros2_control arm over rmw_zenoh (JointState in, Float64MultiArray out), no ROS",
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


def backend_options(config: RobotConfig):
    """The config's ``backend_options`` validated by its backend's ``Options``."""
    cls = backend_class(config.backend, file=config.source)
    return validate_model(
        cls.Options, config.backend_options, file=config.source, prefix="backend_options"
    )


def pose_sensor_options(config: RobotConfig):
    """The config's ``pose_sensor.options`` validated (``None``: no separate pose sensor)."""
    if config.pose_sensor is None:
        return None
    scls = pose_sensor_class(config.pose_sensor.backend, file=config.source)
    return validate_model(
        scls.Options, config.pose_sensor.options, file=config.source, prefix="pose_sensor.options"
    )


def is_simulated(config: RobotConfig) -> bool:
    """Whether the config's backend simulates the robot (has ground truth); checked on the
    class, so nothing is built or connected."""
    cls = backend_class(config.backend, file=config.source)
    return isinstance(cls, type) and issubclass(cls, SimulatedRobot)


def load_robot_config(name_or_path: str | Path) -> RobotConfig:
    """Load and fully validate a robot config, including its backend's options."""
    config, _, _ = _load(name_or_path)
    return config


def _load(name_or_path: str | Path):
    path = resolve_robot(name_or_path)
    config = load_yaml_model(path, RobotConfig)
    config = config.model_copy(update={"source": path.resolve()})
    return config, backend_options(config), pose_sensor_options(config)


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


def build_robot(config: RobotConfig, options=None) -> Robot:
    """The config's robot (not yet configured); ``options``: its validated backend options
    (validated here if not given)."""
    if options is None:
        options = backend_options(config)
    return backend_class(config.backend, file=config.source).from_config(config, options)


def open_robot(config: RobotConfig | str | Path) -> RobotHandle:
    """Build (not yet configure) the robot and pose sensor a config describes."""
    if isinstance(config, RobotConfig):
        options, sensor_options = backend_options(config), pose_sensor_options(config)
    else:
        config, options, sensor_options = _load(config)
    robot = build_robot(config, options)
    if config.pose_sensor is None:
        sensor = robot.pose_sensor()
    else:
        scls = pose_sensor_class(config.pose_sensor.backend, file=config.source)
        sensor = scls.from_config(config, sensor_options)
    return RobotHandle(config=config, robot=robot, sensor=sensor)


@contextlib.contextmanager
def shipped_ground_truth(robot_identity: dict) -> Iterator[GroundTruth | None]:
    """The ground truth of the shipped simulated robot with this identity, while inside.

    ``None`` when no shipped robot has that name, it is not simulated, it cannot be opened
    (logged) or its identity differs (limits changed since the recording: logged).
    """
    name = robot_identity.get("name")
    if name not in shipped_robots():
        yield None
        return
    try:
        handle = open_robot(name)
    except Exception as err:  # noqa: BLE001 - the report then goes without ground truth
        log.warning("cannot open robot %r for ground truth: %s", name, err)
        yield None
        return
    with handle:
        gt = ground_truth_of(handle.robot)
        if gt is not None and dict(gt.robot_identity) != dict(robot_identity):
            log.warning("shipped robot %r differs from the recorded one: no ground truth", name)
            gt = None
        yield gt
