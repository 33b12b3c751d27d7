"""Reproduce the AugNet paper's experiment, side by side with ours, in one command (issue 7).

    .venv/bin/python tools/reproduce.py [--quick] [-o RUN_DIR] [--jobs 2] [--resume]
                                        [--motions N] [--seeds N] [--epochs N] ...

What runs (every number in the report is computed here; only the paper's
medians and the execute issue's targets are typed in, in ``reproduce_report``):

- **Conditions** (:func:`conditions`):
  ``paper-paper7dof`` / ``paper-soft3cc``: the paper's setting: noise-free
  paper-size datasets (30 × 443 arm samples, 20 × 443 soft), AugNet and FFNet
  with the ``paper`` preset, trained on the raw noise-free samples with
  central-difference rates (``--paper-rates``), executed with the paper's IK (K = 0).
  ``ours-iiwa14`` / ``ours-soft3cc``: the robots' default measurement noise, the
  Kalman/RTS-smoothed training set, the ``default`` preset, IK with feedback on the
  model's own pose (K = ``IKSettings.gain``).
  ``ablation-iiwa14-raw``: as ``ours-iiwa14`` but trained on the raw noisy samples
  (``training_set(smoothed=False)``): the smoother's effect, shown not claimed.
- **Tasks** per robot (:func:`make_tasks`, path files in ``RUN/tasks``):
  regulation: ``--regulation-targets`` random poses, the exact forward kinematics of
  uniformly random controls (seeded) within ``--regulation-fraction`` of each range,
  kept when IK on the exact model from home reaches them (so every target is
  reachable; the rejected count is reported); the infinity path (100 samples, position
  + RPY on the arms; 300 samples, x and y only, on the soft robot).
- Every model (and the robot's exact model, the IK's own floor) is executed open loop
  through the HAL on the simulated robot by :class:`kinlearn.execute.executor.Executor` and
  measured with the simulator's ground truth.

Nothing is refused for being inaccurate: the path files' tolerances are wide (the
model-space IK residual is recorded instead) and extrapolation is allowed (reported;
the IK searches each model's training range within the limits, as ``kinlearn execute``
does by default).
One budget guard: a path whose IK solution would have to be slowed more than
``--max-time-scale`` (a model far off; minutes of streaming for nothing) is not
streamed and is listed as skipped. ``--quick`` (the CI smoke test): 8 arm / 6 soft
motions × 150 samples, 1 training each, 100 epochs at batch 128, 20 regulation targets.

Stages write into the run folder and are skipped when re-run with ``--resume``:
``datasets/<robot>-<clean|noisy>`` (collect resumes per motion), ``models/<condition>/
<method>/seed_<k>`` (+ ``fit.json``), ``exec/<condition>/<method>/seed_<k>/<task>.json``,
then ``report.md`` and ``figures/`` are rebuilt (:mod:`reproduce_report`).
Trainings and executions run in ``--jobs`` processes, one torch thread each; the
seeds of one (condition, method) still to train are one job, trained as one stacked
network (:func:`kinlearn.train.fitting.fit_seeds`: per seed the same model as a separate fit),
so training resumes per (condition, method) job.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import logging
import math
import os
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
TOOLS = Path(__file__).resolve().parent
if str(TOOLS) not in sys.path:
    sys.path.insert(0, str(TOOLS))

from kinlearn import __version__  # noqa: E402
from kinlearn.errors import ConfigError, KinlearnError  # noqa: E402
from kinlearn.fileio import write_json  # noqa: E402

log = logging.getLogger("reproduce")

STATE_FILE = "state.json"
SETTINGS_FILE = "settings.json"
METHODS = ("augnet", "ffnet")
ALL_POSE = ["x", "y", "z", "roll", "pitch", "yaw"]
# Tolerances for the executor's "unreachable on the model" refusal: the reproduction
# measures every model, bad ones included, so nothing is refused; the model-space IK
# residual is recorded per execution instead.
NO_REFUSAL = {"position": 100.0, "angle_deg": 360.0}


# -- settings ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSettings:
    """Everything that decides the run's results (stored in ``settings.json``)."""

    quick: bool = False
    arm_motions: int = 30
    soft_motions: int = 20
    samples_per_motion: int = 443
    seeds: int = 5
    epochs_paper: int | None = None  # None: the preset's
    epochs_default: int | None = None
    batch_size: int | None = None  # None: the preset's (quick: smaller, for more steps)
    max_time_scale: float = 10.0  # paths whose IK solution needs more slowing are not streamed
    ik_limit_margin: float | None = None  # rad kept from the position limits; None: IKSettings'

    regulation_targets: int = 100
    regulation_fraction: float = 0.7
    paper_rates: str = "raw"  # raw (central differences) | smoothed
    ablation: bool = True
    only: tuple[str, ...] = ()  # condition keys or groups to run; () = all
    collect_seed: int = 0
    task_seed: int = 0

    def to_dict(self) -> dict:
        """As stored in ``settings.json`` (JSON types: tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


@dataclass(frozen=True)
class Condition:
    """One robot under one setting: its dataset, preset, training rates and IK gain."""

    key: str
    group: str  # paper | ours | ablation
    robot: str
    noisy: bool
    preset: str
    smoothed: bool
    gain: float
    motions: int
    label: str

    @property
    def dataset(self) -> str:
        return f"{self.robot}-{'noisy' if self.noisy else 'clean'}"

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "dataset": self.dataset}


def conditions(s: RunSettings) -> list[Condition]:
    from kinlearn.execute.ik import IKSettings

    paper_smoothed = s.paper_rates == "smoothed"
    k = IKSettings().gain
    out = [
        Condition(
            "paper-paper7dof",
            "paper",
            "paper7dof",
            False,
            "paper",
            paper_smoothed,
            0.0,
            s.arm_motions,
            "paper's setting, paper7dof (the authors' 1.625 m arm)",
        ),
        Condition(
            "paper-soft3cc",
            "paper",
            "soft3cc",
            False,
            "paper",
            paper_smoothed,
            0.0,
            s.soft_motions,
            "paper's setting, soft3cc (3-segment soft robot)",
        ),
        Condition(
            "ours-iiwa14",
            "ours",
            "iiwa14",
            True,
            "default",
            True,
            k,
            s.arm_motions,
            "ours, iiwa14 (noisy data, RTS-smoothed)",
        ),
        Condition(
            "ours-soft3cc",
            "ours",
            "soft3cc",
            True,
            "default",
            True,
            k,
            s.soft_motions,
            "ours, soft3cc (noisy data, RTS-smoothed)",
        ),
    ]
    if s.ablation:
        out.append(
            Condition(
                "ablation-iiwa14-raw",
                "ablation",
                "iiwa14",
                True,
                "default",
                False,
                k,
                s.arm_motions,
                "ablation, iiwa14 trained on the raw noisy data (no smoother)",
            )
        )
    if s.only:
        out = [c for c in out if c.key in s.only or c.group in s.only]
    return out


def robot_config(robot: str, *, noisy: bool):
    """The shipped config, or its noise-free copy (noise is read by the simulated backends)."""
    from kinlearn.hal.config import NoiseConfig
    from kinlearn.hal.registry import load_robot_config

    config = load_robot_config(robot)
    if not noisy:
        config = config.model_copy(update={"noise": NoiseConfig()})
    return config


def train_settings(cond: Condition, s: RunSettings, *, threads: int):
    from kinlearn.hal.registry import load_robot_config
    from kinlearn.train.settings import preset, with_overrides

    epochs = s.epochs_paper if cond.preset == "paper" else s.epochs_default
    # the robot's model_hints, as `kinlearn fit` applies them (chain shape only)
    overrides: dict = {**load_robot_config(cond.robot).model_hints.settings(), "threads": threads}
    # one model per training, as the paper's five trainings (the default fit's ensemble and
    # its uncertainty are measured by tools/bench_uncertainty.py)
    overrides["ensemble_members"] = 1
    if epochs is not None:
        overrides["epochs"] = int(epochs)
    if s.batch_size is not None:
        overrides["batch_size"] = int(s.batch_size)
    return with_overrides(preset(cond.preset), overrides)


# -- tasks ------------------------------------------------------------------------------------


def infinity_task(robot: str) -> dict:
    """The infinity path of each robot (arms: position + RPY, soft: x and y)."""
    if robot == "soft3cc":
        gen = {"type": "infinity", "centre": [0.02, 0.0, 0.07], "size": [0.04, 0.02], "plane": "xy"}
        return {
            "robot": robot,
            "description": "infinity path, x and y, 300 samples",
            "controlled": ["x", "y"],
            "tolerance": NO_REFUSAL,
            "path": {"duration": 10.0, "samples": 300, "timing": "smooth", "generator": gen},
        }
    if robot == "paper7dof":
        gen = {
            "type": "infinity",
            "centre": [0.8, 0.0, 0.6],
            "size": [0.5, 0.25],
            "plane": "yz",
            "rpy": [0.0, math.pi / 4, 0.0],
        }
    elif robot == "iiwa14":
        gen = {
            "type": "infinity",
            "centre": [0.55, 0.0, 0.45],
            "size": [0.4, 0.2],
            "plane": "yz",
            "rpy": [math.pi, 0.0, math.pi],
        }
    else:
        raise ConfigError(f"no infinity path defined for robot {robot!r}", field="robot")
    return {
        "robot": robot,
        "description": "infinity path, position + RPY, 100 samples",
        "controlled": ALL_POSE,
        "tolerance": NO_REFUSAL,
        "path": {"duration": 10.0, "samples": 100, "timing": "smooth", "generator": gen},
    }


def regulation_task(robot: str, s: RunSettings) -> tuple[dict, dict]:
    """Reachable random poses: FK of seeded random controls, kept if exact IK reaches them."""
    from kinlearn.execute.ik import Regulator
    from kinlearn.execute.tasks import COMPONENTS
    from kinlearn.hal.registry import open_robot

    controlled = ["x", "y", "z"] if robot == "soft3cc" else ALL_POSE
    config = robot_config(robot, noisy=False)
    count = s.regulation_targets
    with open_robot(config) as handle:
        d = config.robot_description()
        gt = handle.robot.ground_truth()
        rng = np.random.default_rng([s.task_seed, sum(robot.encode())])
        mid, half = (d.upper + d.lower) / 2, (d.upper - d.lower) / 2 * s.regulation_fraction
        mask = np.array([c in controlled for c in COMPONENTS])
        reg = Regulator(gt, lower=d.lower, upper=d.upper)
        kept: list[np.ndarray] = []
        drawn = 0
        while len(kept) < count:
            if drawn > 50 * count:
                raise ConfigError(f"{robot}: too few reachable targets", field="regulation")
            theta = rng.uniform(mid - half, mid + half, size=(2 * count, d.dof))
            drawn += theta.shape[0]
            poses = gt.pose(theta)
            sol = reg.solve(poses, mask, d.home)
            ok = (sol.position_error < 1e-4) & (sol.angle_error < 1e-3)
            kept.extend(poses[ok])
        targets = np.array(kept[:count])
    entries = []
    for t in targets:
        e = {"position": [float(v) for v in t[:3]]}
        if controlled != ["x", "y", "z"]:
            e["rpy"] = [float(v) for v in t[3:]]
        entries.append(e)
    content = {
        "robot": robot,
        "description": f"regulation: {count} random reachable poses ({', '.join(controlled)})",
        "controlled": controlled,
        "tolerance": NO_REFUSAL,
        "regulation": {"settle": 0.2, "targets": entries},
    }
    info = {
        "drawn": int(drawn),
        "kept": int(len(kept)),
        "used": count,
        "fraction_of_range": s.regulation_fraction,
        "seed": s.task_seed,
        "acceptance": "IK on the exact model from home within 0.1 mm and 0.057 deg",
    }
    return content, info


def make_tasks(run: Path, robots: list[str], s: RunSettings) -> dict[str, dict[str, Path]]:
    """``{robot: {task: path file}}``; existing files are kept (resume)."""
    folder = run / "tasks"
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, dict[str, Path]] = {}
    info_file = folder / "tasks.json"
    info = json.loads(info_file.read_text()) if info_file.is_file() else {}
    for robot in robots:
        out[robot] = {}
        path_file = folder / f"{robot}_infinity.yaml"
        if not path_file.is_file():
            path_file.write_text(yaml.safe_dump(infinity_task(robot), sort_keys=False))
        out[robot]["infinity"] = path_file
        reg_file = folder / f"{robot}_regulation.yaml"
        if not reg_file.is_file() or f"{robot}_regulation" not in info:
            content, meta = regulation_task(robot, s)
            reg_file.write_text(yaml.safe_dump(content, sort_keys=False, width=120))
            info[f"{robot}_regulation"] = meta
        out[robot]["regulation"] = reg_file
    info_file.write_text(json.dumps(info, indent=2))
    return out


# -- workers (run in a process pool; plain dicts in and out) ----------------------------------


def _limit_threads() -> None:
    import torch

    torch.set_num_threads(1)


def train_worker(job: dict) -> dict:
    """Fit the job's seeds of one (condition, method) as one stack, then per seed: save the
    model, evaluate it on its held-out rows against ground truth, write its ``fit.json``."""
    from kinlearn.data.dataset import Dataset
    from kinlearn.hal.registry import open_robot
    from kinlearn.model.folder import save_model
    from kinlearn.train.evaluate import evaluate
    from kinlearn.train.fitting import fit_seeds
    from kinlearn.train.settings import TrainSettings

    _limit_threads()
    t0 = time.perf_counter()
    ds = Dataset.open(job["dataset"])
    ts = ds.training_set(smoothed=job["smoothed"])
    settings = TrainSettings.from_dict(job["settings"])
    results = fit_seeds(ts, method=job["method"], settings=settings, seeds=job["seeds"])
    fit_wall = time.perf_counter() - t0
    config = robot_config(job["robot"], noisy=job["noisy"])
    records = []
    with open_robot(config) as handle:
        gt = handle.robot.ground_truth()
        for result, model_dir, fit_file in zip(
            results, job["model_dirs"], job["fit_files"], strict=True
        ):
            t1 = time.perf_counter()
            meta = dict(result.meta)
            meta.update(
                preset=job["preset"],
                dataset_path=job["dataset"],
                smoothed=job["smoothed"],
                condition=job["condition"],
            )
            held_out = evaluate(result.model, ts.subset(result.split["test"]), ground_truth=gt)
            meta["metrics"] = {**meta.get("metrics", {}), "test_ground_truth": held_out}
            save_model(model_dir, result.model, meta=meta)
            record = {
                "condition": job["condition"],
                "method": job["method"],
                "seed": result.seed,
                "model_dir": model_dir,
                # the stack's training time shared out over its seeds (fit_seeds)
                "train_seconds": result.train_seconds,
                "wall_seconds": fit_wall / len(results) + time.perf_counter() - t1,
                "stacked_seeds": list(job["seeds"]),
                "epochs": settings.epochs,
                "samples": {k: int(len(v)) for k, v in result.split.items()},
                "smoothed": job["smoothed"],
                "preset": job["preset"],
                "test_measured": result.test_metrics,
                "test_ground_truth": held_out,
                "final_train_loss": result.history[-1]["train_loss"] if result.history else None,
            }
            write_json(fit_file, record, indent=1)
            records.append(record)
    return {
        "condition": job["condition"],
        "method": job["method"],
        "seed": ",".join(str(k) for k in job["seeds"]),
        "records": records,
    }


def execute_worker(job: dict) -> dict:
    """Plan on a model (or the exact model), stream to the simulated robot, evaluate."""
    from kinlearn.execute.executor import ExecuteSettings, Executor
    from kinlearn.execute.ik import IKSettings, PathTracker
    from kinlearn.execute.tasks import DesiredPath, load_path
    from kinlearn.hal.registry import open_robot
    from kinlearn.model.folder import load_model, read_model_json

    _limit_threads()
    config = robot_config(job["robot"], noisy=job["noisy"])
    spec = load_path(job["task_file"])
    ik = dataclasses.replace(IKSettings(), gain=float(job["gain"]))
    if job["limit_margin"] is not None:
        ik = dataclasses.replace(ik, limit_margin=float(job["limit_margin"]))
    # "dls": the paper's scheme (PathTracker from the regulation's start), not the QP planner
    settings = ExecuteSettings(ik=ik, ik_scheme="dls", allow_extrapolation=True)
    record: dict = {k: job[k] for k in ("condition", "method", "seed", "task", "robot", "gain")}
    with open_robot(config) as handle:
        if job["model_dir"] is None:
            model = handle.robot.ground_truth()
            record["model_sha256"] = "exact"
        else:
            model = load_model(job["model_dir"])
            record["model_sha256"] = read_model_json(job["model_dir"])["weights_sha256"]
        executor = Executor(handle, model, settings=settings)
        d = executor.connect()

        def give_up(status: str, message: str, **extra) -> dict:
            record.update(status=status, message=message, **extra)
            out = Path(job["out_file"])
            out.parent.mkdir(parents=True, exist_ok=True)
            write_json(out, record, indent=1)
            return record

        # The IK alone (what the executor's plan runs first), timed on its own.
        t0 = time.perf_counter()
        lower, upper = executor.ik_box(d)  # the executor's (training range within limits)
        if isinstance(spec.task, DesiredPath):
            path = spec.task
            dt_ik = settings.ik_period_for(d.control_period, path.duration)  # the executor's
            start = executor.regulate(path.poses[:1], path.mask, d)
            tracker = PathTracker(model, lower=lower, upper=upper, settings=ik)
            track = tracker.track(path, start.theta[0], dt=dt_ik)
            ik_steps = len(track.times) - 1
            ik_seconds = time.perf_counter() - t0
        else:
            sol = executor.regulate(spec.task.targets, spec.task.mask, d)
            ik_steps = int(sol.iterations)
            ik_seconds = time.perf_counter() - t0
        record.update(ik_seconds=ik_seconds, ik_steps=ik_steps)
        t0 = time.perf_counter()
        try:
            plan = executor.plan(spec)
        except KinlearnError as err:
            return give_up("plan_failed", str(err), plan_seconds=time.perf_counter() - t0)
        plan_seconds = time.perf_counter() - t0
        if plan.time_scale > job["max_time_scale"]:
            # A budget guard: such a joint solution means a model far off; streaming it
            # would take minutes of simulated time and measure nothing of interest.
            return give_up(
                "skipped",
                f"the IK solution on this model needs the path slowed "
                f"{plan.time_scale:.1f}x (> --max-time-scale {job['max_time_scale']:g}): "
                "not executed",
                time_scale=plan.time_scale,
                plan_seconds=plan_seconds,
            )
        t0 = time.perf_counter()
        run = executor.run(plan)
        run_seconds = time.perf_counter() - t0
        evaluation = executor.evaluate(plan, run)
    record.update(
        status=run.status,
        message=run.message,
        kind=plan.kind,
        plan_seconds=plan_seconds,
        run_seconds=run_seconds,
        cycles=len(run.t),
        plan=plan.summary(),
        evaluation={k: v for k, v in evaluation.items() if k != "actual"},
        mask=plan.mask.tolist(),
        times=plan.desired_times.tolist(),
        desired=plan.desired.tolist(),
        predicted=plan.predicted.tolist(),
        actual=evaluation["actual"].tolist(),
    )
    out = Path(job["out_file"])
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, record, indent=None)
    return record


# -- the pool ---------------------------------------------------------------------------------


def run_jobs(fn, jobs: list[dict], *, workers: int, what: str) -> list[dict]:
    """Run ``fn`` over ``jobs`` (in ``workers`` spawned processes when > 1); print progress."""
    results: list[dict] = []
    if not jobs:
        return results
    t0 = time.perf_counter()

    def done(i: int, res: dict) -> None:
        results.append(res)
        tag = f"{res['condition']} {res['method']} seed {res['seed']}"
        if "task" in res:
            tag += f" {res['task']}"
        print(
            f"  [{what} {len(results)}/{len(jobs)}] {tag} ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )

    if workers <= 1:
        for i, job in enumerate(jobs):
            done(i, fn(job))
        return results
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(fn, job): i for i, job in enumerate(jobs)}
        for fut in as_completed(futures):
            done(futures[fut], fut.result())
    return results


# -- stages -----------------------------------------------------------------------------------


def training_data_errors(ds, cond: Condition, *, smoothed: bool) -> dict:
    """How far a training set's values and rates are from the exact kinematics at its θ.

    Position and rotation: median ‖P − P_true(θ)‖ (mm) and geodesic angle (deg); rates:
    ``Σ‖ΔP − J_true(θ)Δθ‖ / Σ‖ΔP‖`` over the rows (the pairing the derivative loss needs).
    """
    from kinlearn.geometry import metrics
    from kinlearn.hal.registry import open_robot

    ts = ds.training_set(smoothed=smoothed)
    with open_robot(robot_config(cond.robot, noisy=cond.noisy)) as handle:
        pose, J = handle.robot.ground_truth().pose_and_jacobian(ts.theta)
    dP = np.einsum("nij,nj->ni", J[:, :3], ts.dtheta)
    num = float(np.sum(np.linalg.norm(dP - ts.dposition, axis=1)))
    den = float(np.sum(np.linalg.norm(ts.dposition, axis=1)))
    return {
        "position_mm": float(np.median(metrics.eps_p(ts.position, pose[:, :3]))) * 1e3,
        "rotation_deg": float(np.median(metrics.geodesic_deg(ts.rpy, pose[:, 3:]))),
        "rate_rel_error": num / max(den, 1e-15),
    }


def stage_datasets(run: Path, conds: list[Condition], s: RunSettings) -> dict:
    from kinlearn.collect.collector import collect
    from kinlearn.data.dataset import Dataset

    info = {}
    seen: dict[str, Condition] = {}
    for c in conds:
        seen.setdefault(c.dataset, c)
    for name, c in seen.items():
        folder = run / "datasets" / name
        t0 = time.perf_counter()
        status = "collected"
        if (folder / "meta.json").is_file():
            try:
                ds = Dataset.open(folder)
                if ds.complete and ds.num_motions == c.motions:
                    status = "kept"
            except KinlearnError:
                pass
        if status != "kept":
            print(
                f"collect {name}: {c.motions} motions x {s.samples_per_motion} samples", flush=True
            )
            ds = collect(
                robot_config(c.robot, noisy=c.noisy),
                folder,
                motions=c.motions,
                samples_per_motion=s.samples_per_motion,
                seed=s.collect_seed,
                resume=folder.exists(),
            )
        info[name] = {
            "path": str(folder.relative_to(run)),
            "robot": c.robot,
            "noisy": c.noisy,
            "motions": ds.num_motions,
            "samples_per_motion": s.samples_per_motion,
            "valid_smoothed": len(ds.training_set(smoothed=True)),
            "valid_raw": len(ds.training_set(smoothed=False)),
            "against_ground_truth": {
                kind: training_data_errors(ds, c, smoothed=kind == "smoothed")
                for kind in ("smoothed", "raw")
            },
            "coverage_min": float(np.min(ds.coverage())),
            "checksum": ds.checksum,
            "status": status,
            "seconds": time.perf_counter() - t0,
        }
    return info


def training_jobs(
    run: Path, conds: list[Condition], s: RunSettings, *, resume: bool
) -> tuple[list, list]:
    """(jobs to run, fit records kept from an earlier invocation)."""
    from kinlearn.model.folder import load_model

    todo, kept = [], []
    for c in conds:
        settings = train_settings(c, s, threads=1)
        for method in METHODS:
            seeds, model_dirs, fit_files = [], [], []
            for seed in range(s.seeds):
                model_dir = run / "models" / c.key / method / f"seed_{seed}"
                fit_file = model_dir.parent / f"seed_{seed}.fit.json"
                if resume and fit_file.is_file():
                    try:
                        load_model(model_dir)
                        kept.append(json.loads(fit_file.read_text()))
                        continue
                    except (KinlearnError, json.JSONDecodeError):
                        pass
                seeds.append(seed)
                model_dirs.append(str(model_dir))
                fit_files.append(str(fit_file))
            if not seeds:
                continue
            # all missing seeds of one (condition, method) train as one stack
            todo.append(
                {
                    "condition": c.key,
                    "robot": c.robot,
                    "noisy": c.noisy,
                    "method": method,
                    "seeds": seeds,
                    "preset": c.preset,
                    "smoothed": c.smoothed,
                    "dataset": str(run / "datasets" / c.dataset),
                    "settings": settings.to_dict(),
                    "model_dirs": model_dirs,
                    "fit_files": fit_files,
                }
            )
    # the longest first, so two workers finish together
    todo.sort(key=lambda j: (j["method"] != "augnet", j["preset"] != "default"))
    return todo, kept


def execution_jobs(run: Path, conds: list[Condition], s: RunSettings, tasks, *, resume: bool):
    from kinlearn.model.folder import read_model_json

    todo, kept = [], []
    for c in conds:
        models = [
            (m, k, run / "models" / c.key / m / f"seed_{k}")
            for m in METHODS
            for k in range(s.seeds)
        ]
        if c.group != "ablation":
            models.append(("exact", 0, None))
        for method, seed, model_dir in models:
            for task, task_file in tasks[c.robot].items():
                name = "exact" if model_dir is None else f"{method}/seed_{seed}"
                out = run / "exec" / c.key / name / f"{task}.json"
                if resume and out.is_file():
                    try:
                        old = json.loads(out.read_text())
                        sha = (
                            "exact"
                            if model_dir is None
                            else read_model_json(model_dir)["weights_sha256"]
                        )
                        if old.get("model_sha256") == sha and "status" in old:
                            kept.append(old)
                            continue
                    except (KinlearnError, json.JSONDecodeError, OSError):
                        pass
                todo.append(
                    {
                        "condition": c.key,
                        "robot": c.robot,
                        "noisy": c.noisy,
                        "method": method,
                        "seed": seed,
                        "task": task,
                        "task_file": str(task_file),
                        "gain": c.gain,
                        "limit_margin": s.ik_limit_margin,
                        "max_time_scale": s.max_time_scale,
                        "model_dir": None if model_dir is None else str(model_dir),
                        "out_file": str(out),
                    }
                )
    return todo, kept


# -- main -------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="tools/reproduce",
        description="Reproduce the AugNet paper's experiment side by side with ours.",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: 3 motions x 120 samples, 1 training each, 60 epochs, 20 targets",
    )
    p.add_argument("-o", "--output", type=Path, help="run folder (default runs/reproduce-<UTC>)")
    p.add_argument(
        "--jobs",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="worker processes for trainings and executions (1 torch thread each)",
    )
    p.add_argument(
        "--resume", action="store_true", help="continue a run folder, skipping finished stages"
    )
    p.add_argument("--motions", type=int, help="arm motions (default 30; quick 3)")
    p.add_argument(
        "--soft-motions", type=int, help="soft-robot motions (default 2/3 of --motions, or 20)"
    )
    p.add_argument("--samples-per-motion", type=int, help="default 443 (quick 120)")
    p.add_argument("--seeds", type=int, help="trainings per model (default 5; quick 1)")
    p.add_argument("--epochs", type=int, help="epochs for both presets (default: each preset's)")
    p.add_argument("--epochs-paper", type=int, help="epochs for the paper preset")
    p.add_argument("--epochs-default", type=int, help="epochs for the default preset")
    p.add_argument("--batch-size", type=int, help="override both presets' batch size (quick: 64)")
    p.add_argument(
        "--ik-limit-margin",
        type=float,
        help="rad the IK keeps from each position limit (default: IKSettings')",
    )
    p.add_argument(
        "--max-time-scale",
        type=float,
        default=10.0,
        help="do not stream a path whose IK solution must be slowed more (default 10)",
    )
    p.add_argument("--regulation-targets", type=int, help="default 100 (quick 20)")
    p.add_argument(
        "--regulation-fraction",
        type=float,
        default=0.7,
        help="random controls within this fraction of each range (default 0.7)",
    )
    p.add_argument(
        "--paper-rates",
        choices=("raw", "smoothed"),
        default="raw",
        help="rates of the paper condition's training set: raw central differences of "
        "the noise-free samples (default) or the smoother's",
    )
    p.add_argument("--no-ablation", action="store_true", help="skip the smoother ablation")
    p.add_argument(
        "--only",
        help="comma-separated condition keys or groups (paper, ours, ablation) to run; default all",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    return p.parse_args(argv)


def settings_from_args(a: argparse.Namespace) -> RunSettings:
    q = a.quick
    arm = a.motions if a.motions is not None else (8 if q else 30)
    soft = (
        a.soft_motions
        if a.soft_motions is not None
        else (6 if q else (max(3, round(arm * 2 / 3)) if a.motions is not None else 20))
    )
    quick_epochs = 100 if q else None
    s = RunSettings(
        quick=q,
        arm_motions=arm,
        soft_motions=soft,
        samples_per_motion=a.samples_per_motion or (150 if q else 443),
        seeds=a.seeds or (1 if q else 5),
        epochs_paper=a.epochs_paper or a.epochs or quick_epochs,
        epochs_default=a.epochs_default or a.epochs or quick_epochs,
        regulation_targets=a.regulation_targets or (20 if q else 100),
        regulation_fraction=a.regulation_fraction,
        batch_size=a.batch_size or (128 if q else None),
        ik_limit_margin=a.ik_limit_margin,
        max_time_scale=a.max_time_scale,
        paper_rates=a.paper_rates,
        ablation=not a.no_ablation,
        only=tuple(x.strip() for x in a.only.split(",") if x.strip()) if a.only else (),
    )
    if min(s.arm_motions, s.soft_motions) < 3:
        raise ConfigError(
            "at least 3 motions are needed (train/validation/test)", field="--motions"
        )
    if s.seeds < 1 or s.regulation_targets < 1 or a.jobs < 1:
        raise ConfigError("--seeds, --regulation-targets and --jobs must be >= 1")
    if s.only and not conditions(s):
        raise ConfigError(f"no condition matches {', '.join(s.only)}", field="--only")
    if not 0 < s.regulation_fraction <= 1:
        raise ConfigError("must be in (0, 1]", field="--regulation-fraction")
    return s


def machine_info() -> dict:
    import platform

    import torch

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "kinlearn": __version__,
    }


def prepare_run_folder(run: Path, s: RunSettings, *, resume: bool) -> dict:
    state_file = run / STATE_FILE
    if state_file.is_file():
        if not resume:
            raise ConfigError(
                "run folder exists: pass --resume to continue it, or choose another -o", file=run
            )
        old = json.loads((run / SETTINGS_FILE).read_text())
        if old != s.to_dict():
            diff = sorted(
                k for k in set(old) | set(s.to_dict()) if old.get(k) != s.to_dict().get(k)
            )
            raise ConfigError(
                f"run folder was made with other settings ({', '.join(diff)})", file=run
            )
        return json.loads(state_file.read_text())
    run.mkdir(parents=True, exist_ok=True)
    (run / SETTINGS_FILE).write_text(json.dumps(s.to_dict(), indent=2))
    return {"invocations": []}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return _main(args, argv)
    except KinlearnError as err:
        print(f"reproduce: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("reproduce: interrupted (re-run with --resume to continue)", file=sys.stderr)
        return 130


def _main(args: argparse.Namespace, argv: list[str] | None) -> int:
    import reproduce_report

    wall0 = time.perf_counter()
    started = _dt.datetime.now(_dt.UTC)
    s = settings_from_args(args)
    stamp = started.strftime("%Y%m%dT%H%M%SZ")
    run = args.output or ROOT / "runs" / f"reproduce-{'quick-' if s.quick else ''}{stamp}"
    run = Path(run).resolve()
    state = prepare_run_folder(run, s, resume=args.resume)
    if args.jobs > 1:
        # children inherit these: one BLAS/OpenMP thread per worker process
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
    conds = conditions(s)
    argv_used = sys.argv[1:] if argv is None else argv
    invocation = {
        "command": shlex.join([".venv/bin/python", "tools/reproduce.py", *argv_used]),
        "started_utc": started.isoformat(timespec="seconds"),
        "resumed": bool(state["invocations"]),
        "jobs": args.jobs,
        "machine": machine_info(),
        "stages": {},
    }
    state["invocations"].append(invocation)
    print(f"run folder: {run}", flush=True)

    def save_state() -> None:
        invocation["wall_seconds"] = time.perf_counter() - wall0
        write_json(run / STATE_FILE, state, indent=2)

    def stage(name: str, t0: float, **extra) -> None:
        invocation["stages"][name] = {"seconds": time.perf_counter() - t0, **extra}
        save_state()

    save_state()
    t0 = time.perf_counter()
    state["datasets"] = stage_datasets(run, conds, s)
    stage("datasets", t0)

    t0 = time.perf_counter()
    robots = sorted({c.robot for c in conds})
    tasks = make_tasks(run, robots, s)
    stage("tasks", t0)

    t0 = time.perf_counter()
    todo, kept = training_jobs(run, conds, s, resume=args.resume)
    n_models = sum(len(j["seeds"]) for j in todo)
    print(
        f"train: {n_models} models ({len(kept)} kept) in {len(todo)} job(s) (the seeds of "
        f"a condition and method as one stack), {args.jobs} process(es)",
        flush=True,
    )
    run_jobs(train_worker, todo, workers=args.jobs, what="fit")
    stage("train", t0, trained=n_models, kept=len(kept), jobs=len(todo))

    t0 = time.perf_counter()
    todo, kept = execution_jobs(run, conds, s, tasks, resume=args.resume)
    print(f"execute: {len(todo)} runs ({len(kept)} kept), {args.jobs} job(s)", flush=True)
    results = run_jobs(execute_worker, todo, workers=args.jobs, what="execute")
    failed = [r for r in results if r.get("status") != "completed"]
    stage("execute", t0, executed=len(todo), kept=len(kept), not_completed=len(failed))

    state["conditions"] = [c.to_dict() for c in conds]
    invocation["finished_utc"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    save_state()  # the wall time up to here is what the report states
    report = reproduce_report.build_report(run)
    print(f"report: {report}  (wall time {time.perf_counter() - wall0:.0f} s)")
    for r in failed:
        print(
            f"warning: {r['condition']} {r['method']} seed {r['seed']} {r['task']}: "
            f"{r.get('status')}: {r.get('message')}",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
