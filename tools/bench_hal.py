"""Benchmark: simulated ``read()`` + ``write()`` cycle rate per backend (target ≥ 20 kHz iiwa14).

Also times the pose sensor read and the ground-truth FK / Jacobian per configuration.
Run: ``.venv/bin/python tools/bench_hal.py [--cycles 20000]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from kinlearn.hal.registry import open_robot


def bench_robot(name: str, cycles: int) -> None:
    handle = open_robot(name)
    robot, sensor = handle.robot, handle.sensor
    with robot:
        robot.activate()
        sensor.configure()
        d = robot.description
        # A slow sine about the held pose, within the per-period step limit.
        start = robot.last_command
        amp = np.minimum(0.2, 0.9 * (d.upper - d.lower) / 4)
        omega = 0.5 * np.min(d.velocity / amp)
        t = np.arange(cycles + 200)[:, None] * d.control_period
        targets = np.clip(start + amp * np.sin(omega * t), d.lower, d.upper)
        for q in targets[:200]:  # warm-up
            robot.read()
            robot.write(q)
        t0 = time.perf_counter()
        for q in targets[200:]:
            robot.read()
            robot.write(q)
        dt = time.perf_counter() - t0
        t0 = time.perf_counter()
        n_pose = max(cycles // 10, 100)
        for k in range(n_pose):
            robot.write(targets[-1 - k % 2])  # move so the tip is recomputed each time
            sensor.read()
        dt_pose = time.perf_counter() - t0
    gt = robot.ground_truth()
    Q = np.random.default_rng(0).uniform(d.lower, d.upper, size=(2000, d.dof))
    t0 = time.perf_counter()
    gt.fk(Q)
    dt_fk = time.perf_counter() - t0
    t0 = time.perf_counter()
    gt.geometric_jacobian(Q)
    dt_j = time.perf_counter() - t0
    extra = ""
    if hasattr(gt, "in_collision"):
        t0 = time.perf_counter()
        gt.in_collision(Q)
        extra = f", in_collision {(time.perf_counter() - t0) / len(Q) * 1e6:5.1f} us"
    print(
        f"{name:<10} {robot.__class__.__name__:<10} read+write {cycles / dt / 1e3:7.1f} kHz"
        f" ({dt / cycles * 1e6:5.1f} us/cycle) | write+pose read {dt_pose / n_pose * 1e6:6.1f} us"
        f" | ground truth fk {dt_fk / len(Q) * 1e6:5.1f} us, jacobian {dt_j / len(Q) * 1e6:5.1f} us"
        f"{extra} per config (batch 2000)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=50000)
    parser.add_argument("--robots", default="iiwa14,paper7dof,soft3cc")
    args = parser.parse_args()
    for name in args.robots.split(","):
        bench_robot(name, args.cycles)


if __name__ == "__main__":
    main()
