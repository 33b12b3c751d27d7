"""The AugNet loss on a :class:`~kinlearn.model.chain.net.ChainNet` (the chain's training
objective; torch).

On normalised outputs ``y = [P̃; R]`` (:mod:`kinlearn.model.chain.net`), eq. 4 with the
paper's weights (AugNet w1 = 0.1, w2 = 1; FFNet w1 = 1, w2 = 0):

    L = w1 · mean_i ‖y_i − y(θ_i)‖² + w2 · mean_i ‖Δy_i − J(θ_i)·Δθ_i‖²
        + w3 · mean_i ‖R(θ_i) R(θ_i)ᵀ − I‖²_F

The last term plays eq. 5's part (there the [sin, cos] outputs are held to the unit
circle; here the rotation is held to SO(3)). The rotation targets come from the
measured RPY, ``R = Rz(γ) Ry(β) Rx(α)``, and their increments are
``ΔR = Σ_k ∂R/∂ψ_k Δψ_k`` (paired with ``Δθ`` at the same instant, as every rate
here). With ``rate_pitch_limit_deg`` the rotation rows of the rate term are dropped
where ``|pitch|`` exceeds it, as for the angle cells (the measured roll and yaw rates
there are noise-dominated). The checkpoint is one part, the whole network (all outputs
share it): its lowest validation loss.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from kinlearn.data.training_set import TrainingSet, pitch_rate_mask
from kinlearn.errors import ConfigError
from kinlearn.geometry.rotations import matrix_from_rpy
from kinlearn.hal.config import chain_order_problem
from kinlearn.model.chain.net import ChainNet
from kinlearn.model.chain.spec import ChainSpec

PART = "chain"  # the one checkpoint part


def make_chain_spec(ts: TrainingSet, settings) -> ChainSpec:
    """Architecture (from ``settings``, a :class:`~kinlearn.train.settings.TrainSettings`)
    + normalisation from the training rows ``ts``.

    Revolute controls enter as the angle itself; the others have their training range
    mapped onto [−π/2, π/2] (so the Fourier features see half a period).
    """
    rev = np.asarray(ts.revolute, dtype=bool)
    lo, hi = np.min(ts.theta, axis=0), np.max(ts.theta, axis=0)
    half = np.where(hi - lo > 1e-9, (hi - lo) / 2, 1.0)
    off = np.where(rev, 0.0, (lo + hi) / 2)
    scale = np.where(rev, 1.0, half / (math.pi / 2))
    s = np.std(ts.position, axis=0)
    slots: tuple[int, ...] = ()
    if settings.chain_order is not None:
        names = list(ts.control_names)
        problem = chain_order_problem(settings.chain_order, names)
        if problem:
            raise ConfigError(
                f"{problem} (controls: {', '.join(names)})", field="settings.chain_order"
            )
        slots = tuple(names.index(c) for c in settings.chain_order)
    return ChainSpec(
        n_inputs=ts.theta.shape[1],
        revolute=tuple(bool(r) for r in rev),
        rank=settings.chain_rank,
        columns=settings.chain_columns,
        harmonics=settings.chain_harmonics,
        input_offset=tuple(off),
        input_scale=tuple(scale),
        position_offset=tuple(np.mean(ts.position, axis=0)),
        position_scale=tuple(np.where(s > 1e-9, s, 1.0)),
        slots=slots,
    )


def rotation_targets(rpy: np.ndarray, drpy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R (N, 9)`` row-major and its increment ``ΔR = dR/dψ · Δψ`` (central difference)."""
    h = 1e-6
    R = matrix_from_rpy(rpy)
    dR = (matrix_from_rpy(rpy + h * drpy) - matrix_from_rpy(rpy - h * drpy)) / (2 * h)
    return R.reshape(-1, 9), dR.reshape(-1, 9)


class ChainTargets:
    """Inputs and normalised targets of a chain fit, as tensors."""

    def __init__(self, theta, dtheta, y, dy, rate_mask) -> None:
        self.theta, self.dtheta, self.y, self.dy, self.rate_mask = theta, dtheta, y, dy, rate_mask

    @classmethod
    def of(
        cls,
        ts: TrainingSet,
        spec: ChainSpec,
        *,
        rate_gain: float,
        rate_pitch_limit_deg: float | None,
        dtype=torch.float32,
    ) -> ChainTargets:
        off, scale = np.asarray(spec.position_offset), np.asarray(spec.position_scale)
        R, dR = rotation_targets(ts.rpy, ts.drpy)
        y = np.concatenate([(ts.position - off) / scale, R], axis=1)
        dy = np.concatenate([ts.dposition / scale, dR], axis=1) * rate_gain
        keep = pitch_rate_mask(ts, rate_pitch_limit_deg).astype(np.float64)
        mask = np.ones_like(dy)
        mask[:, 3:] = keep[:, None]
        return cls(
            torch.as_tensor(ts.theta, dtype=dtype),
            torch.as_tensor(ts.dtheta * rate_gain, dtype=dtype),
            torch.as_tensor(y, dtype=dtype),
            torch.as_tensor(dy, dtype=dtype),
            torch.as_tensor(mask, dtype=dtype),
        )

    def __len__(self) -> int:
        return int(self.theta.shape[0])

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """The fields in constructor order (``ChainTargets(*t.tensors())`` is ``t``)."""
        return self.theta, self.dtheta, self.y, self.dy, self.rate_mask

    def rows(self, index: torch.Tensor | slice) -> ChainTargets:
        return ChainTargets(
            self.theta[index],
            self.dtheta[index],
            self.y[index],
            self.dy[index],
            self.rate_mask[index],
        )

    def magnitudes(self) -> dict:
        """Mean squared targets of the value and rate terms (how the two compare)."""
        return {
            part: {
                "value_ms": float((self.y[:, sl] ** 2).sum(-1).mean()),
                "rate_ms": float(((self.dy[:, sl] ** 2) * self.rate_mask[:, sl]).sum(-1).mean()),
            }
            for part, sl in (("position", slice(0, 3)), ("rotation", slice(3, 12)))
        }


def chain_residuals(
    net: ChainNet,
    batch: ChainTargets,
    *,
    weights: tuple[float, float, float],
    rate: str = "tangent",
) -> torch.Tensor:
    """Per row ``r_i (B, 33)``: √w1 (y − ŷ), √w2 (Δy − JΔθ) (masked rows 0), √w3 (RRᵀ − I);
    ``mean_i ‖r_i‖²`` is :func:`chain_loss` (the rate block is left out when unused)."""
    w1, w2, w3 = weights
    if rate == "none" or w2 == 0:
        out, jv = net(batch.theta), None
    else:
        out, jv = net.value_and_rate(batch.theta, batch.dtheta, mode=rate)
    parts = [math.sqrt(w1) * (out - batch.y)]
    if jv is not None:
        parts.append(math.sqrt(w2) * (jv - batch.dy) * batch.rate_mask)  # mask: 0 or 1
    R = out[:, 3:].reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=out.dtype)
    parts.append(math.sqrt(w3) * (R @ R.transpose(1, 2) - eye).flatten(1))
    return torch.cat(parts, -1)


def chain_loss(
    net: ChainNet,
    batch: ChainTargets,
    *,
    weights: tuple[float, float, float],
    rate: str = "tangent",
) -> torch.Tensor:
    """The loss of the module docstring on one batch (``rate="none"`` skips the rate term)."""
    w1, w2, w3 = weights
    theta, dtheta = batch.theta, batch.dtheta
    if rate == "none" or w2 == 0:
        out, jv = net(theta), None
    elif rate == "explicit":
        out, jv = net(theta), net.explicit_rate(theta, dtheta)
    else:
        out, jv = net.value_and_rate(theta, dtheta, mode=rate)
    loss = w1 * ((out - batch.y) ** 2).sum(-1).mean()
    if jv is not None:
        loss = loss + w2 * (((jv - batch.dy) ** 2) * batch.rate_mask).sum(-1).mean()
    R = out[:, 3:].reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=out.dtype)
    return loss + w3 * ((R @ R.transpose(1, 2) - eye) ** 2).sum((-1, -2)).mean()


class ChainObjective:
    """The chain's part of training (see the module docstring); the loop is the train
    package's. ``settings``: a :class:`~kinlearn.train.settings.TrainSettings`."""

    stacks = False  # a chain fit is small and fast: several seeds run one after the other

    def make_spec(self, ts: TrainingSet, settings) -> ChainSpec:
        return make_chain_spec(ts, settings)

    def make_net(self, spec: ChainSpec, *, generator: torch.Generator) -> ChainNet:
        return ChainNet(spec, generator=generator)

    def targets(self, ts: TrainingSet, spec: ChainSpec, settings) -> ChainTargets:
        return ChainTargets.of(
            ts,
            spec,
            rate_gain=settings.rate_gain,
            rate_pitch_limit_deg=settings.rate_pitch_limit_deg,
        )

    def loss(self, net: ChainNet, batch: ChainTargets, *, weights, rate: str) -> torch.Tensor:
        return chain_loss(net, batch, weights=weights, rate=rate)

    def residuals(self, net: ChainNet, batch: ChainTargets, *, weights, rate: str):
        """Per-row residuals whose mean squared norm is :meth:`loss` (for least squares)."""
        return chain_residuals(net, batch, weights=weights, rate=rate)

    def validate(self, net: ChainNet, val: ChainTargets, *, weights, rate: str, checkpoint_on):
        vl = float(chain_loss(net, val, weights=weights, rate=rate))
        vv = float(chain_loss(net, val, weights=(1.0, 0.0, 0.0), rate="none"))
        score = vv if checkpoint_on == "value" else vl
        return {"val_loss": vl, "val_value": vv}, {PART: score}

    def parts(self, net: ChainNet):
        return {PART: [(j, slice(None)) for j in range(len(list(net.parameters())))]}

    def weights(self, net: ChainNet) -> dict[str, np.ndarray]:
        return {k: v.detach().numpy().copy() for k, v in net.tensors().items()}

    def fit_meta(self, train_ts: TrainingSet, spec: ChainSpec, train: ChainTargets, settings):
        limit = settings.rate_pitch_limit_deg
        return {
            "term_magnitudes": train.magnitudes(),
            "rate_rows_dropped": {
                "rotation": int(np.sum(~pitch_rate_mask(train_ts, limit))),
                "of": len(train_ts),
                "why": "|pitch| above rate_pitch_limit_deg (ZYX gimbal lock): rotation rate "
                "term zeroed, value term kept",
            },
        }

    def best_val_loss(self, best: dict[str, float]):
        v = best.get(PART, math.inf)
        return v if math.isfinite(v) else None
