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


def softtendon_files(*, seed: int = 0, fraction: float = 0.8) -> None:
    """softtendon (a continuum robot, position only, in the tracker's frame): a regulation
    set of 30 settled tip positions of random commands inside 80 % of the feasible set, and
    a closed path in x, y and z: the settled tip along a smooth loop of commands (both bends
    turning, section 2 twice as fast), so both are reachable by construction."""
    robot = "softtendon"
    cfg = load_robot_config(robot)
    with open_robot(cfg) as handle:
        d = handle.robot.configure()
        gt = handle.robot.ground_truth()
        fs = d.feasible
        inner = fs.shrunk(1.0 - fraction)
        rng = np.random.default_rng(seed)
        theta = np.array([inner.draw(rng, d.lower, d.upper) for _ in range(30)])
        P = gt.fk(theta)[0]
        header = f"""
# Regulation on softtendon: 30 settled tip positions (x, y, z, in the tracker's frame, m),
# each reached from home by IK on the model, then executed one after the other, held
# `settle` s each (longer than the robot's settle time, so the pose at the end is settled).
# Made by tools/make_example_paths.py (seed {seed}): the ground truth's settled tip at random
# commands inside {fraction:.0%} of the feasible set (reachable by construction).
"""
        content = {
            "robot": robot,
            "description": "regulation: 30 settled tip positions (x, y, z)",
            "frame": "tracker",
            "controlled": ["x", "y", "z"],
            "tolerance": {"position": 0.002, "angle_deg": 90.0},
            "regulation": {
                "settle": 1.0,
                "on_unreachable": "run",
                "targets": [{"position": [round(float(v), 6) for v in p]} for p in P],
            },
        }
        write(robot, "regulation", content, header)
        # the loop: bends b1 = 0.45 (cos, sin)(2πs), b2 = 0.35 (cos, sin)(4πs + 1), common
        # modes in the middle of their bands; s from 0 to 1 over the path
        s = np.linspace(0.0, 1.0, 81)
        c = fs.config
        u = np.zeros((len(s), d.dof))
        names = list(d.control_names)
        bends = [
            0.45 * np.stack([np.cos(2 * np.pi * s), np.sin(2 * np.pi * s)], axis=1),
            0.35 * np.stack([np.cos(4 * np.pi * s + 1), np.sin(4 * np.pi * s + 1)], axis=1),
        ]
        total = np.zeros_like(bends[0])
        for sec, b in zip(c.sections, bends, strict=True):
            total = total + b
            mid = 0.5 * sum(sec.common_mode)
            for name, beta in zip(sec.controls, np.radians(sec.tendon_angles_deg), strict=True):
                e = np.array([np.cos(beta), np.sin(beta)])
                u[:, names.index(name)] = c.tendon_radius * total @ e + mid / 3
        assert np.all(fs.contains(u)), "the loop leaves the feasible set"
        P = gt.fk(u)[0]
        duration = 40.0
        header = """
# A closed path in x, y and z on softtendon (position only, in the tracker's frame, m): the
# settled tip along a smooth loop of tendon commands (section 1 bends 0.45 rad turning
# once, section 2 0.35 rad turning twice), 81 waypoints over 40 s (slow: the tip moves about
# 10 mm/s, so its dynamic lag stays small). Made by tools/make_example_paths.py from the
# ground truth's settled poses (reachable by construction).
"""
        content = {
            "robot": robot,
            "description": "closed loop in x, y, z (settled tip along a loop of commands)",
            "frame": "tracker",
            "controlled": ["x", "y", "z"],
            "tolerance": {"position": 0.002, "angle_deg": 90.0},
            "path": {
                "waypoints": [
                    {
                        "t": round(float(t * duration), 6),
                        "position": [round(float(v), 6) for v in p],
                    }
                    for t, p in zip(s, P, strict=True)
                ],
            },
        }
        write(robot, "loop", content, header)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--robots", nargs="*", default=["iiwa14", "paper7dof", "soft3cc", "softtendon"]
    )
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

    if "softtendon" in args.robots:
        softtendon_files()


if __name__ == "__main__":
    main()
