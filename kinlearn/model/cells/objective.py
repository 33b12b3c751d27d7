"""The AugNet loss on the paper's four cells (the cells' training objective; torch).

Per cell ``c`` (eq. 4, 5), on normalised quantities (see :mod:`kinlearn.model.cells.net`):

    L_c = w1 · mean_i ‖y_i − y_c(θ_i)‖² + w2 · mean_i ‖Δy_i − J_c(θ_i)·Δθ_i‖²
          [+ w3 · mean_i (s_c(θ_i)² + c_c(θ_i)² − 1)²   for the angle cells]

AugNet: w1 = 0.1, w2 = 1; FFNet: w1 = 1, w2 = 0 (its rate term is not computed).
With ``rate_pitch_limit_deg`` set, the angle cells' rate term is zeroed on rows with
``|pitch|`` beyond it (gimbal lock, :func:`~kinlearn.data.training_set.pitch_rate_mask`),
in training and validation losses alike; the mean still runs over all rows.
``J_c·Δθ`` comes from forward-mode AD over the batch (``AugNet.value_and_rate``).
The four cells are trained in one loop (same-shape cells as one batched stack), but the
total loss is a plain sum of the cells' own losses and no parameter is shared, so each
cell gets exactly the gradient of its own loss. Each cell keeps its own checkpoint: the
epoch with its lowest validation loss (a checkpoint part per cell). Several seeds train
as one stack of all their cells (:class:`~kinlearn.model.cells.net.AugNetStack`,
:mod:`kinlearn.train.seeds`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from kinlearn.data.training_set import TrainingSet, pitch_rate_mask
from kinlearn.model.cells.net import AugNet, AugNetStack
from kinlearn.model.cells.spec import CELL_NAMES, CELL_OUTPUTS, AugNetSpec, tensor_name


def _scale(x: np.ndarray) -> np.ndarray:
    s = np.std(x, axis=0)
    return np.where(s > 1e-9, s, 1.0)


def make_spec(ts: TrainingSet, settings) -> AugNetSpec:
    """Architecture (from ``settings``, a :class:`~kinlearn.train.settings.TrainSettings`)
    + normalisation from the training rows ``ts``."""
    pos_layers, ang_layers = settings.layers_for(ts.theta.shape[1])
    return AugNetSpec(
        n_inputs=ts.theta.shape[1],
        revolute=ts.revolute,
        position_layers=pos_layers,
        angle_layers=ang_layers,
        activation=settings.activation,
        sincos_inputs=settings.sincos_inputs,
        input_offset=tuple(np.mean(ts.theta, axis=0)),
        input_scale=tuple(_scale(ts.theta)),
        position_offset=tuple(np.mean(ts.position, axis=0)),
        position_scale=tuple(_scale(ts.position)),
    )


@dataclass
class Targets:
    """Per cell group: inputs and normalised targets as tensors."""

    theta: torch.Tensor  # (N, n)
    dtheta: torch.Tensor  # (N, n), × rate_gain
    y: list[torch.Tensor]  # per group (k, N, out)
    dy: list[torch.Tensor]  # per group (k, N, out), × rate_gain
    mask: list[torch.Tensor]  # per group (k, 1, out): 1 where the cell has that output
    angle: list[torch.Tensor]  # per group (k,): 1 for angle cells
    rate_mask: list[torch.Tensor]  # per group (k, N, 1): 0 drops that row's rate term

    def __len__(self) -> int:
        return int(self.theta.shape[0])

    def rows(self, index: torch.Tensor | slice) -> Targets:
        return Targets(
            self.theta[index],
            self.dtheta[index],
            [y[:, index] for y in self.y],
            [d[:, index] for d in self.dy],
            self.mask,
            self.angle,
            [r[:, index] for r in self.rate_mask],
        )


def make_targets(
    ts: TrainingSet,
    spec: AugNetSpec,
    *,
    rate_gain: float,
    rate_pitch_limit_deg: float | None = None,
    dtype=torch.float32,
) -> Targets:
    keep = pitch_rate_mask(ts, rate_pitch_limit_deg).astype(np.float64)
    off = np.asarray(spec.position_offset)
    scale = np.asarray(spec.position_scale)
    per_cell = {"position": ((ts.position - off) / scale, ts.dposition / scale)}
    sc, dsc = ts.sincos, ts.dsincos
    for j, name in enumerate(CELL_NAMES[1:]):
        per_cell[name] = (sc[:, j], dsc[:, j])
    N = len(ts)
    ys, dys, masks, angles, rate_masks = [], [], [], [], []
    for names, _, out in spec.groups():
        y = np.zeros((len(names), N, out))
        dy = np.zeros((len(names), N, out))
        mask = np.zeros((len(names), 1, out))
        rate_mask = np.ones((len(names), N, 1))
        for i, name in enumerate(names):
            o = CELL_OUTPUTS[name]
            y[i, :, :o], dy[i, :, :o] = per_cell[name]
            mask[i, 0, :o] = 1.0
            if name != "position":
                rate_mask[i, :, 0] = keep
        ys.append(torch.as_tensor(y, dtype=dtype))
        dys.append(torch.as_tensor(dy * rate_gain, dtype=dtype))
        masks.append(torch.as_tensor(mask, dtype=dtype))
        angles.append(torch.tensor([n != "position" for n in names], dtype=dtype))
        rate_masks.append(torch.as_tensor(rate_mask, dtype=dtype))
    return Targets(
        torch.as_tensor(ts.theta, dtype=dtype),
        torch.as_tensor(ts.dtheta * rate_gain, dtype=dtype),
        ys,
        dys,
        masks,
        angles,
        rate_masks,
    )


def cell_losses(
    net: AugNet,
    batch: Targets,
    *,
    weights: tuple[float, float, float],
    rate: str = "tangent",
) -> dict[str, torch.Tensor]:
    """Each cell's own loss (eq. 4 + 5) on ``batch``: ``{cell name: scalar}``.

    ``rate``: ``"tangent"`` (forward mode written per layer, the training path),
    ``"jvp"`` (``torch.func.jvp``, same numbers), ``"explicit"`` (per-sample
    Jacobians, reference only) or ``"none"`` (w2 = 0: FFNet skips the rate term).
    """
    w1, w2, w3 = weights
    if rate == "none" or w2 == 0:
        values, rates = net(batch.theta), None
    elif rate in ("jvp", "tangent"):
        values, rates = net.value_and_rate(batch.theta, batch.dtheta, mode=rate)
    elif rate == "explicit":
        values, rates = net(batch.theta), net.explicit_rate(batch.theta, batch.dtheta)
    else:
        raise ValueError(f"unknown rate mode {rate!r}")
    out = {}
    for g, names in enumerate(net.group_names):
        mask = batch.mask[g]
        loss = w1 * (((values[g] - batch.y[g]) ** 2) * mask).sum(-1).mean(-1)
        if rates is not None:
            sq = ((rates[g] - batch.dy[g]) ** 2) * mask * batch.rate_mask[g]
            loss = loss + w2 * sq.sum(-1).mean(-1)
        circle = (values[g][..., 0] ** 2 + values[g][..., 1] ** 2 - 1.0) ** 2
        loss = loss + w3 * batch.angle[g] * circle.mean(-1)
        for i, name in enumerate(names):
            out[name] = loss[i]
    return out


def term_magnitudes(
    ts: TrainingSet,
    spec: AugNetSpec,
    *,
    rate_gain: float,
    rate_pitch_limit_deg: float | None = None,
) -> dict:
    """Mean squared normalised targets of the value and rate terms (how they compare)."""
    t = make_targets(
        ts,
        spec,
        rate_gain=rate_gain,
        rate_pitch_limit_deg=rate_pitch_limit_deg,
        dtype=torch.float64,
    )
    res = {}
    for g, names in enumerate(spec.groups()):
        for i, name in enumerate(names[0]):
            res[name] = {
                "value_ms": float((t.y[g][i] ** 2).sum(-1).mean()),
                "rate_ms": float(((t.dy[g][i] ** 2) * t.rate_mask[g][i]).sum(-1).mean()),
            }
    return res


# -- several seeds as one stack -----------------------------------------------------------
@dataclass
class StackTargets:
    """``S`` seeds' rows side by side, padded to one length; ``weight`` 0 marks padding.

    Every seed's last row is padding, the row a gather's unused slots point to.

    ``theta, dtheta (S, L, n)``, ``weight (S, L)``; per group ``y, dy (S·k, L, out)``,
    ``mask (S·k, 1, out)``, ``angle (S·k,)``, ``rate_mask (S·k, L, 1)`` (seed-major).
    """

    theta: torch.Tensor
    dtheta: torch.Tensor
    weight: torch.Tensor
    y: list[torch.Tensor]
    dy: list[torch.Tensor]
    mask: list[torch.Tensor]
    angle: list[torch.Tensor]
    rate_mask: list[torch.Tensor]

    @classmethod
    def stack(cls, parts: list[Targets]) -> StackTargets:
        S = len(parts)
        L = max(int(t.theta.shape[0]) for t in parts) + 1  # the last row: padding
        n = parts[0].theta.shape[1]
        dtype = parts[0].theta.dtype
        theta = torch.zeros(S, L, n, dtype=dtype)
        dtheta = torch.zeros(S, L, n, dtype=dtype)
        weight = torch.zeros(S, L, dtype=dtype)
        for s, t in enumerate(parts):
            N = t.theta.shape[0]
            theta[s, :N], dtheta[s, :N], weight[s, :N] = t.theta, t.dtheta, 1.0

        def pad(tensors: list[torch.Tensor]) -> torch.Tensor:
            out = []
            for x in tensors:
                z = torch.zeros(x.shape[0], L, *x.shape[2:], dtype=x.dtype)
                z[:, : x.shape[1]] = x
                out.append(z)
            return torch.cat(out, dim=0)

        G = len(parts[0].y)
        return cls(
            theta,
            dtheta,
            weight,
            [pad([t.y[g] for t in parts]) for g in range(G)],
            [pad([t.dy[g] for t in parts]) for g in range(G)],
            [torch.cat([t.mask[g] for t in parts]) for g in range(G)],
            [torch.cat([t.angle[g] for t in parts]) for g in range(G)],
            [pad([t.rate_mask[g] for t in parts]) for g in range(G)],
        )

    def gather(self, index: torch.Tensor) -> StackTargets:
        """Rows ``index (S, L')`` of each seed (its own permutation)."""
        S = self.theta.shape[0]
        seed = torch.arange(S)[:, None]

        def per_copy(x: torch.Tensor) -> torch.Tensor:
            k = x.shape[0] // S
            return x[torch.arange(S * k)[:, None], index.repeat_interleave(k, dim=0)]

        return StackTargets(
            self.theta[seed, index],
            self.dtheta[seed, index],
            self.weight[seed, index],
            [per_copy(y) for y in self.y],
            [per_copy(d) for d in self.dy],
            self.mask,
            self.angle,
            [per_copy(r) for r in self.rate_mask],
        )

    def rows(self, index: slice) -> StackTargets:
        return StackTargets(
            self.theta[:, index],
            self.dtheta[:, index],
            self.weight[:, index],
            [y[:, index] for y in self.y],
            [d[:, index] for d in self.dy],
            self.mask,
            self.angle,
            [r[:, index] for r in self.rate_mask],
        )


def stack_cell_losses(
    stack: AugNetStack,
    batch: StackTargets,
    *,
    weights: tuple[float, float, float],
    rate: str = "tangent",
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Per group ``(S·k,)``: each cell's own loss (as :func:`cell_losses`, means over
    its seed's valid rows) and its mean squared value error alone (checkpointing)."""
    w1, w2, w3 = weights
    if rate == "none" or w2 == 0:
        values, rates = stack(batch.theta), None
    else:
        values, rates = stack.value_and_rate(batch.theta, batch.dtheta, mode=rate)
    count = batch.weight.sum(-1).clamp_min(1.0)  # (S,)
    losses, value_terms = [], []
    for g in range(len(stack.group_names)):
        k = stack.copies(g)
        w = batch.weight.repeat_interleave(k, dim=0)  # (S·k, B)
        n = count.repeat_interleave(k)

        def mean(x, w=w, n=n):
            return (x * w).sum(-1) / n

        mask = batch.mask[g]
        value = mean((((values[g] - batch.y[g]) ** 2) * mask).sum(-1))
        loss = w1 * value
        if rates is not None:
            sq = ((rates[g] - batch.dy[g]) ** 2) * mask * batch.rate_mask[g]
            loss = loss + w2 * mean(sq.sum(-1))
        circle = (values[g][..., 0] ** 2 + values[g][..., 1] ** 2 - 1.0) ** 2
        loss = loss + w3 * batch.angle[g] * mean(circle)
        losses.append(loss)
        value_terms.append(value)
    return losses, value_terms


def _flat_weights(group_layers) -> dict[str, np.ndarray]:
    """``[(group names, [(W, b)…])]`` → the model folder's tensors."""
    out = {}
    for names, layers in group_layers:
        key = "+".join(names)
        for layer, (w, b) in enumerate(layers):
            out[tensor_name(key, "W", layer)] = w
            out[tensor_name(key, "b", layer)] = b
    return out


class CellsObjective:
    """The cells' part of training (see the module docstring); the loop is the train
    package's. ``settings``: a :class:`~kinlearn.train.settings.TrainSettings`."""

    stacks = True  # several seeds train as one stack

    def make_spec(self, ts: TrainingSet, settings) -> AugNetSpec:
        return make_spec(ts, settings)

    def make_net(self, spec: AugNetSpec, *, generator: torch.Generator) -> AugNet:
        return AugNet(spec, generator=generator)

    def targets(self, ts: TrainingSet, spec: AugNetSpec, settings) -> Targets:
        return make_targets(
            ts,
            spec,
            rate_gain=settings.rate_gain,
            rate_pitch_limit_deg=settings.rate_pitch_limit_deg,
        )

    def loss(self, net: AugNet, batch: Targets, *, weights, rate: str) -> torch.Tensor:
        return sum(cell_losses(net, batch, weights=weights, rate=rate).values())

    def validate(self, net: AugNet, val: Targets, *, weights, rate: str, checkpoint_on: str):
        vl = cell_losses(net, val, weights=weights, rate=rate)
        # Checkpoints follow the held-out *value* error: on unseen motions the rate term
        # of an untrained cell (J ≈ 0) is small, so the full loss picked near-untrained
        # angle cells (measured: 104° vs 50°).
        vv = cell_losses(net, val, weights=(1.0, 0.0, 0.0), rate="none")
        fields = {
            "val_loss": float(sum(vl.values())),
            "val_cells": {k: float(v) for k, v in vl.items()},
            "val_value_cells": {k: float(v) for k, v in vv.items()},
        }
        key = "val_value_cells" if checkpoint_on == "value" else "val_cells"
        return fields, dict(fields[key])

    def parts(self, net: AugNet):
        """One checkpoint part per cell: its copy of its group's parameters."""
        params = list(net.parameters())
        parts = {}
        for names, cell in zip(net.group_names, net.cell_groups, strict=True):
            ids = [j for j, p in enumerate(params) if any(p is q for q in cell.parameters())]
            for i, name in enumerate(names):
                parts[name] = [(j, i) for j in ids]
        return {name: parts[name] for name in CELL_NAMES}

    def weights(self, net: AugNet) -> dict[str, np.ndarray]:
        return _flat_weights(
            (names, [(w.numpy().copy(), b.numpy().copy()) for w, b in cell.arrays()])
            for names, cell in zip(net.group_names, net.cell_groups, strict=True)
        )

    def fit_meta(self, train_ts: TrainingSet, spec: AugNetSpec, train: Targets, settings):
        limit = settings.rate_pitch_limit_deg
        return {
            "term_magnitudes": term_magnitudes(
                train_ts, spec, rate_gain=settings.rate_gain, rate_pitch_limit_deg=limit
            ),
            "rate_rows_dropped": {
                "angle_cells": int(np.sum(~pitch_rate_mask(train_ts, limit))),
                "of": len(train_ts),
                "why": "|pitch| above rate_pitch_limit_deg (ZYX gimbal lock): angle-cell rate "
                "term zeroed, value term kept",
            },
        }

    def best_val_loss(self, best: dict[str, float]):
        return {k: (v if math.isfinite(v) else None) for k, v in best_per_cell(best).items()}

    # -- stacks ------------------------------------------------------------------------
    def stack(self, nets: list[AugNet]) -> AugNetStack:
        return AugNetStack(nets)

    def stack_targets(self, parts: list[Targets]) -> StackTargets:
        return StackTargets.stack(parts)

    def stack_copies(self, stack: AugNetStack) -> list[int]:
        """Per parameter of the stack: its copies per member."""
        return [
            stack.copies(g) for g, cell in enumerate(stack.cell_groups) for _ in cell.parameters()
        ]

    def stack_loss(self, stack: AugNetStack, batch: StackTargets, *, weights, rate: str):
        """The total loss (backward) and each member's loss ``(S,)``, detached."""
        losses, _ = stack_cell_losses(stack, batch, weights=weights, rate=rate)
        S = stack.n_stack
        total = sum(x.sum() for x in losses)
        per_seed = sum(x.detach().view(S, -1).sum(1) for x in losses)
        return total, per_seed

    def stack_validate(
        self, stack: AugNetStack, val: StackTargets, *, has_val, weights, rate, checkpoint_on
    ):
        vl, vv = stack_cell_losses(stack, val, weights=weights, rate=rate)
        out = []
        for s, validated in enumerate(has_val):
            if not validated:
                out.append(None)
                continue
            cells, values = {}, {}
            for g, names in enumerate(stack.group_names):
                k = len(names)
                for i, name in enumerate(names):
                    cells[name] = float(vl[g][s * k + i])
                    # value error alone, without the circle term (as validate()'s)
                    values[name] = float(vv[g][s * k + i])
            fields = {
                "val_cells": cells,
                "val_value_cells": values,
                "val_loss": float(sum(cells.values())),
            }
            out.append((fields, dict(values if checkpoint_on == "value" else cells)))
        return out

    def stack_parts(self, stack: AugNetStack):
        params = list(stack.parameters())
        param_group = [g for g, cell in enumerate(stack.cell_groups) for _ in cell.parameters()]
        members = []
        for s in range(stack.n_stack):
            parts = {}
            for g, names in enumerate(stack.group_names):
                k = len(names)
                ids = [j for j in range(len(params)) if param_group[j] == g]
                for i, name in enumerate(names):
                    parts[name] = [(j, s * k + i) for j in ids]
            members.append({name: parts[name] for name in CELL_NAMES})
        return members

    def stack_weights(self, stack: AugNetStack, s: int) -> dict[str, np.ndarray]:
        layers = stack.member_layers(s)
        return _flat_weights((key.split("+"), layers[key]) for key in layers)


def best_per_cell(best: dict[str, float]) -> dict[str, float]:
    """Every cell's best score, ``inf`` for one never validated."""
    return {name: best.get(name, math.inf) for name in CELL_NAMES}
