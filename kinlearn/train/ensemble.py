"""The members of an ensemble: bootstraps of whole training motions, trained as one job of
the one loop (:func:`kinlearn.train.loop.run_training`).

Member ``k`` trains on a bootstrap of the training motions: as many motions as there are,
drawn with replacement (a motion drawn twice enters twice, one never drawn is left out),
seeded by ``(seed, k)``; with ``anchor`` (``settings.ensemble_point="anchor"``) member 0
trains on all of them once (the point prediction, :mod:`kinlearn.model.ensemble`);
every member sees the same validation motions (its checkpoints) and none sees the
calibration or test motions. Whole motions, not rows: neighbouring rows of one motion are
nearly the same sample, and a bootstrap of rows would give every member almost the same
data (too little spread where data are missing).

A member whose final training loss is far above the others' (:func:`stalled`) has failed
to optimise (LM sometimes sits on a plateau): :func:`kinlearn.train.fitting.fit_ensemble`
restarts it once from another initialisation and keeps the better run; a bootstrap member
still stalled is dropped (the spread of a failed fit is not the model's uncertainty).

The members train as :class:`MembersJob`: one :class:`~kinlearn.train.job.SingleJob` per
member (its own step rule, Adam or L-BFGS), stepped in turn inside the one loop, which
keeps each member's checkpoints and checks each for divergence. With ``optimizer="lm"``
the members' Levenberg–Marquardt iterations are batched (one
:class:`~kinlearn.train.lm.StackedLevenbergMarquardt` for all: one ``vmap`` over members,
one batched solve; the arithmetic is per member, so no cheaper than one after another); their
Adam warm starts step in turn.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kinlearn.data.training_set import TrainingSet
from kinlearn.train.job import least_squares

#: a member whose final training loss is above this many times the members' median has
#: stalled (an optimisation failure, not the bootstrap: converged LM members of one iiwa14
#: ensemble ended within 20 % of each other, 4.0-4.8e-6; stalled ones 5x to 50,000x above)
STALL_RATIO = 3.0


def member_seed(seed: int, k: int, *, attempt: int = 0) -> int:
    """The seed of member ``k`` (< 64) of the ensemble of fit seed ``seed``; ``attempt`` > 0:
    its restart after a stall."""
    return 1000 * int(seed) + int(k) + 100 * int(attempt)


def stalled(final_losses: Sequence[float]) -> list[int]:
    """Indices of the members whose final training loss is above :data:`STALL_RATIO` times
    the median (or not finite)."""
    x = np.asarray(final_losses, dtype=np.float64)
    med = float(np.median(x[np.isfinite(x)])) if np.isfinite(x).any() else np.inf
    return [i for i, v in enumerate(x) if not np.isfinite(v) or v > STALL_RATIO * med]


def bootstrap_rows(
    ts: TrainingSet,
    train_rows: np.ndarray,
    *,
    members: int,
    seed: int,
    stride: int = 1,
    anchor: bool = False,
) -> list[tuple[np.ndarray, list[int]]]:
    """Per member: (its training rows into ``ts``, the motions drawn, with repeats).
    ``anchor``: member 0 gets every motion once (and every row: no stride).

    ``stride > 1``: member ``k`` keeps every ``stride``-th row of each motion drawn,
    starting at row ``k mod stride``."""
    rows = np.asarray(train_rows)
    motions = np.unique(ts.motion[rows])
    by_motion = {int(m): rows[ts.motion[rows] == m] for m in motions}
    out = []
    for k in range(members):
        rng = np.random.default_rng([int(seed), int(k), 0xB007])
        whole = members == 1 or (anchor and k == 0)
        if whole:
            drawn = [int(m) for m in motions]
        else:
            drawn = sorted(int(m) for m in rng.choice(motions, size=len(motions), replace=True))
        step = 1 if anchor and k == 0 else stride
        keep = [by_motion[m][k % step :: step] for m in drawn]
        out.append((np.concatenate(keep), drawn))
    return out


class _MemberCheckpoints:
    """The loop's view of the members' own checkpoints (member ``s`` → its job's member 0)."""

    def __init__(self, jobs) -> None:
        self.jobs = jobs

    def keep(self, member: int, part: str) -> None:
        self.jobs[member].checkpoints.keep(0, part)

    def restore(self, member: int) -> None:
        self.jobs[member].checkpoints.restore(0)


class MembersJob:
    """:class:`~kinlearn.train.loop.TrainingJob` of several one-member jobs, stepped in turn."""

    def __init__(self, jobs: Sequence, *, settings=None) -> None:
        self.jobs = list(jobs)
        self.seeds = [job.seeds[0] for job in self.jobs]
        self.n_rows = [job.n_rows[0] for job in self.jobs]
        self.steps_per_epoch = [job.steps_per_epoch[0] for job in self.jobs]
        self.schedule_steps = [job.schedule_steps[0] for job in self.jobs]
        self.checkpoints = _MemberCheckpoints(self.jobs)
        self.lm = None  # the members' LM iterations, batched
        if settings is not None and all(job.lm is not None for job in self.jobs):
            first = self.jobs[0]
            self.lm = least_squares(
                first.objective,
                [job.net for job in self.jobs],
                settings,
                first.weights,
                first.rate,
                [job.generator for job in self.jobs],
            )

    def shuffle(self) -> None:
        for job in self.jobs:
            job.shuffle()

    def step_rows(self, j: int) -> list[int]:
        return [job.step_rows(j)[0] if j < job.steps_per_epoch[0] else 0 for job in self.jobs]

    def step(self, j: int, lrs, active) -> list[float]:
        if self.lm is not None and self.jobs[0].polishing:
            return self.lm.step([job.train for job in self.jobs], active)
        return [
            job.step(j, [lr], [True])[0] if on else 0.0
            for job, lr, on in zip(self.jobs, lrs, active, strict=True)
        ]

    def validate(self):
        return [job.validate()[0] for job in self.jobs]
