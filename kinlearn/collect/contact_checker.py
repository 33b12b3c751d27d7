"""Keep excitation motions free of contacts and inside an optional workspace box.

Built from a robot config's ``collision_model`` (an MJCF, its own geometry: this is
known geometry, not the learnt model, so it is valid for the real robot too) and
``workspace_box``. A configuration is *free* when MuJoCo reports no contact between
the model's own geoms (link–link, link–floor, per the MJCF's filters) and, if a box
is given, the tip site lies inside it.
"""

from __future__ import annotations

import logging

import numpy as np

from kinlearn.errors import ConfigError
from kinlearn.hal.config import RobotConfig

log = logging.getLogger(__name__)


class ContactChecker:
    """``free(theta (N, n)) -> (N,) bool``; ``None`` from :meth:`from_config` when unused."""

    def __init__(self, kinematics, *, box: np.ndarray | None = None, clearance: float = 0.0):
        self.kinematics = kinematics
        self.box = None if box is None else np.asarray(box, dtype=np.float64)
        self.clearance = float(clearance)

    @classmethod
    def from_config(cls, config: RobotConfig) -> ContactChecker | None:
        if config.collision_model is None:
            if config.workspace_box is not None:
                raise ConfigError(
                    "workspace_box needs a collision_model (MJCF) to locate the tip",
                    file=config.source,
                    field="workspace_box",
                )
            return None
        # Imported here: robots without a collision model never load MuJoCo.
        from kinlearn.robots.mujoco_kinematics import MujocoKinematics, load_mjcf

        path = config.resolve(config.collision_model)
        model = load_mjcf(path, file=config.source, field="collision_model")
        identity = config.robot_description().identity()
        kin = MujocoKinematics(model, robot_identity=identity)
        if kin.dof != len(config.controls):
            raise ConfigError(
                f"collision model has {kin.dof} joints, the robot {len(config.controls)} controls",
                file=config.source,
                field="collision_model",
            )
        box = None
        if config.workspace_box is not None:
            box = np.asarray(config.workspace_box, dtype=np.float64)
            if box.shape != (2, 3) or np.any(box[0] >= box[1]):
                raise ConfigError(
                    "expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max",
                    file=config.source,
                    field="workspace_box",
                )
        return cls(kin, box=box)

    def free(self, theta: np.ndarray) -> np.ndarray:
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        ok = ~self.kinematics.in_collision(theta, clearance=self.clearance)
        if self.box is not None:
            P = self.kinematics.tip_positions(theta)
            ok &= np.all((P >= self.box[0]) & (P <= self.box[1]), axis=1)
        return ok

    __call__ = free
