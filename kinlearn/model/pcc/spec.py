"""``PCCSpec``: the shape of a piecewise-constant-curvature tendon robot model (no torch).

``sections`` sections of ``tendons`` tendons each; the controls are the tendon
displacements, section by section (control ``t·k + i`` is tendon ``i`` of section ``k``,
counted from the base); tendon ``i`` of section ``k`` sits at the angle
``σ_k + direction · 2π i / tendons`` about the backbone (``direction`` ±1: the order the
tendons are counted in). The fitted constants are the model folder's tensors
(:mod:`kinlearn.model.pcc.evaluator`).
"""

from __future__ import annotations

from dataclasses import dataclass

from kinlearn.model.spec import SpecDict


@dataclass(frozen=True)
class PCCSpec(SpecDict):
    """Sections, tendons per section and the tendons' counting direction."""

    n_inputs: int
    sections: int
    tendons: int = 3
    direction: int = 1
    kind: str = "pcc"

    def __post_init__(self):
        if self.kind != "pcc":
            raise ValueError("kind must be 'pcc'")
        if self.sections < 1 or self.tendons < 3:
            raise ValueError("needs sections >= 1 and tendons >= 3 per section")
        if self.sections * self.tendons != self.n_inputs:
            raise ValueError(
                f"{self.n_inputs} controls are not {self.sections} sections × "
                f"{self.tendons} tendons"
            )
        if self.direction not in (1, -1):
            raise ValueError("direction must be 1 or -1")

    def tensor_shapes(self) -> dict[str, list[int]]:
        S = self.sections
        return {
            "pcc.radius": [S],  # m, each section's tendons' distance to the backbone
            "pcc.length": [S],  # m, arc length of each section
            "pcc.angle": [S],  # rad, σ_k: the angle of tendon 0 of section k
            "pcc.bend_offset": [S, 2],  # rad, the bend the zero offsets account for
            "pcc.base": [6],  # tracker-frame base: rotation vector (3), position (3, m)
            "pcc.marker": [6],  # tracked body in the tip frame: rotation vector, offset (m)
        }
