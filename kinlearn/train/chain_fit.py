"""Training a :class:`~kinlearn.model.chain.net.ChainNet` with the AugNet loss.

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
there are noise-dominated). The split, the validation rows, the schedule and the
checkpoint (lowest validation loss, one for the whole network since all outputs share
it) follow the same settings as the cell networks (:mod:`kinlearn.train.fitting`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import ConfigError, TrainingDiverged
from kinlearn.geometry.rotations import matrix_from_rpy
from kinlearn.hal.config import chain_order_problem
from kinlearn.model.chain.evaluator import ChainPoseModel
from kinlearn.model.chain.net import ChainNet, ChainSpec
from kinlearn.train.settings import TrainSettings


def make_chain_spec(ts: TrainingSet, settings: TrainSettings) -> ChainSpec:
    """Architecture + normalisation from the training rows ``ts``.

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

    def __init__(
        self,
        ts: TrainingSet,
        spec: ChainSpec,
        *,
        rate_gain: float,
        rate_pitch_limit_deg: float | None,
        dtype=torch.float32,
    ) -> None:
        from kinlearn.train.fitting import pitch_rate_mask

        off, scale = np.asarray(spec.position_offset), np.asarray(spec.position_scale)
        R, dR = rotation_targets(ts.rpy, ts.drpy)
        y = np.concatenate([(ts.position - off) / scale, R], axis=1)
        dy = np.concatenate([ts.dposition / scale, dR], axis=1) * rate_gain
        keep = pitch_rate_mask(ts, rate_pitch_limit_deg).astype(np.float64)
        mask = np.ones_like(dy)
        mask[:, 3:] = keep[:, None]
        self.theta = torch.as_tensor(ts.theta, dtype=dtype)
        self.dtheta = torch.as_tensor(ts.dtheta * rate_gain, dtype=dtype)
        self.y = torch.as_tensor(y, dtype=dtype)
        self.dy = torch.as_tensor(dy, dtype=dtype)
        self.rate_mask = torch.as_tensor(mask, dtype=dtype)

    def __len__(self) -> int:
        return int(self.theta.shape[0])

    def magnitudes(self) -> dict:
        """Mean squared targets of the value and rate terms (how the two compare)."""
        return {
            part: {
                "value_ms": float((self.y[:, sl] ** 2).sum(-1).mean()),
                "rate_ms": float(((self.dy[:, sl] ** 2) * self.rate_mask[:, sl]).sum(-1).mean()),
            }
            for part, sl in (("position", slice(0, 3)), ("rotation", slice(3, 12)))
        }


def chain_loss(
    net: ChainNet,
    theta: torch.Tensor,
    dtheta: torch.Tensor,
    y: torch.Tensor,
    dy: torch.Tensor,
    rate_mask: torch.Tensor,
    *,
    weights: tuple[float, float, float],
    rate: str = "tangent",
) -> torch.Tensor:
    """The loss of the module docstring on one batch (``rate="none"`` skips the rate term)."""
    w1, w2, w3 = weights
    if rate == "none" or w2 == 0:
        out, jv = net(theta), None
    elif rate == "explicit":
        out, jv = net(theta), net.explicit_rate(theta, dtheta)
    else:
        out, jv = net.value_and_rate(theta, dtheta, mode=rate)
    loss = w1 * ((out - y) ** 2).sum(-1).mean()
    if jv is not None:
        loss = loss + w2 * (((jv - dy) ** 2) * rate_mask).sum(-1).mean()
    R = out[:, 3:].reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=out.dtype)
    return loss + w3 * ((R @ R.transpose(1, 2) - eye) ** 2).sum((-1, -2)).mean()


def fit_chain(
    training_set: TrainingSet,
    *,
    method: str,
    settings: TrainSettings,
    seed: int,
    progress=None,
):
    """One seed of a chain fit: the same contract as :func:`kinlearn.train.fitting.fit`."""
    from kinlearn.train.fitting import (
        check_training_set,
        fit_meta,
        fit_result,
        pitch_rate_mask,
        run_epochs,
        split_indices,
        torch_threads,
        training_range,
    )

    weights = settings.loss_weights(method)
    check_training_set(training_set)
    split = split_indices(training_set, settings, seed=seed)
    train_ts = training_set.subset(split["train"])
    spec = make_chain_spec(train_ts, settings)
    with torch_threads(settings.threads):
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        net = ChainNet(spec, generator=gen)
        limit = settings.rate_pitch_limit_deg
        train = ChainTargets(
            train_ts, spec, rate_gain=settings.rate_gain, rate_pitch_limit_deg=limit
        )
        val = None
        if len(split["val"]):
            val = ChainTargets(
                training_set.subset(split["val"]),
                spec,
                rate_gain=settings.rate_gain,
                rate_pitch_limit_deg=limit,
            )
        rate_mode = "none" if weights[1] == 0 else settings.rate_mode
        params = list(net.parameters())
        opt = torch.optim.Adam(params, lr=settings.lr, foreach=True)
        N = len(train)
        bs = min(settings.batch_size, N)
        best = math.inf
        best_params = [p.detach().clone() for p in params]

        def batches(perm):
            for start in range(0, N, bs):
                idx = perm[start : start + bs]
                yield len(idx), idx

        def loss_of(idx):
            rows = (train.theta, train.dtheta, train.y, train.dy, train.rate_mask)
            return chain_loss(net, *(c[idx] for c in rows), weights=weights, rate=rate_mode)

        def evaluate(entry: dict) -> None:
            nonlocal best
            if val is None:
                return
            with torch.no_grad():
                vt = (val.theta, val.dtheta, val.y, val.dy, val.rate_mask)
                vl = float(chain_loss(net, *vt, weights=weights, rate=rate_mode))
                vv = float(chain_loss(net, *vt, weights=(1.0, 0.0, 0.0), rate="none"))
            entry["val_loss"], entry["val_value"] = vl, vv
            score = vv if settings.checkpoint_on == "value" else vl
            if score < best:
                best = score
                for b, p in zip(best_params, params, strict=True):
                    b.copy_(p.detach())

        history, train_seconds = run_epochs(
            opt,
            settings=settings,
            generator=gen,
            n_rows=N,
            batch_size=bs,
            batches=batches,
            loss_of=loss_of,
            evaluate=evaluate,
            progress=progress,
        )
        if val is not None and not math.isfinite(best):
            raise TrainingDiverged("the validation loss was never finite (training diverged)")
        if val is not None:
            with torch.no_grad():
                for p, b in zip(params, best_params, strict=True):
                    p.copy_(b)

    tensors = {k: v.detach().numpy().copy() for k, v in net.tensors().items()}
    meta = {
        **fit_meta(
            training_set,
            method=method,
            seed=seed,
            settings=settings,
            weights=weights,
            split=split,
            train_seconds=train_seconds,
        ),
        "term_magnitudes": train.magnitudes(),
        "rate_rows_dropped": {
            "rotation": int(np.sum(~pitch_rate_mask(train_ts, limit))),
            "of": len(train_ts),
            "why": "|pitch| above rate_pitch_limit_deg (ZYX gimbal lock): rotation rate "
            "term zeroed, value term kept",
        },
        "best_val_loss": best if math.isfinite(best) else None,
    }
    model = ChainPoseModel(
        spec,
        tensors,
        robot_identity=training_set.robot_identity,
        training_range=training_range(train_ts),
        meta=meta,
    )
    return fit_result(
        model,
        training_set,
        method=method,
        seed=seed,
        settings=settings,
        history=history,
        split=split,
        train_seconds=train_seconds,
    )
