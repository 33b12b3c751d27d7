"""``TrainedPoseModel``: what every trained pose model carries besides its maths.

The robot identity it was trained for, the training range of each control (recorded
in the model folder, checked before motion) and the metadata, plus the shape check of
``θ`` (one configuration ``(n,)`` or a batch ``(N, n)``). Each model kind's evaluator
(:mod:`kinlearn.model.kinds`) subclasses it: it sets ``spec`` (with ``n_inputs``) and
implements ``pose`` / ``pose_and_jacobian``, the model folder's ``from_weights`` /
``weights`` and, optionally, ``diagnostics`` (kind-specific checks the evaluation report
adds).
"""

from __future__ import annotations

import numpy as np

from kinlearn.errors import InputError


class TrainedPoseModel:
    """Identity, training range and metadata of a learned pose model."""

    def __init__(
        self,
        spec,
        *,
        robot_identity: dict,
        training_range: tuple[np.ndarray, np.ndarray],
        meta: dict | None = None,
    ) -> None:
        self.spec = spec
        self._identity = dict(robot_identity)
        lo, hi = (np.asarray(v, dtype=np.float64).copy() for v in training_range)
        lo.setflags(write=False)
        hi.setflags(write=False)
        self._range = (lo, hi)
        self.meta = dict(meta or {})

    @property
    def robot_identity(self) -> dict:
        return dict(self._identity)

    @property
    def training_range(self) -> tuple[np.ndarray, np.ndarray]:
        return self._range

    @classmethod
    def from_weights(
        cls,
        spec,
        weights: dict[str, np.ndarray],
        *,
        robot_identity: dict,
        training_range: tuple[np.ndarray, np.ndarray],
        meta: dict | None = None,
    ) -> TrainedPoseModel:
        """The model from the model folder's tensors (named by ``spec.tensor_shapes()``);
        by default the constructor takes them as they are."""
        return cls(
            spec, weights, robot_identity=robot_identity, training_range=training_range, meta=meta
        )

    def weights(self) -> dict[str, np.ndarray]:
        """The model folder's tensors (inverse of :meth:`from_weights`)."""
        raise NotImplementedError

    def diagnostics(self, theta: np.ndarray) -> dict:
        """Kind-specific figures of the model on ``theta (N, n)`` for the evaluation report."""
        return {}

    @property
    def n_inputs(self) -> int:
        return self.spec.n_inputs

    def _check(self, theta) -> tuple[np.ndarray, bool]:
        """``θ`` as a float64 batch ``(N, n)`` and whether it was one configuration."""
        theta = np.asarray(theta, dtype=np.float64)
        single = theta.ndim == 1
        th = theta[None, :] if single else theta
        if th.ndim != 2 or th.shape[1] != self.spec.n_inputs:
            raise InputError(
                f"theta must have shape ({self.spec.n_inputs},) or (N, {self.spec.n_inputs}), "
                f"got {theta.shape}",
                field="theta",
            )
        return th, single
