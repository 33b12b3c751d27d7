"""The AugNet loss on an :class:`~kinlearn.model.mlp.net.MLPNet`: the chain's loss on
``[P̃; R]`` (value, rate and ``‖R Rᵀ − I‖²``; :mod:`kinlearn.model.chain.objective`), the
checkpoint the whole network (torch)."""

from __future__ import annotations

import math

import numpy as np
import torch

from kinlearn.data.training_set import TrainingSet
from kinlearn.model.chain.objective import ChainObjective
from kinlearn.model.mlp.net import MLPNet
from kinlearn.model.mlp.spec import MLPSpec


def make_mlp_spec(ts: TrainingSet, settings) -> MLPSpec:
    """Architecture from ``settings`` (``mlp_layers``, ``activation``), normalisation from
    the training rows (the training range onto [−1, 1])."""
    rev = np.asarray(ts.revolute, dtype=bool)
    lo, hi = np.min(ts.theta, axis=0), np.max(ts.theta, axis=0)
    half = np.where(hi - lo > 1e-12, (hi - lo) / 2, 1.0)
    s = np.std(ts.position, axis=0)
    act = settings.activation if settings.activation in ("silu", "tanh", "softplus") else "silu"
    return MLPSpec(
        n_inputs=ts.theta.shape[1],
        revolute=tuple(bool(r) for r in rev),
        layers=tuple(settings.mlp_layers),
        activation=act,
        input_offset=tuple(np.where(rev, 0.0, (lo + hi) / 2)),
        input_scale=tuple(np.where(rev, 1.0, half)),
        position_offset=tuple(np.mean(ts.position, axis=0)),
        position_scale=tuple(np.where(s > 1e-9, s, 1.0)),
    )


class MLPObjective(ChainObjective):
    """The chain's objective with an MLP for the network."""

    def make_spec(self, ts: TrainingSet, settings) -> MLPSpec:
        return make_mlp_spec(ts, settings)

    def make_net(self, spec: MLPSpec, *, generator: torch.Generator) -> MLPNet:
        return MLPNet(spec, generator=generator)

    def best_val_loss(self, best):
        v = best.get("chain", math.inf)
        return v if math.isfinite(v) else None
