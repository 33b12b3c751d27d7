"""``CompliantSpec``: the architecture and normalisation of a compliant-chain model (no torch).

The pose chain's rank ``r``, columns ``q``, harmonics ``H`` (as
:class:`~kinlearn.model.chain.spec.ChainSpec`, each control once, in order) and the rank
``r_U`` and harmonics ``H_U`` of the potential chain; see
:mod:`kinlearn.model.compliant.net`.
"""

from __future__ import annotations

from dataclasses import dataclass

from kinlearn.model.chain.spec import OUTPUTS, ChainSpec
from kinlearn.model.spec import SpecDict, normalise_spec


@dataclass(frozen=True)
class CompliantSpec(SpecDict):
    """Architecture and normalisation of a :class:`CompliantNet`."""

    n_inputs: int
    revolute: tuple[bool, ...]
    rank: int = 4
    columns: int = 4
    harmonics: int = 1
    potential_rank: int = 5
    potential_harmonics: int = 1
    input_offset: tuple[float, ...] = ()
    input_scale: tuple[float, ...] = ()
    position_offset: tuple[float, ...] = (0.0, 0.0, 0.0)
    position_scale: tuple[float, ...] = (1.0, 1.0, 1.0)
    kind: str = "compliant"

    def __post_init__(self):
        normalise_spec(self)
        sizes = (self.rank, self.columns, self.harmonics)
        if min(sizes + (self.potential_rank, self.potential_harmonics)) < 1:
            raise ValueError("ranks, columns and harmonics must be >= 1")
        if self.kind != "compliant":
            raise ValueError("kind must be 'compliant'")

    @property
    def n_features(self) -> int:
        return 1 + 2 * self.harmonics

    @property
    def potential_features(self) -> int:
        return 1 + 2 * self.potential_harmonics

    def chain_spec(self) -> ChainSpec:
        """The pose chain's own spec (evaluated at the link angles ``θ + δ``)."""
        return ChainSpec(
            n_inputs=self.n_inputs,
            revolute=self.revolute,
            rank=self.rank,
            columns=self.columns,
            harmonics=self.harmonics,
            input_offset=self.input_offset,
            input_scale=self.input_scale,
            position_offset=self.position_offset,
            position_scale=self.position_scale,
        )

    def tensor_shapes(self) -> dict[str, list[int]]:
        n, r, q, ru = self.n_inputs, self.rank, self.columns, self.potential_rank
        return {
            "chain.G": [n, self.n_features, r, r],
            "chain.V": [r, q],
            "chain.W": [OUTPUTS, r * q],
            "chain.b": [OUTPUTS],
            "potential.E": [n, self.potential_features, ru, ru],
            "potential.a": [ru],
            "potential.v": [ru],
            "potential.c": [n],
        }
