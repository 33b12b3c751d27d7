"""Benchmarks of the ensemble's uncertainty (issue 19). Prints figures; asserts nothing.

    .venv/bin/python tools/bench_uncertainty.py fit   --dataset DIR [--set key=value ...]
    .venv/bin/python tools/bench_uncertainty.py ood   --dataset DIR [--fraction 0.7] [--set …]
    .venv/bin/python tools/bench_uncertainty.py drift --dataset DIR --model DIR

``fit``: the default fit (an ensemble) end to end on a dataset: wall time, held-out
accuracy against the simulator's ground truth, and the calibration on the test motions.

``ood``: train on the rows of the training motions inside ``fraction`` of each joint's
range (centred), minus a carved-out region (joints 1 and 2 both within ±15 % of their
range of the centre), then score the held-out test motions (whole range) against ground
truth in three classes: *in* the training distribution, *outside* the range, in the
*hole*. Per class: Spearman rank correlation of predicted σ and true error; the samples
whose true error exceeds 5× the in-distribution median ("large"), and the share of them
flagged; the share of in-distribution samples flagged (false alarms). "Flagged": the
guard's rule (kinlearn.execute.guard) with only its relative part, the predicted 95 %
bound above 5× the model's median bound on its calibration motions; also with the path
file's default absolute floors (1 mm, 0.5°).

``drift``: the model's drift check (kinlearn.train.calibrate, D = median(e/σ)/1.538,
flagged above 2) on each of the model's test motions of the dataset, unchanged (false
alarms) and with simulated changes of the robot applied to the measured poses: a tool
offset of 0.1, 0.3, 1, 3, 10 mm (random directions in the tool frame, P' = P + R o) and
a moved tracker (the base frame turned 0.5° about a random axis and shifted 1 mm). A
payload change needs a compliant robot (the lab arm); none is on main yet.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]

from kinlearn.data.dataset import Dataset  # noqa: E402
from kinlearn.geometry.rotations import matrix_from_rpy, rpy_from_matrix  # noqa: E402
from kinlearn.hal.registry import shipped_ground_truth  # noqa: E402
from kinlearn.model.folder import load_model  # noqa: E402
from kinlearn.train.calibrate import errors, uncertainty_report  # noqa: E402
from kinlearn.train.evaluate import evaluate  # noqa: E402
from kinlearn.train.fitting import fit, model_hints  # noqa: E402
from kinlearn.train.settings import preset, with_overrides  # noqa: E402
from kinlearn.train.split import split_indices  # noqa: E402

_OPEN = contextlib.ExitStack()


def _load():
    return "load avg {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


#: the ensemble these benchmarks measure (the default fit's size; --set ensemble_members=N
#: overrides)
ENSEMBLE = {"ensemble_members": "5"}


def _data(path):
    ds = Dataset.open(path)
    gt = _OPEN.enter_context(shipped_ground_truth(ds.robot_identity))
    return ds, ds.training_set(smoothed=True), gt


def _settings(ds, path, overrides):
    hints = model_hints(ds.meta, file=Path(path) / "meta.json")
    kv = dict(item.split("=", 1) for item in overrides)
    return with_overrides(preset("default"), {**ENSEMBLE, **hints, **kv})


def bench_fit(args):
    ds, ts, gt = _data(args.dataset)
    settings = _settings(ds, args.dataset, args.set)
    print(f"{_load()} at start; {len(ts)} rows; settings {settings.to_dict()}")
    t0 = time.perf_counter()
    r = fit(ts, settings=settings, seed=0)
    wall = time.perf_counter() - t0
    test = ts.subset(r.split["test"])
    rep = evaluate(r.model, test, ground_truth=gt)
    print(f"wall {wall:.1f} s (training loop {r.train_seconds:.1f} s); {_load()} at end")
    print(
        f"held out ({rep['n_samples']} rows of test motions, ground truth): tip median "
        f"{rep['tip_error_mm']['median']:.4f} mm (p95 {rep['tip_error_mm']['p95']:.4f}, max "
        f"{rep['tip_error_mm']['max']:.4f}), orientation median "
        f"{rep['orientation_deg']['median']:.4f} deg"
    )
    if hasattr(r.model, "uncertainty"):
        for ref, name in ((None, "measured"), (gt, "ground truth")):
            u = uncertainty_report(r.model, test, reference=ref)
            for out in ("tip", "angle"):
                c = u[out]["coverage"]
                print(
                    f"  calibration on test vs {name}, {out}: in 68 % {100 * c['68']:.1f} %, "
                    f"in 95 % {100 * c['95']:.1f} %, rank corr {u[out]['rank_correlation']:.2f}"
                )
    if args.save:
        from kinlearn.model.folder import save_model

        save_model(args.save, r.model, meta=r.meta)
        print(f"saved {args.save}")


def bench_ood(args):
    if args.synthetic:
        sys.path.insert(0, str(ROOT / "tests"))
        from dh_arm import DHArm, dh_training_set

        gt = DHArm()
        pool_ts = dh_training_set(motions=30, samples=443, span=args.fraction, seed=0)
        test = dh_training_set(motions=8, samples=443, span=0.95, seed=1)
        kv = dict(kv.split("=", 1) for kv in args.set)
        settings = with_overrides(preset("default"), {**ENSEMBLE, **kv})
        lo, hi = pool_ts.theta.min(0), pool_ts.theta.max(0)
        print(f"{_load()} at start; synthetic DH iiwa14: 30 training motions within "
              f"{args.fraction:.0%} of the limits, 8 test motions within 95 %")  # fmt: skip
    else:
        ds, ts, gt = _data(args.dataset)
        settings = _settings(ds, args.dataset, args.set)
        print(f"{_load()} at start; {len(ts)} rows")
        lo, hi = ts.theta.min(0), ts.theta.max(0)
        c, w = (lo + hi) / 2, (hi - lo)
        lo, hi = c - args.fraction * w / 2, c + args.fraction * w / 2
        # hold out whole test motions first (the same rule as the fit's split)
        test_rows = split_indices(ts, settings, seed=99)["test"]
        pool_ts = ts.subset(np.setdiff1d(np.arange(len(ts)), test_rows))
        test = ts.subset(test_rows)
    c, w = (lo + hi) / 2, (hi - lo)

    def classes_of(theta):
        inside = np.all((theta >= lo) & (theta <= hi), axis=1)
        hole = np.all(np.abs(theta[:, :2] - c[:2]) <= 0.15 * w[:2], axis=1) & inside
        return inside, hole

    inside, hole = classes_of(pool_ts.theta)
    train_rows = np.flatnonzero(inside & ~hole)
    print(
        f"box: {args.fraction:.0%} of each joint range; hole: joints 1-2 within ±15 % of the "
        f"box's range of its centre; {len(train_rows)} training rows of {len(pool_ts)}"
    )
    ts = pool_ts
    t0 = time.perf_counter()
    r = fit(ts.subset(train_rows), settings=settings, seed=0)
    print(f"fit {time.perf_counter() - t0:.1f} s; {_load()}")
    model = r.model
    e = errors(model, test, reference=gt)["tip"] * 1e3
    u = model.uncertainty(test.theta)
    bound = u.tip_bound_mm
    t_inside, t_hole = classes_of(test.theta)
    classes = {"in": t_inside & ~t_hole, "outside": ~t_inside, "hole": t_hole}
    med_in = float(np.median(e[classes["in"]]))
    cal_med = model.calibration["median_bound"]["tip_mm"]
    ang_med = model.calibration["median_bound"]["angle_deg"]
    rel = bound > 5 * cal_med
    angle_bound = u.angle_bound_deg
    floors = (bound > max(1.0, 5 * cal_med)) | (angle_bound > max(0.5, 5 * ang_med))
    large = e > 5 * med_in
    print(f"in-distribution median true tip error {med_in:.4f} mm; calib median bound "
          f"{cal_med:.4f} mm; 'large' = true error > {5 * med_in:.4f} mm")  # fmt: skip
    print(f"{'class':>8} {'rows':>6} {'med err mm':>11} {'med bound':>10} {'rank corr':>9} "
          f"{'large':>6} {'large flagged':>13} {'flagged':>8} {'flagged(abs)':>12}")  # fmt: skip
    for name, sel in {**classes, "ood": ~classes["in"]}.items():
        if not sel.any():
            continue
        rho = spearmanr(bound[sel], e[sel]).statistic if sel.sum() > 2 else float("nan")
        lg = large & sel
        print(
            f"{name:>8} {int(sel.sum()):>6} {np.median(e[sel]):>11.4f} "
            f"{np.median(bound[sel]):>10.4f}"
            f" {rho:>9.2f} {int(lg.sum()):>6} "
            f"{(100 * rel[lg].mean() if lg.any() else float('nan')):>12.1f}% "
            f"{100 * rel[sel].mean():>7.1f}% {100 * floors[sel].mean():>11.1f}%"
        )
    lg = large
    if not lg.any():
        print("no sample has a true error above 5x the in-distribution median")
        return
    print(
        f"all large ({int(lg.sum())}): {100 * rel[lg].mean():.1f} % flagged (relative rule), "
        f"{100 * floors[lg].mean():.1f} % (with the absolute floors); false alarms in "
        f"distribution {100 * rel[classes['in']].mean():.1f} % / "
        f"{100 * floors[classes['in']].mean():.1f} %"
    )


def _drifted(ts, rng, kind: str, size: float):
    R = matrix_from_rpy(ts.rpy)
    if kind == "tool":
        o = rng.standard_normal(3)
        o *= size * 1e-3 / np.linalg.norm(o)
        return dataclasses.replace(ts, position=ts.position + R @ o)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    a = np.radians(0.5)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    Rb = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    p = rng.standard_normal(3)
    p *= 1e-3 / np.linalg.norm(p)
    return dataclasses.replace(ts, position=ts.position @ Rb.T + p, rpy=rpy_from_matrix(Rb @ R))


def bench_drift(args):
    ds, ts, _ = _data(args.dataset)
    model = load_model(args.model)
    motions = model.meta.get("split_motions", {}).get("test") or sorted(np.unique(ts.motion))
    print(f"{_load()}; {len(motions)} test motions of the model's split")
    rng = np.random.default_rng(0)
    cases = [("unchanged", None, 0.0)]
    cases += [(f"tool {s:g} mm", "tool", s) for s in (0.1, 0.3, 1.0, 3.0, 10.0)]
    cases += [("moved tracker (0.5 deg, 1 mm)", "tracker", 0.0)]
    for label, kind, size in cases:
        stats = []
        for m in motions:
            part = ts.subset(np.flatnonzero(ts.motion == m))
            for _ in range(1 if kind is None else args.repeats):
                data = part if kind is None else _drifted(part, rng, kind, size)
                stats.append(uncertainty_report(model, data)["drift"]["statistic"])
        stats = np.array(stats)
        print(
            f"{label:>30}: D median {np.median(stats):.2f} (min {stats.min():.2f}), "
            f"flagged {100 * np.mean(stats > 2.0):.0f} % of {len(stats)} motion checks"
        )


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("fit", "ood", "drift"))
    p.add_argument("--dataset")
    p.add_argument("--synthetic", action="store_true", help="ood: the analytic iiwa14 instead")
    p.add_argument("--model")
    p.add_argument("--save", help="fit: save the model folder here")
    p.add_argument("--fraction", type=float, default=0.7)
    p.add_argument("--repeats", type=int, default=3, help="drift: random directions per motion")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    {"fit": bench_fit, "ood": bench_ood, "drift": bench_drift}[args.what](args)


if __name__ == "__main__":
    main()
