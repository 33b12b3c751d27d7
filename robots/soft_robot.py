"""``backend: constant_curvature`` — the simulated 3-segment soft robot, in process, lockstep.

Same conventions as the MuJoCo arm (:mod:`kinlearn.robots.lockstep_robot`): an ideal
position servo on the controls ``[ρ1, Ψ1, ρ2, Ψ2, ρ3, Ψ3]``, simulated time advanced by
one control period per ``write()``, seeded noise on what is read. The tip pose comes
from the closed-form model (:class:`~kinlearn.robots.constant_curvature.ConstantCurvature`);
a MuJoCo chain that follows the arcs (:class:`~kinlearn.robots.soft_scene.SoftScene`)
is built only to render it.

``backend_options`` (validated by :class:`SoftRobotOptions`, unknown keys are errors)::

    segment_lengths: [0.026667, 0.026667, 0.026667]   # m, base to tip (80 mm in all)
    pieces_per_segment: 8                             # links per segment in the scene
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, field_validator

from kinlearn.errors import ConfigError
from kinlearn.hal.config import RobotConfig, StrictModel
from kinlearn.robots.constant_curvature import ConstantCurvature
from kinlearn.robots.lockstep_robot import LockstepRobot
from kinlearn.robots.scene_renderer import render_scene


class SoftRobotOptions(StrictModel):
    segment_lengths: list[float] = Field(
        default_factory=lambda: [0.08 / 3] * 3, min_length=1, description="m, base to tip"
    )
    pieces_per_segment: int = Field(8, ge=1, le=64)

    @field_validator("segment_lengths")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if any(length <= 0 for length in v):
            raise ValueError("segment lengths must be positive")
        return v


class SoftRobot(LockstepRobot):
    """Constant-curvature soft robot with 2 controls (bend ρ, plane Ψ) per segment."""

    Options = SoftRobotOptions

    def __init__(self, config: RobotConfig, options: SoftRobotOptions) -> None:
        n = 2 * len(options.segment_lengths)
        if len(config.controls) != n:
            raise ConfigError(
                f"{len(options.segment_lengths)} segments need {n} controls, "
                f"the config has {len(config.controls)}",
                file=config.source,
                field="controls",
            )
        super().__init__(config)
        self.options = options
        self._model = ConstantCurvature(
            options.segment_lengths, robot_identity=self._spec.identity()
        )
        self._scene = None

    @classmethod
    def from_config(cls, config: RobotConfig, options: SoftRobotOptions) -> SoftRobot:
        """``options``: ``backend_options`` as the registry validated them."""
        return cls(config, options)

    def _tip_pose(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._model.fk_one(theta)

    def ground_truth(self) -> ConstantCurvature:
        """The closed-form CC model (evaluation and tests only; never for learning)."""
        return self._model

    def scene(self):
        """The MuJoCo chain that follows the arcs (built on first use)."""
        if self._scene is None:
            from kinlearn.robots.soft_scene import SoftScene

            self._scene = SoftScene(
                self.options.segment_lengths, pieces=self.options.pieces_per_segment
            )
        return self._scene

    def render_frame(self, theta=None, *, width: int = 640, height: int = 480) -> np.ndarray:
        """An RGB image ``(H, W, 3)`` of the robot at ``theta`` (default: its current state)."""
        scene = self.scene()
        data = scene.set_controls(self._theta if theta is None else theta)
        total = float(sum(self.options.segment_lengths))
        return render_scene(
            scene.model,
            data,
            lookat=(0.0, 0.0, 0.4 * total),
            distance=2.3 * total,
            width=width,
            height=height,
        )
