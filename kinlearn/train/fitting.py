"""Fitting: a training set → one trained model per seed, and a dataset folder → model folders.

:func:`fit` trains one seed of the kind ``settings.architecture`` names (the registry of
model kinds, :mod:`kinlearn.model.kinds`, gives its training objective);
:func:`fit_seeds` trains several, as one stack when the kind stacks
(:mod:`kinlearn.train.seeds`), else one after the other; both run the one loop
(:mod:`kinlearn.train.loop`). :func:`fit_dataset` fits a dataset folder and saves each
model once.

Learning code never sees ground truth: the test metrics here compare against the
dataset's measured values (``kinlearn.train.evaluate``); :func:`fit_dataset` adds a
report against ground truth only when it is given one (the CLI does, for a shipped
simulated robot), after training.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from kinlearn import __version__
from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import ConfigError, DatasetError
from kinlearn.fileio import write_json
from kinlearn.geometry.rotations import RPY_CONVENTION
from kinlearn.model import kinds
from kinlearn.model.ensemble import EnsemblePoseModel
from kinlearn.model.pose_model import PoseModel
from kinlearn.train.calibrate import fit_calibration, uncertainty_report
from kinlearn.train.ensemble import MembersJob, bootstrap_rows, member_seed, stalled
from kinlearn.train.evaluate import evaluate
from kinlearn.train.form_selection import choose_form
from kinlearn.train.job import SingleJob
from kinlearn.train.lm import MAX_PARAMETERS
from kinlearn.train.loop import MemberRun, SeedProgress, run_training
from kinlearn.train.seeds import StackJob
from kinlearn.train.settings import FORM_KEYS, TrainSettings, with_overrides
from kinlearn.train.settings import preset as get_preset
from kinlearn.train.split import check_training_set, split_indices, split_motions

log = logging.getLogger(__name__)

Progress = Callable[[int, int, float, float], None]  # (epoch, epochs, train loss, val loss)


@dataclass
class FitResult:
    model: PoseModel
    method: str
    seed: int
    settings: TrainSettings
    history: list[dict]
    split: dict[str, np.ndarray]  # "train", "val", "test": row indices into the training set
    test_metrics: dict  # against the dataset's measured values (no ground truth)
    train_seconds: float
    meta: dict = field(default_factory=dict)  # what save_model writes into model.json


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


def resolve_optimizer(training_set: TrainingSet, settings: TrainSettings) -> TrainSettings:
    """``optimizer="auto"`` made concrete: ``"lm"`` for ``min(epochs, lm_adam_epochs +
    lm_iterations)`` epochs where the kind gives residuals and its network has at most
    :data:`~kinlearn.train.lm.MAX_PARAMETERS` parameters (the iiwa14 chain: 556), else
    ``"adam"`` for ``epochs`` (the cells, the soft robot's rank-16 chain); other rules as
    given."""
    if settings.optimizer != "auto":
        return settings
    check_training_set(training_set)
    objective = kinds.kind(settings.architecture).training_objective()
    if hasattr(objective, "residuals"):
        spec = objective.make_spec(training_set, settings)
        net = objective.make_net(spec, generator=torch.Generator().manual_seed(0))
        if sum(p.numel() for p in net.parameters()) <= MAX_PARAMETERS:
            epochs = min(settings.epochs, settings.lm_adam_epochs + settings.lm_iterations)
            # LM's epochs are final: one full-batch iteration each, no minimum of steps
            return replace(settings, optimizer="lm", epochs=epochs, min_steps=0)
    return replace(settings, optimizer="adam")


def fit(
    training_set: TrainingSet,
    *,
    method: str = "augnet",
    settings: TrainSettings,
    seed: int = 0,
    progress: Progress | None = None,
) -> FitResult:
    """Train one seed of ``settings.architecture`` on ``training_set``: the model and its
    test metrics. :func:`fit_seeds` trains several."""
    cb = None if progress is None else (lambda _seed, *a: progress(*a))
    record, result = None, None
    if settings.form_selection == "auto":
        members = settings.ensemble_members
        settings, record, result = _choose(
            training_set, method=method, settings=settings, seed=seed, progress=cb
        )
        settings = replace(settings, ensemble_members=members)
        if members > 1 or not _same_rule(training_set, settings, result):
            # trained again (as an ensemble, or with the fit's own step rule): the
            # selection's run of the winner is part of the selection's cost
            record = _retrained(record, result)
            result = None
    if result is None and settings.ensemble_members > 1:
        result = fit_ensemble(
            training_set, method=method, settings=settings, seed=seed, progress=cb
        )
    elif result is None:
        result = _fit_one(training_set, method=method, settings=settings, seed=seed, progress=cb)
    return _with_selection(result, record)


def _choose(
    training_set: TrainingSet,
    *,
    method: str,
    settings: TrainSettings,
    seed: int,
    progress: SeedProgress | None,
):
    """The form chosen from the data (:func:`kinlearn.train.form_selection.choose_form`):
    ``(settings, record, the winner's one-model result or None)``."""
    check_training_set(training_set)

    def train(ts, *, method, settings, seed, full):
        # progress for the first candidate's full run only (one bar per seed); the
        # winner's, if another, is logged
        cb = progress if full == 1 else None
        if full == 2:
            log.info("training the chosen form in full (%d epochs)", settings.epochs)
        return _fit_one(ts, method=method, settings=settings, seed=seed, progress=cb)

    return choose_form(training_set, method=method, settings=settings, seed=seed, train=train)


def _retrained(record: dict, result) -> dict:
    """The selection's record when its run of the winner is not the model kept."""
    if result is None:
        return record
    return {**record, "seconds": record["seconds"] + result.train_seconds}


def _same_rule(training_set: TrainingSet, settings: TrainSettings, result) -> bool:
    """Whether the selection's full run of the winner (``result``) used the step rule the
    fit itself would (selection compares every form under Adam's, see form_selection)."""
    if result is None:
        return False
    return resolve_optimizer(training_set, settings).optimizer == result.settings.optimizer


def with_min_steps(settings: TrainSettings, n_train: int) -> TrainSettings:
    """``settings`` with enough epochs for ``settings.min_steps`` optimiser steps on
    ``n_train`` rows (``min_steps`` then 0: the epochs are final)."""
    if not settings.min_steps or n_train < 1:
        return settings
    per_epoch = math.ceil(n_train / min(settings.batch_size, n_train))
    epochs = max(settings.epochs, math.ceil(settings.min_steps / per_epoch))
    return replace(settings, epochs=epochs, min_steps=0)


def _with_selection(result: FitResult, record: dict | None) -> FitResult:
    """The selection's record in the result's metadata (model.json ``form_selection``) and
    its seconds in the fit's total (``fit_seconds_total``)."""
    if record is not None:
        result.meta["form_selection"] = record
        if record.get("selected"):
            result.meta["settings"]["form_selection"] = "auto"
    extra = (record or {}).get("seconds", 0.0)
    result.meta["fit_seconds_total"] = result.train_seconds + extra
    return result


def fit_ensemble(
    training_set: TrainingSet,
    *,
    method: str = "augnet",
    settings: TrainSettings,
    seed: int = 0,
    progress: SeedProgress | None = None,
) -> FitResult:
    """An ensemble of ``settings.ensemble_members`` members (:mod:`kinlearn.train.ensemble`)
    on one split (seeded by ``seed``), its uncertainty calibrated on the split's
    calibration motions (:mod:`kinlearn.train.calibrate`). ``progress(member seed, …)``."""
    settings = resolve_optimizer(training_set, settings)
    kind, objective, weights = _prepare(training_set, method=method, settings=settings)
    if getattr(objective, "direct", False):
        raise ConfigError(
            f"{settings.architecture}: a directly fitted model has no ensemble",
            field="settings.ensemble_members",
        )
    M = settings.ensemble_members
    split = split_indices(training_set, settings, seed=seed)
    settings = with_min_steps(settings, len(split["train"]))
    train_ts = training_set.subset(split["train"])
    spec = objective.make_spec(train_ts, settings)
    anchor = settings.ensemble_point == "anchor"
    boot = bootstrap_rows(
        training_set,
        split["train"],
        members=M,
        seed=seed,
        stride=settings.train_row_stride,
        anchor=anchor,
    )
    rate = _rate_mode(settings, weights)
    val = None

    def train(ks: list[int], attempt: int):
        """Train members ``ks`` as one job: their runs, tensors and final training losses."""
        jobs = []
        for k in ks:
            gen = torch.Generator().manual_seed(member_seed(seed, k, attempt=attempt))
            net = objective.make_net(spec, generator=gen)
            rows = objective.targets(training_set.subset(boot[k][0]), spec, settings)
            jobs.append(
                SingleJob(
                    objective,
                    net,
                    rows,
                    val,
                    seed=member_seed(seed, k, attempt=attempt),
                    settings=settings,
                    weights=weights,
                    rate=rate,
                    generator=gen,
                )
            )
        job = jobs[0] if len(jobs) == 1 else MembersJob(jobs, settings=settings)
        runs, secs = run_training(job, settings=settings, progress=progress)
        final = [run.history[-1]["train_loss"] for run in runs]
        return runs, [objective.weights(j.net) for j in jobs], final, secs, jobs[0].train

    with torch_threads(settings.threads):
        torch.manual_seed(seed)
        if len(split["val"]):
            val = objective.targets(training_set.subset(split["val"]), spec, settings)
        runs, tensors, final, seconds, train0 = train(list(range(M)), 0)
        # a stalled member (its optimisation failed: the LM step rule sometimes sits on a
        # plateau) restarts once from another initialisation; still stalled, a bootstrap
        # member is dropped, a stalled anchor kept with a warning (kinlearn.train.ensemble)
        status = ["trained"] * M
        bad = stalled(final)
        if bad:
            log.warning("ensemble members %s stalled; restarting them", [runs[k].seed for k in bad])
            r2, t2, f2, s2, _ = train(bad, 1)
            seconds += s2
            for i, k in enumerate(bad):
                if f2[i] < final[k]:
                    runs[k], tensors[k], final[k] = r2[i], t2[i], f2[i]
                status[k] = "restarted"
            for k in stalled(final):
                status[k] = "stalled"
    drop = [k for k in range(M) if status[k] == "stalled" and not (anchor and k == 0)]
    if drop and M - len(drop) >= 2:
        log.warning("ensemble members %s stalled twice: dropped", [runs[k].seed for k in drop])
        for k in drop:
            status[k] = "dropped"
    elif drop:
        log.warning("ensemble members %s stalled twice (kept: too few left)", drop)
    if status[0] == "stalled":
        log.warning("the ensemble's first member stalled twice: its pose is poor")
    keep = [k for k in range(M) if status[k] != "dropped"]
    trange = training_range(train_ts)
    members = [
        kind.evaluator.from_weights(
            spec, tensors[k], robot_identity=training_set.robot_identity, training_range=trange
        )
        for k in keep
    ]
    meta = {
        **fit_meta(
            training_set,
            method=method,
            seed=seed,
            settings=settings,
            weights=weights,
            split=split,
            train_seconds=seconds,
        ),
        **objective.fit_meta(train_ts, spec, train0, settings),
        "best_val_loss": objective.best_val_loss(runs[0].best),
        "ensemble_members": [
            {
                "seed": runs[k].seed,
                "bootstrap_motions": boot[k][1],
                "best_val_loss": objective.best_val_loss(runs[k].best),
                "final_train_loss": final[k],
                "status": status[k],
                **({"anchor": True} if anchor and k == 0 else {}),
            }
            for k in keep
        ],
        "ensemble_dropped": [
            {"seed": runs[k].seed, "final_train_loss": final[k]} for k in range(M) if k not in keep
        ],
    }
    model = EnsemblePoseModel(
        members,
        robot_identity=training_set.robot_identity,
        training_range=trange,
        meta=meta,
        point=settings.ensemble_point,
    )
    if len(split["calib"]):
        model.calibration = fit_calibration(model, training_set.subset(split["calib"]))
    else:
        log.warning("no calibration motions: the ensemble's uncertainty is uncalibrated")
    test = training_set.subset(split["test"])
    test_metrics = evaluate(model, test)
    model.meta["metrics"] = {"test_measured": test_metrics}
    if len(test):
        model.meta["metrics"]["uncertainty_test_measured"] = uncertainty_report(model, test)
    history = [dict(h, member=runs[k].seed) for k in keep for h in runs[k].history]
    return FitResult(
        model=model,
        method=method,
        seed=seed,
        settings=settings,
        history=history,
        split=split,
        test_metrics=test_metrics,
        train_seconds=seconds,
        meta=model.meta,
    )


def fit_seeds(
    training_set: TrainingSet,
    *,
    method: str = "augnet",
    settings: TrainSettings,
    seeds: Sequence[int] = (0,),
    progress: SeedProgress | None = None,
    stack_size: int | None = None,
) -> list[FitResult]:
    """Train one model per seed; results in seed order.

    Seed ``k`` gets what ``fit(..., seed=k)`` does. A kind that stacks trains its seeds as
    one stack (:mod:`kinlearn.train.seeds`; ``stack_size``: at most this many seeds per
    stack, stacks trained one after the other, ``None``: all in one), the others one after
    the other. ``progress(seed, epoch, epochs, train loss, val loss)``.
    """
    seeds = [int(k) for k in seeds]
    if not seeds:
        raise ValueError("fit_seeds needs at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"repeated seeds in {seeds}")
    if stack_size is not None and stack_size < 1:
        raise ValueError("stack_size must be >= 1")
    # the form is chosen once, on the first seed's split, for every seed
    record, first = None, []
    if settings.form_selection == "auto":
        members = settings.ensemble_members
        settings, record, result = _choose(
            training_set, method=method, settings=settings, seed=seeds[0], progress=progress
        )
        settings = replace(settings, ensemble_members=members)
        if not (members == 1 and _same_rule(training_set, settings, result)):
            record = _retrained(record, result)
        else:
            first, seeds = [_with_selection(result, record)], seeds[1:]
            if not seeds:
                return first
    if settings.ensemble_members > 1:
        return [
            _with_selection(
                fit_ensemble(
                    training_set, method=method, settings=settings, seed=k, progress=progress
                ),
                record,
            )
            for k in seeds
        ]
    objective = kinds.kind(settings.architecture).training_objective()
    if not objective.stacks:
        size = 1
    else:
        size = len(seeds) if stack_size is None else stack_size
    results = []
    for i in range(0, len(seeds), size):
        chunk = seeds[i : i + size]
        if len(chunk) == 1:
            results.append(
                _fit_one(
                    training_set,
                    method=method,
                    settings=settings,
                    seed=chunk[0],
                    progress=progress,
                )
            )
        else:
            results += _fit_stack(
                training_set, method=method, settings=settings, seeds=chunk, progress=progress
            )
    return first + [_with_selection(r, record) for r in results]


def _fit_one(
    training_set: TrainingSet,
    *,
    method: str,
    settings: TrainSettings,
    seed: int,
    progress: SeedProgress | None,
) -> FitResult:
    settings = resolve_optimizer(training_set, settings)
    kind, objective, weights = _prepare(training_set, method=method, settings=settings)
    split = split_indices(training_set, settings, seed=seed)
    train_ts = training_set.subset(split["train"])
    settings = with_min_steps(settings, len(split["train"]))
    if getattr(objective, "direct", False):
        return _fit_direct(
            kind, objective, training_set, method=method, settings=settings, weights=weights,
            split=split, train_ts=train_ts, seed=seed,
        )  # fmt: skip
    spec = objective.make_spec(train_ts, settings)
    with torch_threads(settings.threads):
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        net = objective.make_net(spec, generator=gen)
        train = objective.targets(train_ts, spec, settings)
        val = None
        if len(split["val"]):
            val = objective.targets(training_set.subset(split["val"]), spec, settings)
        job = SingleJob(
            objective,
            net,
            train,
            val,
            seed=seed,
            settings=settings,
            weights=weights,
            rate=_rate_mode(settings, weights),
            generator=gen,
        )
        (run,), seconds = run_training(job, settings=settings, progress=progress)
    return _finish(
        kind,
        objective,
        training_set,
        method=method,
        settings=settings,
        weights=weights,
        split=split,
        train_ts=train_ts,
        spec=spec,
        train=train,
        tensors=objective.weights(net),
        run=run,
        train_seconds=seconds,
    )


def _fit_direct(
    kind, objective, training_set, *, method, settings, weights, split, train_ts, seed
) -> FitResult:
    """A kind fitted without the training loop (``objective.direct``: the PCC baseline's
    least squares): its constants from the training rows, scored like every model."""
    t0 = time.perf_counter()
    spec, tensors, record = objective.fit(train_ts, settings=settings, seed=seed)
    seconds = time.perf_counter() - t0
    meta = {
        **fit_meta(
            training_set,
            method=method,
            seed=seed,
            settings=settings,
            weights=weights,
            split=split,
            train_seconds=seconds,
        ),
        "method": "least_squares",
        "direct_fit": record,
        "best_val_loss": None,
    }
    model = kind.evaluator.from_weights(
        spec,
        tensors,
        robot_identity=training_set.robot_identity,
        training_range=training_range(train_ts),
        meta=meta,
    )
    if len(split["val"]):
        model.meta["validation_measured"] = evaluate(model, training_set.subset(split["val"]))
    test_metrics = evaluate(model, training_set.subset(split["test"]))
    model.meta["metrics"] = {"test_measured": test_metrics}
    return FitResult(
        model=model,
        method="least_squares",
        seed=seed,
        settings=settings,
        history=[],
        split=split,
        test_metrics=test_metrics,
        train_seconds=seconds,
        meta=model.meta,
    )


def _fit_stack(
    training_set: TrainingSet,
    *,
    method: str,
    settings: TrainSettings,
    seeds: list[int],
    progress: SeedProgress | None,
) -> list[FitResult]:
    """Several seeds of a kind that stacks, as one stack (:mod:`kinlearn.train.seeds`)."""
    if settings.optimizer == "auto":  # the stack's step rule is Adam's
        settings = replace(settings, optimizer="adam")
    kind, objective, weights = _prepare(training_set, method=method, settings=settings)
    S = len(seeds)
    splits = [split_indices(training_set, settings, seed=k) for k in seeds]
    settings = with_min_steps(settings, len(splits[0]["train"]))  # one epoch count for all
    train_sets = [training_set.subset(sp["train"]) for sp in splits]
    specs = [objective.make_spec(t, settings) for t in train_sets]
    with torch_threads(settings.threads):
        torch.manual_seed(seeds[0])
        gens = [torch.Generator().manual_seed(k) for k in seeds]
        nets = [objective.make_net(spec, generator=g) for spec, g in zip(specs, gens, strict=True)]
        trains = [
            objective.targets(t, spec, settings) for t, spec in zip(train_sets, specs, strict=True)
        ]
        has_val = [len(sp["val"]) > 0 for sp in splits]
        vals = []
        if any(has_val):
            vals = [
                objective.targets(training_set.subset(sp["val"]), spec, settings)
                for sp, spec in zip(splits, specs, strict=True)
            ]
        job = StackJob(
            objective,
            nets,
            trains,
            vals,
            has_val=has_val,
            seeds=seeds,
            settings=settings,
            weights=weights,
            rate=_rate_mode(settings, weights),
            generators=gens,
        )
        del nets
        runs, stack_seconds = run_training(job, settings=settings, progress=progress)
    return [
        _finish(
            kind,
            objective,
            training_set,
            method=method,
            settings=settings,
            weights=weights,
            split=splits[s],
            train_ts=train_sets[s],
            spec=specs[s],
            train=trains[s],
            tensors=objective.stack_weights(job.stack, s),
            run=runs[s],
            # the stack's wall time shared out: seconds of training per model
            train_seconds=stack_seconds / S,
            extra_meta={
                "stacked": {
                    "seeds": seeds,
                    "train_seconds_total": stack_seconds,
                    "steps_per_epoch": job.steps_per_epoch[s],
                    "why": "trained as one stack with the other seeds; train_seconds "
                    "is the stack's wall time divided by the number of seeds",
                }
            },
        )
        for s in range(S)
    ]


def _prepare(training_set: TrainingSet, *, method: str, settings: TrainSettings):
    """The kind, its training objective and the loss weights; the data checked."""
    kind = kinds.kind(settings.architecture)
    weights = settings.loss_weights(method)
    check_training_set(training_set)
    objective = kind.training_objective()
    if settings.optimizer == "lm" and not hasattr(objective, "residuals"):
        raise ConfigError(
            f"optimizer: lm needs a least-squares model kind (one with residuals); "
            f"{settings.architecture!r} has none: use adam or lbfgs",
            field="settings",
        )
    return kind, objective, weights


def _rate_mode(settings: TrainSettings, weights: tuple[float, float, float]) -> str:
    return "none" if weights[1] == 0 else settings.rate_mode


def _finish(
    kind,
    objective,
    training_set: TrainingSet,
    *,
    method: str,
    settings: TrainSettings,
    weights: tuple[float, float, float],
    split: dict[str, np.ndarray],
    train_ts: TrainingSet,
    spec,
    train,
    tensors: dict[str, np.ndarray],
    run: MemberRun,
    train_seconds: float,
    extra_meta: dict | None = None,
) -> FitResult:
    """The trained weights → model, metadata and test metrics (one seed)."""
    meta = {
        **fit_meta(
            training_set,
            method=method,
            seed=run.seed,
            settings=settings,
            weights=weights,
            split=split,
            train_seconds=train_seconds,
        ),
        **objective.fit_meta(train_ts, spec, train, settings),
        "best_val_loss": objective.best_val_loss(run.best),
        **(extra_meta or {}),
    }
    model = kind.evaluator.from_weights(
        spec,
        tensors,
        robot_identity=training_set.robot_identity,
        training_range=training_range(train_ts),
        meta=meta,
    )
    test_metrics = evaluate(model, training_set.subset(split["test"]))
    model.meta["metrics"] = {"test_measured": test_metrics}
    return FitResult(
        model=model,
        method=method,
        seed=run.seed,
        settings=settings,
        history=run.history,
        split=split,
        test_metrics=test_metrics,
        train_seconds=train_seconds,
        meta=model.meta,
    )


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
        "split_motions": split_motions(training_set, split) if settings.split == "motion" else None,
        "train_seconds": train_seconds,
        "software_version": __version__,
    }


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
    ground_truth: PoseModel | None = None,
) -> list[SavedFit]:
    """Fit ``seeds`` models (seed 0..seeds−1) on a dataset folder and save each, once.

    One model in ``out_dir`` when ``seeds == 1``, otherwise ``out_dir/seed_<k>`` and
    ``out_dir/summary.json``; several seeds train as :func:`fit_seeds` does
    (``stack_size`` seeds at most per stack). With ``ground_truth`` (the dataset's robot's
    exact model) each model's test rows are also scored against it
    (``metrics.test_ground_truth``), after training and before saving.
    ``progress(seed, epoch, epochs, train, val)``. The same as :func:`train_dataset`
    followed by :func:`save_fits` (which ``kinlearn fit`` calls apart, to keep a finished
    training when its folder cannot be written).
    """
    results = train_dataset(
        dataset_path,
        method=method,
        preset=preset,
        seeds=seeds,
        overrides=overrides,
        progress=progress,
        stack_size=stack_size,
        ground_truth=ground_truth,
    )
    return save_fits(out_dir, results)


def train_dataset(
    dataset_path: str | Path,
    *,
    method: str = "augnet",
    preset: str = "default",
    seeds: int = 1,
    overrides: dict | None = None,
    progress: SeedProgress | None = None,
    stack_size: int | None = None,
    ground_truth: PoseModel | None = None,
) -> list[FitResult]:
    """:func:`fit_dataset`'s training: the results, their metadata complete, not saved."""
    from kinlearn.data.dataset import Dataset

    if seeds < 1:
        raise DatasetError("seeds must be >= 1", field="--seeds")
    dataset = Dataset.open(dataset_path)
    hints = model_hints(dataset.meta, file=Path(dataset_path) / "meta.json")
    auto = get_preset(preset).form_selection == "auto"
    settings = with_overrides(get_preset(preset), {**hints, **(overrides or {})})
    settings.loss_weights(method)  # validates the method name early
    given = sorted(set(hints) | (set(overrides or {}) & FORM_KEYS))
    given_note = None
    if given and auto and settings.form_selection == "off":
        # a form the robot's description or the user names is trained as given
        given_note = {
            "selected": False,
            "why": "the form was given: "
            + ", ".join(f"{k} ({'robot model_hints' if k in hints else '--set'})" for k in given),
        }
    ts = dataset.training_set(smoothed=True)
    if not ts.checksum:
        ts = replace(ts, checksum=str(getattr(dataset, "checksum", "")))
    results = fit_seeds(
        ts,
        method=method,
        settings=settings,
        seeds=range(seeds),
        progress=progress,
        stack_size=stack_size,
    )
    for result in results:
        if given_note is not None:
            result.meta["form_selection"] = given_note
        if ground_truth is not None:
            test = ts.subset(result.split["test"])
            report = evaluate(result.model, test, ground_truth=ground_truth)
            result.meta["metrics"]["test_ground_truth"] = report
            if isinstance(result.model, EnsemblePoseModel) and len(test):
                result.meta["metrics"]["uncertainty_test_ground_truth"] = uncertainty_report(
                    result.model, test, reference=ground_truth
                )
        result.meta["preset"] = preset
        result.meta["dataset_path"] = str(Path(dataset_path))
    return results


def save_fits(out_dir: str | Path, results: list[FitResult]) -> list[SavedFit]:
    """Save :func:`train_dataset`'s results: one model in ``out_dir`` for one result,
    otherwise ``out_dir/seed_<k>`` and ``out_dir/summary.json``."""
    from kinlearn.model.folder import save_model

    out_dir = Path(out_dir)
    saved = []
    for k, result in enumerate(results):
        folder = out_dir if len(results) == 1 else out_dir / f"seed_{k}"
        save_model(folder, result.model, meta=result.meta)
        saved.append(SavedFit(folder, result))
        log.info("seed %d: saved %s", k, folder)
    if len(results) > 1:
        write_summary(out_dir, saved)
    return saved


def model_hints(dataset_meta: dict, *, file: str | Path | None = None) -> dict[str, int]:
    """The chain-shape settings the dataset's robot config suggests (``model_hints``);
    ``file`` (the dataset's ``meta.json``) is named in the error if they are invalid."""
    from kinlearn.hal.config import ModelHints, validate_model

    config = dataset_meta.get("robot_config")
    raw = (config.get("model_hints") if isinstance(config, dict) else None) or {}
    return validate_model(ModelHints, raw, file=file, prefix="robot_config.model_hints").settings()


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
    return write_json(path, {"seeds": rows, "median_over_seeds": medians})
