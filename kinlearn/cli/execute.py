"""``kinlearn execute PATH.yaml --model DIR``: learned IK, Ruckig smoothing, open-loop run.

Exit codes: 0 done; 2 bad path file, model, robot or output folder (nothing moved); 1
a failure while running (link lost, IK diverged; the partial run is saved); 130 Ctrl-C,
143 SIGTERM (after a controlled stop; the partial run is saved).

The run folder (``-o``) is created and checked writable before anything moves. If it
cannot be written after the motion (disk full, folder removed), the run is saved in a
rescue folder under the system's temporary folder instead and its name printed (exit 1);
a signal that arrives while saving waits until the run is saved.

Before anything moves, the guard (:mod:`kinlearn.execute.guard`) asks whether the model
knows the plan: with an ensemble model it predicts its own error along the whole command
stream (95 % bounds, tip mm and rotation deg) against the path file's ``guard`` limits, and
for every model it checks the joints stay in the model's training range (the IK searches
only that range unless ``--ik-range limits``). Flagged samples refuse the plan (exit 2,
naming the first ones and their predicted error) unless ``--allow-extrapolation`` is given:
one flag for "run although the model does not know this". ``--dry-run`` reports the same
and moves nothing.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import sys
from pathlib import Path

import numpy as np

from kinlearn import __version__
from kinlearn.cli.outputs import DeferSignals, remove_if_empty, save_with_rescue, writable_folder
from kinlearn.errors import ConfigError, RuntimeFailure
from kinlearn.execute.executor import ExecuteSettings, Executor
from kinlearn.execute.guard import describe
from kinlearn.execute.ik import IKSettings
from kinlearn.execute.ik_qp import QPSettings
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
        help=f"IK feedback gain K on the model's own pose error, 1/s, 0..{MAX_GAIN:g} (0 = "
        f"the paper's scheme; default {IKSettings.gain:g})",
    )
    p.add_argument("--dry-run", action="store_true", help="plan and check only; nothing moves")
    p.add_argument(
        "--allow-extrapolation",
        action="store_true",
        help="run even where the guard flags the plan: the model's predicted error above the "
        "path's guard limits, or joints outside its training range",
    )
    p.add_argument(
        "--ik-range",
        choices=("trained", "limits"),
        default=ExecuteSettings.ik_range,
        help="joint range the IK searches: the model's training range within the limits "
        "(default) or the whole limits (then --allow-extrapolation may be needed)",
    )
    p.add_argument(
        "--compensate-lag",
        action="store_true",
        help="identify the servos' lag on a small excursion after activation and stream the "
        "path that much early (the lag is reported in metrics.json)",
    )
    p.add_argument(
        "--ik-scheme",
        choices=("qp", "dls"),
        default=ExecuteSettings.ik_scheme,
        help="path IK: 'qp' plans the arm's redundancy over the whole path from distinct "
        "start solutions, one QP per step within every joint limit (default); 'dls' is "
        "damped least squares from the regulation's start, clamped at the limits (with "
        "--gain 0 the paper's scheme)",
    )
    p.add_argument("--plot", action="store_true", help="write path.png and error.png")
    p.add_argument("--render", action="store_true", help="write a few MuJoCo frames")
    p.add_argument("-o", "--output", help="run folder (default runs/<path>-<UTC time>)")
    p.add_argument("--force", action="store_true", help="replace a run folder that holds a run")
    p.set_defaults(func=run)


MAX_GAIN = 1000.0  # 1/s; the IK uses min(K, 1/dt) anyway
RUN_FILES = ("metrics.json", "config.yaml", "commanded.csv", "measured.csv")


def prepare_output(out: Path, *, force: bool) -> bool:
    """Refuse a run folder holding a run (unless ``force``); create it and check it is
    writable before anything moves. Returns whether it was created here."""
    if out.is_dir() and not force and any((out / f).exists() for f in RUN_FILES):
        raise ConfigError("holds a run already (--force replaces it)", file=out, field="--output")
    return writable_folder(out, option="--output", what="the run folder")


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
    if not (math.isfinite(args.gain) and 0.0 <= args.gain <= MAX_GAIN):
        raise ConfigError(f"{args.gain:g}: must be a finite 0..{MAX_GAIN:g} (1/s)", field="--gain")
    spec = load_path(args.path)
    model = _load_model(args.model)
    config = _resolve_robot(args, model)
    check_robot(spec, config.name)
    settings = ExecuteSettings(
        ik=dataclasses.replace(
            QPSettings() if args.ik_scheme == "qp" else IKSettings(), gain=args.gain
        ),  # fmt: skip
        ik_scheme=args.ik_scheme,
        allow_extrapolation=args.allow_extrapolation or args.dry_run,
        ik_range=args.ik_range,
        compensate_lag=args.compensate_lag,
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
            "ik_scheme": args.ik_scheme,
            "ik_plan": dataclasses.asdict(settings.ik_plan) if args.ik_scheme == "qp" else None,
        },
    }
    created = prepare_output(out, force=args.force)
    try:
        return _execute(args, config, model, spec, settings, resolved, out)
    finally:
        if created:
            remove_if_empty(out)  # nothing was saved (refused before motion)


def _execute(args, config, model, spec, settings, resolved, out: Path) -> int:
    from kinlearn.hal.registry import open_robot

    with open_robot(config) as handle:
        executor = Executor(handle, model, settings=settings)
        executor.connect()
        plan = executor.plan(spec)
        _print_plan(plan)
        if args.dry_run:

            def write_plan(folder: Path) -> None:
                write_run_folder(
                    folder, resolved_config=resolved, plan=plan, record=None, evaluation=None
                )

            with DeferSignals():
                saved, failed = save_with_rescue(out, write_plan)
                if args.plot:
                    _extra("plots", lambda: plot_run(saved, plan, None))
            _say_saved(out, saved, failed)
            print(f"dry run: nothing moved; plan written to {saved}")
            return 1 if failed else 0
        record = executor.run(plan)
        with DeferSignals():
            evaluation = executor.evaluate(plan, record)

            def write_all(folder: Path) -> None:
                write_run_folder(
                    folder,
                    resolved_config=resolved,
                    plan=plan,
                    record=record,
                    evaluation=evaluation,
                )

            saved, failed = save_with_rescue(out, write_all)
            if args.plot:
                _extra("plots", lambda: plot_run(saved, plan, evaluation))
            if args.render:
                frames = _extra(
                    "render", lambda: render_frames(saved, handle.robot, record.commanded)
                )
                if frames == []:
                    print("render: this robot has no renderer", file=sys.stderr)
    _print_metrics(evaluation)
    print(f"run folder: {saved}" + (" (metrics.json, path.png, error.png)" if args.plot else ""))
    _say_saved(out, saved, failed)
    if record.status != "completed":
        print(f"kinlearn execute: error: {record.message}; partial run saved", file=sys.stderr)
    return record.exit_code or (1 if failed else 0)


def _extra(what: str, make):
    """Plots and frames after the run is saved: a failure is a warning, not a lost run."""
    try:
        return make()
    except (OSError, RuntimeFailure) as err:
        print(f"kinlearn execute: warning: {what} not written: {err}", file=sys.stderr)
        return None


def _say_saved(out: Path, saved: Path, failed: str | None) -> None:
    if failed:
        print(
            f"kinlearn execute: error: {out}: --output: cannot save the run ({failed}); "
            f"it is kept in the rescue folder {saved}",
            file=sys.stderr,
        )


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
    g = plan.guard
    if g and g.get("uncertainty"):
        lim = g["limits_95"]
        tip_max = np.nanmax(g["predicted_tip_mm_95"])
        print(
            f"  predicted model error (95 % bound): tip max {tip_max:.3g}"
            f" mm, angle max {np.nanmax(g['predicted_angle_deg_95']):.3g} deg (limits "
            f"{lim['tip_mm']:.3g} mm, {lim['angle_deg']:.3g} deg"
            + ("" if g.get("calibrated") else ", uncalibrated")
            + ")"
        )
    line = describe(plan)
    if line:
        print(f"  guard: {line}")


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
    u = ev.get("uncertainty")
    if u:
        m = u["median"]
        print(
            f"model error: measured median {m['measured_tip_mm']:.3g} mm / "
            f"{m['measured_angle_deg']:.3g} deg, predicted 95 % bound median "
            f"{m['predicted_tip_mm_95']:.3g} mm / {m['predicted_angle_deg_95']:.3g} deg; "
            f"within the bound: {100 * u['within_predicted_95']['tip']:.0f} % / "
            f"{100 * u['within_predicted_95']['angle']:.0f} %"
        )
