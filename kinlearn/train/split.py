"""What training may use of a training set, and the seeded split of its rows.

``split="motion"`` holds disjoint sets of whole motions out for test, validation and
calibration (DESIGN.md "Held-out"); ``split="random"`` is the paper's split of samples.
"""

from __future__ import annotations

import logging

import numpy as np

from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import DatasetError
from kinlearn.train.settings import TrainSettings

log = logging.getLogger(__name__)

MIN_TEST_MOTIONS = 6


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
    """Seeded, disjoint ``train`` / ``val`` / ``calib`` / ``test`` rows.

    ``split="motion"``: whole motions for test, validation (``val_split="motion"``) and
    calibration, the rest trains; ``split="random"``: rows, as the paper. Every key is
    present (possibly empty).
    """
    rng = np.random.default_rng(seed)
    N = len(ts)
    if settings.split == "random":
        perm = rng.permutation(N)
        sizes = [int(round(f * N)) for f in (settings.test_fraction, settings.val_fraction)]
        sizes.append(int(round(settings.calib_fraction * N)))
        ends = np.cumsum(sizes)
        parts = {
            "test": perm[: ends[0]],
            "val": perm[ends[0] : ends[1]],
            "calib": perm[ends[1] : ends[2]],
            "train": perm[ends[2] :],
        }
        return {k: np.sort(v) for k, v in parts.items()}
    motions = ts.motions()
    val_motions = settings.val_fraction > 0 and settings.val_split == "motion"
    calib = settings.calib_fraction
    if calib > 0 and len(motions) < 3 + int(val_motions):
        log.warning(
            "%d motion(s): none kept for calibration (the model's uncertainty stays "
            "uncalibrated); record more motions",
            len(motions),
        )
        calib = 0.0
    need = 2 + int(val_motions) + int(calib > 0)
    if len(motions) < need:
        raise DatasetError(
            f"{len(motions)} motion(s): this whole-motion split needs at least {need} "
            "(or use --set split=random)",
            field="motion",
        )

    def count(fraction: float) -> int:
        return max(1, int(round(fraction * len(motions)))) if fraction > 0 else 0

    n_val = count(settings.val_fraction) if val_motions else 0
    n_calib = count(calib)
    n_test = min(count(settings.test_fraction), len(motions) - 1 - n_val - n_calib)
    if n_test < MIN_TEST_MOTIONS:
        log.warning(
            "only %d test motion(s) held out (DESIGN.md asks for at least %d): "
            "its figures are rough",
            n_test,
            MIN_TEST_MOTIONS,
        )
    perm = rng.permutation(motions)
    ends = np.cumsum([n_test, n_val, n_calib])
    groups = {
        "test": perm[: ends[0]],
        "val": perm[ends[0] : ends[1]],
        "calib": perm[ends[1] : ends[2]],
        "train": perm[ends[2] :],
    }
    parts = {k: np.flatnonzero(np.isin(ts.motion, v)) for k, v in groups.items()}
    if settings.val_split == "samples" and settings.val_fraction > 0:
        rows = rng.permutation(parts["train"])
        n_rows = int(round(settings.val_fraction * len(ts)))
        parts["val"], parts["train"] = rows[:n_rows], rows[n_rows:]
    return {k: np.sort(v) for k, v in parts.items()}


def split_motions(ts: TrainingSet, split: dict[str, np.ndarray]) -> dict[str, list[int]]:
    """The motion indices each part of a split holds (recorded in model.json)."""
    return {k: sorted(int(m) for m in np.unique(ts.motion[v])) for k, v in split.items()}
