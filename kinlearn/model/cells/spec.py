"""``AugNetSpec``: the architecture and normalisation of the paper's four cells (no torch).

Cells: position (3 outputs) and roll, pitch, yaw as ``[sin, cos]`` (2 each). Cells of the
same shape form one group (one batched stack of weights, :meth:`AugNetSpec.groups`).
Normalisation: ``θ̃ = (θ − μ_θ)/s_θ`` per control and ``P̃ = (P − μ_P)/s_P`` per axis
(see :mod:`kinlearn.model.cells.net`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from kinlearn.model.spec import SpecDict, normalise_spec

CELL_NAMES = ("position", "roll", "pitch", "yaw")
CELL_OUTPUTS = {"position": 3, "roll": 2, "pitch": 2, "yaw": 2}


#: smooth activations only: the rate term needs σ'
ACTIVATIONS = ("sigmoid", "tanh", "silu", "softplus")


@dataclass(frozen=True)
class AugNetSpec(SpecDict):
    """Architecture and normalisation: everything needed to rebuild the network."""

    n_inputs: int
    revolute: tuple[bool, ...]
    position_layers: tuple[int, ...]
    angle_layers: tuple[int, ...]
    activation: str = "silu"
    sincos_inputs: bool = False
    input_offset: tuple[float, ...] = ()
    input_scale: tuple[float, ...] = ()
    position_offset: tuple[float, ...] = (0.0, 0.0, 0.0)
    position_scale: tuple[float, ...] = (1.0, 1.0, 1.0)
    cells: tuple[str, ...] = field(default=CELL_NAMES)

    def __post_init__(self):
        for key in ("position_layers", "angle_layers"):
            object.__setattr__(self, key, tuple(int(v) for v in getattr(self, key)))
        normalise_spec(self)
        if tuple(self.cells) != CELL_NAMES:
            raise ValueError(f"cells must be {CELL_NAMES}")

    @property
    def encoded_dim(self) -> int:
        if not self.sincos_inputs:
            return self.n_inputs
        return self.n_inputs + sum(self.revolute)

    def groups(self) -> list[tuple[tuple[str, ...], tuple[int, ...], int]]:
        """Cells of the same shape train as one stack: ``[(names, hidden, out_dim)]``."""
        if self.position_layers == self.angle_layers:
            return [(CELL_NAMES, self.position_layers, 3)]
        return [(("position",), self.position_layers, 3), (CELL_NAMES[1:], self.angle_layers, 2)]

    def tensor_shapes(self) -> dict[str, list[int]]:
        """The model folder's tensors: per group and layer ``W (k, out, in)``, ``b (k, out)``."""
        shapes = {}
        for names, hidden, out in self.groups():
            key = "+".join(names)
            sizes = (self.encoded_dim, *hidden, out)
            for layer, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
                shapes[tensor_name(key, "W", layer)] = [len(names), fan_out, fan_in]
                shapes[tensor_name(key, "b", layer)] = [len(names), fan_out]
        return shapes


def tensor_name(group: str, kind: str, layer: int) -> str:
    """``"<group>.<W|b><layer>"``, e.g. ``"position.W0"``, ``"roll+pitch+yaw.b2"``."""
    return f"{group}.{kind}{layer}"


ARCHITECTURE_FIELDS = (
    "n_inputs",
    "revolute",
    "position_layers",
    "angle_layers",
    "activation",
    "sincos_inputs",
)
