"""``MLPSpec``: the architecture and normalisation of an MLP pose model (no torch).

Inputs: revolute controls as ``[sin θ, cos θ]``, the others as ``(θ − μ)/s`` (the
training range onto [−1, 1]); hidden ``layers`` of a smooth ``activation``; 12 outputs,
``[P̃ (3); R (9, row-major)]`` with ``P̃ = (P − μ_P)/s_P`` (as the chain's).
"""

from __future__ import annotations

from dataclasses import dataclass

from kinlearn.model.spec import SpecDict, normalise_spec

OUTPUTS = 12
ACTIVATIONS = ("silu", "tanh", "softplus")


@dataclass(frozen=True)
class MLPSpec(SpecDict):
    n_inputs: int
    revolute: tuple[bool, ...]
    layers: tuple[int, ...] = (128, 128, 128)
    activation: str = "silu"
    input_offset: tuple[float, ...] = ()
    input_scale: tuple[float, ...] = ()
    position_offset: tuple[float, ...] = (0.0, 0.0, 0.0)
    position_scale: tuple[float, ...] = (1.0, 1.0, 1.0)
    kind: str = "mlp"

    def __post_init__(self):
        object.__setattr__(self, "layers", tuple(int(v) for v in self.layers))
        normalise_spec(self)
        if self.kind != "mlp":
            raise ValueError("kind must be 'mlp'")
        if not self.layers or min(self.layers) < 1:
            raise ValueError("layers: at least one hidden layer of >= 1 unit")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}")

    @property
    def encoded_dim(self) -> int:
        return self.n_inputs + sum(self.revolute)

    def tensor_shapes(self) -> dict[str, list[int]]:
        sizes = (self.encoded_dim, *self.layers, OUTPUTS)
        shapes = {}
        for k, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            shapes[f"mlp.W{k}"] = [b, a]
            shapes[f"mlp.b{k}"] = [b]
        return shapes
