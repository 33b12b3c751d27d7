"""Accuracy of the learned model on the tendon-driven soft robot (issue 17): held out and open
loop (the robot itself, its sag and coupling: tools/bench_tendon.py). Prints figures;
asserts nothing.

    .venv/bin/python tools/bench_tendon_fit.py heldout [--dataset DIR] [--motions 20] [--keep DIR]
                                                   [--no-paper] [--threads 1]
    .venv/bin/python tools/bench_tendon_fit.py openloop --model DIR [--paths NAME ...]

``heldout``: a ``softtendon`` dataset (collected with ``--motions`` unless ``--dataset``; its
robot time is printed beside the paper-size arm set's 1,329 s), then on the same split's
held-out whole test motions, against the simulator's ground truth where the robot ships
one (else the measured values):

- the shipped default fit, with no model hints (it chooses its form from the data; the
  selection's candidates, scores and seconds are printed);
- the fitted piecewise-constant-curvature baseline (``--set architecture=pcc``);
- the paper's cells (``--preset paper``, its own 70/30 random split of samples).

Targets: default median tip ≤ 0.5 % of the robot's length and ≤ 1°, ≥ 5× below PCC's.

``openloop``: the shipped ``softtendon`` paths (``--paths``; default every shipped one)
executed open loop with a model folder: ε_P (mean, mm and % of length) against the true
tip, at the path's duration. Targets: a path in x, y, z ≤ 1 % of the length,
regulation ≤ 1.5 %.
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROBOT = "softtendon"
ARM_ROBOT_TIME_S = 30 * 443 * 0.1  # the paper-size arm set: 30 motions × 443 samples × 0.1 s


def load() -> str:
    return f"load {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} cores"


def robot_length(config) -> float | None:
    """The robot's backbone length (m) from its feasible set's sections, if it states one."""
    fs = getattr(config, "feasible_set", None)
    sections = getattr(fs, "sections", None) if fs is not None else None
    if not sections:
        raw = (config.model_dump() if hasattr(config, "model_dump") else {}).get("feasible_set")
        sections = (raw or {}).get("sections")
    if not sections:
        return None
    return float(sum(s["length"] if isinstance(s, dict) else s.length for s in sections))


def robot_seconds(dataset) -> float:
    """Simulated seconds of the dataset (its motions' robot time where recorded)."""
    total = 0.0
    for entry in dataset.meta.get("motions", []):
        settled = entry.get("settled") or {}
        if "robot_seconds" in settled:
            total += float(settled["robot_seconds"])
        else:
            total += (
                entry.get("samples", dataset.meta["samples_per_motion"]) * dataset.sample_period
            )
    return total


def fit_one(path: Path, *, label: str, gt, **kw):
    from kinlearn.train.fitting import train_dataset

    t0 = time.perf_counter()
    (r,) = train_dataset(path, ground_truth=gt, **kw)
    wall = time.perf_counter() - t0
    rep = r.meta["metrics"].get("test_ground_truth") or r.meta["metrics"]["test_measured"]
    return r, rep, wall


def cmd_heldout(a) -> int:
    from kinlearn.data.dataset import Dataset
    from kinlearn.hal.registry import load_robot_config, shipped_ground_truth

    print(load())
    if a.dataset:
        path = Path(a.dataset)
    else:
        base = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="bench_tendon_"))
        path = base / "data"
        t0 = time.perf_counter()
        subprocess.run(
            [str(Path(sys.executable).parent / "kinlearn"), "collect", "--robot", ROBOT,
             "-o", str(path), "--motions", str(a.motions), "--force"],
            check=True,
        )  # fmt: skip
        print(f"collect: {time.perf_counter() - t0:.0f} s wall")
    ds = Dataset.open(path)
    config = load_robot_config(ROBOT)
    hints = config.model_hints.settings()
    ts = ds.training_set(smoothed=True)
    secs = robot_seconds(ds)
    print(
        f"dataset {path}: {len(np.unique(ts.motion))} motions, {len(ts)} samples, "
        f"{secs:.0f} s of robot time (paper-size arm set: {ARM_ROBOT_TIME_S:.0f} s)"
        + (f"; the robot file has model hints {hints}" if hints else "; no model hints")
    )
    over = {"threads": str(a.threads)}
    with shipped_ground_truth(ds.robot_identity) as gt:
        ref = "ground truth" if gt is not None else "measured values"
        d, drep, dwall = fit_one(path, label="default", gt=gt, overrides=over)
        p, prep, pwall = fit_one(
            path, label="pcc", gt=gt, overrides={**over, "architecture": "pcc"}
        )
        c = None
        if not a.no_paper:
            c, crep, cwall = fit_one(path, label="paper", gt=gt, preset="paper", overrides=over)
    length = robot_length(config)
    if length is None:
        length = float(np.sum(p.model.params["length"]))
        how = "the fitted PCC's section lengths"
    else:
        how = "the robot file's sections"
    form = d.meta.get("form_selection", {})
    print(f"robot length {length * 1e3:.0f} mm ({how}); test motions against the {ref}")
    if form.get("selected"):
        print(f"default form: {form['winner']} — {form['why']}")
        for row in form["candidates"]:
            print(
                f"  {row['form']:48s} {row['run']:20s} validation tip "
                f"{row['val_tip_median_mm']:8.3f} mm, {row['val_orientation_median_deg']:7.3f}°,"
                f" score {row['score']:9.2f}, {row['seconds']:6.1f} s"
            )
    else:
        print(f"default form: not selected ({form.get('why', '?')})")
    tip, ori = drep["tip_error_mm"]["median"], drep["orientation_deg"]["median"]
    ptip, pori = prep["tip_error_mm"]["median"], prep["orientation_deg"]["median"]
    print(
        f"default: median tip {tip:.3f} mm = {100 * tip / (length * 1e3):.3f} % of the length "
        f"(p95 {drep['tip_error_mm']['p95']:.3f} mm), geodesic {ori:.3f}° (p95 "
        f"{drep['orientation_deg']['p95']:.3f}°), Jacobian position "
        f"{100 * drep.get('jacobian_position_rel_error', {}).get('median', float('nan')):.2f} % | "
        f"fit {d.meta['fit_seconds_total']:.0f} s in all (selection "
        f"{form.get('seconds', 0.0):.0f} s), {dwall:.0f} s wall"
    )
    print(
        f"PCC (fitted): median tip {ptip:.3f} mm = {100 * ptip / (length * 1e3):.3f} %, "
        f"geodesic {pori:.3f}° | fit {pwall:.1f} s; constants "
        f"{p.meta['direct_fit']['constants']}"
    )
    print(f"ratio PCC / default: tip {ptip / tip:.2f}×, orientation {pori / ori:.2f}×")
    if c is not None:
        print(
            f"paper cells (--preset paper, its 70/30 random split): median tip "
            f"{crep['tip_error_mm']['median']:.3f} mm, geodesic "
            f"{crep['orientation_deg']['median']:.3f}° | {cwall:.0f} s"
        )
    ok = tip <= 0.005 * length * 1e3 and ori <= 1.0 and ptip >= 5 * tip
    print(f"targets (≤ 0.5 % and ≤ 1°, ≥ 5× below PCC): {'met' if ok else 'NOT met'}")
    if a.keep:
        from kinlearn.train.fitting import save_fits

        save_fits(Path(a.keep) / "model-default", [d])
        save_fits(Path(a.keep) / "model-pcc", [p])
        print(f"models kept in {a.keep}")
    print(load())
    return 0


def cmd_openloop(a) -> int:
    from kinlearn.execute.executor import ExecuteSettings, Executor
    from kinlearn.execute.tasks import load_path
    from kinlearn.hal.registry import load_robot_config, open_robot, shipped_paths
    from kinlearn.model.folder import load_model

    print(load())
    config = load_robot_config(ROBOT)
    length = robot_length(config)
    model = load_model(a.model)
    paths = {k: v for k, v in shipped_paths().items() if k.startswith(ROBOT + "/")}
    names = a.paths or [k.split("/", 1)[1] for k in paths]
    for name in names:
        spec = load_path(paths[f"{ROBOT}/{name}"])
        with open_robot(ROBOT) as h:
            ex = Executor(h, model, settings=ExecuteSettings())
            ex.connect()
            plan = ex.plan(spec)
            rec = ex.run(plan)
            ev = ex.evaluate(plan, rec)
        e = ev["eps_p_mm"]
        share = "" if length is None else f" = {100 * e['mean'] / (length * 1e3):.3f} % of length"
        dur = ev.get("duration_s") or getattr(plan, "duration", None)
        print(
            f"{name:12s} ε_P mean {e['mean']:.3f} mm{share}, max {e['max']:.3f} mm | "
            f"duration {dur if dur is None else f'{float(dur):.1f} s'} | {rec.status}"
        )
    print(load())
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("heldout")
    h.add_argument("--dataset")
    h.add_argument("--motions", type=int, default=20)
    h.add_argument("--keep", help="keep the dataset and models here")
    h.add_argument("--no-paper", action="store_true")
    h.add_argument("--threads", type=int, default=1)
    h.set_defaults(func=cmd_heldout)
    o = sub.add_parser("openloop")
    o.add_argument("--model", required=True)
    o.add_argument("--paths", nargs="*")
    o.set_defaults(func=cmd_openloop)
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("kinlearn.train.form_selection").setLevel(logging.INFO)
    return a.func(a)


if __name__ == "__main__":
    sys.exit(main())
