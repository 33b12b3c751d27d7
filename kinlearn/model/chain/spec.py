"""``ChainSpec``: the architecture and normalisation of a chain model (no torch).

Rank ``r``, columns ``q``, harmonics ``H`` of the cores ``M_k(θ) = Σ_f φ_f(u_{c(k)}) G_{k,f}``
and the control of each core (``slots``); see :mod:`kinlearn.model.chain.net`.
"""

from __future__ import annotations

from dataclasses import dataclass

from kinlearn.model.spec import SpecDict, normalise_spec

OUTPUTS = 12  # P (3), R row-major (9)


@dataclass(frozen=True)
class ChainSpec(SpecDict):
    """Architecture and normalisation of a :class:`ChainNet`."""

    n_inputs: int
    revolute: tuple[bool, ...]
    rank: int = 16
    columns: int = 4
    harmonics: int = 1
    input_offset: tuple[float, ...] = ()
    input_scale: tuple[float, ...] = ()
    position_offset: tuple[float, ...] = (0.0, 0.0, 0.0)
    position_scale: tuple[float, ...] = (1.0, 1.0, 1.0)
    slots: tuple[int, ...] = ()  # control of each core in product order; () = 0 … n−1
    kind: str = "chain"

    def __post_init__(self):
        normalise_spec(self)
        if min(self.rank, self.columns, self.harmonics) < 1:
            raise ValueError("rank, columns and harmonics must be >= 1")
        if self.kind != "chain":
            raise ValueError("kind must be 'chain'")
        if self.slots:
            object.__setattr__(self, "slots", tuple(int(i) for i in self.slots))
            if set(self.slots) != set(range(self.n_inputs)):
                raise ValueError(
                    f"slots must name every control 0..{self.n_inputs - 1} (at least once), "
                    f"got {list(self.slots)}"
                )

    @property
    def n_features(self) -> int:
        return 1 + 2 * self.harmonics

    @property
    def core_controls(self) -> tuple[int, ...]:
        """The control of each core, in product order."""
        return self.slots or tuple(range(self.n_inputs))

    @property
    def n_cores(self) -> int:
        return len(self.core_controls)

    def tensor_shapes(self) -> dict[str, list[int]]:
        r, q = self.rank, self.columns
        return {
            "chain.G": [self.n_cores, self.n_features, r, r],
            "chain.V": [r, q],
            "chain.W": [OUTPUTS, r * q],
            "chain.b": [OUTPUTS],
        }
