"""What every model kind's spec shares: the JSON round trip and the normalisation fields.

A spec is a frozen dataclass holding a model's architecture and normalisation, everything
needed to rebuild it; no torch (``kinlearn execute`` loads models without it).
"""

from __future__ import annotations

from dataclasses import asdict


class SpecDict:
    """JSON round trip of a frozen spec dataclass (tuples as lists), shared by every
    kind's spec."""

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, data: dict):
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown architecture fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def normalise_spec(spec) -> None:
    """Check and fill a frozen spec's ``revolute`` and normalisation fields in place.

    Shared by every kind's spec: one entry per
    input for ``revolute``, ``input_offset`` (default 0) and ``input_scale`` (default 1),
    three for ``position_offset`` and ``position_scale``, every scale positive.
    """
    n = spec.n_inputs
    object.__setattr__(spec, "revolute", tuple(bool(r) for r in spec.revolute))
    for key in ("input_offset", "input_scale", "position_offset", "position_scale"):
        object.__setattr__(spec, key, tuple(float(v) for v in getattr(spec, key)))
    if not spec.input_offset:
        object.__setattr__(spec, "input_offset", (0.0,) * n)
    if not spec.input_scale:
        object.__setattr__(spec, "input_scale", (1.0,) * n)
    if len(spec.revolute) != n or len(spec.input_offset) != n or len(spec.input_scale) != n:
        raise ValueError("revolute, input_offset and input_scale need one entry per input")
    if len(spec.position_offset) != 3 or len(spec.position_scale) != 3:
        raise ValueError("position_offset and position_scale need 3 entries")
    if min(spec.input_scale + spec.position_scale) <= 0:
        raise ValueError("normalisation scales must be positive")
