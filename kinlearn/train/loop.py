"""The one training loop every model kind and the seeds stack share.

A :class:`TrainingJob` holds the members being trained (one per seed: a single network,
or several stacked into one) and knows how to take one optimiser step; the loop owns
the rest, the same for all:

- each epoch: :meth:`TrainingJob.shuffle`, then step ``j = 0, 1, …`` with each member's
  learning rate from its own schedule over its own step count
  (``settings.lr_schedule(epochs × steps per epoch)``); a member with no rows in a step
  sits it out and its step count stays;
- the training loss of an epoch is the row-weighted mean of its steps' losses; a
  non-finite one is :class:`~kinlearn.errors.TrainingDiverged`;
- on the first, every ``eval_every``-th and the last epoch: a history entry
  ``{"epoch", "train_loss", <validation fields>, "seconds"}`` per member, and each
  checkpoint part (a cell, or the whole network) whose validation score improved is
  kept (:class:`Checkpoints`);
- at the end every member that validated gets its best parts back; one whose score
  was never finite is :class:`~kinlearn.errors.TrainingDiverged`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import torch

from kinlearn.errors import TrainingDiverged

#: ``progress(seed, epoch, epochs, train loss, validation loss)``
SeedProgress = Callable[[int, int, int, float, float], None]

#: checkpoint parts of one member: part name → ``[(parameter index, index into it)]``
Parts = dict[str, list[tuple[int, int | slice]]]


class TrainingJob(Protocol):
    """What the loop needs of a training (see the module docstring)."""

    seeds: Sequence[int]  # one member per seed
    n_rows: Sequence[int]  # training rows per member
    steps_per_epoch: Sequence[int]  # per member
    # optional, per member: the steps the learning-rate schedule spans (default: epochs ×
    # steps_per_epoch; a step rule whose Adam phase is shorter, such as "lm", sets it)
    schedule_steps: Sequence[int]

    def shuffle(self) -> None:
        """Start an epoch: draw each member's order of its rows."""

    def step_rows(self, j: int) -> Sequence[int]:
        """Rows of each member in step ``j`` of the epoch (0: it sits the step out)."""

    def step(self, j: int, lrs: Sequence[float], active: Sequence[bool]) -> Sequence[float]:
        """One optimiser step; each member's mean loss over its rows of the step."""

    def validate(self) -> Sequence[tuple[dict, dict[str, float]] | None]:
        """Per member: (history fields, checkpoint score per part), or None (no validation)."""

    checkpoints: Checkpoints  # the job's parameters at each part's best score


class Checkpoints:
    """Copies of the parameters at each part's best validation score.

    ``parts[member]``: that member's checkpoint parts, each a list of ``(parameter index,
    index into it)`` (a cell's copy in a stacked tensor, or ``slice(None)``: all of it).
    """

    def __init__(self, params: Sequence[torch.Tensor], parts: Sequence[Parts]) -> None:
        self.params = list(params)
        self.parts = list(parts)
        self.best = [p.detach().clone() for p in self.params]

    def keep(self, member: int, part: str) -> None:
        """Remember ``part`` of ``member`` as it is now (its best so far)."""
        for j, ix in self.parts[member][part]:
            self.best[j][ix] = self.params[j].detach()[ix]

    @torch.no_grad()
    def restore(self, member: int) -> None:
        """Put every kept part of ``member`` back."""
        for rows in self.parts[member].values():
            for j, ix in rows:
                self.params[j][ix] = self.best[j][ix]


@dataclass
class MemberRun:
    """What the loop returns per member."""

    seed: int
    history: list[dict]
    best: dict[str, float]  # best validation score per part (inf: never validated)
    validated: bool


def run_training(
    job: TrainingJob, *, settings, progress: SeedProgress | None = None
) -> tuple[list[MemberRun], float]:
    """Train ``job`` for ``settings.epochs`` epochs: ``(per member run, wall seconds)``."""
    seeds = list(job.seeds)
    S = len(seeds)
    epochs = settings.epochs
    spans = getattr(job, "schedule_steps", None) or [epochs * n for n in job.steps_per_epoch]
    schedules = [settings.lr_schedule(n) for n in spans]
    n_steps = max(job.steps_per_epoch)
    best: list[dict[str, float]] = [{} for _ in seeds]
    validated = [False] * S
    histories: list[list[dict]] = [[] for _ in seeds]
    last_val = [math.nan] * S
    step_of = [0] * S
    t0 = time.perf_counter()
    for epoch in range(1, epochs + 1):
        job.shuffle()
        running = [0.0] * S
        for j in range(n_steps):
            rows = job.step_rows(j)
            active = [r > 0 for r in rows]
            lrs = [schedules[s](step_of[s]) if active[s] else 0.0 for s in range(S)]
            losses = job.step(j, lrs, active)
            for s in range(S):
                if active[s]:
                    running[s] += float(losses[s]) * rows[s]
                    step_of[s] += 1
        train_loss = [running[s] / job.n_rows[s] for s in range(S)]
        for s, loss in enumerate(train_loss):
            if not math.isfinite(loss):
                raise TrainingDiverged(
                    f"seed {seeds[s]}: the training loss is {loss} at epoch {epoch} "
                    "(training diverged; a lower --set lr may help)"
                )
        if epoch % settings.eval_every == 0 or epoch == epochs or epoch == 1:
            entries = [{"epoch": epoch, "train_loss": train_loss[s]} for s in range(S)]
            for s, result in enumerate(job.validate()):
                if result is None:
                    continue
                fields, scores = result
                validated[s] = True
                entries[s].update(fields)
                for part, score in scores.items():
                    if score < best[s].get(part, math.inf):
                        best[s][part] = score
                        job.checkpoints.keep(s, part)
                    else:
                        best[s].setdefault(part, math.inf)
            seconds = time.perf_counter() - t0
            for s in range(S):
                entries[s]["seconds"] = seconds
                histories[s].append(entries[s])
                last_val[s] = entries[s].get("val_loss", math.nan)
        if progress is not None:
            for s in range(S):
                progress(seeds[s], epoch, epochs, train_loss[s], last_val[s])
    seconds = time.perf_counter() - t0
    for s in range(S):
        if not validated[s]:
            continue
        never = sorted(part for part, score in best[s].items() if not math.isfinite(score))
        if never:
            raise TrainingDiverged(
                f"seed {seeds[s]}: the validation loss of {', '.join(never)} was never finite "
                "(training diverged)"
            )
        job.checkpoints.restore(s)
    runs = [MemberRun(seeds[s], histories[s], best[s], validated[s]) for s in range(S)]
    return runs, seconds
