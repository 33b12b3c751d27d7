"""The AugNet loss on a :class:`~kinlearn.model.compliant.net.CompliantNet` (torch).

The chain's objective (:mod:`kinlearn.model.chain.objective`: the same targets, loss and
one checkpoint part), with the compliant net in place of the chain: its spec adds the
potential's rank and harmonics (``compliance_rank``, ``compliance_harmonics``).

The deflection is switched on after the fraction ``compliance_start`` of each member's
steps: until then the member trains as the plain chain (``c = 0``, the potential untouched,
a chain step's cost), then the compliance and the potential refine a chain that already
fits the rigid part. Trained jointly from the first step on, the deflection absorbs what
the chain has not learnt yet (iiwa14-lab, 300 epochs from scratch: 258 mm, against 69 mm
for the chain alone at the same steps).

``warm_start``: a trained chain's tensors (``chain.G``, ``chain.V``, ``chain.W``, ``chain.b``,
of the same spec) copied into each new net's chain; with ``c = 0`` the net is then that chain
exactly, and ``compliance_start = 0`` trains only the refinement (how a form selection can
screen this kind from the chain's full run).
"""

from __future__ import annotations

import numpy as np
import torch

from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import ConfigError
from kinlearn.model.chain.objective import ChainObjective, make_chain_spec
from kinlearn.model.compliant.net import CompliantNet
from kinlearn.model.compliant.spec import CompliantSpec


def make_compliant_spec(ts: TrainingSet, settings) -> CompliantSpec:
    """The chain's architecture and normalisation (:func:`make_chain_spec`) + the potential's."""
    if settings.chain_order is not None:
        raise ConfigError(
            "the compliant model takes each control once, in order (chain_order unset)",
            field="settings.chain_order",
        )
    chain = make_chain_spec(ts, settings)
    return CompliantSpec(
        n_inputs=chain.n_inputs,
        revolute=chain.revolute,
        rank=chain.rank,
        columns=chain.columns,
        harmonics=chain.harmonics,
        potential_rank=settings.compliance_rank,
        potential_harmonics=settings.compliance_harmonics,
        input_offset=chain.input_offset,
        input_scale=chain.input_scale,
        position_offset=chain.position_offset,
        position_scale=chain.position_scale,
    )


class CompliantObjective(ChainObjective):
    """The compliant model's part of training; the loop is the train package's."""

    def make_spec(self, ts: TrainingSet, settings) -> CompliantSpec:
        self._start = settings.compliance_start
        return make_compliant_spec(ts, settings)

    def progress(self, net: CompliantNet, fraction: float) -> None:
        """Switch the deflection on once ``fraction`` of the steps reach ``compliance_start``."""
        net.deflecting = fraction >= getattr(self, "_start", 0.0)

    warm_start: dict[str, np.ndarray] | None = None

    def make_net(self, spec: CompliantSpec, *, generator: torch.Generator) -> CompliantNet:
        net = CompliantNet(spec, generator=generator)
        if self.warm_start is not None:
            own = net.chain.tensors()
            with torch.no_grad():
                for key, tensor in own.items():
                    value = torch.as_tensor(np.asarray(self.warm_start[key]), dtype=tensor.dtype)
                    if value.shape != tensor.shape:
                        raise ValueError(
                            f"warm_start {key}: shape {list(value.shape)}, the spec needs "
                            f"{list(tensor.shape)}"
                        )
                    tensor.copy_(value)
        return net

    def weights(self, net: CompliantNet) -> dict[str, np.ndarray]:
        return {k: v.detach().numpy().copy() for k, v in net.tensors().items()}
