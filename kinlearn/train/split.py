"""What training may use of a training set, and the seeded split of its rows.

``split="motion"`` holds whole motions out for the test set (and, with
``val_split="motion"``, for validation); ``val_split="samples"`` draws the validation rows
from the training motions. ``split="random"`` is the paper's split of samples.
"""

from __future__ import annotations

import numpy as np

from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import DatasetError
from kinlearn.train.settings import TrainSettings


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
