"""Choosing the model's form from the data: a generic list of candidates, scored on the
validation motions (never on test motions).

One list for every robot (:data:`CANDIDATES`, cheapest first): the chain of an arm (rank
4, first harmonics, each control once: the preset's form), a wider chain with second
harmonics, a chain in which each control drives two cores beside its neighbours'
(``c1 c2 c1 c3 c2 … cn``: it holds ``ψ ρ ψ`` per constant-curvature segment, and any order
whose repeated controls sit next to each other, the extra cores free to learn the
identity), and one smooth MLP from the controls to ``[P; R]`` (:mod:`kinlearn.model.mlp`;
no product structure).

Adaptive, so that it costs an arm nothing: the first candidate is trained in full (it is
the fit an arm needs anyway). If its validation medians are within the measurement noise
the dataset records (the smoother's calibration ``σ`` per axis), there is nothing left
to choose and the fit is done. Otherwise every other candidate gets a short run
(``form_screen_steps`` optimiser steps, at most :data:`SHORT_SHARE` of a full run's, its
own cosine schedule, the fit's split); the best of them and the runner-up within
:data:`SHORT_TIE` of it (short runs favour the forms that start fast, so a near tie is
settled by full runs), if they already score better than the first candidate's full run,
are trained in full; the best full run wins (over the first candidate by more than
:data:`MARGIN`). A short run cannot rank the arm's form (the rank-4 chain of the
iiwa14 sits on a plateau for its first ~2,000 steps: 14 mm after 3,200 steps, 0.03 mm
after 16,000), which is why the first candidate is never judged on one.

Score: ``tip / σ_P + angle / σ_R`` of the validation medians (without a recorded noise,
in units of the tip positions' spread and radians). Recorded in model.json
``form_selection``: each candidate's run (full or short), validation errors and score,
the winner and why, and the seconds the selection added.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import ConfigError
from kinlearn.train.evaluate import evaluate
from kinlearn.train.settings import TrainSettings
from kinlearn.train.split import split_indices

log = logging.getLogger(__name__)

MARGIN = 0.10  # a costlier candidate must be this much (relative) better
SHORT_SHARE = 0.15  # a short run's steps at most this share of a full run's
FINALISTS = 2  # short-run candidates that may get a full run
SHORT_TIE = 0.25  # … if their short score is within this (relative) of the best one


@dataclass(frozen=True)
class Form:
    """A candidate: its name, the settings it changes, and its chain order rule."""

    name: str
    settings: dict
    order: str = "once"  # "once": each control one core, in order; "twice": see module

    def apply(self, settings: TrainSettings, controls: tuple[str, ...]) -> TrainSettings:
        order = None if self.order == "once" else twice_order(controls)
        return replace(settings, **self.settings, chain_order=order)


def twice_order(controls) -> tuple[str, ...]:
    """Each control on two cores, beside its neighbours': ``c1 c2 c1 c3 c2 … cn cn−1 cn``."""
    c = list(controls)
    seq = [c[0]]
    for k in range(1, len(c)):
        seq += [c[k], c[k - 1]]
    return tuple(seq + [c[-1]]) if len(c) > 1 else tuple(seq)


CANDIDATES: tuple[Form, ...] = (
    Form(
        "chain rank 4, 1 harmonic", {"architecture": "chain", "chain_rank": 4, "chain_harmonics": 1}
    ),
    Form(
        "chain rank 8, 2 harmonics",
        {"architecture": "chain", "chain_rank": 8, "chain_harmonics": 2},
    ),
    Form(
        "chain rank 16, 2 harmonics, each control twice",
        {"architecture": "chain", "chain_rank": 16, "chain_harmonics": 2},
        order="twice",
    ),
    Form("MLP [128, 128, 128] to [P; R]", {"architecture": "mlp"}),
)


def noise_floor(ts: TrainingSet) -> tuple[float, float] | None:
    """The recorded measurement noise ``(σ_P m, σ_R rad)``: the largest per-axis σ of the
    dataset's smoother calibration, or None."""
    try:
        cal = ts.meta["smoother"]["calibration"]
        sp, sr = float(max(cal["position_sigma"])), float(max(cal["rpy_sigma"]))
    except (KeyError, TypeError, ValueError):
        return None
    return (sp, sr) if sp > 0 and sr > 0 else None


def choose_form(
    ts: TrainingSet,
    *,
    method: str,
    settings: TrainSettings,
    seed: int,
    train: Callable[..., object],
    candidates: tuple[Form, ...] = CANDIDATES,
):
    """``(the winner's settings (selection off), the record, the winner's full-run result)``.

    ``train(ts, method=, settings=, seed=, full=)`` trains one candidate (the fit's own
    one-model fit) and returns a result with ``.model`` and ``.train_seconds``; ``full``:
    0 for a short run, 1 for the first candidate's full run, 2 for the winner's. The full
    runs are one-model fits (``ensemble_members = 1``); the caller trains the ensemble of
    the winner.
    """
    # every candidate under one step rule: Adam's where the fit's own is chosen per form
    # (``optimizer="auto"``: LM for a small chain, Adam otherwise), so that no form wins by
    # its optimiser; the winner's settings get the fit's rule back
    rule = settings.optimizer
    base = replace(
        settings,
        form_selection="off",
        ensemble_members=1,
        optimizer="adam" if rule == "auto" else rule,
    )
    split = split_indices(ts, base, seed=seed)
    if not len(split["val"]):
        s1 = candidates[0].apply(base, ts.control_names)
        why = {"selected": False, "why": "no validation motions to choose on"}
        return replace(s1, optimizer=rule), why, None
    val = ts.subset(split["val"])
    n_train = len(split["train"])
    steps_per_epoch = math.ceil(n_train / min(settings.batch_size, n_train))
    # a short run is never more than SHORT_SHARE of a full one (tiny fits stay tiny)
    full_steps = max(settings.epochs * steps_per_epoch, settings.min_steps)
    steps = min(settings.form_screen_steps, SHORT_SHARE * full_steps)
    epochs = max(1, math.ceil(steps / steps_per_epoch))
    floor = noise_floor(ts)
    if floor is None:
        scale = (float(np.linalg.norm(np.std(ts.position, axis=0))) or 1.0, 1.0)
        units = "tip in units of the tip positions' spread + angle in rad (no recorded noise)"
    else:
        scale = floor
        units = "tip / σ_P + angle / σ_R (the dataset's recorded measurement noise)"

    def run(form: Form, *, full: int):
        s = form.apply(base, ts.control_names)
        if not full:
            s = replace(s, epochs=epochs, eval_every=epochs, min_steps=0)
        t = time.perf_counter()
        try:
            result = train(ts, method=method, settings=s, seed=seed, full=full)
        except ConfigError as err:  # a form these settings cannot train (e.g. lm's size cap)
            if not full:
                log.info("form %s skipped: %s", form.name, err)
                skipped.append({"form": form.name, "skipped": str(err)})
                return None
            raise
        report = evaluate(result.model, val)
        tip, ang = report["tip_error_mm"]["median"], report["orientation_deg"]["median"]
        row = {
            "form": form.name,
            "settings": {**form.settings, "chain_order": form.order},
            "run": "full" if full else f"short ({epochs * steps_per_epoch} steps)",
            "val_tip_median_mm": tip,
            "val_orientation_median_deg": ang,
            "score": tip * 1e-3 / scale[0] + math.radians(ang) / scale[1],
            "seconds": time.perf_counter() - t,
        }
        log.info("form %s (%s run): validation %.3g mm, %.3g deg, score %.3g",
                 form.name, row["run"], tip, ang, row["score"])  # fmt: skip
        at_floor = floor is not None and tip * 1e-3 <= floor[0] and math.radians(ang) <= floor[1]
        return s, result, row, at_floor

    t0 = time.perf_counter()
    skipped: list[dict] = []
    s1, r1, row1, at_floor = run(candidates[0], full=1)
    rows, why = [row1], ""
    win = (s1, r1, row1)
    if at_floor:
        why = f"{candidates[0].name} reached the noise floor on the validation motions"
    else:
        short = [r + (form,) for form in candidates[1:] if (r := run(form, full=0))]
        rows += [r[2] for r in short]
        ranked = sorted(short, key=lambda r: r[2]["score"])
        # the best short runs that beat the first candidate's full run, and every one
        # within SHORT_TIE of the best (short runs favour the fast starters): in full
        finals = [
            r
            for r in ranked[:FINALISTS]
            if r[2]["score"] < row1["score"]
            and r[2]["score"] <= (1 + SHORT_TIE) * ranked[0][2]["score"]
        ]
        best_full = None
        for r in finals:
            full = run(r[4], full=2)
            rows.append(full[2])
            if best_full is None or full[2]["score"] < best_full[2]["score"]:
                best_full = full[:3]
        if best_full is None:
            why = f"no short run scored better than {candidates[0].name}'s full run"
        elif best_full[2]["score"] < (1 - MARGIN) * row1["score"]:
            win = best_full
            why = f"{best_full[2]['form']}'s full run scored best on the validation motions"
        else:
            why = (
                f"{best_full[2]['form']}'s full run was not {100 * MARGIN:.0f} % better than "
                f"{candidates[0].name}'s"
            )
    record = {
        "selected": True,
        "winner": win[2]["form"],
        "why": f"{why} (score: {units})",
        "candidates": rows,
        "skipped": skipped,
        "screen_steps": epochs * steps_per_epoch,
        "validation_motions": int(len(np.unique(val.motion))),
        "noise_floor": None if floor is None else {"position_m": floor[0], "rpy_rad": floor[1]},
        # the seconds the selection added to the winner's own training
        "seconds": time.perf_counter() - t0 - win[1].train_seconds,
    }
    return replace(win[0], optimizer=rule), record, win[1]
