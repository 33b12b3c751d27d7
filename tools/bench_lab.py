"""Benchmarks of the lab arm pipeline (issue 16). Prints figures; asserts nothing.

    .venv/bin/python tools/bench_lab.py heldout [--dataset DIR] [--motions 30] [--keep DIR]
                                                [--set architecture=compliant]
    .venv/bin/python tools/bench_lab.py clock   [--seeds 5] [--first 0] [--motions 30]
    .venv/bin/python tools/bench_lab.py collect [--motions 30] [--workers N]
    .venv/bin/python tools/bench_lab.py openloop [--model DIR]
    .venv/bin/python tools/bench_lab.py labels --dataset DIR

``heldout``: the paper-size ``iiwa14-lab`` set (collected unless ``--dataset``), the default
fit, and on the held-out whole test motions, against the static truth (the settled marker
pose at the measured motor angles): the default learned model against the nominal
kinematics — the published DH table handed the true registration and marker offset for
free — and the nominal with the registration fitted (A X = Y B) on the non-test motions, the
honest baseline. Targets: learned median ≤ 0.2 mm and ≤ 0.05°, ≥ 10× below the nominal's.
``--set key=value`` (repeatable) changes the fit's settings as ``kinlearn fit --set`` does;
``--warm MODEL`` starts a ``compliant`` fit from that chain model folder (fitted on the same
dataset and split: ``--set architecture=compliant --set compliance_start=0 --set epochs=150``
is the chain's refinement).

``clock``: for each seed a paper-size collection (seed 0: the shipped tracker; others: a
random clock offset of 1–8 s, drift of ±50 ppm, latency of 4–12 ms, the registration and
marker drawn anew), the estimated shift against the true one at every sample instant
(target: max ≤ 1 ms) and the labels (smoothed pose of valid samples) further than 5 σ of
the tracker noise from the true marker pose at their instant (target: 0).

``collect``: wall time of the paper-size collection (target ≤ 60 s on 2 cores).

``labels``: on a collected dataset, the samples an oracle that knows the true gaps and
outliers would label but the pipeline did not (target ≤ 1 % of the samples).

``openloop``: the shipped ``iiwa14-lab`` paths (infinity, regulation; relative to home) with
a model folder and with the exact static truth, servo-lag compensation off and on: ε_P
against the true pose at each desired sample's time (targets: infinity mean ≤ 0.5 mm,
regulation ≤ 1 mm), the lag part (settled pose at the planned commands vs at the true
motor angles) and the dynamic part (settled vs true pose at the motor angles) apart.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from kinlearn.collect.collector import Collector, resolve_calibration
from kinlearn.data.dataset import Dataset
from kinlearn.geometry import metrics
from kinlearn.geometry.rotations import geodesic_angle, matrix_from_rpy, rpy_from_matrix
from kinlearn.hal.registry import load_robot_config, open_robot


def load() -> str:
    return f"load {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} cores"


def pct(x: np.ndarray) -> str:
    return f"median {np.median(x):.4f}  p95 {np.percentile(x, 95):.4f}  max {np.max(x):.4f}"


def lab_config(name: str, *, tracker: dict | None = None, **backend):
    config = load_robot_config(name)
    options = {**config.backend_options, **backend}
    if tracker:
        options["tracker"] = {**options["tracker"], **tracker}
    return config.model_copy(update={"backend_options": options})


def collect_timed(config, out: Path, motions: int, *, seed: int = 0, observer=None):
    calib, source = resolve_calibration(config, None)
    collector = Collector(
        config,
        motions=motions,
        samples_per_motion=config.excitation.samples_per_motion,
        seed=seed,
        calibration=calib,
        calibration_source=source,
        observer=observer,
    )
    t0, c0 = time.perf_counter(), time.process_time()
    ds = collector.run(out, force=True)
    return ds, time.perf_counter() - t0, time.process_time() - c0


def nominal_flange(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The published DH table's flange in the base frame (the manufacturer's kinematics)."""
    return open_robot("iiwa14").robot.ground_truth().fk(theta)


def nominal_true_registration(truth, theta: np.ndarray) -> np.ndarray:
    """Nominal flange with the TRUE registration and marker offset (free): ``[P, rpy]``."""
    P, R = nominal_flange(theta)
    Pm, Rm = truth.geometry.marker_in_tracker(P, R)
    return np.concatenate([Pm, rpy_from_matrix(Rm)], axis=1)


def homogeneous(P: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.zeros((len(P), 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, P, 1.0
    return T


def calibrated_registration(ts):
    """``A X = Y B`` on the given rows (nominal flange A, tracker labels B): a user's baseline."""
    from kinlearn.calibration.hand_eye import register

    A = homogeneous(*nominal_flange(ts.theta))
    B = homogeneous(ts.position, matrix_from_rpy(ts.rpy))
    return register(A, B, ts.motion)


def nominal_calibrated(he, theta: np.ndarray) -> np.ndarray:
    """Nominal flange with the calibrated registration: marker in tracker = Y⁻¹ A X."""
    T = np.linalg.inv(he.Y) @ homogeneous(*nominal_flange(theta)) @ he.X
    return np.concatenate([T[:, :3, 3], rpy_from_matrix(T[:, :3, :3])], axis=1)


def cmd_heldout(args) -> None:
    from kinlearn.train.fitting import fit_dataset

    config = lab_config(args.robot)
    print(f"{load()}")
    with tempfile.TemporaryDirectory() as tmp:
        ds_dir = Path(args.dataset) if args.dataset else Path(args.keep or tmp) / "data"
        if not args.dataset:
            _, wall, cpu = collect_timed(config, ds_dir, args.motions)
            print(f"collect: {args.motions} motions in {wall:.1f} s wall, {cpu:.1f} s CPU")
        t0 = time.perf_counter()
        overrides = {"threads": args.threads} | dict(kv.split("=", 1) for kv in args.set)
        if args.warm:
            from kinlearn.model.compliant.objective import CompliantObjective
            from kinlearn.model.folder import load_model

            CompliantObjective.warm_start = load_model(args.warm).weights()
        print(f"fit overrides: {overrides}")
        saved = fit_dataset(ds_dir, Path(args.keep or tmp) / "model", overrides=overrides)
        print(f"fit: {time.perf_counter() - t0:.1f} s wall ({args.threads} thread); {load()}")
        result = saved[0].result
        ds = Dataset.open(ds_dir)
        ts = ds.training_set(smoothed=True)
        test = ts.subset(result.split["test"])
        fitted = ts.subset(np.concatenate([result.split[k] for k in ("train", "val", "calib")]))
        he = calibrated_registration(fitted)
        truth = open_robot(ds.meta["robot_config"]["name"]).robot.ground_truth()
        true = truth.pose(test.theta)
        poses = {
            "learned": result.model.pose(test.theta),
            "nominal DH + calib. reg.": nominal_calibrated(he, test.theta),
            "nominal DH + true reg.": nominal_true_registration(truth, test.theta),
        }
        parts = {k: len(np.unique(ts.motion[v])) for k, v in result.split.items()}
        print(f"\nsplit (whole motions): {parts}")
        print(
            f"registration A X = Y B on the non-test motions: residual rms "
            f"{he.rms_position * 1e3:.3f} mm / {np.degrees(he.rms_rotation):.4f} deg, "
            f"1σ |t_Y| {np.linalg.norm(he.sigma_Y[:3]) * 1e3:.3f} mm"
        )
        print(f"held-out test motions {sorted(set(test.motion.tolist()))}, {len(test)} rows,")
        print("against the static truth at the measured motor angles:")
        rows = {}
        for name, pose in poses.items():
            e = 1e3 * metrics.eps_p(true[:, :3], pose[:, :3])
            a = metrics.geodesic_deg(true[:, 3:], pose[:, 3:])
            rows[name] = (np.median(e), np.median(a))
            print(f"  {name:26s} tip mm  {pct(e)}")
            print(f"  {'':26s} deg     {pct(a)}")
        le, la = rows["learned"]
        for name in ("nominal DH + calib. reg.", "nominal DH + true reg."):
            ne, na = rows[name]
            print(f"  {name} / learned: tip {ne / le:.1f}x, orientation {na / la:.1f}x")
        print(load())


def cmd_clock(args) -> None:
    print(load())
    base = load_robot_config(args.robot)
    sigma_p = base.noise.position_sigma
    sigma_r = base.noise.orientation_sigma
    for seed in range(args.first, args.first + args.seeds):
        rng = np.random.default_rng(1000 + seed)
        tracker = {"seed": seed}
        if seed > 0:
            tracker |= {
                "clock_offset": float(rng.uniform(1.0, 8.0)),
                "clock_drift": float(rng.uniform(-50e-6, 50e-6)),
                "latency": float(rng.uniform(0.004, 0.012)),
            }
        config = lab_config(args.robot, tracker=tracker)
        o = config.backend_options["tracker"]
        truth_at: dict[int, tuple] = {}

        def observer(index, robot, raw, truth_at=truth_at, n=config.excitation.samples_per_motion):
            t = raw.t[:: (len(raw.t) - 1) // (n - 1)]  # the sample instants (robot clock)
            truth_at[index] = (t, *robot.ground_truth().pose_at(t))

        with tempfile.TemporaryDirectory() as tmp:
            ds, wall, _ = collect_timed(
                config, Path(tmp), args.motions, seed=seed, observer=observer
            )
            ta = ds.meta["time_alignment"]
            worst = bad_p = bad_r = labels = 0
            sig = []
            for idx in ds.motion_indices:
                rec = ds.motion(idx)
                t, P, R = truth_at[idx]
                est = ta["a"] + ta["d"] * t
                true_shift = o["clock_offset"] + o["clock_drift"] * t + o["latency"]
                worst = max(worst, float(np.max(np.abs(est - true_shift))))
                x = t - ta["t_ref"]
                c = np.asarray(ta["cov"])
                sig.append(np.sqrt(c[0, 0] + 2 * x * c[0, 1] + x * x * c[1, 1]).max())
                ok = rec.valid
                labels += int(ok.sum())
                bad_p += int(np.sum(np.any(np.abs(rec.position[ok] - P[ok]) > 5 * sigma_p, 1)))
                ang = geodesic_angle(matrix_from_rpy(rec.rpy[ok]), R[ok])
                bad_r += int(np.sum(ang > 5 * sigma_r))
            print(
                f"seed {seed}: offset {o['clock_offset']:.3f} s, drift "
                f"{o['clock_drift'] * 1e6:+.1f} ppm, latency {o['latency'] * 1e3:.1f} ms | "
                "shift error max "
                f"{worst * 1e3:.4f} ms (1σ ≤ {max(sig) * 1e3:.4f} ms) | labels {labels}: "
                f"{bad_p} position, {bad_r} orientation beyond 5σ | collect {wall:.0f} s"
            )


def cmd_openloop(args) -> None:
    """The shipped iiwa14-lab paths open loop, lag compensation off and on."""
    from kinlearn.execute.executor import ExecuteSettings, Executor
    from kinlearn.execute.tasks import load_path
    from kinlearn.hal.registry import shipped_paths
    from kinlearn.model.folder import load_model

    print(load())
    paths = shipped_paths()
    models = {"exact static truth": None}
    if args.model:
        models = {"learned " + Path(args.model).name: load_model(args.model), **models}
    for label, model in models.items():
        for task in ("infinity", "regulation"):
            spec = load_path(paths[f"{args.robot}/{task}"])
            for compensate in (False, True):
                with open_robot(args.robot) as h:
                    m = model if model is not None else h.robot.ground_truth()
                    ex = Executor(h, m, settings=ExecuteSettings(compensate_lag=compensate))
                    ex.connect()
                    plan = ex.plan(spec)
                    rec = ex.run(plan)
                    ev = ex.evaluate(plan, rec)
                lag = ev.get("servo_lag", {}).get("delay_s")
                print(
                    f"{label:22s} {task:10s} lag comp. {'on ' if compensate else 'off'}"
                    f"{'' if lag is None else f' ({lag * 1e3:.1f} ms)':10s} | ε_P vs true pose "
                    f"mean {ev['eps_p_mm']['mean']:.3f} max {ev['eps_p_mm']['max']:.3f} mm | "
                    f"lag part mean {ev['lag']['eps_p_mm']['mean']:.3f} mm | dynamic part "
                    f"mean {ev['dynamic']['eps_p_mm']['mean']:.3f} mm | settled "
                    f"{ev['settled_at_motor']['eps_p_mm']['mean']:.3f} mm | {rec.status}"
                )
    print(load())


def cmd_labels(args) -> None:
    """Labels lost beyond the true gaps and outliers, on a collected dataset folder."""
    from kinlearn.collect.collector import noise_seed
    from kinlearn.collect.pose_resampling import frames_clear
    from kinlearn.data.motion_record import MotionRecord
    from kinlearn.data.raw_record import RawMotion, raw_file_name

    folder = Path(args.dataset)
    meta = json.loads((folder / "meta.json").read_text())
    config = load_robot_config(args.robot)
    margin_frames = meta["merge"]["tracker"]["processing"]["label_margin_frames"]
    total = extra = joint_ok = true_out = found_out = 0
    for entry in meta["motions"]:
        i = entry["index"]
        raw, _ = RawMotion.from_bytes((folder / raw_file_name(i)).read_bytes(), file=i)
        rec = MotionRecord.from_bytes((folder / entry["file"]).read_bytes(), file=i)
        noise = config.noise.model_copy(update={"seed": noise_seed(config, meta["seed"], i)})
        with open_robot(config.model_copy(update={"noise": noise})) as h:
            tracker = h.robot.pose_sensor()
            truth = tracker.truth_of(raw.frame_seq)
            t_true = tracker.capture_time(raw.frame_seq)
        usable = raw.frame_valid & ~truth["outlier"]
        period = 1.0 / tracker.options.rate
        oracle = frames_clear(t_true, usable, raw.t, margin_frames * period)
        m = (len(raw.t) - 1) // (rec.num_samples - 1)
        at = oracle[::m][: rec.num_samples] & rec.theta_valid
        total += rec.num_samples
        joint_ok += int(at.sum())
        extra += int(np.sum(at & ~rec.pose_valid))
        true_out += int(np.sum(truth["outlier"] & raw.frame_valid))
        found_out += int(entry["tracker"]["outliers"])
    print(
        f"{len(meta['motions'])} motions, {total} samples: {joint_ok} labelled by an oracle "
        f"that knows the true gaps and outliers (same {margin_frames} frame margin); the "
        f"pipeline lost {extra} of them ({100 * extra / total:.3f} % of the samples; "
        f"target ≤ 1 %) | frames gated as outliers {found_out}, true outliers {true_out}"
    )


def cmd_collect(args) -> None:
    config = load_robot_config(args.robot)
    print(load())
    with tempfile.TemporaryDirectory() as tmp:
        ds, wall, cpu = collect_timed(config, Path(tmp), args.motions)
        n = sum(m["samples"] for m in ds.meta["motions"])
        print(f"collect {args.robot}: {n} samples in {wall:.1f} s wall ({cpu:.1f} s CPU here)")
    print(load())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("heldout")
    h.add_argument("--dataset", default=None)
    h.add_argument("--keep", default=None, help="keep the dataset and model in this folder")
    h.add_argument("--threads", type=int, default=1, help="torch threads of the fit")
    h.add_argument("--set", action="append", default=[], help="a fit setting key=value")
    h.add_argument("--warm", default=None, help="a chain model folder a compliant fit starts from")
    c = sub.add_parser("clock")
    c.add_argument("--seeds", type=int, default=5)
    c.add_argument("--first", type=int, default=0, help="first seed (split a run in parts)")
    k = sub.add_parser("collect")
    o = sub.add_parser("openloop")
    o.add_argument("--model", default=None, help="a model folder (and the exact static truth)")
    la = sub.add_parser("labels")
    la.add_argument("--dataset", required=True, help="a collected iiwa14-lab dataset folder")
    for p in (h, c, k, o, la):
        p.add_argument("--robot", default="iiwa14-lab")
        p.add_argument("--motions", type=int, default=30)
    args = ap.parse_args()
    commands = {"heldout": cmd_heldout, "clock": cmd_clock, "collect": cmd_collect}
    commands["openloop"] = cmd_openloop
    commands["labels"] = cmd_labels
    commands[args.cmd](args)


if __name__ == "__main__":
    main()
