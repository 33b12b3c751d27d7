"""How held-out accuracy scales with the amount of data (issue 4). Prints figures only.

    .venv/bin/python tools/fit_scaling.py --dataset BIG --test TEST
                                          [--motions 30 60 120] [--steps 20000]
                                          [--preset default] [--method augnet]
                                          [--set key=value ...] [--threads 1]

``BIG`` is a dataset with many motions (e.g. ``kinlearn collect --robot iiwa14
--motions 120 --seed 1``), ``TEST`` an independent one (another seed, e.g. ``--motions
20 --seed 99``): whole motions the models never saw, scored against the simulator's
ground truth. For each ``K`` in ``--motions`` the first ``K`` motions of ``BIG`` are
trained on for the same number of optimiser steps (``--steps``, so larger sets are
not favoured by more updates; the epochs follow), and the script prints

- the held-out tip error (mm) and orientation error (deg) on ``TEST``, and the fit on
  the training rows, so the generalisation gap is visible;
- the median distance (rad, Euclidean in joint space) from each ``TEST`` sample to its
  nearest training sample: the density of the data in the robot's control space;
- a power law ``e = c·N^{-a}`` through the held-out medians and the sample count it
  would need for 1 mm (an extrapolation, labelled as such).

The fit's own internal test split is random (1 %, unused here); validation for the
per-cell checkpoints is drawn from the training rows as in the default preset.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

from kinlearn.data.dataset import Dataset
from kinlearn.hal.registry import shipped_ground_truth
from kinlearn.train.evaluate import evaluate
from kinlearn.train.fitting import fit
from kinlearn.train.settings import preset, with_overrides


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, help="dataset with many motions")
    p.add_argument("--test", required=True, help="independent dataset (other seed)")
    p.add_argument("--motions", type=int, nargs="+", default=[30, 60, 120])
    p.add_argument("--steps", type=int, default=20000, help="optimiser steps per fit")
    p.add_argument("--preset", default="default")
    p.add_argument("--method", default="augnet")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    a = p.parse_args(argv)

    big = Dataset.open(a.dataset)
    test_ds = Dataset.open(a.test)
    ts_all = big.training_set(smoothed=True)
    test = test_ds.training_set(smoothed=True)
    with shipped_ground_truth(test_ds.robot_identity) as gt:
        return _run(a, ts_all, test, gt)


def _run(a, ts_all, test, gt) -> int:
    if gt is None:
        print("the test dataset's robot has no shipped ground truth", file=sys.stderr)
        return 2
    available = len(np.unique(ts_all.motion))
    print(
        f"data: {a.dataset} ({available} motions, {len(ts_all)} samples); held out: "
        f"{a.test} ({len(np.unique(test.motion))} motions, {len(test)} samples); "
        f"{a.preset} preset, {a.method}, {a.steps} steps per fit, {a.threads} thread(s)"
    )
    rows = []
    for k in a.motions:
        if k > available:
            print(f"skip {k} motions: the dataset has {available}")
            continue
        ts = ts_all.subset(np.flatnonzero(ts_all.motion < k))
        base = with_overrides(preset(a.preset), {})
        n_train = int(len(ts) * (1 - 0.01 - base.val_fraction))
        epochs = max(1, math.ceil(a.steps / math.ceil(n_train / base.batch_size)))
        over = {"split": "random", "test_fraction": 0.01, "epochs": epochs, "threads": a.threads}
        for item in a.set:
            key, _, value = item.partition("=")
            over[key] = value
        settings = with_overrides(base, over)
        t0 = time.perf_counter()
        r = fit(ts, method=a.method, settings=settings, seed=a.seed)
        wall = time.perf_counter() - t0
        held = evaluate(r.model, test, ground_truth=gt)
        train_rows = ts.subset(r.split["train"][:: max(1, len(r.split["train"]) // 4000)])
        fitted = evaluate(r.model, train_rows, ground_truth=gt)
        train_theta = ts.theta[r.split["train"]]
        nn, _ = cKDTree(train_theta).query(test.theta)
        row = {
            "motions": k,
            "samples": len(train_theta),
            "held_tip": held["tip_error_mm"]["median"],
            "held_ori": held["orientation_deg"]["median"],
            "gap": held["tip_error_mm"]["median"] - fitted["tip_error_mm"]["median"],
        }
        rows.append(row)
        print(
            f"{k:4d} motions, {len(train_theta):6d} training samples, {epochs:5d} epochs, "
            f"{wall:6.0f} s | held out: tip median {held['tip_error_mm']['median']:7.2f} mm "
            f"(mean {held['tip_error_mm']['mean']:.2f}, p95 {held['tip_error_mm']['p95']:.2f}),"
            f" orientation median {held['orientation_deg']['median']:6.2f} deg, Jacobian rel. "
            f"pos {held['jacobian_position_rel_error']['median']:.3f} | training rows: tip "
            f"median {fitted['tip_error_mm']['median']:.2f} mm, orientation "
            f"{fitted['orientation_deg']['median']:.2f} deg, gap {row['gap']:.2f} mm | nearest "
            "training sample: "
            f"median {np.median(nn):.3f} rad",
            flush=True,
        )
    # The gap (held out − training rows) is what more data buys; the training-row error is
    # what more optimisation buys (at a fixed step budget it grows with N).
    for key, what in (("held_tip", "held-out tip medians"), ("gap", "generalisation gaps")):
        pts = [(r["samples"], r[key]) for r in rows if r[key] > 0]
        if len(pts) < 2:
            continue
        slope, icpt = np.polyfit(np.log([p[0] for p in pts]), np.log([p[1] for p in pts]), 1)
        if slope < 0:
            print(
                f"power law through the {what}: e ∝ N^{slope:.2f}; 1 mm at about "
                f"{math.exp(-icpt / slope):.3g} samples (extrapolated, not measured)"
            )
        else:
            print(f"{what} do not fall with N here (slope {slope:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
