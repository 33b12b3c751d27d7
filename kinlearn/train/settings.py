"""``TrainSettings`` and the two presets, ``default`` and ``paper``.

``paper`` is the paper's recipe (FACTS.md): layer sizes by robot (7-DOF arm:
position [100, 50, 50], angles [100, 50]; smaller robots such as the soft one:
[100, 50] and [100]), sigmoid, raw θ inputs, Adam lr 1e-3, 2,000 epochs (the
authors' code; the paper states none), a seeded 70/30 random split of samples
and no validation set (the last epoch is kept).

``default`` is the same AugNet method (the same loss, eq. 4, with the same weights) on a
model of the whole pose built like a kinematic chain (``architecture="chain"``,
:mod:`kinlearn.model.chain.net`): a learned product of one trigonometric matrix per control,
rank 4, first harmonics (robots whose description says otherwise, such as the
constant-curvature one, set ``chain_*`` in their ``model_hints``). Rank 4 is a homogeneous
transform's, which a revolute chain is exactly: on the iiwa14 (seed 0, whole motions held
out, 1,000 epochs) rank 4 reached 0.029 mm / 0.009° (max 0.08 mm), rank 8 0.16 mm / 0.016°,
rank 16 0.30 mm / 0.056°, and the single-sample call is cheapest at 4. The soft robot's
position is not a finite trigonometric product, and it keeps rank 16 (0.21 mm against
0.31 mm at 8). Adam 3e-3,
5 % linear warm-up then cosine, batch 512, 1,000 epochs (iiwa14: 19,000 steps, 200 s on 2
threads; the soft robot's smaller set, at 600 epochs, was under-trained: 1.04 mm held out
against 0.28 mm at 1,800). Why not the paper's four MLP
cells: on whole motions held out they do not generalise from 13,290 samples (iiwa14,
tools/fit_scaling.py: 40 mm / 50° with the best MLP recipe we found, against 0.6 mm /
0.12° for the chain in less time; the MLP's error falls only as N^-1.6 with more data).
``--set architecture=cells --set epochs=2000`` gives the MLP recipe of earlier versions:
[sin θ, cos θ] inputs for revolute controls, SiLU, four [64, 64, 64] cells.
The default split holds out disjoint sets of whole motions (DESIGN.md "Held-out"): test
(``test_fraction``), validation (``val_fraction``: checkpoints and form selection) and
calibration (``calib_fraction``: the uncertainty), the rest trains; rows of a training
motion never validate. (``val_split="samples"`` draws validation rows from the training
motions instead; it suited the MLP cells, whose untrained [sin, cos] outputs (≈ 0) score
better on unseen motions than confident wrong ones: iiwa14, 600 epochs, 57° vs 104°.)
The loss terms are not rebalanced (``rate_gain`` = 1, recorded in the model).
Rows with |pitch| > 75° (ZYX) drop the angle cells' rate term (``rate_pitch_limit_deg``):
near gimbal lock the roll/yaw increments reach radians per sample (median 0.036 rad on
the iiwa14 data) and would dominate the squared rate loss; ``paper`` keeps every row.

Every numeric setting is finite and inside its range (:data:`RANGES`, checked when a
``TrainSettings`` is made, so also for ``--set``): a value outside is a ``ConfigError``
naming the setting (exit 2) before anything trains.

The default fit is an ensemble of 5 (``ensemble_members``; 1: one model, no uncertainty;
:mod:`kinlearn.train.ensemble`): an anchor member on all the training motions is the point
prediction, 4 bootstraps of whole training motions give the spread around it, calibrated
on the calibration motions (:mod:`kinlearn.train.calibrate`). The step rule is ``auto``:
Levenberg–Marquardt after a 10-epoch Adam warm start (90 epochs in all,
:mod:`kinlearn.train.lm`) where the model is a small least-squares problem (the iiwa14
chain), else Adam for ``epochs`` (the soft robot's rank-16 chain, the cells: five times one
model's cost there). Why the anchor: a bootstrap member sees ~63 % of the motions, and the
members' mean was 0.043 mm held out on the iiwa14 against 0.027 mm for one model; the
anchor is one model (figures: README). A member whose training loss stalls restarts once.
(Cheaper members do not work: members on every 4th row, ``train_row_stride=4``, reached
3 to 131 mm; full-batch L-BFGS, ``optimizer=lbfgs``, 8 mm.)

Loss weights: AugNet w1 = 0.1, w2 = 1; FFNet w1 = 1, w2 = 0 (eq. 4); the
unit-circle penalty w3 = 1e-2 on (s² + c² − 1)² (eq. 5, read as a squared penalty).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, fields

from kinlearn.errors import ConfigError
from kinlearn.model import kinds
from kinlearn.model.cells.spec import ACTIVATIONS

METHODS = ("augnet", "ffnet")
OPTIMIZERS = ("adam", "lbfgs", "lm", "auto")
METHOD_WEIGHTS = {"augnet": (0.1, 1.0), "ffnet": (1.0, 0.0)}

#: The range of every numeric setting: (low, high, low included, high included). A value
#: outside (NaN and ±inf included) is refused by name before anything trains (issue #15
#: item 9: ``lr=nan`` crashed in Adam, ``chain_rank=100000`` tried to allocate 840 GB).
#: The chain's bounds are the robot config's ``model_hints`` bounds (kinlearn.hal.config).
RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "chain_rank": (1, 128, True, True),
    "chain_columns": (1, 64, True, True),
    "chain_harmonics": (1, 8, True, True),
    "compliance_rank": (1, 64, True, True),
    "compliance_harmonics": (1, 8, True, True),
    "compliance_start": (0, 1, True, False),
    "w1": (0, 1e6, True, True),
    "w2": (0, 1e6, True, True),
    "w3": (0, 1e6, True, True),
    "rate_gain": (0, 1e6, False, True),
    "rate_pitch_limit_deg": (0, 90, False, True),
    "epochs": (1, 1_000_000, True, True),
    "batch_size": (1, 1_000_000, True, True),
    "eval_every": (1, 1_000_000, True, True),
    "lr": (0, 1, False, True),
    "lr_final": (0, 1, True, True),
    "warmup": (0, 1, True, False),
    "test_fraction": (0, 1, False, False),
    "val_fraction": (0, 1, True, False),
    "calib_fraction": (0, 1, True, False),
    "threads": (0, 256, True, True),
    "lbfgs_history": (1, 1000, True, True),
    "lbfgs_iterations": (1, 10_000, True, True),
    "lm_adam_epochs": (0, 1_000_000, True, True),
    "lm_rows": (1, 1_000_000, True, True),
    "lm_iterations": (1, 1_000_000, True, True),
    "ensemble_members": (1, 64, True, True),
    "train_row_stride": (1, 1000, True, True),
    "form_screen_steps": (1, 1_000_000, True, True),
    "min_steps": (0, 10_000_000, True, True),
}
WHOLE_NUMBERS = frozenset(
    (
        "chain_rank",
        "chain_columns",
        "chain_harmonics",
        "compliance_rank",
        "compliance_harmonics",
        "epochs",
        "batch_size",
        "eval_every",
        "threads",
        "lbfgs_history",
        "lbfgs_iterations",
        "lm_adam_epochs",
        "lm_rows",
        "lm_iterations",
        "ensemble_members",
        "train_row_stride",
        "form_screen_steps",
        "min_steps",
    )
)
OPTIONAL = frozenset(("w1", "w2", "rate_pitch_limit_deg"))  # None: by method / every row
#: settings that name a form: an override of any of them (``--set``, the robot's
#: ``model_hints``, :func:`with_overrides`) turns ``form_selection`` off, unless
#: ``form_selection`` itself is given
FORM_KEYS = frozenset(
    (
        "architecture",
        "chain_rank",
        "chain_columns",
        "chain_harmonics",
        "chain_order",
        "position_layers",
        "angle_layers",
        "mlp_layers",
    )
)
MAX_LAYER_WIDTH = 1024  # per layer of an MLP cell
MAX_LAYERS = 8  # hidden layers of an MLP cell


def _interval(low: float, high: float, low_in: bool, high_in: bool) -> str:
    return f"{'[' if low_in else '('}{low:g}, {high:g}{']' if high_in else ')'}"


def _range_problems(s: TrainSettings):
    """One message per numeric setting out of :data:`RANGES` (``None`` where allowed)."""
    for key, (low, high, low_in, high_in) in RANGES.items():
        v = getattr(s, key)
        if v is None and key in OPTIONAL:
            continue
        whole = key in WHOLE_NUMBERS
        if isinstance(v, bool) or not isinstance(v, int if whole else int | float):
            yield f"{key}: {v!r} is not {'a whole number' if whole else 'a number'}"
            continue
        inside = (
            math.isfinite(v)
            and (low <= v if low_in else low < v)
            and (v <= high if high_in else v < high)
        )
        if not inside:
            yield f"{key}: {v!r} must be a finite number in {_interval(low, high, low_in, high_in)}"
    for key in ("position_layers", "angle_layers", "mlp_layers"):
        v = getattr(s, key)
        if v is None:
            continue
        if not 1 <= len(v) <= MAX_LAYERS or not all(1 <= w <= MAX_LAYER_WIDTH for w in v):
            yield f"{key}: {list(v)}: needs 1..{MAX_LAYERS} layers of 1..{MAX_LAYER_WIDTH} units"


@dataclass(frozen=True)
class TrainSettings:
    """Every training setting. ``None`` layer sizes are chosen by the robot (see module)."""

    # "cells": the paper's four independent MLP cells (kinlearn.model.cells); "chain": one
    # learned product of per-control matrices for the whole pose (kinlearn.model.chain).
    architecture: str = "cells"
    chain_rank: int = 16
    chain_columns: int = 4
    chain_harmonics: int = 1
    # the control of each chain core, in product order (None: each control once, in order)
    chain_order: tuple[str, ...] | None = None
    # architecture="compliant" (kinlearn.model.compliant): the rank and harmonics of the
    # learned potential whose gradient, times a learned compliance, deflects the joints
    # (5: a rigid serial arm's gravity potential is a rank-5 chain product)
    compliance_rank: int = 5
    compliance_harmonics: int = 1
    # ... switched on after this fraction of the steps (before: the plain chain)
    compliance_start: float = 0.5
    position_layers: tuple[int, ...] | None = None
    angle_layers: tuple[int, ...] | None = None
    # hidden layers of the MLP pose model (architecture="mlp", kinlearn.model.mlp)
    mlp_layers: tuple[int, ...] = (128, 128, 128)
    activation: str = "silu"
    sincos_inputs: bool = True
    w1: float | None = None  # None: by method (METHOD_WEIGHTS)
    w2: float | None = None
    w3: float = 1e-2
    rate_gain: float = 1.0  # Δθ and Δy both × this (keeps Δy = JΔθ); balances the two terms
    rate_mode: str = "tangent"  # forward mode: "tangent" (per layer) or "jvp" (torch.func)
    # Rows with |pitch| above this (degrees, ZYX) drop the angle cells' rate term (their
    # value term stays): near gimbal lock roll/yaw increments blow up (FACTS.md: a few huge
    # residuals ruin a squared derivative loss). None: every row, the paper exactly.
    rate_pitch_limit_deg: float | None = None
    epochs: int = 2000  # with optimizer="lbfgs": lbfgs_iterations L-BFGS iterations each
    # the step rule (kinlearn.train.job): "adam" (minibatches), "lbfgs" (full batch) or
    # "lm" (lm_adam_epochs of Adam, then one Levenberg–Marquardt iteration per epoch), or
    # "auto": "lm" for min(epochs, lm_adam_epochs + lm_iterations) epochs where the kind
    # gives residuals and is small enough for LM, else "adam" for `epochs`
    # (kinlearn.train.fitting.resolve_optimizer; model.json records the rule it chose)
    optimizer: str = "adam"
    lbfgs_history: int = 20
    lbfgs_iterations: int = 10
    lm_adam_epochs: int = 10
    lm_rows: int = 100  # rows drawn per LM iteration for its Gauss–Newton matrix
    lm_iterations: int = 80  # optimizer="auto": LM iterations after the Adam warm start
    # members of the ensemble a fit trains (bootstraps of whole training motions,
    # kinlearn.train.ensemble); 1: one model, no uncertainty
    ensemble_members: int = 1
    # the ensemble's point prediction: "anchor" (member 0 trains on all training motions,
    # the bootstraps give the spread around it) or "mean" (every member a bootstrap, the
    # pose their mean; kinlearn.model.ensemble)
    ensemble_point: str = "anchor"
    # an ensemble member trains on every k-th row of its motions (member m starts at row
    # m mod k: the members see different rows); rows 100 ms apart are nearly repeats
    train_row_stride: int = 1
    batch_size: int = 512
    lr: float = 3e-3
    lr_final: float = 0.0  # cosine schedule ends here
    schedule: str = "cosine"  # "cosine" | "constant"
    warmup: float = 0.0  # fraction of the steps with a linear ramp up to lr
    split: str = "motion"  # "motion": whole motions held out; "random": samples
    test_fraction: float = 0.2
    val_fraction: float = 0.1
    # whole motions (or rows, split="random") kept for calibrating the uncertainty: never
    # trained on, never used for checkpoints or form selection (DESIGN.md "Held-out")
    calib_fraction: float = 0.0
    eval_every: int = 10  # epochs between validation checks (checkpointing)
    checkpoint_on: str = "loss"  # per-cell checkpoint by validation "loss" or "value" error
    val_split: str = "samples"  # with split="motion": validation "samples" or whole "motion"s
    # torch intra-op threads (0 leaves torch's setting alone). Two: on an idle 2-core
    # machine the default fit takes 217 s with 2 threads, 320 s with 1. On a busy machine use
    # `--set threads=1`: with 2 threads and the other core taken, an epoch took 7-20x longer
    # (OpenMP workers spin-waiting); tools/reproduce.py runs its processes on 1 thread each.
    threads: int = 2
    # "auto": choose the form (architecture, chain rank, harmonics, order) from the data
    # by short runs of a generic list of candidates scored on the validation motions
    # (kinlearn.train.form_selection); "off": train the form these settings name
    form_selection: str = "off"
    form_screen_steps: int = 1500  # optimiser steps of each candidate's short run
    # at least this many optimiser steps in a fit (more epochs on a small training set: the
    # optimiser needs steps, not passes); 0: the epochs as they are. An override of
    # ``epochs`` alone sets it to 0 (a given epoch count is trained as given).
    min_steps: int = 0

    def __post_init__(self):
        problems = [p for p in _range_problems(self) if p]
        if self.activation not in ACTIVATIONS:
            problems.append(f"activation: {self.activation!r} not in {ACTIVATIONS}")
        if self.architecture not in kinds.names():  # the registry of model kinds
            problems.append(f"architecture: {self.architecture!r} not in {kinds.names()}")
        if self.schedule not in ("cosine", "constant"):
            problems.append(f"schedule: {self.schedule!r} not in ('cosine', 'constant')")
        if self.optimizer not in OPTIMIZERS:
            problems.append(f"optimizer: {self.optimizer!r} not in {OPTIMIZERS}")
        if (
            min(self.lbfgs_history, self.lbfgs_iterations, self.ensemble_members) < 1
            or self.train_row_stride < 1
        ):
            problems.append(
                "lbfgs_history, lbfgs_iterations, ensemble_members, train_row_stride: >= 1"
            )
        if self.form_selection not in ("auto", "off"):
            problems.append(f"form_selection: {self.form_selection!r} not in ('auto', 'off')")
        if self.ensemble_point not in ("anchor", "mean"):
            problems.append(f"ensemble_point: {self.ensemble_point!r} not in ('anchor', 'mean')")
        if self.rate_mode not in ("tangent", "jvp"):
            problems.append(f"rate_mode: {self.rate_mode!r} not in ('tangent', 'jvp')")
        if self.checkpoint_on not in ("value", "loss"):
            problems.append(f"checkpoint_on: {self.checkpoint_on!r} not in ('value', 'loss')")
        if self.val_split not in ("samples", "motion"):
            problems.append(f"val_split: {self.val_split!r} not in ('samples', 'motion')")
        if self.split not in ("motion", "random"):
            problems.append(f"split: {self.split!r} not in ('motion', 'random')")
        if not problems and self.lr_final > self.lr:
            problems.append(f"lr_final: {self.lr_final:g} is above lr ({self.lr:g})")
        if not problems and self.test_fraction + self.val_fraction + self.calib_fraction >= 0.9:
            problems.append("test, val and calib fractions must leave training data")
        if problems:
            raise ConfigError("; ".join(problems), field="settings")

    def loss_weights(self, method: str) -> tuple[float, float, float]:
        if method not in METHODS:
            raise ConfigError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
        w1, w2 = METHOD_WEIGHTS[method]
        w1 = w1 if self.w1 is None else self.w1
        w2 = w2 if self.w2 is None else self.w2
        if w1 == 0 and w2 == 0:
            raise ConfigError(
                f"w1 and w2 are both 0 for {method}: the loss has no data term",
                field="settings",
            )
        return w1, w2, self.w3

    def lr_schedule(self, total: int) -> Callable[[int], float]:
        """``lr(step)`` over ``total`` steps: a linear warm-up, then constant or cosine.

        The cosine runs over all ``total`` steps (the warm-up overlays its start), so with
        no warm-up it is the plain cosine of earlier versions, step for step.
        """
        lr0, lr1, ramp = self.lr, self.lr_final, int(self.warmup * total)

        def lr_at(step: int) -> float:
            if step < ramp:
                return lr0 * (step + 1) / ramp
            if self.schedule == "constant":
                return lr0
            return lr1 + 0.5 * (lr0 - lr1) * (1.0 + math.cos(math.pi * step / total))

        return lr_at

    def layers_for(self, dof: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Layer sizes, the paper's by number of controls when not set."""
        arm = dof >= 7
        pos = self.position_layers or ((100, 50, 50) if arm else (100, 50))
        ang = self.angle_layers or ((100, 50) if arm else (100,))
        return tuple(pos), tuple(ang)

    def to_dict(self) -> dict:
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }

    @classmethod
    def from_dict(cls, data: dict) -> TrainSettings:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"unknown settings {sorted(unknown)}", field="settings")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


PRESETS: dict[str, TrainSettings] = {
    "default": TrainSettings(
        architecture="chain",
        chain_rank=4,
        chain_columns=4,
        chain_harmonics=1,
        warmup=0.05,
        position_layers=(64, 64, 64),
        angle_layers=(64, 64, 64),
        activation="silu",
        sincos_inputs=True,
        epochs=1000,
        optimizer="auto",
        ensemble_members=5,
        batch_size=512,
        lr=3e-3,
        schedule="cosine",
        split="motion",
        test_fraction=0.2,
        val_fraction=0.1,
        calib_fraction=0.1,
        val_split="motion",
        rate_pitch_limit_deg=75.0,
        form_selection="auto",
        min_steps=16_000,
    ),
    "paper": TrainSettings(
        position_layers=None,
        angle_layers=None,
        activation="sigmoid",
        sincos_inputs=False,
        epochs=2000,
        batch_size=512,
        lr=1e-3,
        schedule="constant",
        split="random",
        test_fraction=0.3,
        val_fraction=0.0,
    ),
}


def preset(name: str) -> TrainSettings:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})", field="preset")
    return PRESETS[name]


def _parse_value(name: str, text: str, current):
    kind = type(current)
    try:
        if name == "chain_order":
            names = tuple(v for v in text.replace(" ", "").strip("[]()").split(",") if v)
            return None if text.lower() == "none" else names
        if name in ("position_layers", "angle_layers", "mlp_layers"):
            return tuple(int(v) for v in text.replace(" ", "").strip("[]()").split(",") if v)
        if isinstance(current, bool) or name == "sincos_inputs":
            low = text.lower()
            if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise ValueError(text)
            return low in ("true", "1", "yes", "on")
        if name in ("w1", "w2", "rate_pitch_limit_deg") or kind is float:
            return None if text.lower() == "none" else float(text)
        if kind is int:
            return int(text)
        return text
    except ValueError:
        raise ConfigError(f"bad value {text!r}", field=f"settings.{name}") from None


def with_overrides(settings: TrainSettings, overrides: dict[str, object] | None) -> TrainSettings:
    """``settings`` with ``overrides`` applied; strings (``--set key=value``) are parsed."""
    if not overrides:
        return settings
    known = {f.name for f in fields(TrainSettings)}
    changes = {}
    for key, value in overrides.items():
        if key not in known:
            raise ConfigError(
                f"unknown setting {key!r} (known: {', '.join(sorted(known))})", field="--set"
            )
        current = getattr(settings, key)
        changes[key] = _parse_value(key, value, current) if isinstance(value, str) else value
    if set(changes) & FORM_KEYS and "form_selection" not in changes:
        changes["form_selection"] = "off"  # a named form is trained as named
    if "epochs" in changes and "min_steps" not in changes:
        changes["min_steps"] = 0  # a given epoch count is trained as given
    return dataclasses.replace(settings, **changes)
