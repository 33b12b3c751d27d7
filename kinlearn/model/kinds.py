"""The registry of model kinds: one line per kind, ``name -> "module:attribute"``.

A kind is a subpackage of :mod:`kinlearn.model` whose ``__init__`` declares a
:class:`ModelKind` (imported on first use, so listing the kinds imports nothing):

- ``spec``: its architecture + normalisation, a frozen dataclass with ``to_dict`` /
  ``from_dict``, ``n_inputs`` and ``tensor_shapes()`` (the weights the model folder holds);
  no torch;
- ``evaluator``: the numpy :class:`~kinlearn.model.pose_model.PoseModel` (a
  :class:`~kinlearn.model.trained.TrainedPoseModel`) with ``from_weights(spec, weights,
  …)`` and ``weights()``; no torch;
- ``objective``: ``"module:Class"`` of its training objective (torch: the network, the
  targets, the loss, the checkpoint parts), imported only by training.

The model folder (:mod:`kinlearn.model.folder`) saves and loads every kind through
these; training (:mod:`kinlearn.train`) runs every kind's objective in one loop. A new
kind is a new subpackage and one line here.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from kinlearn.errors import ConfigError

KINDS: dict[str, str] = {
    "cells": "kinlearn.model.cells:KIND",
    "chain": "kinlearn.model.chain:KIND",
    "compliant": "kinlearn.model.compliant:KIND",
    "pcc": "kinlearn.model.pcc:KIND",
    "mlp": "kinlearn.model.mlp:KIND",
}

#: the kind of a model.json architecture that names none (format 1 wrote ``kind`` only
#: for the chain)
UNNAMED_KIND = "cells"


@dataclass(frozen=True)
class ModelKind:
    """A model kind's declaration (see the module docstring)."""

    name: str
    spec: type
    evaluator: type
    objective: str  # "module:Class", torch

    def training_objective(self):
        """An instance of the kind's training objective (imports torch)."""
        module, _, attr = self.objective.partition(":")
        return getattr(importlib.import_module(module), attr)()


def names() -> tuple[str, ...]:
    return tuple(KINDS)


def kind(name: str, *, file=None, field: str = "architecture") -> ModelKind:
    """The kind called ``name`` (:class:`~kinlearn.errors.ConfigError` if unknown)."""
    if name not in KINDS:
        raise ConfigError(
            f"unknown model kind {name!r} (known: {', '.join(KINDS)})", file=file, field=field
        )
    module, _, attr = KINDS[name].partition(":")
    return getattr(importlib.import_module(module), attr)


def kind_of(model) -> ModelKind:
    """The kind of a trained model (its evaluator's class)."""
    for name in KINDS:
        k = kind(name)
        if isinstance(model, k.evaluator):
            return k
    raise TypeError(f"{type(model).__name__} is no registered model kind's evaluator")


def kind_of_architecture(architecture: dict, *, file=None) -> ModelKind:
    """The kind a model.json ``architecture`` names (``kind``; none: :data:`UNNAMED_KIND`)."""
    return kind(architecture.get("kind", UNNAMED_KIND), file=file, field="architecture.kind")
