"""Write the shipped regulation path files ``robots/<robot>/paths/regulation.yaml``
(run: ``python tools/make_example_paths.py``).

Path files are plain text; this script only exists so the regulation targets
(100 random reachable poses, as in the paper) are reproducible. Each target is
the simulator's ground-truth tip pose at a random configuration (seeded) within
``fraction`` of each joint range, kept only if IK on the *exact* model from home
reaches it, so that the regulation task measures the learned model and not IK
local minima. Ground truth is used here to write a task file, never by the IK.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import yaml

from kinlearn.execute.ik import Regulator
from kinlearn.execute.tasks import COMPONENTS
from kinlearn.hal.registry import load_robot_config, open_robot

ROBOTS = Path(__file__).resolve().parent.parent / "robots"


def regulation_targets(robot: str, *, count: int, controlled, seed: int, fraction: float):
    cfg = load_robot_config(robot)
    with open_robot(cfg) as handle:
        d = handle.robot.configure()
        gt = handle.robot.ground_truth()
        rng = np.random.default_rng(seed)
        mid, half = (d.upper + d.lower) / 2, (d.upper - d.lower) / 2 * fraction
        mask = np.array([c in controlled for c in COMPONENTS])
        reg = Regulator(gt, lower=d.lower, upper=d.upper)
        kept = []
        while len(kept) < count:
            theta = rng.uniform(mid - half, mid + half, size=(4 * count, d.dof))
            poses = gt.pose(theta)
            sol = reg.solve(poses, mask, d.home)
            ok = (sol.position_error < 1e-4) & (sol.angle_error < 1e-3)
            kept.extend(poses[ok].tolist())
        return np.array(kept[:count])


def write(robot: str, task: str, content: dict, header: str) -> None:
    text = yaml.safe_dump(content, sort_keys=False, default_flow_style=None, width=100)
    file = ROBOTS / robot / "paths" / f"{task}.yaml"
    file.parent.mkdir(exist_ok=True)
    file.write_text(header.strip() + "\n" + text)
    print("wrote", file)


def regulation_file(robot: str, controlled, *, seed: int, fraction: float, tol):
    targets = regulation_targets(
        robot, count=100, controlled=controlled, seed=seed, fraction=fraction
    )
    angles = any(c in controlled for c in ("roll", "pitch", "yaw"))
    entries = []
    for t in targets:
        e = {"position": [round(float(v), 6) for v in t[:3]]}
        if angles:
            e["rpy"] = [round(float(v), 6) for v in t[3:]]
        entries.append(e)
    header = f"""
# Regulation task on {robot}: 100 random reachable poses, each reached from home by IK on
# the model (the paper's eq. 1), then executed one after the other, held `settle` s each.
# Made by tools/make_example_paths.py (seed {seed}, {fraction:.0%} of each joint range):
# ground-truth tip poses of random configurations that IK on the exact model reaches.
# on_unreachable: run -- a target the IK on the learned model misses is still executed
# (its best solution) and counted, as in the paper; `error` would refuse the file.
"""
    content = {
        "robot": robot,
        "description": f"regulation: 100 random reachable poses ({', '.join(controlled)})",
        "controlled": list(controlled),
        "tolerance": tol,
        "regulation": {"settle": 0.2, "on_unreachable": "run", "targets": entries},
    }
    write(robot, "regulation", content, header)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", nargs="*", default=["iiwa14", "paper7dof", "soft3cc"])
    args = parser.parse_args()
    full = list(COMPONENTS)
    if "iiwa14" in args.robots:
        regulation_file(
            "iiwa14",
            full,
            seed=0,
            fraction=0.7,
            tol={"position": 0.01, "angle_deg": 5.0},
        )
    if "paper7dof" in args.robots:
        regulation_file(
            "paper7dof",
            full,
            seed=0,
            fraction=0.7,
            tol={"position": 0.01, "angle_deg": 5.0},
        )
    if "soft3cc" in args.robots:
        regulation_file(
            "soft3cc",
            ["x", "y", "z"],
            seed=0,
            fraction=0.8,
            tol={"position": 0.001, "angle_deg": 5.0},
        )


if __name__ == "__main__":
    main()
