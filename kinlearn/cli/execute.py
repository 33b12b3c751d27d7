"""``kinlearn execute PATH.yaml --model DIR``: learned IK, Ruckig smoothing, open-loop run.

Exit codes: 0 done; 2 bad path file, model or robot (nothing moved); 1 a failure
while running (link lost, IK diverged; the partial run is saved); 130 Ctrl-C
(after a controlled stop; the partial run is saved).

The IK searches the model's training range (within the limits); with
``--ik-range limits`` it may use the whole joint range, and joint solutions
outside the training range are then listed before anything moves and refused
(exit 2) unless ``--allow-extrapolation`` is given; with ``--dry-run`` they are
listed and nothing is refused or moved.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import sys
from pathlib import Path

from kinlearn import __version__
from kinlearn.errors import ConfigError
from kinlearn.execute.executor import ExecuteSettings, Executor
from kinlearn.execute.ik import IKSettings
from kinlearn.execute.plots import plot_run, render_frames
from kinlearn.execute.run_folder import write_run_folder
from kinlearn.execute.tasks import check_robot, load_path


def register(sub) -> None:
    p = sub.add_parser(
        "execute",
        help="track a path.yaml with IK on a learned model, open loop, and report the error",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("path", help="path.yaml (shipped ones: robots/<name>/paths/)")
    p.add_argument("--model", required=True, help="model folder from `kinlearn fit`")
    p.add_argument("--robot", help="robot name or config file (default: the model's robot)")
    p.add_argument(
        "--gain",
        type=float,
        default=IKSettings.gain,
        help=f"IK feedback gain K on the model's own pose error, 1/s (0 = the paper's "
        f"scheme; default {IKSettings.gain:g})",
    )
    p.add_argument("--dry-run", action="store_true", help="plan and check only; nothing moves")
    p.add_argument(
        "--allow-extrapolation",
        action="store_true",
        help="run even if the joint solution leaves the model's training range",
    )
    p.add_argument(
        "--ik-range",
        choices=("trained", "limits"),
        default=ExecuteSettings.ik_range,
        help="joint range the IK searches: the model's training range within the limits "
        "(default) or the whole limits (then --allow-extrapolation may be needed)",
    )
    p.add_argument("--plot", action="store_true", help="write path.png and error.png")
    p.add_argument("--render", action="store_true", help="write a few MuJoCo frames")
    p.add_argument("-o", "--output", help="run folder (default runs/<path>-<UTC time>)")
    p.set_defaults(func=run)


def _load_model(folder: str):
    from kinlearn.model.folder import load_model

    return load_model(folder)


def _resolve_robot(args, model):
    from kinlearn.hal.registry import load_robot_config

    name = args.robot or model.robot_identity.get("name")
    if not name:
        raise ConfigError("the model names no robot; give --robot", file=args.model)
    return load_robot_config(name)


def run(args) -> int:
    from kinlearn.hal.registry import open_robot

    if args.gain < 0 or args.gain != args.gain:
        raise ConfigError("must be >= 0", field="--gain")
    spec = load_path(args.path)
    model = _load_model(args.model)
    config = _resolve_robot(args, model)
    check_robot(spec, config.name)
    settings = ExecuteSettings(
        ik=dataclasses.replace(IKSettings(), gain=args.gain),
        allow_extrapolation=args.allow_extrapolation or args.dry_run,
        ik_range=args.ik_range,
    )
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    out = Path(args.output or f"runs/{Path(args.path).stem}-{stamp}")
    resolved = {
        "kinlearn": __version__,
        "path_file": str(Path(args.path).resolve()),
        "path": spec.content,
        "model": str(Path(args.model).resolve()),
        "model_identity": model.robot_identity,
        "robot": config.to_dict(),
        "robot_file": str(config.source),
        "settings": {
            "ik": dataclasses.asdict(settings.ik),
            "dry_run": args.dry_run,
            "allow_extrapolation": args.allow_extrapolation,
            "ik_range": args.ik_range,
        },
    }
    with open_robot(config) as handle:
        executor = Executor(handle, model, settings=settings)
        executor.connect()
        plan = executor.plan(spec)
        _print_plan(plan)
        if args.dry_run:
            write_run_folder(out, resolved_config=resolved, plan=plan, record=None, evaluation=None)
            if args.plot:
                plot_run(out, plan, None)
            print(f"dry run: nothing moved; plan written to {out}")
            return 0
        record = executor.run(plan)
        evaluation = executor.evaluate(plan, record)
        write_run_folder(
            out, resolved_config=resolved, plan=plan, record=record, evaluation=evaluation
        )
        if args.plot:
            plot_run(out, plan, evaluation)
        if args.render:
            frames = render_frames(out, handle.robot, record.commanded)
            if not frames:
                print("render: this robot has no renderer", file=sys.stderr)
    _print_metrics(evaluation)
    print(f"run folder: {out}" + (" (metrics.json, path.png, error.png)" if args.plot else ""))
    if record.status != "completed":
        print(f"kinlearn execute: error: {record.message}; partial run saved", file=sys.stderr)
    return record.exit_code


def _print_plan(plan) -> None:
    s = plan.summary()
    m = s["model_space_errors"]
    line = f"plan: {s['kind']}, {s['samples']} samples, controlled {','.join(s['controlled'])}"
    line += f", {s['stream_duration_s']:.2f} s of commands, time scale {s['time_scale']:.3f}"
    print(line)
    if "eps_p_mm" in m:
        print(f"  on the model: mean eps_P {m['eps_p_mm']['mean']:.4f} mm", end="")
        if "eps_rpy" in m:
            print(f", mean eps_RPY {m['eps_rpy']['mean']:.3g}", end="")
        print()
    for w in s["warnings"]:
        print(f"  warning: {w}")


def _print_metrics(ev: dict) -> None:
    if "eps_p_mm" not in ev and "eps_rpy" not in ev:
        print("no evaluation (no ground truth or pose sensor readings)")
        return
    parts = [f"{ev['samples_reached']} samples ({ev.get('source', '?')})"]
    if "eps_p_mm" in ev:
        parts.append(f"mean eps_P {ev['eps_p_mm']['mean']:.3f} mm")
    if "eps_rpy" in ev:
        parts.append(f"mean eps_RPY {ev['eps_rpy']['mean']:.3g}")
    if "geodesic_deg" in ev:
        parts.append(f"mean geodesic {ev['geodesic_deg']['mean']:.3f} deg")
    print("result: " + ", ".join(parts))
