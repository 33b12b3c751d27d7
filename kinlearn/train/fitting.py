"""Training AugNet / FFNet: the losses of the paper, the loop, and fitting a dataset folder.

Per cell ``c`` (eq. 4, 5), on normalised quantities (see :mod:`kinlearn.model.cells.net`):

    L_c = w1 · mean_i ‖y_i − y_c(θ_i)‖² + w2 · mean_i ‖Δy_i − J_c(θ_i)·Δθ_i‖²
          [+ w3 · mean_i (s_c(θ_i)² + c_c(θ_i)² − 1)²   for the angle cells]

AugNet: w1 = 0.1, w2 = 1; FFNet: w1 = 1, w2 = 0 (its rate term is not computed).
With ``rate_pitch_limit_deg`` set, the angle cells' rate term is zeroed on rows with
``|pitch|`` beyond it (gimbal lock, :func:`pitch_rate_mask`), in training and validation
losses alike; the mean still runs over all rows.
``J_c·Δθ`` comes from forward-mode AD over the batch (``AugNet.value_and_rate``).
The four cells are trained in one loop (same-shape cells as one batched stack),
but the total loss is a plain sum of the cells' own losses and no parameter is
shared, so each cell gets exactly the gradient of its own loss. Each cell also
keeps its own checkpoint: the epoch with its lowest validation loss.
Several seeds (:func:`fit_seeds`) train the same way as one stack of all their
cells (:class:`~kinlearn.model.cells.net.AugNetStack`, :class:`StackedAdam`), each seed with
its own split, init, minibatches, schedule, loss and checkpoints.

Learning code never sees ground truth: the test metrics here compare against
the dataset's measured values only (``kinlearn.train.evaluate``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from kinlearn import __version__
from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import DatasetError
from kinlearn.geometry.rotations import RPY_CONVENTION
from kinlearn.model.cells.evaluator import LearnedPoseModel
from kinlearn.model.cells.net import CELL_NAMES, CELL_OUTPUTS, AugNet, AugNetSpec, AugNetStack
from kinlearn.model.chain.evaluator import ChainPoseModel
from kinlearn.train.settings import TrainSettings, with_overrides
from kinlearn.train.settings import preset as get_preset

log = logging.getLogger(__name__)

Progress = Callable[[int, int, float, float], None]  # (epoch, epochs, train loss, val loss)
SeedProgress = Callable[[int, int, int, float, float], None]  # (seed, epoch, …)


@dataclass
class FitResult:
    model: LearnedPoseModel | ChainPoseModel
    method: str
    seed: int
    settings: TrainSettings
    history: list[dict]
    split: dict[str, np.ndarray]  # "train", "val", "test": row indices into the training set
    test_metrics: dict  # against the dataset's measured values (no ground truth)
    train_seconds: float
    meta: dict = field(default_factory=dict)  # what save_model writes into model.json


# -- data checks and split ---------------------------------------------------------
def check_training_set(ts: TrainingSet) -> None:
    """Raise :class:`DatasetError` for data training cannot use."""
    if len(ts) == 0:
        raise DatasetError("the training set is empty (no valid samples)")
    n = ts.theta.shape[1] if ts.theta.ndim == 2 else -1
    N = len(ts)
    shapes = {
        "theta": (ts.theta, (N, n)),
        "dtheta": (ts.dtheta, (N, n)),
        "position": (ts.position, (N, 3)),
        "dposition": (ts.dposition, (N, 3)),
        "rpy": (ts.rpy, (N, 3)),
        "drpy": (ts.drpy, (N, 3)),
        "motion": (ts.motion, (N,)),
    }
    for name, (array, shape) in shapes.items():
        if np.shape(array) != shape:
            raise DatasetError(f"expected shape {shape}, got {np.shape(array)}", field=name)
        if name != "motion" and not np.all(np.isfinite(array)):
            bad = int(np.sum(~np.all(np.isfinite(np.reshape(array, (N, -1))), axis=1)))
            raise DatasetError(f"{bad} row(s) hold NaN or infinite values", field=name)
    if len(ts.control_names) != n or len(ts.revolute) != n:
        raise DatasetError(f"control_names/revolute need {n} entries", field="control_names")
    if not (ts.sample_period > 0):
        raise DatasetError("sample_period must be > 0", field="sample_period")
    if N < 20:
        raise DatasetError(f"only {N} samples: too few to train and test")


def split_indices(ts: TrainingSet, settings: TrainSettings, *, seed: int) -> dict[str, np.ndarray]:
    """Seeded train/val/test rows: whole motions (``split="motion"``) or samples."""
    rng = np.random.default_rng(seed)
    N = len(ts)
    if settings.split == "random":
        perm = rng.permutation(N)
        n_test = int(round(settings.test_fraction * N))
        n_val = int(round(settings.val_fraction * N))
        parts = {
            "test": perm[:n_test],
            "val": perm[n_test : n_test + n_val],
            "train": perm[n_test + n_val :],
        }
    else:
        motions = ts.motions()
        need = 2 + (settings.val_fraction > 0)
        if len(motions) < need:
            raise DatasetError(
                f"{len(motions)} motion(s): a whole-motion split needs at least {need} "
                "(or use --set split=random)",
                field="motion",
            )
        perm = rng.permutation(motions)
        n_test = max(1, int(round(settings.test_fraction * len(motions))))
        n_val = max(1, int(round(settings.val_fraction * len(motions))))
        if settings.val_fraction == 0 or settings.val_split == "samples":
            n_val = 0
        n_test = min(n_test, len(motions) - 1 - n_val)
        groups = {
            "test": perm[:n_test],
            "val": perm[n_test : n_test + n_val],
            "train": perm[n_test + n_val :],
        }
        parts = {k: np.flatnonzero(np.isin(ts.motion, v)) for k, v in groups.items()}
        if settings.val_split == "samples" and settings.val_fraction > 0:
            # Validation rows drawn from the training motions: checkpoints then follow
            # the fit, not extrapolation to unseen motions, which favoured near-untrained
            # angle cells (held-out orientation 104° vs 57° at 600 epochs, iiwa14).
            rows = rng.permutation(parts["train"])
            n_val = int(round(settings.val_fraction * len(ts)))
            parts["val"], parts["train"] = rows[:n_val], rows[n_val:]
    return {k: np.sort(v) for k, v in parts.items()}


# -- normalisation and targets ----------------------------------------------------------
def _scale(x: np.ndarray) -> np.ndarray:
    s = np.std(x, axis=0)
    return np.where(s > 1e-9, s, 1.0)


def make_spec(ts: TrainingSet, settings: TrainSettings) -> AugNetSpec:
    """Architecture + normalisation from the training rows ``ts``."""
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


def pitch_rate_mask(ts: TrainingSet, limit_deg: float | None) -> np.ndarray:
    """``(N,)`` bool: rows whose angle-cell rate term is kept (``|pitch| ≤ limit``).

    Near ``|pitch| = 90°`` the ZYX roll and yaw are singular: their increments
    ``Δα, Δγ ∝ 1 / cos β`` reach radians per sample and would dominate the squared
    rate loss. ``None`` keeps every row (the paper).
    """
    if limit_deg is None:
        return np.ones(len(ts), dtype=bool)
    return np.abs(ts.rpy[:, 1]) <= np.deg2rad(limit_deg)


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


# -- losses ------------------------------------------------------------------------------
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


# -- the loop ----------------------------------------------------------------------------
def _net_layers(net: AugNet) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    return {
        "+".join(names): [(w.numpy().copy(), b.numpy().copy()) for w, b in cell.arrays()]
        for names, cell in zip(net.group_names, net.cell_groups, strict=True)
    }


def fit(
    training_set: TrainingSet,
    *,
    method: str = "augnet",
    settings: TrainSettings,
    seed: int = 0,
    progress: Progress | None = None,
) -> FitResult:
    """Train the four cells on ``training_set``; return the model and its test metrics.

    One seed; :func:`fit_seeds` trains several as one stack. With
    ``settings.architecture == "chain"`` the model is a :class:`~kinlearn.model.chain.net.ChainNet`
    (:func:`kinlearn.train.chain_fit.fit_chain`).
    """
    if settings.architecture == "chain":
        from kinlearn.train.chain_fit import fit_chain

        return fit_chain(
            training_set, method=method, settings=settings, seed=seed, progress=progress
        )
    weights = settings.loss_weights(method)
    check_training_set(training_set)
    split = split_indices(training_set, settings, seed=seed)
    train_ts = training_set.subset(split["train"])
    spec = make_spec(train_ts, settings)
    with torch_threads(settings.threads):
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        net = AugNet(spec, generator=gen)
        limit = settings.rate_pitch_limit_deg
        train = make_targets(
            train_ts, spec, rate_gain=settings.rate_gain, rate_pitch_limit_deg=limit
        )
        val = None
        if len(split["val"]):
            val = make_targets(
                training_set.subset(split["val"]),
                spec,
                rate_gain=settings.rate_gain,
                rate_pitch_limit_deg=limit,
            )
        rate_mode = "none" if weights[1] == 0 else settings.rate_mode
        opt = torch.optim.Adam(net.parameters(), lr=settings.lr, foreach=True)
        N = len(train_ts)
        bs = min(settings.batch_size, N)

        # Per-cell checkpoints: parameters of each cell at its best validation loss.
        best = {name: math.inf for name in CELL_NAMES}
        best_params = [p.detach().clone() for p in net.parameters()]
        cell_slices = []  # (param index, copy index) per cell name
        params = list(net.parameters())
        for names, cell in zip(net.group_names, net.cell_groups, strict=True):
            ids = [i for i, p in enumerate(params) if any(p is q for q in cell.parameters())]
            cell_slices.append((names, ids))

        def batches(perm):
            data = train.rows(perm)
            for start in range(0, N, bs):
                yield min(start + bs, N) - start, data.rows(slice(start, start + bs))

        def loss_of(batch):
            return sum(cell_losses(net, batch, weights=weights, rate=rate_mode).values())

        def evaluate(entry: dict) -> None:
            if val is None:
                return
            with torch.no_grad():
                vl = cell_losses(net, val, weights=weights, rate=rate_mode)
                # Checkpoints follow the held-out *value* error: on unseen motions
                # the rate term of an untrained cell (J ≈ 0) is small, so the full
                # loss picked near-untrained angle cells (measured: 104° vs 50°).
                vv = cell_losses(net, val, weights=(1.0, 0.0, 0.0), rate="none")
            entry["val_loss"] = float(sum(vl.values()))
            entry["val_cells"] = {k: float(v) for k, v in vl.items()}
            entry["val_value_cells"] = {k: float(v) for k, v in vv.items()}
            key = "val_value_cells" if settings.checkpoint_on == "value" else "val_cells"
            for names, ids in cell_slices:
                for i, name in enumerate(names):
                    if entry[key][name] < best[name]:
                        best[name] = entry[key][name]
                        for j in ids:
                            best_params[j][i] = params[j].detach()[i]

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
        if val is not None:
            with torch.no_grad():
                for p, b in zip(params, best_params, strict=True):
                    p.copy_(b)

    return _finish_fit(
        training_set,
        method=method,
        settings=settings,
        weights=weights,
        seed=seed,
        split=split,
        train_ts=train_ts,
        spec=spec,
        layers=_net_layers(net),
        best=best,
        history=history,
        train_seconds=train_seconds,
    )


def run_epochs(
    opt: torch.optim.Optimizer,
    *,
    settings: TrainSettings,
    generator: torch.Generator,
    n_rows: int,
    batch_size: int,
    batches: Callable,
    loss_of: Callable,
    evaluate: Callable[[dict], None],
    progress: Progress | None,
) -> tuple[list[dict], float]:
    """The epoch loop of one fit (cells and chain): ``(history, seconds)``.

    Each epoch shuffles the rows (``generator``), takes ``batches(perm)`` — ``(rows,
    batch)`` pairs — and steps ``opt`` on ``loss_of(batch)`` with the preset's learning-rate
    schedule over all steps. On the first, every ``eval_every``-th and the last epoch it
    records ``{"epoch", "train_loss"}``, lets ``evaluate(entry)`` add the validation
    losses (and checkpoint), and stamps the seconds since the start.
    """
    lr_at = settings.lr_schedule(settings.epochs * math.ceil(n_rows / batch_size))
    history: list[dict] = []
    last_val = math.nan
    step = 0
    t0 = time.perf_counter()
    for epoch in range(1, settings.epochs + 1):
        running = 0.0
        for rows, batch in batches(torch.randperm(n_rows, generator=generator)):
            for group in opt.param_groups:
                group["lr"] = lr_at(step)
            loss = loss_of(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            running += float(loss.detach()) * rows
            step += 1
        train_loss = running / n_rows
        if epoch % settings.eval_every == 0 or epoch == settings.epochs or epoch == 1:
            entry = {"epoch": epoch, "train_loss": train_loss}
            evaluate(entry)
            entry["seconds"] = time.perf_counter() - t0
            history.append(entry)
            last_val = entry.get("val_loss", math.nan)
        if progress is not None:
            progress(epoch, settings.epochs, train_loss, last_val)
    return history, time.perf_counter() - t0


def _finish_fit(
    training_set: TrainingSet,
    *,
    method: str,
    settings: TrainSettings,
    weights: tuple[float, float, float],
    seed: int,
    split: dict[str, np.ndarray],
    train_ts: TrainingSet,
    spec: AugNetSpec,
    layers: dict,
    best: dict[str, float],
    history: list[dict],
    train_seconds: float,
    extra_meta: dict | None = None,
) -> FitResult:
    """The trained layers → model, metadata and test metrics (one seed)."""
    limit = settings.rate_pitch_limit_deg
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
        "term_magnitudes": term_magnitudes(
            train_ts, spec, rate_gain=settings.rate_gain, rate_pitch_limit_deg=limit
        ),
        "rate_rows_dropped": {
            "angle_cells": int(np.sum(~pitch_rate_mask(train_ts, limit))),
            "of": len(train_ts),
            "why": "|pitch| above rate_pitch_limit_deg (ZYX gimbal lock): angle-cell rate "
            "term zeroed, value term kept",
        },
        "best_val_loss": {k: (v if math.isfinite(v) else None) for k, v in best.items()},
        **(extra_meta or {}),
    }
    model = LearnedPoseModel(
        spec,
        layers,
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


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op threads set to ``n`` inside (``n <= 0``: left alone), then restored."""
    old = torch.get_num_threads()
    if n > 0:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def training_range(train_ts: TrainingSet) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest value of each control in the training rows."""
    return np.min(train_ts.theta, axis=0), np.max(train_ts.theta, axis=0)


def fit_meta(
    training_set: TrainingSet,
    *,
    method: str,
    seed: int,
    settings: TrainSettings,
    weights: tuple[float, float, float],
    split: dict[str, np.ndarray],
    train_seconds: float,
) -> dict:
    """The metadata every fit records, whatever its model."""
    return {
        "method": method,
        "seed": seed,
        "settings": settings.to_dict(),
        "loss_weights": {"w1": weights[0], "w2": weights[1], "w3": weights[2]},
        "rate_gain": settings.rate_gain,
        "rate_pitch_limit_deg": settings.rate_pitch_limit_deg,
        "control_names": list(training_set.control_names),
        "sample_period": training_set.sample_period,
        "rpy": RPY_CONVENTION,
        "dataset_checksum": training_set.checksum,
        "split": {k: int(len(v)) for k, v in split.items()},
        "split_kind": settings.split,
        "train_seconds": train_seconds,
        "software_version": __version__,
    }


def fit_result(
    model,
    training_set: TrainingSet,
    *,
    method: str,
    seed: int,
    settings: TrainSettings,
    history: list[dict],
    split: dict[str, np.ndarray],
    train_seconds: float,
) -> FitResult:
    """Score ``model`` on its test rows (measured data only), record it, wrap it up."""
    from kinlearn.train.evaluate import evaluate  # evaluation against measured data only

    test_metrics = evaluate(model, training_set.subset(split["test"]))
    model.meta["metrics"] = {"test_measured": test_metrics}
    return FitResult(
        model=model,
        method=method,
        seed=seed,
        settings=settings,
        history=history,
        split=split,
        test_metrics=test_metrics,
        train_seconds=train_seconds,
        meta=model.meta,
    )


# -- several seeds as one stack -----------------------------------------------------------
class StackedAdam:
    """Adam on stacked parameters ``(copies, …)`` with a learning rate and an on/off per copy.

    The update is elementwise (``torch.optim.Adam``'s, β = (0.9, 0.999), ε = 1e-8), with
    its own step count per copy: a copy that is off in a step keeps its moments and
    count unchanged, exactly as if that step did not exist for it. That lets seeds with
    fewer minibatches per epoch sit out the extra steps of the stack.
    """

    def __init__(self, params: list[torch.Tensor], *, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params = list(params)
        self.b1, self.b2 = betas
        self.eps = eps
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        self.t = [torch.zeros(p.shape[0], dtype=torch.float64) for p in self.params]

    @torch.no_grad()
    def step(self, lrs: list[torch.Tensor], active: list[torch.Tensor]) -> None:
        """``lrs[i]``, ``active[i]``: ``(copies,)`` float64 / bool for parameter ``i``."""
        for p, m, v, t, lr, on in zip(
            self.params, self.m, self.v, self.t, lrs, active, strict=True
        ):
            g = p.grad
            shape = (-1,) + (1,) * (p.dim() - 1)
            a = on.to(p.dtype).view(shape)
            m.lerp_(g, (1.0 - self.b1) * a)
            v.lerp_(g * g, (1.0 - self.b2) * a)
            t += on
            tt = torch.where(on, t, torch.ones_like(t))
            step = torch.where(on, lr / (1.0 - self.b1**tt), torch.zeros_like(lr))
            bc2 = torch.sqrt(1.0 - self.b2**tt)
            denom = (v.sqrt() / bc2.to(p.dtype).view(shape)).add_(self.eps)
            p.addcdiv_(m * step.to(p.dtype).view(shape), denom, value=-1.0)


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


def fit_seeds(
    training_set: TrainingSet,
    *,
    method: str = "augnet",
    settings: TrainSettings,
    seeds: Sequence[int] = (0,),
    progress: SeedProgress | None = None,
    stack_size: int | None = None,
) -> list[FitResult]:
    """Train one model per seed, the seeds as one stacked network; results in seed order.

    Seed ``k`` gets what ``fit(..., seed=k)`` does: its own split, normalisation, init
    (``Generator().manual_seed(k)``), minibatch order, learning-rate schedule, loss and
    per-cell checkpoints. Only the arithmetic is shared: one batched forward/backward
    and one :class:`StackedAdam` step per minibatch for all seeds. Seeds whose training
    sets differ in size take their own number of steps per epoch (their own
    ``ceil(N/batch)``): the stack runs the largest count, a seed's missing steps are
    padded rows of weight 0 and that seed's copies sit the optimiser step out, so its
    schedule and step count stay its own. A single seed calls :func:`fit` (the same path).
    Measured (tools/bench_fit.py stack, 1 thread, 5 seeds, paper-size iiwa14): FFNet and the
    paper preset's AugNet ~1.4x faster per seed; the default AugNet (compute-bound) no
    faster than separate fits.
    ``stack_size``: at most this many seeds per stack, stacks trained one after the
    other (``None``: all in one). ``progress(seed, epoch, epochs, train loss, val loss)``.
    """
    seeds = [int(k) for k in seeds]
    if not seeds:
        raise ValueError("fit_seeds needs at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"repeated seeds in {seeds}")
    if stack_size is not None and stack_size < 1:
        raise ValueError("stack_size must be >= 1")
    if settings.architecture == "chain":
        # A chain fit is small and fast: the seeds run one after the other.
        return [
            fit(
                training_set,
                method=method,
                settings=settings,
                seed=k,
                progress=None if progress is None else _seed_progress(progress, k),
            )
            for k in seeds
        ]
    size = len(seeds) if stack_size is None else stack_size
    results = []
    for i in range(0, len(seeds), size):
        results += _fit_stack(
            training_set,
            method=method,
            settings=settings,
            seeds=seeds[i : i + size],
            progress=progress,
        )
    return results


def _seed_progress(progress: SeedProgress, seed: int) -> Progress:
    return lambda epoch, epochs, train, val: progress(seed, epoch, epochs, train, val)


def _fit_stack(
    training_set: TrainingSet,
    *,
    method: str,
    settings: TrainSettings,
    seeds: list[int],
    progress: SeedProgress | None,
) -> list[FitResult]:
    """:func:`fit_seeds` for one stack."""
    if len(seeds) == 1:
        k = seeds[0]
        cb = None if progress is None else (lambda *a: progress(k, *a))
        return [fit(training_set, method=method, settings=settings, seed=k, progress=cb)]
    weights = settings.loss_weights(method)
    check_training_set(training_set)
    S = len(seeds)
    splits = [split_indices(training_set, settings, seed=k) for k in seeds]
    train_sets = [training_set.subset(sp["train"]) for sp in splits]
    specs = [make_spec(t, settings) for t in train_sets]
    limit = settings.rate_pitch_limit_deg
    with torch_threads(settings.threads):
        torch.manual_seed(seeds[0])
        gens = [torch.Generator().manual_seed(k) for k in seeds]
        nets = [AugNet(spec, generator=g) for spec, g in zip(specs, gens, strict=True)]
        stack = AugNetStack(nets)
        del nets
        train = StackTargets.stack(
            [
                make_targets(t, spec, rate_gain=settings.rate_gain, rate_pitch_limit_deg=limit)
                for t, spec in zip(train_sets, specs, strict=True)
            ]
        )
        has_val = [len(sp["val"]) > 0 for sp in splits]
        val = None
        if any(has_val):
            val = StackTargets.stack(
                [
                    make_targets(
                        training_set.subset(sp["val"]),
                        spec,
                        rate_gain=settings.rate_gain,
                        rate_pitch_limit_deg=limit,
                    )
                    for sp, spec in zip(splits, specs, strict=True)
                ]
            )
        rate_mode = "none" if weights[1] == 0 else settings.rate_mode
        params = list(stack.parameters())
        opt = StackedAdam(params)
        # which cell group each parameter belongs to (its copies: S·k rows)
        param_group = [g for g, cell in enumerate(stack.cell_groups) for _ in cell.parameters()]
        Ns = [len(t) for t in train_sets]
        bss = [min(settings.batch_size, n) for n in Ns]
        steps = [math.ceil(n / b) for n, b in zip(Ns, bss, strict=True)]
        S_max, bs_max = max(steps), max(bss)
        totals = [settings.epochs * st for st in steps]
        copies = [stack.copies(param_group[i]) for i in range(len(params))]
        schedules = [settings.lr_schedule(t) for t in totals]

        # The rows of every step of an epoch, per seed: index (S, S_max, bs_max) into
        # its own rows, padded (weight 0) where a seed's batch or epoch is shorter.
        valid = torch.zeros(S, S_max, bs_max, dtype=torch.bool)
        for s in range(S):
            pos = torch.arange(Ns[s])
            valid[s].view(-1)[((pos // bss[s]) * bs_max + pos % bss[s])] = True
        counts = valid.sum(-1)  # (S, S_max) rows per seed and step
        width = counts.max(0).values.tolist()  # columns needed per step
        active = counts > 0
        where = valid.view(S, -1)
        pad_row = train.theta.shape[1] - 1

        best = [{name: math.inf for name in CELL_NAMES} for _ in seeds]
        best_params = [p.detach().clone() for p in params]
        group_params = [
            [j for j, gj in enumerate(param_group) if gj == g]
            for g in range(len(stack.cell_groups))
        ]
        histories: list[list[dict]] = [[] for _ in seeds]
        last_val = [math.nan] * S
        step_of = [0] * S
        t0 = time.perf_counter()
        for epoch in range(1, settings.epochs + 1):
            index = torch.full((S, S_max * bs_max), pad_row, dtype=torch.long)
            for s in range(S):
                index[s, where[s]] = torch.randperm(Ns[s], generator=gens[s])
            data = train.gather(index)
            running = torch.zeros(S, dtype=torch.float64)
            for j in range(S_max):
                lo = j * bs_max
                batch = data.rows(slice(lo, lo + width[j]))
                on = active[:, j]
                lr = torch.tensor(
                    [schedules[s](step_of[s]) if on[s] else 0.0 for s in range(S)],
                    dtype=torch.float64,
                )
                losses, _ = stack_cell_losses(stack, batch, weights=weights, rate=rate_mode)
                loss = sum(x.sum() for x in losses)
                for p in params:
                    p.grad = None
                loss.backward()
                opt.step(
                    [lr.repeat_interleave(k) for k in copies],
                    [on.repeat_interleave(k) for k in copies],
                )
                per_seed = sum(x.detach().view(S, -1).sum(1) for x in losses)
                running += per_seed.double() * counts[:, j]
                for s in range(S):
                    step_of[s] += int(on[s])
            train_loss = (running / torch.tensor(Ns, dtype=torch.float64)).tolist()
            last = epoch == settings.epochs
            if epoch % settings.eval_every == 0 or last or epoch == 1:
                entries = [
                    {"epoch": epoch, "train_loss": train_loss[s], "seconds": 0.0} for s in range(S)
                ]
                if val is not None:
                    with torch.no_grad():
                        vl, vv = stack_cell_losses(stack, val, weights=weights, rate=rate_mode)
                    for g, names in enumerate(stack.group_names):
                        k = len(names)
                        for s in range(S):
                            if not has_val[s]:
                                continue
                            e = entries[s]
                            e.setdefault("val_cells", {})
                            e.setdefault("val_value_cells", {})
                            for i, name in enumerate(names):
                                e["val_cells"][name] = float(vl[g][s * k + i])
                                # value error alone, without the circle term (as fit()'s)
                                e["val_value_cells"][name] = float(vv[g][s * k + i])
                    key = "val_value_cells" if settings.checkpoint_on == "value" else "val_cells"
                    for s in range(S):
                        if not has_val[s]:
                            continue
                        e = entries[s]
                        e["val_loss"] = float(sum(e["val_cells"].values()))
                        for g, names in enumerate(stack.group_names):
                            k = len(names)
                            for i, name in enumerate(names):
                                if e[key][name] < best[s][name]:
                                    best[s][name] = e[key][name]
                                    for j in group_params[g]:
                                        best_params[j][s * k + i] = params[j].detach()[s * k + i]
                seconds = time.perf_counter() - t0
                for s in range(S):
                    entries[s]["seconds"] = seconds
                    histories[s].append(entries[s])
                    last_val[s] = entries[s].get("val_loss", math.nan)
            if progress is not None:
                for s, k in enumerate(seeds):
                    progress(k, epoch, settings.epochs, train_loss[s], last_val[s])
        stack_seconds = time.perf_counter() - t0
        with torch.no_grad():
            for g, names in enumerate(stack.group_names):
                k = len(names)
                for s in range(S):
                    if has_val[s]:
                        for j in group_params[g]:
                            params[j][s * k : (s + 1) * k] = best_params[j][s * k : (s + 1) * k]

    results = []
    for s, k in enumerate(seeds):
        results.append(
            _finish_fit(
                training_set,
                method=method,
                settings=settings,
                weights=weights,
                seed=k,
                split=splits[s],
                train_ts=train_sets[s],
                spec=specs[s],
                layers=stack.member_layers(s),
                best=best[s],
                history=histories[s],
                # the stack's wall time shared out: seconds of training per model
                train_seconds=stack_seconds / S,
                extra_meta={
                    "stacked": {
                        "seeds": seeds,
                        "train_seconds_total": stack_seconds,
                        "steps_per_epoch": steps[s],
                        "why": "trained as one stack with the other seeds; train_seconds "
                        "is the stack's wall time divided by the number of seeds",
                    }
                },
            )
        )
    return results


# -- a dataset folder → model folder(s) ------------------------------------------------
@dataclass
class SavedFit:
    folder: Path
    result: FitResult


def fit_dataset(
    dataset_path: str | Path,
    out_dir: str | Path,
    *,
    method: str = "augnet",
    preset: str = "default",
    seeds: int = 1,
    overrides: dict | None = None,
    progress: SeedProgress | None = None,
    stack_size: int | None = None,
) -> list[SavedFit]:
    """Fit ``seeds`` models (seed 0..seeds−1) on a dataset folder and save each.

    One model in ``out_dir`` when ``seeds == 1``, otherwise ``out_dir/seed_<k>`` and
    ``out_dir/summary.json``; several seeds train as one stack (:func:`fit_seeds`;
    ``stack_size`` seeds at most per stack).
    ``progress(seed, epoch, epochs, train, val)``.
    """
    from kinlearn.data.dataset import Dataset
    from kinlearn.model.folder import save_model

    if seeds < 1:
        raise DatasetError("seeds must be >= 1", field="--seeds")
    dataset = Dataset.open(dataset_path)
    hints = model_hints(dataset.meta, file=Path(dataset_path) / "meta.json")
    settings = with_overrides(get_preset(preset), {**hints, **(overrides or {})})
    settings.loss_weights(method)  # validates the method name early
    ts = dataset.training_set(smoothed=True)
    if not ts.checksum:
        ts = _with_checksum(ts, dataset)
    out_dir = Path(out_dir)
    saved = []
    # One seed: fit() as ever; several: one stacked training (same per-seed results).
    results = fit_seeds(
        ts,
        method=method,
        settings=settings,
        seeds=range(seeds),
        progress=progress,
        stack_size=stack_size,
    )
    for k, result in enumerate(results):
        result.meta["preset"] = preset
        result.meta["dataset_path"] = str(Path(dataset_path))
        folder = out_dir if seeds == 1 else out_dir / f"seed_{k}"
        save_model(folder, result.model, meta=result.meta)
        saved.append(SavedFit(folder, result))
        log.info("seed %d: saved %s", k, folder)
    if seeds > 1:
        write_summary(out_dir, saved)
    return saved


def model_hints(dataset_meta: dict, *, file: str | Path | None = None) -> dict[str, int]:
    """The chain-shape settings the dataset's robot config suggests (``model_hints``);
    ``file`` (the dataset's ``meta.json``) is named in the error if they are invalid."""
    from kinlearn.hal.config import ModelHints, validate_model

    config = dataset_meta.get("robot_config")
    raw = (config.get("model_hints") if isinstance(config, dict) else None) or {}
    return validate_model(ModelHints, raw, file=file, prefix="robot_config.model_hints").settings()


def _with_checksum(ts: TrainingSet, dataset) -> TrainingSet:
    from dataclasses import replace

    return replace(ts, checksum=str(getattr(dataset, "checksum", "")))


def write_summary(out_dir: Path, saved: list[SavedFit], *, key: str = "test_measured") -> Path:
    """``summary.json``: each seed's metrics and their medians (the paper's statistic)."""
    rows = []
    for s in saved:
        rows.append(
            {
                "seed": s.result.seed,
                "folder": str(s.folder),
                "metrics": s.result.meta.get("metrics", {}),
            }
        )
    medians = {}
    for name in ("tip_error_mm", "orientation_deg", "rate_error_mm", "jacobian_rel_error"):
        for ref in ("test_measured", "test_ground_truth"):
            vals = [r["metrics"].get(ref, {}).get(name, {}).get("median") for r in rows]
            vals = [v for v in vals if v is not None]
            if vals:
                medians[f"{ref}.{name}.median"] = float(np.median(vals))
    path = Path(out_dir) / "summary.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"seeds": rows, "median_over_seeds": medians}, indent=2))
    return path
