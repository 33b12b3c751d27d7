"""Benchmarks of the learned IK and the executor (prints figures; asserts nothing).

    python tools/bench_ik.py [--model models/iiwa14-augnet] [--soft-model DIR]
                             [--parts step,regulation,schemes]

1. The IK step (pose + Jacobian + damped least squares + joint-limit step), one
   sample, on the learned model: median µs (target ≤ 50 µs), at one configuration (the
   start of the infinity path) and over every step of tracking that path. Without
   ``--model`` a model of the default preset's architecture is trained for one epoch on a
   small dataset: the timing depends on the architecture only, not on the weights.
   Wall time (perf_counter) and this thread's CPU time are both printed, with the load
   average: on a shared machine the wall figure includes time lost to other processes.
2. The 100-pose regulation batch (robots/iiwa14/paths/regulation.yaml) solved as one
   batch from home: wall time (target ≤ 1 s), on the learned model and on the
   exact model.
3. The paper's scheme (K = 0) against feedback on the model's own pose (default K)
   on the same tasks, executed on the simulator: mean ε_P, ε_RPY, geodesic angle,
   with the exact model (the IK's own error) and with the learned model (if given).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from kinlearn.errors import ConfigError
from kinlearn.execute.executor import ExecuteSettings, Executor
from kinlearn.execute.ik import IKSettings, PathTracker, Regulator, damped_pinv_solve, length_scale
from kinlearn.execute.tasks import load_path, parse_path
from kinlearn.hal.registry import load_robot_config, open_robot, shipped_paths

ROOT = Path(__file__).resolve().parent.parent
PATHS = shipped_paths()


def _timeit(fn, *, repeat: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall and thread-CPU seconds of ``repeat`` calls (after a warm-up)."""
    for _ in range(200):
        fn()
    wall, cpu = np.empty(repeat), np.empty(repeat)
    for i in range(repeat):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        fn()
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        wall[i], cpu[i] = (t1 - t0) * 1e-9, (c1 - c0) * 1e-9
    return wall, cpu


def _load() -> str:
    return "load avg {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def _us(label: str, times: tuple[np.ndarray, np.ndarray], target: str = "") -> str:
    wall, cpu = times
    return (
        f"    {label:20s} median {np.median(wall) * 1e6:6.1f} us wall"
        f" (p95 {np.percentile(wall, 95) * 1e6:6.1f}), {np.median(cpu) * 1e6:6.1f} us CPU{target}"
    )


def _quick_model(robot: str):
    import torch

    from kinlearn.collect.collector import collect
    from kinlearn.train.fitting import fit
    from kinlearn.train.settings import PRESETS

    torch.set_num_threads(2)
    tmp = Path(tempfile.mkdtemp(prefix="bench_ik_"))
    ds = collect(load_robot_config(robot), tmp / "data", motions=3, samples_per_motion=120, seed=0)
    settings = dataclasses.replace(PRESETS["default"], epochs=1)
    return fit(ds.training_set(), method="augnet", settings=settings, seed=0).model


def bench_step(model, label: str, repeat: int) -> None:
    with open_robot("iiwa14") as h:
        d = h.robot.configure()
    path = load_path(PATHS["iiwa14/infinity"]).task
    tracker = PathTracker(model, lower=d.lower, upper=d.upper)
    theta = (
        Regulator(model, lower=d.lower, upper=d.upper)
        .solve(path.poses[:1], path.mask, d.home)
        .theta[0]
    )
    p0, p1 = path.pose_at(np.array([1.0, 1.005]))
    mask = path.mask
    scale = length_scale(model, theta)
    t_pj = _timeit(lambda: model.pose_and_jacobian(theta), repeat=repeat)
    _, J = model.pose_and_jacobian(theta)
    e = np.full(6, 1e-3)
    t_dls = _timeit(lambda: damped_pinv_solve(J, e, IKSettings(), scale=scale), repeat=repeat)
    t_step = _timeit(lambda: tracker.step(theta, p0, p1, mask, 0.005, scale=scale), repeat=repeat)
    print(f"[1] IK step, one sample, {label} ({_load()}):")
    print(_us("pose + Jacobian", t_pj))
    print(_us("damped LS solve", t_dls))
    print(_us("whole IK step", t_step, "  (target <= 50 us)"))
    # every step of tracking the infinity path at 1 kHz (the configurations a run meets)
    dt = 1e-3
    times = np.arange(0.0, path.duration + 1e-12, dt)
    desired = path.pose_at(times)
    th = theta.copy()
    wall, cpu = np.empty(times.size - 1), np.empty(times.size - 1)
    for k in range(times.size - 1):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        th = tracker.step(th, desired[k], desired[k + 1], mask, dt, scale=scale)[0]
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        wall[k], cpu[k] = (t1 - t0) * 1e-9, (c1 - c0) * 1e-9
    print(_us(f"along path ({wall.size})", (wall, cpu), "  (target <= 50 us)"))


def bench_regulation(model, label: str, repeat: int = 5) -> None:
    with open_robot("iiwa14") as h:
        d = h.robot.configure()
    task = load_path(PATHS["iiwa14/regulation"]).task
    reg = Regulator(model, lower=d.lower, upper=d.upper)
    times, sol = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        sol = reg.solve(task.targets, task.mask, d.home)
        times.append(time.perf_counter() - t0)
    print(
        f"[2] regulation, {task.targets.shape[0]} poses as one batch, {label} ({_load()}): median "
        f"{np.median(times):.3f} s over {repeat} (target <= 1 s), {sol.iterations} iterations, "
        f"{int(sol.converged.sum())} converged, model-space residual median "
        f"{np.median(sol.position_error) * 1e3:.4f} mm"
    )


def _run(model, robot: str, file: Path, gain: float, ik_period=None, ik_range="trained") -> dict:
    settings = ExecuteSettings(
        ik=dataclasses.replace(IKSettings(), gain=gain),
        ik_scheme="dls",  # this bench measures the DLS IK; bench_ik_paths.py compares the QP
        allow_extrapolation=True,
        ik_period=ik_period,
        ik_range=ik_range,
    )
    spec = load_path(file)
    if ik_period is not None:  # the paper's coarse step drifts: measure it, do not refuse
        content = dict(spec.content, tolerance={"position": 1.0, "angle_deg": 180.0})
        spec = parse_path(content, file=file)
    with open_robot(robot) as h:
        ex = Executor(h, model, settings=settings)
        ex.connect()
        plan = ex.plan(spec)
        rec = ex.run(plan)
        return ex.evaluate(plan, rec)


def _fmt(ev: dict) -> str:
    parts = [f"eps_P {ev['eps_p_mm']['mean']:9.4f} mm" if "eps_p_mm" in ev else ""]
    if "eps_rpy" in ev:
        parts.append(f"eps_RPY {ev['eps_rpy']['mean']:9.2e}")
    if "geodesic_deg" in ev:
        parts.append(f"geodesic {ev['geodesic_deg']['mean']:8.4f} deg")
    return ", ".join(p for p in parts if p)


def bench_schemes(models: dict, tasks: list[tuple[str, str]]) -> None:
    print(
        "[3] K = 0 (the paper) vs feedback on the model's own pose, "
        "executed on the simulator (means):"
    )
    for robot, name in tasks:
        file = PATHS[name]
        task = load_path(file).task
        variants = [(0.0, None, "K =   0"), (IKSettings.gain, None, f"K = {IKSettings.gain:g}")]
        if hasattr(task, "times"):  # the paper's step: one IK step per path sample
            dt = float(task.times[1] - task.times[0])
            variants.insert(1, (0.0, dt, f"K =   0, IK step {dt * 1e3:.0f} ms (paper)"))
        for label, model in models.get(robot, {}).items():
            for gain, ik_period, what in variants:
                try:
                    line = _fmt(_run(model, robot, file, gain, ik_period))
                except ConfigError as err:
                    # Unreachable inside the training range (the executor's default): the
                    # schemes are still compared, with the IK free to use the whole limits.
                    try:
                        ev = _run(model, robot, file, gain, ik_period, ik_range="limits")
                        line = _fmt(ev) + " (IK over the whole limits: " + err.message + ")"
                    except Exception as err2:  # a task a poor model cannot do is a result too
                        line = f"refused: {err2}"
                except Exception as err:
                    line = f"refused: {err}"
                print(f"    {name:26s} {label:8s} {what:30s}: {line}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", help="a learned iiwa14 model folder")
    ap.add_argument("--paper7dof-model", help="a learned paper7dof model folder")
    ap.add_argument("--soft-model", help="a learned soft3cc model folder")
    ap.add_argument("--repeat", type=int, default=5000)
    ap.add_argument("--parts", default="step,regulation,schemes", help="comma-separated")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    from kinlearn.model.folder import load_model

    with open_robot("iiwa14") as h:
        gt = h.robot.ground_truth()
    if args.model:
        learned, label = load_model(args.model), f"learned model {args.model}"
    else:
        learned, label = _quick_model("iiwa14"), "default-preset architecture (1-epoch weights)"
    if "step" in parts:
        bench_step(learned, label, args.repeat)
        bench_step(gt, "exact model (MuJoCo ground truth)", args.repeat)
    if "regulation" in parts:
        bench_regulation(learned, label)
        bench_regulation(gt, "exact model")
    if "schemes" not in parts:
        return
    models: dict = {"iiwa14": {"exact": gt}}
    if args.model:
        models["iiwa14"]["learned"] = learned
    with open_robot("paper7dof") as h:
        models["paper7dof"] = {"exact": h.robot.ground_truth()}
    if args.paper7dof_model:
        models["paper7dof"]["learned"] = load_model(args.paper7dof_model)
    tasks = [
        ("iiwa14", "iiwa14/infinity"),
        ("iiwa14", "iiwa14/square"),
        ("iiwa14", "iiwa14/regulation"),
        ("paper7dof", "paper7dof/infinity"),
        ("paper7dof", "paper7dof/regulation"),
    ]
    try:
        with open_robot("soft3cc") as h:
            models["soft3cc"] = {"exact": h.robot.ground_truth()}
        if args.soft_model:
            models["soft3cc"]["learned"] = load_model(args.soft_model)
        tasks += [("soft3cc", "soft3cc/infinity"), ("soft3cc", "soft3cc/regulation")]
    except Exception as err:
        print(f"    (soft3cc skipped: {err})")
    bench_schemes(models, tasks)


if __name__ == "__main__":
    main()
