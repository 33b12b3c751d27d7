"""Benchmarks of the redundancy-aware QP IK (issue #18); prints figures, asserts nothing.

    python tools/bench_ik_paths.py [--count 200] [--robots iiwa14,paper7dof]
        [--model iiwa14=DIR --model paper7dof=DIR] [--jobs 1] [--out FILE.json]
        [--parts paths,executor,variants,learned,step,plan,regulation,solvers]

- ``paths``: ``--count`` feasible paths per robot (``tools/feasible_paths.py``, seed
  ``--seed``), each planned on the **exact** model (the simulator's ground truth) with the
  QP IK and its start planning (:func:`kinlearn.execute.ik_plan.plan_path`), and — in the
  same run, on the same paths — with today's IK (home → :func:`~kinlearn.execute.ik.solve_within`
  → :class:`~kinlearn.execute.ik.PathTracker`). Per path, at its samples, against ground truth:
  the largest tip error and rotation error (geodesic when all three angles are controlled,
  else the largest controlled angle's), whether the joint path breaks a position, velocity or
  acceleration limit (velocity on the IK grid, acceleration on it too), and whether the
  executor's time warp would slow it (:meth:`TrajectorySmoother.time_warp`, margin 0.95, 20 ms
  grid; the share of path time it slows). *Tracked* = every sample within 0.1 mm and 0.1°,
  no time warp, no limit broken.
  Soft robots (``soft3cc``) are redundant in a position-only task: their paths control x, y, z.
- ``executor``: the same paths through the executor's whole plan on the exact model
  (:meth:`Executor.plan`: IK, time warp, Ruckig smoothing, the limit check), with
  ``ik_scheme`` "qp" (default) and "dls" (today's), in the same run: the planned commands'
  error at the samples (the exact model is the ground truth), the time warp and the planning
  time. *Tracked* as above, on the smoothed commands; a refused path (unreachable on the
  model) is not tracked.
- ``variants``: the QP IK with other settings (posture everywhere, none, the singularity
  gradient on, no curvature feed-forward) on the first ``--variants-first`` paths: why the
  defaults are what they are.
- ``learned``: the same paths planned on a learned model (``--model``; the IK's box is the
  training range within the limits, as the executor's), executed open loop = evaluated on
  ground truth; mean ε_P against 2 × the model's held-out median tip error (model.json).
- ``step``: the IK step on the learned iiwa14 model, one thread: median along a planned path
  (as run: DAQP only when a bound is active) and with the QP solved by DAQP every step.
- ``plan``: planning a 100-sample path with the start search (shipped infinity path and the
  first generated paths), on the learned model.
- ``regulation``: the shipped 100-pose regulation batch: QP regulation with the multi-start
  (:func:`solve_within`) and today's.
- ``solvers``: one step's QP by DAQP's direct API, through ``qpsolvers`` (daqp, proxqp,
  quadprog), agreement.

With ``BENCH_ROWS=FILE`` every path's figures are appended to FILE (JSON lines) as each is done,
so a run cut short still has its figures (``--summary FILE`` prints the summary of such a file).
Wall and this process's CPU time are printed with the load average: on a shared machine the
wall figure includes time lost to other processes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import feasible_paths  # noqa: E402

from kinlearn.execute.ik import IKSettings, PathTracker, solve_within  # noqa: E402
from kinlearn.execute.ik_plan import plan_path, regulate  # noqa: E402
from kinlearn.execute.ik_qp import (  # noqa: E402
    JointLimits,
    QPRegulator,
    QPSettings,
    masked_angle_error,
    position_error,
)
from kinlearn.execute.trajectory_smoother import TrajectorySmoother  # noqa: E402
from kinlearn.hal.registry import open_robot, shipped_paths  # noqa: E402

TRACKED_MM, TRACKED_DEG = 0.1, 0.1


def _load() -> str:
    return "load avg {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def _interp(t, times, theta):
    return np.stack([np.interp(t, times, theta[:, j]) for j in range(theta.shape[1])], axis=1)


def evaluate(gt, d, path, times, theta) -> dict:
    """Errors at the path's samples on ground truth, limits, time warp of one joint path."""
    t = path.times
    th = _interp(t, times, theta)
    P = gt.pose(th)
    D = path.pose_fn(t)
    mask = path.mask
    pe = position_error(D, P, mask[:3]) * 1e3 if mask[:3].any() else np.zeros(len(t))
    ae = np.degrees(masked_angle_error(D[:, 3:], P[:, 3:], mask[3:]))
    h = np.diff(times)
    vel = np.abs(np.diff(theta, axis=0)) / h[:, None]
    acc = np.abs(np.diff(theta, 2, axis=0)) / (h[1:, None] ** 2) if len(h) > 1 else np.zeros((1, 1))
    broken = []
    if np.any(theta < d.lower - 1e-9) or np.any(theta > d.upper + 1e-9):
        broken.append("position")
    if np.any(vel > d.velocity * (1 + 1e-9)):
        broken.append("velocity")
    if np.any(acc > d.acceleration * (1 + 1e-9)):
        broken.append("acceleration")
    smoother = TrajectorySmoother(d, margin=0.95)
    warped = smoother.time_warp(times, theta, coarse_period=0.02)
    local = np.diff(warped) / np.diff(times)
    out = {
        "max_mm": float(pe.max()),
        "mean_mm": float(pe.mean()),
        "max_deg": float(ae.max()),
        "mean_deg": float(ae.mean()),
        "broken": broken,
        "time_scale": float(warped[-1] / times[-1]),
        "warped_share": float(np.sum(h[local > 1 + 1e-9]) / times[-1]),
        "velocity_usage": float(np.max(vel / d.velocity)),
        "acceleration_usage": float(np.max(acc / d.acceleration)),
    }
    out["tracked"] = (
        out["max_mm"] <= TRACKED_MM
        and out["max_deg"] <= TRACKED_DEG
        and not broken
        and out["time_scale"] <= 1 + 1e-9
    )
    return out


CONTROLLED = {"soft3cc": ("x", "y", "z")}  # soft robots: redundant in a position-only task


_GENERATED: dict = {}  # generated once in the parent; forked workers inherit it


def _paths(robot, count, seed):
    key = (robot, count, seed)
    if key not in _GENERATED:
        controlled = CONTROLLED.get(robot, feasible_paths.COMPONENTS)
        _GENERATED[key] = feasible_paths.generate(robot, count, seed=seed, controlled=controlled)
    return _GENERATED[key]


def _job(args) -> list[dict]:
    """One chunk of paths of one robot: the QP IK and today's, and the learned model's (or,
    with ``variant``, the QP IK with other settings)."""
    robot, indices, count, seed, model_dir, variant = args
    import torch  # noqa: F401  (only to pin its threads when a model loads it)

    torch.set_num_threads(1)
    paths, _ = _paths(robot, count, seed)
    rows = []
    with open_robot(robot) as h:
        d = h.robot.configure()
        gt = h.robot.ground_truth()
    limits = JointLimits(d.lower, d.upper, d.velocity, d.acceleration, d.jerk)
    learned = box = None
    if model_dir:
        from kinlearn.model.folder import load_model

        learned = load_model(model_dir)
        lo, hi = (np.asarray(a, dtype=float) for a in learned.training_range)
        box = JointLimits(
            np.maximum(d.lower, lo), np.minimum(d.upper, hi), d.velocity, d.acceleration, d.jerk
        )
    for i in indices:
        p = paths[i]
        task = p.task()
        row = {"name": p.name, "family": p.family, "duration": p.duration, "robot": robot}
        if variant == "executor":
            for scheme in ("qp", "dls"):
                row[f"exec_{scheme}"] = _executor_plan(robot, gt, task, scheme)
        elif variant is not None:
            plan = plan_path(
                gt, task, limits=limits, home=d.home, dt=d.control_period,
                settings=QPSettings(**variant),
            )  # fmt: skip
            row["variant"] = evaluate(gt, d, p, plan.track.times, plan.track.theta)
        elif model_dir is None:
            t0, c0 = time.perf_counter(), time.process_time()
            plan = plan_path(gt, task, limits=limits, home=d.home, dt=d.control_period)
            row["qp_seconds"] = time.perf_counter() - t0
            row["qp_cpu"] = time.process_time() - c0
            row["qp"] = evaluate(gt, d, p, plan.track.times, plan.track.theta)
            row["qp"]["repaired"] = bool(plan.candidates[plan.chosen].drifts)
            row["qp"]["distinct_starts"] = plan.solutions_found
            row["qp"]["min_margin"] = plan.candidates[plan.chosen].min_margin
            t0 = time.perf_counter()
            start = solve_within(
                gt, task.poses[:1], task.mask, d.home, box=(d.lower, d.upper),
                limits=(d.lower, d.upper),
            )  # fmt: skip
            old = PathTracker(gt, lower=d.lower, upper=d.upper, settings=IKSettings())
            tr = old.track(task, start.theta[0], dt=d.control_period)
            row["old_seconds"] = time.perf_counter() - t0
            row["old"] = evaluate(gt, d, p, tr.times, tr.theta)
            row["old"]["limit_steps"] = tr.limit_steps
        else:
            plan = plan_path(learned, task, limits=box, home=d.home, dt=d.control_period)
            row["learned"] = evaluate(gt, d, p, plan.track.times, plan.track.theta)
            row["learned"]["model_max_mm"] = float(np.max(plan.track.position_error) * 1e3)
        rows.append(row)
        if os.environ.get("BENCH_ROWS"):  # each path's figures as it is done (a partial run)
            with open(os.environ["BENCH_ROWS"], "a") as f:
                f.write(json.dumps(row, default=float) + "\n")
    return rows


def _executor_plan(robot, gt, task, scheme: str) -> dict:
    """The executor's plan of one path on the exact model: errors of its commands."""
    from kinlearn.errors import ConfigError
    from kinlearn.execute.executor import ExecuteSettings, Executor
    from kinlearn.execute.tasks import PathSpec

    spec = PathSpec(robot, task, None, {})
    t0, c0 = time.perf_counter(), time.process_time()
    with open_robot(robot) as h:
        ex = Executor(h, gt, settings=ExecuteSettings(ik_scheme=scheme, allow_extrapolation=True))
        ex.connect()
        try:
            plan = ex.plan(spec)
        except ConfigError as err:
            return {"refused": err.message, "tracked": False, "seconds": time.perf_counter() - t0}
    e = plan.model_errors()
    ang = e.get("geodesic_deg", e.get("eps_rpy"))
    out = {
        "max_mm": e["eps_p_mm"]["max"] if "eps_p_mm" in e else 0.0,
        "mean_mm": e["eps_p_mm"]["mean"] if "eps_p_mm" in e else 0.0,
        "max_deg": ang["max"] if "geodesic_deg" in e else None,
        "mean_deg": ang["mean"] if "geodesic_deg" in e else None,
        "time_scale": plan.time_scale,
        "warped_share": plan.time_warp_share,
        "max_smoothing_deviation": plan.max_deviation,
        "seconds": time.perf_counter() - t0,
        "cpu": time.process_time() - c0,
        "ik_plan": None if plan.ik_plan is None else {
            k: plan.ik_plan.get(k) for k in ("rate_limits_in_ik", "repaired", "velocity_need")
        },
    }  # fmt: skip
    out["tracked"] = (
        out["max_mm"] <= TRACKED_MM
        and (out["max_deg"] is None or out["max_deg"] <= TRACKED_DEG)
        and out["time_scale"] <= 1 + 1e-9
    )
    return out


def bench_executor(robots, count, seed, jobs, out: dict) -> None:
    print(f"[executor] {count} feasible paths per robot, exact model, Executor.plan qp vs dls "
          f"({_load()})")  # fmt: skip
    for robot in robots:
        t0 = time.perf_counter()
        rows = _run_paths(robot, count, seed, jobs, variant="executor")
        out.setdefault("executor", {})[robot] = rows
        print(f"  {robot} ({time.perf_counter() - t0:.0f} s, {_load()}):")
        for scheme in ("qp", "dls"):
            rs = [r[f"exec_{scheme}"] for r in rows]
            ok = [r for r in rs if "refused" not in r]
            n = len(rs)
            tracked = sum(r["tracked"] for r in rs)
            print(
                f"    {scheme:3s}: tracked {tracked}/{n} ({100 * tracked / n:.1f} %), refused "
                f"{n - len(ok)}, mean eps_P {np.mean([r['mean_mm'] for r in ok]):.4f} mm "
                f"(of the planned), time warp on {sum(r['time_scale'] > 1 + 1e-9 for r in ok)}, "
                f"smoothing deviation > 1e-3 rad on "
                f"{sum(r['max_smoothing_deviation'] > 1e-3 for r in ok)}, planning median "
                f"{np.median([r['seconds'] for r in rs]):.2f} s wall"
            )
        for r in rows:
            q, o = r["exec_qp"], r["exec_dls"]
            if not q["tracked"]:
                what = q.get("refused") or (
                    f"max {q['max_mm']:.4f} mm, {q['max_deg']} deg, scale {q['time_scale']:.3f}, "
                    f"smoothing {q['max_smoothing_deviation']:.2g} rad, {q['ik_plan']}"
                )
                print(f"      qp not tracked: {r['name']} ({r['family']}): {what}; "
                      f"dls tracked {o['tracked']}")  # fmt: skip


def _run_paths(
    robot, count, seed, jobs, model_dir=None, variant=None, first=None, start=0
) -> list[dict]:
    todo = list(range(start, count if first is None else min(first, count)))
    chunks = [todo[i::jobs] for i in range(jobs)]
    args = [(robot, c, count, seed, model_dir, variant) for c in chunks if c]
    if jobs == 1:
        return _job(args[0])
    _paths(robot, count, seed)  # before the fork
    with ProcessPoolExecutor(jobs) as pool:
        return [r for part in pool.map(_job, args) for r in part]


def _summary(rows: list[dict], key: str) -> str:
    rs = [r[key] for r in rows]
    n = len(rs)
    tracked = sum(r["tracked"] for r in rs)
    broken = sum(bool(r["broken"]) for r in rs)
    warped = sum(r["time_scale"] > 1 + 1e-9 for r in rs)
    share = np.mean([r["warped_share"] for r in rs])
    mean_mm = np.mean([r["mean_mm"] for r in rs])
    mean_deg = np.mean([r["mean_deg"] for r in rs])
    return (
        f"tracked {tracked}/{n} ({100 * tracked / n:.1f} %), mean eps_P {mean_mm:.4f} mm, "
        f"mean rotation {mean_deg:.4f} deg, limits broken on {broken}, time warp on {warped} "
        f"(mean share of path time slowed {100 * share:.2f} %)"
    )


def bench_paths(robots, count, seed, jobs, out: dict, start: int = 0) -> None:
    print(f"[paths] {count - start} feasible paths per robot (from {start}), exact model, QP IK "
          f"vs today's ({_load()})")  # fmt: skip
    for robot in robots:
        t0 = time.perf_counter()
        rows = _run_paths(robot, count, seed, jobs, start=start)
        out.setdefault("paths", {})[robot] = rows
        print(f"  {robot} ({time.perf_counter() - t0:.0f} s):")
        print(f"    QP IK + start planning: {_summary(rows, 'qp')}")
        print(f"    today's IK            : {_summary(rows, 'old')}")
        rep = sum(r["qp"]["repaired"] for r in rows)
        print(
            f"    QP IK: repaired with self-motion on {rep} paths; planning median "
            f"{np.median([r['qp_seconds'] for r in rows]):.2f} s wall, "
            f"{np.median([r['qp_cpu'] for r in rows]):.2f} s CPU per path; distinct start "
            f"solutions min {min(r['qp']['distinct_starts'] for r in rows)}"
        )
        for fam in sorted({r["family"] for r in rows}):
            fr = [r for r in rows if r["family"] == fam]
            q = sum(r["qp"]["tracked"] for r in fr)
            o = sum(r["old"]["tracked"] for r in fr)
            worst_o = max(r["old"]["max_mm"] for r in fr)
            print(
                f"      {fam:18s} {len(fr):3d} paths: QP {q:3d} tracked (worst "
                f"{max(r['qp']['max_mm'] for r in fr):8.4f} mm), today's {o:3d} (worst "
                f"{worst_o:8.2f} mm)"
            )
        bad = [r for r in rows if not r["qp"]["tracked"]]
        for r in bad:
            q = r["qp"]
            print(
                f"      not tracked: {r['name']} {r['family']} {q['max_mm']:.4f} mm "
                f"{q['max_deg']:.4f} deg broken={q['broken']} time scale {q['time_scale']:.3f}"
            )


VARIANTS = {
    "posture everywhere (posture_start 0)": {"posture_start": 0.0},
    "no posture (minimum norm)": {"posture_gain": 0.0},
    "singularity gradient on (k_s 0.05)": {"singularity_gain": 0.05},
    "no curvature feed-forward": {"curvature": False},
}


def bench_variants(robots, count, seed, jobs, first, out: dict) -> None:
    """The defaults against alternatives, on the first ``first`` paths of each robot."""
    print(f"[variants] the QP IK's settings, first {first} paths, exact model ({_load()})")
    for robot in robots:
        for name, kw in VARIANTS.items():
            rows = _run_paths(robot, count, seed, jobs, variant=kw, first=first)
            out.setdefault("variants", {}).setdefault(robot, {})[name] = rows
            print(f"  {robot} {name:38s}: {_summary(rows, 'variant')}")


def _held_out_median_mm(model_dir: str) -> float:
    meta = json.loads((Path(model_dir) / "model.json").read_text())
    return float(meta["metrics"]["test_ground_truth"]["tip_error_mm"]["median"])


def bench_learned(models: dict, count, seed, jobs, out: dict, first=None) -> None:
    print(
        "[learned] the same paths, planned on the learned model, evaluated on ground truth "
        f"({'all' if first is None else f'the first {first}'} of them, {_load()})"
    )
    for robot, model_dir in models.items():
        rows = _run_paths(robot, count, seed, jobs, model_dir, first=first)
        out.setdefault("learned", {})[robot] = rows
        med = _held_out_median_mm(model_dir)
        mean = np.mean([r["learned"]["mean_mm"] for r in rows])
        print(
            f"  {robot}: mean eps_P {mean:.4f} mm vs 2 x held-out median {2 * med:.4f} mm "
            f"({'met' if mean <= 2 * med else 'NOT met'}); {_summary(rows, 'learned')}"
        )


def _timeit(fn, repeat):
    for _ in range(100):
        fn()
    wall, cpu = np.empty(repeat), np.empty(repeat)
    for i in range(repeat):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        fn()
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        wall[i], cpu[i] = (t1 - t0) * 1e-9, (c1 - c0) * 1e-9
    return wall, cpu


def _us(label, wc, target=""):
    wall, cpu = wc
    return (
        f"    {label:34s} median {np.median(wall) * 1e6:7.1f} us wall (p95 "
        f"{np.percentile(wall, 95) * 1e6:7.1f}), {np.median(cpu) * 1e6:7.1f} us CPU{target}"
    )


def _iiwa_learned(models):
    from kinlearn.model.folder import load_model

    if "iiwa14" not in models:
        raise SystemExit("--model iiwa14=DIR is needed for this part")
    return load_model(models["iiwa14"])


class _RPYOnly:
    """A model with the PoseModel protocol only (pose and RPY Jacobian), as a learned one."""

    def __init__(self, gt) -> None:
        self.gt = gt
        self.robot_identity = gt.robot_identity

    def pose(self, theta):
        return self.gt.pose(theta)

    def pose_and_jacobian(self, theta):
        return self.gt.pose_and_jacobian(theta)


def bench_step(models) -> None:
    import torch

    torch.set_num_threads(1)
    with open_robot("iiwa14") as h:
        d = h.robot.configure()
        gt = h.robot.ground_truth()
    # without --model: the exact model behind the RPY-only interface a learned model has
    model = _iiwa_learned(models) if "iiwa14" in models else _RPYOnly(gt)
    from kinlearn.execute.ik import length_scale
    from kinlearn.execute.ik_qp import QPTracker
    from kinlearn.execute.tasks import load_path

    path = load_path(shipped_paths()["iiwa14/infinity"]).task
    lim = JointLimits(d.lower, d.upper, d.velocity, d.acceleration, d.jerk)
    start = QPRegulator(model, lower=d.lower, upper=d.upper).solve(
        path.poses[:1], path.mask, d.home
    )
    tracker = QPTracker(model, limits=lim)
    th0 = start.theta[0]
    which = "learned" if "iiwa14" in models else "exact (RPY interface)"
    print(f"[step] IK step, {which} iiwa14 model, one thread ({_load()}):")
    print(_us("model pose + Jacobian", _timeit(lambda: model.pose_and_jacobian(th0), 3000)))
    from kinlearn.execute.ik_qp import _PathData, _Run

    data = _PathData(path, d.control_period)  # what a track precomputes once per path
    for forced in (False, True):
        # one IK step as a track runs it (_Run.advance: rows, posture, bounds, QP, bookkeeping)
        run = _Run(tracker.prepare(path.mask, data.h, length_scale(model, th0)), data, th0)
        run.stepper.solver.always_daqp = forced  # every step's QP through DAQP
        wall, cpu = np.empty(data.steps), np.empty(data.steps)
        for k in range(data.steps):
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            run.advance(k)
            c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
            wall[k], cpu[k] = (t1 - t0) * 1e-9, (c1 - c0) * 1e-9
        used = run.used
        what = "every QP by DAQP" if forced else f"as run (DAQP on {used} of {len(wall)})"
        print(_us(f"step along the path, {what}", (wall, cpu), "  (target <= 50 us)"))
    old = PathTracker(model, lower=d.lower, upper=d.upper)
    scale = length_scale(model, th0)
    D = np.asarray(data.desired)
    th = th0.copy()
    wall, cpu = np.empty(data.steps), np.empty(data.steps)
    for k in range(data.steps):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        th = old.step(th, D[k], D[k + 1], path.mask, data.h, scale=scale)[0]
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        wall[k], cpu[k] = (t1 - t0) * 1e-9, (c1 - c0) * 1e-9
    print(_us("today's step (DLS + clamping)", (wall, cpu)))


def bench_plan(models, count, seed) -> None:
    model = _iiwa_learned(models)
    from kinlearn.execute.tasks import load_path

    with open_robot("iiwa14") as h:
        d = h.robot.configure()
    lo, hi = (np.asarray(a, dtype=float) for a in model.training_range)
    box = JointLimits(
        np.maximum(d.lower, lo), np.minimum(d.upper, hi), d.velocity, d.acceleration, d.jerk
    )
    tasks = [("shipped infinity", load_path(shipped_paths()["iiwa14/infinity"]).task)]
    paths, _ = _paths("iiwa14", min(count, 8), seed)
    tasks += [(f"{p.name} {p.family} {p.duration:.1f} s", p.task()) for p in paths]
    print(f"[plan] 100-sample paths with the start search, learned iiwa14 model ({_load()}):")
    for name, task in tasks:
        t0, c0 = time.perf_counter(), time.process_time()
        plan = plan_path(model, task, limits=box, home=d.home, dt=d.control_period)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        s = plan.seconds
        print(
            f"    {name:40s} {wall:6.2f} s wall, {cpu:6.2f} s CPU (start search "
            f"{s['start_search']:.2f} s, tracking {s['tracking']:.2f} s, "
            f"{len(plan.candidates)} tracks)  (target <= 2 s)"
        )


def bench_regulation(models) -> None:
    from kinlearn.execute.ik import Regulator
    from kinlearn.execute.tasks import load_path

    task = load_path(shipped_paths()["iiwa14/regulation"]).task
    with open_robot("iiwa14") as h:
        d = h.robot.configure()
        gt = h.robot.ground_truth()
    cases = [("exact model", gt)]
    if "iiwa14" in models:
        cases.insert(0, ("learned model", _iiwa_learned(models)))
    print(f"[regulation] {task.targets.shape[0]} poses as one batch ({_load()}):")
    for label, model in cases:
        for name, reg in (
            ("QP + multi-start", QPRegulator),
            ("QP, LM fallback", "executor"),  # the executor's (ik_scheme "qp")
            ("today's", Regulator),
        ):
            times, cpus = [], []
            for _ in range(3):
                t0, c0 = time.perf_counter(), time.process_time()
                if reg == "executor":
                    sol = regulate(
                        model, task.targets, task.mask, d.home, box=(d.lower, d.upper),
                        limits=(d.lower, d.upper),
                    )  # fmt: skip
                else:
                    sol = solve_within(
                        model, task.targets, task.mask, d.home, box=(d.lower, d.upper),
                        limits=(d.lower, d.upper), regulator=reg,
                    )  # fmt: skip
                times.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            print(
                f"    {label:14s} {name:17s} median {np.median(times):.3f} s wall, "
                f"{np.median(cpus):.3f} s CPU (target <= 1 s), "
                f"{int(sol.converged.sum())} converged, residual median "
                f"{np.median(sol.position_error) * 1e3:.2e} mm"
                + (f", {sol.solver}" if sol.solver else "")
            )


def bench_solvers() -> None:
    import qpsolvers

    from kinlearn.execute.ik_qp import solve_box_qp

    rng = np.random.default_rng(0)
    with open_robot("iiwa14") as h:
        d = h.robot.configure()
        gt = h.robot.ground_truth()
    _, J = gt.pose_and_jacobian(d.home)
    A = J * np.array([1, 1, 1, 0.27, 0.27, 0.27])[:, None]
    H = A.T @ A + 1e-8 * np.eye(7)
    f = -A.T @ (rng.normal(0, 1e-3, 6))
    lo, hi = -np.full(7, 2e-3), np.full(7, 2e-3)
    x0 = solve_box_qp(H, f, lo, hi)
    print(f"[solvers] one step's QP (7 variables, box bounds, active) ({_load()}):")
    print(_us("DAQP direct API", _timeit(lambda: solve_box_qp(H, f, lo, hi), 3000)))
    for name in ("daqp", "proxqp", "quadprog"):
        if name not in qpsolvers.available_solvers:
            continue
        x = qpsolvers.solve_qp(H, f, lb=lo, ub=hi, solver=name)
        wc = _timeit(lambda n=name: qpsolvers.solve_qp(H, f, lb=lo, ub=hi, solver=n), 1000)
        print(_us(f"qpsolvers {name} (|dx| {np.max(np.abs(x - x0)):.1e})", wc))


def summarize_rows(path: str) -> None:
    """The ``paths`` summary of a ``BENCH_ROWS`` file (a run cut short)."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    for robot in sorted({r["robot"] for r in rows}):
        rs = sorted((r for r in rows if r["robot"] == robot and "qp" in r), key=lambda r: r["name"])
        if not rs:
            continue
        print(f"  {robot} ({len(rs)} paths: {rs[0]['name']} ... {rs[-1]['name']}):")
        print(f"    QP IK + start planning: {_summary(rs, 'qp')}")
        print(f"    today's IK            : {_summary(rs, 'old')}")
        for r in rs:
            if not r["qp"]["tracked"]:
                q = r["qp"]
                print(f"      not tracked: {r['name']} {r['family']} {q['max_mm']:.4f} mm "
                      f"{q['max_deg']:.4f} deg broken={q['broken']} time scale "
                      f"{q['time_scale']:.3f}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--robots", default="iiwa14,paper7dof")
    ap.add_argument("--model", action="append", default=[], help="ROBOT=MODEL_DIR")
    ap.add_argument("--parts", default="paths,learned,step,plan,regulation,solvers")
    ap.add_argument("--variants-first", type=int, default=48, help="paths per robot (variants)")
    ap.add_argument("--start", type=int, default=0, help="paths: skip the first START paths")
    ap.add_argument("--learned-first", type=int, help="paths per robot (learned; default all)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", help="write every path's figures here (JSON)")
    ap.add_argument("--summary", help="print the summary of a BENCH_ROWS file and stop")
    args = ap.parse_args()
    if args.summary:
        summarize_rows(args.summary)
        return
    parts = set(args.parts.split(","))
    robots = args.robots.split(",")
    models = dict(m.split("=", 1) for m in args.model)
    out: dict = {"load": os.getloadavg(), "count": args.count, "seed": args.seed}
    if "paths" in parts:
        bench_paths(robots, args.count, args.seed, args.jobs, out, args.start)
    if "executor" in parts:
        bench_executor(robots, args.count, args.seed, args.jobs, out)
    if "variants" in parts:
        bench_variants(robots, args.count, args.seed, args.jobs, args.variants_first, out)
    if "learned" in parts and models:
        bench_learned(models, args.count, args.seed, args.jobs, out, args.learned_first)
    if "step" in parts:
        bench_step(models)
    if "plan" in parts and models:
        bench_plan(models, args.count, args.seed)
    if "regulation" in parts:
        bench_regulation(models)
    if "solvers" in parts:
        bench_solvers()
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
