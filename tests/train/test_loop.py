"""The one training loop (kinlearn.train.loop): schedule, checkpoints, divergence — the same
for every model kind and for the seeds stack."""

from __future__ import annotations

import math

import pytest
from dh_arm import dh_training_set

from kinlearn.errors import TrainingDiverged
from kinlearn.model.cells.objective import CellsObjective
from kinlearn.model.chain.objective import ChainObjective
from kinlearn.train.fitting import fit, fit_seeds
from kinlearn.train.loop import run_training
from kinlearn.train.settings import TrainSettings


class FakeJob:
    """Two members with scripted losses and validation scores."""

    def __init__(self, train_losses, scores, *, rows=(10, 7), steps=(2, 1)):
        self.seeds = [3, 5]
        self.n_rows = list(rows)
        self.steps_per_epoch = list(steps)
        self.train_losses, self.scores = train_losses, scores
        self.epoch = 0
        self.lrs: list[list[float]] = []
        self.kept: list[tuple[int, int, str]] = []
        self.restored: list[int] = []
        self.checkpoints = self  # keep / restore below

    def shuffle(self):
        self.epoch += 1

    def step_rows(self, j):
        # member 0: 6 + 4 rows in two steps; member 1: 7 rows in its one step
        return [(6, 4)[j], 7 if j == 0 else 0]

    def step(self, j, lrs, active):
        self.lrs.append(list(lrs))
        return [self.train_losses[s](self.epoch) for s in range(2)]

    def validate(self):
        return [
            None if self.scores[s] is None else ({"val_loss": 1.0}, self.scores[s](self.epoch))
            for s in range(2)
        ]

    def keep(self, member, part):
        self.kept.append((self.epoch, member, part))

    def restore(self, member):
        self.restored.append(member)


SETTINGS = TrainSettings(epochs=4, eval_every=2, lr=1e-2, schedule="constant")


def test_schedule_rows_checkpoints_and_restore():
    job = FakeJob(
        [lambda e: 1.0, lambda e: 2.0],
        [lambda e: {"a": 5.0 - e, "b": 1.0 if e == 1 else 3.0}, None],
    )
    calls = []
    runs, _ = run_training(job, settings=SETTINGS, progress=lambda *a: calls.append(a))
    # a member with no rows in a step sits it out (lr 0, its step count unchanged)
    assert job.lrs[1] == [1e-2, 0.0]
    # validated on epochs 1, 2 and 4 (first, every 2nd, last): "a" improves each time,
    # "b" only at epoch 1
    assert [e["epoch"] for e in runs[0].history] == [1, 2, 4]
    assert job.kept == [(1, 0, "a"), (1, 0, "b"), (2, 0, "a"), (4, 0, "a")]
    assert runs[0].best == {"a": 1.0, "b": 1.0} and runs[0].validated
    assert job.restored == [0]  # member 1 never validated: nothing to restore
    assert not runs[1].validated and runs[1].history[0]["train_loss"] == 2.0
    assert runs[0].history[0]["train_loss"] == pytest.approx(1.0)  # row-weighted mean
    assert calls[0] == (3, 1, 4, 1.0, 1.0) and calls[1][:2] == (5, 1)
    assert math.isnan(calls[1][4])  # no validation loss for member 1


def test_non_finite_training_loss_is_divergence():
    job = FakeJob([lambda e: 1.0, lambda e: math.inf if e == 3 else 1.0], [None, None])
    with pytest.raises(TrainingDiverged, match="seed 5.*epoch 3"):
        run_training(job, settings=SETTINGS)


def test_never_finite_validation_is_divergence():
    job = FakeJob([lambda e: 1.0, lambda e: 1.0], [lambda e: {"a": 1.0, "b": math.nan}, None])
    with pytest.raises(TrainingDiverged, match="seed 3.*b was never finite"):
        run_training(job, settings=SETTINGS)
    assert job.restored == []  # no half-restored model


# -- the same for every kind and for the stack (fails before the one loop: a cells fit
# whose validation loss was never finite kept its initial weights silently) -------------
TS = dh_training_set(motions=5, samples=40, seed=2)
QUICK = {"epochs": 2, "batch_size": 64, "threads": 1}


def _nan_scores(original):
    def validate(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        if isinstance(out, list):  # the stack: one (fields, scores) per member
            return [None if o is None else (o[0], {k: math.nan for k in o[1]}) for o in out]
        fields, scores = out
        return fields, {k: math.nan for k in scores}

    return validate


@pytest.mark.parametrize(
    ("architecture", "objective", "method"),
    [("cells", CellsObjective, "validate"), ("chain", ChainObjective, "validate")],
)
def test_every_kind_raises_on_a_never_finite_validation_loss(
    monkeypatch, architecture, objective, method
):
    monkeypatch.setattr(objective, method, _nan_scores(getattr(objective, method)))
    settings = TrainSettings(architecture=architecture, **QUICK)
    with pytest.raises(TrainingDiverged, match="never finite"):
        fit(TS, settings=settings, seed=0)


def test_the_stack_raises_on_a_never_finite_validation_loss(monkeypatch):
    monkeypatch.setattr(
        CellsObjective, "stack_validate", _nan_scores(CellsObjective.stack_validate)
    )
    settings = TrainSettings(architecture="cells", **QUICK)
    with pytest.raises(TrainingDiverged, match="never finite"):
        fit_seeds(TS, settings=settings, seeds=[0, 1])


@pytest.mark.parametrize("architecture", ["cells", "chain"])
def test_every_kind_raises_on_a_diverged_training_loss(architecture):
    # an absurd learning rate without a validation set (the paper's recipe): the weights
    # blow up and the loss leaves the floats; never a silent NaN model. TrainSettings refuses
    # lr > 1 (#15 item 9), so it is set past that check: the loop's own check is tested.
    settings = TrainSettings(architecture=architecture, val_fraction=0.0, split="random", **QUICK)
    object.__setattr__(settings, "lr", 1e30)
    with pytest.raises(TrainingDiverged, match="training loss"):
        fit(TS, settings=settings, seed=0)
