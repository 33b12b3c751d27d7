"""Inspection sub-commands: ``kinlearn robots``, ``kinlearn pose``, ``kinlearn render``.

``pose --robot`` and ``render`` need a simulated backend: they read the simulator's ground
truth (``kinlearn.hal.ground_truth_of``). ``pose --model DIR`` prints a learned model's pose
instead, with its predicted uncertainty (an ensemble: σ and the 95 % bound of the tip and
rotation error) and whether the configuration lies in the model's training range.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from kinlearn.errors import InputError, KinlearnError

# Headless rendering: MuJoCo picks its GL backend when it is first imported, and its
# default (GLFW) needs a display.
if sys.platform.startswith("linux") and not (
    os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
):
    os.environ.setdefault("MUJOCO_GL", "egl")


MIN_PIXELS, MAX_PIXELS = 16, 4096


def register(sub) -> None:
    p = sub.add_parser("robots", help="list the shipped robots and the registered backends")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_robots)

    p = sub.add_parser(
        "pose", help="tip pose of a simulated robot (ground truth) or of a learned model"
    )
    p.add_argument("--robot", help="shipped robot name or robot config .yaml")
    p.add_argument("--model", help="model folder: its pose and predicted uncertainty")
    p.add_argument(
        "--q",
        default="home",
        help="comma-separated control values in the robot's units, or 'home' (default)",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_pose)

    p = sub.add_parser("render", help="draw a simulated robot to a PNG (MUJOCO_GL=egl headless)")
    p.add_argument("--robot", required=True, help="shipped robot name or robot config .yaml")
    p.add_argument("--pose", default="home", help="'home' or comma-separated control values")
    p.add_argument("-o", "--output", required=True, help="PNG file to write")
    p.add_argument("--width", type=int, default=640, help=f"pixels, {MIN_PIXELS}..{MAX_PIXELS}")
    p.add_argument("--height", type=int, default=480, help=f"pixels, {MIN_PIXELS}..{MAX_PIXELS}")
    p.set_defaults(func=cmd_render)


# -- robots ---------------------------------------------------------------------------
def cmd_robots(args) -> int:
    from kinlearn.hal.registry import BACKEND_SUMMARY, BACKENDS, load_robot_config, shipped_robots

    robots = []
    for name, path in shipped_robots().items():
        entry = {"name": name, "file": str(path)}
        try:
            config = load_robot_config(path)
        except (KinlearnError, ImportError) as err:  # e.g. a driver backend not installed
            entry.update(backend=None, dof=None, summary=f"(unavailable: {err})")
        else:
            entry.update(backend=config.backend, dof=len(config.controls), summary=config.summary)
        robots.append(entry)
    backends = [{"name": b, "summary": BACKEND_SUMMARY.get(b, "")} for b in BACKENDS]
    if args.json:
        print(json.dumps({"robots": robots, "backends": backends}, indent=2))
        return 0
    print("Robots (use the name with --robot, or give a robot config .yaml):")
    width = max((len(r["name"]) for r in robots), default=4)
    for r in robots:
        backend = r["backend"] or "-"
        dof = "-" if r["dof"] is None else f"{r['dof']} dof"
        print(f"  {r['name']:<{width}}  {backend:<18} {dof:<6}  {r['summary']}")
    print("Backends (backend: in a robot config):")
    width = max(len(b["name"]) for b in backends)
    for b in backends:
        print(f"  {b['name']:<{width}}  {b['summary']}")
    return 0


# -- pose / render ----------------------------------------------------------------------
def _open_simulated(name: str):
    from kinlearn.hal.registry import build_robot, is_simulated, load_robot_config

    config = load_robot_config(name)
    # Checked on the class: building a driver client could already open its link.
    if not is_simulated(config):
        raise InputError(
            f"robot {config.name!r} uses backend {config.backend!r}, which has no ground truth: "
            "pose and render need a simulated backend",
            file=config.source,
            field="backend",
        )
    return config, build_robot(config)


def parse_controls(text: str, description, *, option: str) -> np.ndarray:
    """``'home'`` or comma-separated values → a configuration within the limits."""
    if text.strip().lower() == "home":
        return description.home.copy()
    try:
        q = np.array([float(v) for v in text.replace(" ", "").split(",") if v != ""])
    except ValueError:
        raise InputError(
            f"expected comma-separated numbers or 'home', got {text!r}", field=option
        ) from None
    if q.shape != (description.dof,):
        raise InputError(
            f"expected {description.dof} values ({', '.join(description.control_names)}), "
            f"got {q.size}",
            field=option,
        )
    if not np.all(np.isfinite(q)):
        raise InputError("values must be finite", field=option)
    bad = np.flatnonzero((q < description.lower - 1e-9) | (q > description.upper + 1e-9))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"{description.control_names[i]} = {q[i]:g} outside "
            f"[{description.lower[i]:.6g}, {description.upper[i]:.6g}] {description.units[i]}",
            field=option,
        )
    return q


def cmd_model_pose(args) -> int:
    from kinlearn.geometry.rotations import RPY_CONVENTION
    from kinlearn.hal.registry import load_robot_config
    from kinlearn.model.ensemble import K95, has_uncertainty
    from kinlearn.model.folder import load_model

    model = load_model(args.model)
    config = load_robot_config(args.robot or model.robot_identity["name"])
    description = config.robot_description()
    q = parse_controls(args.q, description, option="--q")
    pose = model.pose(q)
    lo, hi = model.training_range
    outside = [
        n
        for n, v, a, b in zip(description.control_names, q, lo, hi, strict=True)
        if not a <= v <= b
    ]
    out = {
        "model": str(args.model),
        "controls": dict(zip(description.control_names, q.tolist(), strict=True)),
        "position": pose[:3].tolist(),
        "position_units": "m",
        "rpy": pose[3:].tolist(),
        "rpy_units": "rad",
        "rpy_convention": f"{RPY_CONVENTION}: R = Rz(yaw) Ry(pitch) Rx(roll)",
        "outside_training_range": outside,
    }
    if has_uncertainty(model):
        u = model.uncertainty(q)
        out["uncertainty"] = {
            "tip_sigma_mm": float(u.tip[0] * 1e3),
            "angle_sigma_deg": float(math.degrees(u.angle[0])),
            "tip_bound_95_mm": float(u.tip_bound_mm[0]),
            "angle_bound_95_deg": float(u.angle_bound_deg[0]),
            "calibrated": u.calibrated,
            "meaning": f"Maxwell scale sigma per axis: |error| <= {K95:.3f} sigma with 95 %",
        }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    kind = f"ensemble of {model.size}" if has_uncertainty(model) else "single model"
    print(f"model     {args.model} ({kind}, robot {config.name})")
    print("q         " + ", ".join(f"{v:.6g}" for v in q))
    print("position  " + "  ".join(f"{v: .6f}" for v in pose[:3]) + "   m")
    print(
        "rpy       "
        + "  ".join(f"{v: .6f}" for v in pose[3:])
        + "   rad  ("
        + ", ".join(f"{math.degrees(v):.3f}" for v in pose[3:])
        + " deg)"
    )
    if "uncertainty" in out:
        u = out["uncertainty"]
        print(
            f"σ         tip {u['tip_sigma_mm']:.4g} mm, angle {u['angle_sigma_deg']:.4g} deg per "
            f"axis; 95 % bound {u['tip_bound_95_mm']:.4g} mm, {u['angle_bound_95_deg']:.4g} deg"
            + ("" if u["calibrated"] else " (uncalibrated)")
        )
    else:
        print("σ         none (not an ensemble: refit with the default settings)")
    if outside:
        print("warning   outside the training range: " + ", ".join(outside))
    return 0


def cmd_pose(args) -> int:
    from kinlearn.geometry.rotations import RPY_CONVENTION, rpy_from_matrix
    from kinlearn.hal.ground_truth import ground_truth_of

    if args.model:
        return cmd_model_pose(args)
    if not args.robot:
        raise InputError(
            "give --robot (ground truth) or --model (a learned model)", field="--robot"
        )
    config, robot = _open_simulated(args.robot)
    description = config.robot_description()
    q = parse_controls(args.q, description, option="--q")
    P, R = ground_truth_of(robot).fk(q[None])
    position, rotation = P[0], R[0]
    rpy = rpy_from_matrix(rotation)
    if args.json:
        out = {
            "robot": config.name,
            "controls": dict(zip(description.control_names, q.tolist(), strict=True)),
            "position": position.tolist(),
            "position_units": "m",
            "rpy": rpy.tolist(),
            "rpy_units": "rad",
            "rpy_convention": f"{RPY_CONVENTION}: R = Rz(yaw) Ry(pitch) Rx(roll)",
            "rotation": rotation.tolist(),
        }
        print(json.dumps(out, indent=2))
        return 0
    print(f"robot     {config.name} (ground truth, {config.backend})")
    print("q         " + ", ".join(f"{v:.6g}" for v in q))
    print("position  " + "  ".join(f"{v: .6f}" for v in position) + "   m")
    print(
        "rpy       "
        + "  ".join(f"{v: .6f}" for v in rpy)
        + "   rad  ("
        + ", ".join(f"{math.degrees(v):.3f}" for v in rpy)
        + " deg; R = Rz(yaw) Ry(pitch) Rx(roll))"
    )
    print(
        "rotation  " + "\n          ".join("  ".join(f"{v: .6f}" for v in row) for row in rotation)
    )
    return 0


def cmd_render(args) -> int:
    for option, value in (("--width", args.width), ("--height", args.height)):
        if not MIN_PIXELS <= value <= MAX_PIXELS:
            raise InputError(f"{value}: must be {MIN_PIXELS}..{MAX_PIXELS} pixels", field=option)
    config, robot = _open_simulated(args.robot)
    if not hasattr(robot, "render_frame"):
        raise InputError(
            f"backend {config.backend!r} cannot render", file=config.source, field="backend"
        )
    q = parse_controls(args.pose, config.robot_description(), option="--pose")
    out = Path(args.output)
    if out.suffix.lower() != ".png":
        raise InputError("output must be a .png file", field="--output")
    if not out.parent.is_dir():
        raise InputError(f"folder {out.parent} does not exist", field="--output")
    image = robot.render_frame(q, width=args.width, height=args.height)
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import image as mpimg

    mpimg.imsave(out, image)
    print(f"wrote {out} ({image.shape[1]}x{image.shape[0]})", file=sys.stderr)
    return 0
