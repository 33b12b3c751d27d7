"""Training AugNet / FFNet: the losses of the paper, the loop, and fitting a dataset folder.

Per cell ``c`` (eq. 4, 5), on normalised quantities (see :mod:`kinlearn.augnet`):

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

Learning code never sees ground truth: the test metrics here compare against
the dataset's measured values only (``kinlearn.evaluate``).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from kinlearn import __version__
from kinlearn.augnet import CELL_NAMES, CELL_OUTPUTS, AugNet, AugNetSpec
from kinlearn.errors import DatasetError
from kinlearn.learned_pose_model import LearnedPoseModel
from kinlearn.presets import TrainSettings, with_overrides
from kinlearn.presets import preset as get_preset
from kinlearn.rotations import RPY_CONVENTION
from kinlearn.training_set import TrainingSet

log = logging.getLogger(__name__)

Progress = Callable[[int, int, float, float], None]  # (epoch, epochs, train loss, val loss)


@dataclass
class FitResult:
    model: LearnedPoseModel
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
    """Train the four cells on ``training_set``; return the model and its test metrics."""
    from kinlearn.evaluate import evaluate  # evaluation against measured data only

    weights = settings.loss_weights(method)
    check_training_set(training_set)
    split = split_indices(training_set, settings, seed=seed)
    train_ts = training_set.subset(split["train"])
    spec = make_spec(train_ts, settings)
    old_threads = torch.get_num_threads()
    if settings.threads > 0:
        torch.set_num_threads(settings.threads)
    try:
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
        steps_per_epoch = math.ceil(N / bs)
        total = settings.epochs * steps_per_epoch
        lr0, lr1 = settings.lr, settings.lr_final

        def lr_at(step: int) -> float:
            if settings.schedule == "constant":
                return lr0
            return lr1 + 0.5 * (lr0 - lr1) * (1.0 + math.cos(math.pi * step / total))

        # Per-cell checkpoints: parameters of each cell at its best validation loss.
        best = {name: math.inf for name in CELL_NAMES}
        best_params = [p.detach().clone() for p in net.parameters()]
        cell_slices = []  # (param index, copy index) per cell name
        params = list(net.parameters())
        for names, cell in zip(net.group_names, net.cell_groups, strict=True):
            ids = [i for i, p in enumerate(params) if any(p is q for q in cell.parameters())]
            cell_slices.append((names, ids))

        history: list[dict] = []
        last_val = math.nan
        step = 0
        t0 = time.perf_counter()
        for epoch in range(1, settings.epochs + 1):
            perm = torch.randperm(N, generator=gen)
            data = train.rows(perm)
            running = 0.0
            for start in range(0, N, bs):
                batch = data.rows(slice(start, start + bs))
                for group in opt.param_groups:
                    group["lr"] = lr_at(step)
                losses = cell_losses(net, batch, weights=weights, rate=rate_mode)
                loss = sum(losses.values())
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                running += float(loss.detach()) * (min(start + bs, N) - start)
                step += 1
            train_loss = running / N
            last = epoch == settings.epochs
            if epoch % settings.eval_every == 0 or last or epoch == 1:
                entry = {"epoch": epoch, "train_loss": train_loss, "seconds": 0.0}
                if val is not None:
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
                entry["seconds"] = time.perf_counter() - t0
                history.append(entry)
                last_val = entry.get("val_loss", math.nan)
            if progress is not None:
                progress(epoch, settings.epochs, train_loss, last_val)
        train_seconds = time.perf_counter() - t0
        if val is not None:
            with torch.no_grad():
                for p, b in zip(params, best_params, strict=True):
                    p.copy_(b)
    finally:
        torch.set_num_threads(old_threads)

    lo = np.min(train_ts.theta, axis=0)
    hi = np.max(train_ts.theta, axis=0)
    meta = {
        "method": method,
        "seed": seed,
        "settings": settings.to_dict(),
        "loss_weights": {"w1": weights[0], "w2": weights[1], "w3": weights[2]},
        "rate_gain": settings.rate_gain,
        "term_magnitudes": term_magnitudes(
            train_ts,
            spec,
            rate_gain=settings.rate_gain,
            rate_pitch_limit_deg=settings.rate_pitch_limit_deg,
        ),
        "rate_pitch_limit_deg": settings.rate_pitch_limit_deg,
        "rate_rows_dropped": {
            "angle_cells": int(np.sum(~pitch_rate_mask(train_ts, settings.rate_pitch_limit_deg))),
            "of": len(train_ts),
            "why": "|pitch| above rate_pitch_limit_deg (ZYX gimbal lock): angle-cell rate "
            "term zeroed, value term kept",
        },
        "control_names": list(training_set.control_names),
        "sample_period": training_set.sample_period,
        "rpy": RPY_CONVENTION,
        "dataset_checksum": training_set.checksum,
        "split": {k: int(len(v)) for k, v in split.items()},
        "split_kind": settings.split,
        "best_val_loss": {k: (v if math.isfinite(v) else None) for k, v in best.items()},
        "train_seconds": train_seconds,
        "software_version": __version__,
    }
    model = LearnedPoseModel(
        spec,
        _net_layers(net),
        robot_identity=training_set.robot_identity,
        training_range=(lo, hi),
        meta=meta,
    )
    test_metrics = evaluate(model, training_set.subset(split["test"]))
    meta["metrics"] = {"test_measured": test_metrics}
    model.meta = meta
    return FitResult(
        model=model,
        method=method,
        seed=seed,
        settings=settings,
        history=history,
        split=split,
        test_metrics=test_metrics,
        train_seconds=train_seconds,
        meta=meta,
    )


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
    progress: Callable[[int, int, int, float, float], None] | None = None,
) -> list[SavedFit]:
    """Fit ``seeds`` models (seed 0..seeds−1) on a dataset folder and save each.

    One model in ``out_dir`` when ``seeds == 1``, otherwise ``out_dir/seed_<k>`` and
    ``out_dir/summary.json``. ``progress(seed, epoch, epochs, train, val)``.
    """
    from kinlearn.dataset import Dataset
    from kinlearn.model_io import save_model

    settings = with_overrides(get_preset(preset), overrides)
    settings.loss_weights(method)  # validates the method name early
    if seeds < 1:
        raise DatasetError("seeds must be >= 1", field="--seeds")
    dataset = Dataset.open(dataset_path)
    ts = dataset.training_set(smoothed=True)
    if not ts.checksum:
        ts = _with_checksum(ts, dataset)
    out_dir = Path(out_dir)
    saved = []
    for k in range(seeds):
        cb = None if progress is None else (lambda *a, k=k: progress(k, *a))
        result = fit(ts, method=method, settings=settings, seed=k, progress=cb)
        result.meta["preset"] = preset
        result.meta["dataset_path"] = str(Path(dataset_path))
        folder = out_dir if seeds == 1 else out_dir / f"seed_{k}"
        save_model(folder, result.model, meta=result.meta)
        saved.append(SavedFit(folder, result))
        log.info("seed %d: saved %s", k, folder)
    if seeds > 1:
        write_summary(out_dir, saved)
    return saved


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
