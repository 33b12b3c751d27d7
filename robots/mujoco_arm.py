"""``backend: mujoco`` — a serial arm simulated in MuJoCo, in process, lockstep.

Servo mode: **kinematic** (an ideal position servo). ``write()`` sets ``qpos``
to the command and advances simulated time by one control period; no dynamics
are integrated. That is enough and exact here: every command is already checked
against the position and per-period step limits by the HAL and jerk-limited by
the executor (Ruckig), and what kinlearn learns is the kinematics, which a
dynamic servo would only blur with tracking lag. Kinematics are computed lazily
(``mj_kinematics`` only, when the tip pose is asked for), which keeps a
``read()``+``write()`` cycle in the tens of microseconds.

``backend_options`` (validated by :class:`MujocoArmOptions`, unknown keys are errors)::

    model: iiwa14.xml        # MJCF, relative to the robot config file
    tip_site: tip            # site at the flange
    tool_offset: [0, 0, 0]   # m, in the flange frame; the tip is flange + offset
    mode: kinematic          # the only servo mode
"""

from __future__ import annotations

from typing import Literal

import mujoco
import numpy as np
from pydantic import Field

from kinlearn.errors import ConfigError
from kinlearn.hal.config import RobotConfig, StrictModel
from kinlearn.robots.lockstep_robot import LockstepRobot
from kinlearn.robots.mujoco_kinematics import MujocoKinematics, apply_tool_offset, load_mjcf
from kinlearn.robots.scene_renderer import render_scene


class MujocoArmOptions(StrictModel):
    model: str = Field(description="MJCF file, relative to the robot config")
    tip_site: str = "tip"
    tool_offset: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0], min_length=3, max_length=3
    )
    mode: Literal["kinematic"] = "kinematic"


class MujocoArm(LockstepRobot):
    """A MuJoCo arm whose ``qpos`` are the controls (hinges, in control order)."""

    Options = MujocoArmOptions

    def __init__(self, config: RobotConfig, options: MujocoArmOptions, model: mujoco.MjModel):
        super().__init__(config)
        self.options = options
        if model.nq != len(config.controls) or model.nv != model.nq:
            raise ConfigError(
                f"MJCF has {model.nq} position coordinates, the config "
                f"{len(config.controls)} controls",
                file=config.source,
                field="backend_options.model",
            )
        try:
            self._site = int(model.site(options.tip_site).id)
        except KeyError:
            raise ConfigError(
                f"MJCF has no site {options.tip_site!r}",
                file=config.source,
                field="backend_options.tip_site",
            ) from None
        apply_tool_offset(model, self._site, options.tool_offset)
        self.model = model
        self._data = mujoco.MjData(model)
        self._kinematics: MujocoKinematics | None = None

    @classmethod
    def from_config(cls, config: RobotConfig, options: MujocoArmOptions) -> MujocoArm:
        """``options``: ``backend_options`` as the registry validated them."""
        path = config.resolve(options.model)
        model = load_mjcf(path, file=config.source, field="backend_options.model")
        return cls(config, options, model)

    def _tip_pose(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = self._data
        d.qpos[:] = theta
        d.time = self._t
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self._site].copy(), d.site_xmat[self._site].reshape(3, 3).copy()

    def ground_truth(self) -> MujocoKinematics:
        """Exact kinematics of this arm (evaluation and tests only; never for learning)."""
        if self._kinematics is None:
            # Built from the model as loaded, before the tool offset: MujocoKinematics applies it.
            path = self.config.resolve(self.options.model)
            self._kinematics = MujocoKinematics(
                load_mjcf(path, file=self.config.source, field="backend_options.model"),
                robot_identity=self._spec.identity(),
                tip_site=self.options.tip_site,
                tool_offset=self.options.tool_offset,
            )
        return self._kinematics

    def render_frame(self, theta=None, *, width: int = 640, height: int = 480) -> np.ndarray:
        """An RGB image ``(H, W, 3)`` of the arm at ``theta`` (default: its current state)."""
        data = mujoco.MjData(self.model)
        data.qpos[:] = self._theta if theta is None else np.asarray(theta, dtype=np.float64)
        mujoco.mj_forward(self.model, data)
        reach = float(np.sum(np.linalg.norm(self.model.body_pos, axis=1)))
        return render_scene(
            self.model,
            data,
            lookat=(0.0, 0.0, 0.35 * reach),
            distance=1.9 * reach,
            width=width,
            height=height,
        )
