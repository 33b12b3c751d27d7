"""``kinlearn collect``, ``kinlearn calibrate`` and ``kinlearn info``.

- ``collect --robot NAME|FILE -o DIR``: excitation motions → dataset (progress bar,
  summary, ``--plot`` PNG of a few motions raw vs smoothed, like the paper's Fig. 3).
- ``calibrate --robot NAME|FILE -o FILE``: hold still, estimate σ per channel, write YAML.
- ``info DATASET``: summary of a dataset folder.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from kinlearn.errors import ConfigError, DatasetError


def register(sub) -> None:
    p = sub.add_parser("collect", help="record a training dataset with random excitation motions")
    p.add_argument("--robot", required=True, help="shipped robot name or robot config .yaml")
    p.add_argument("-o", "--output", required=True, type=Path, help="dataset folder to write")
    p.add_argument("--motions", type=int, default=None, help="number of motions (config default)")
    p.add_argument("--samples", type=int, default=None, help="samples per motion (config default)")
    p.add_argument("--seed", type=int, default=0, help="seed of the motions and simulated noise")
    p.add_argument("--calibration", type=Path, default=None, help="noise calibration YAML (R)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted dataset")
    p.add_argument("--force", action="store_true", help="replace an existing dataset")
    p.add_argument(
        "--rerecord-damaged",
        action="store_true",
        help="with --resume: record a damaged motion again (its file is kept in DIR/damaged/)",
    )
    p.add_argument(
        "--plot",
        nargs="?",
        const="",
        default=None,
        metavar="PNG",
        help="write a PNG of the first motions, raw vs smoothed (default DIR/collect.png)",
    )
    p.add_argument(
        "--smoother-engine",
        choices=("numpy", "filterpy"),
        default="numpy",
        help="KF+RTS implementation: vectorised numpy (default) or filterpy (slower, same result)",
    )
    p.add_argument(
        "--excitation",
        choices=("cosines", "waypoints"),
        default=None,
        help="excitation motions: time-scaled sums of cosines or Ruckig segments between "
        "random waypoints (default: kinlearn.collect.excitation's default)",
    )
    p.add_argument(
        "--tracker-clock",
        nargs=2,
        type=float,
        default=None,
        metavar=("SHIFT", "DRIFT"),
        help="own-clock tracker: its clock given instead of estimated: tracker time = robot "
        "time + SHIFT (s: clock offset + latency) + DRIFT x robot time",
    )
    p.add_argument(
        "--settle",
        type=float,
        default=None,
        metavar="SECONDS",
        help="quasi-static robot (e.g. softtendon): hold each sample's command this long before "
        "the sample (default and minimum: its quasi_static.settle_time)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=2,
        help="motions recorded side by side (a lockstep simulator with an own-clock tracker)",
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress (default: a bar on a terminal, a line per motion elsewhere)",
    )
    p.set_defaults(func=run_collect)

    c = sub.add_parser("calibrate", help="estimate measurement noise from a stationary hold")
    c.add_argument("--robot", required=True, help="shipped robot name or robot config .yaml")
    c.add_argument("-o", "--output", required=True, type=Path, help="calibration YAML to write")
    c.add_argument("--samples", type=int, default=400, help="readings to take (default 400)")
    c.add_argument("--force", action="store_true", help="overwrite an existing file")
    c.set_defaults(func=run_calibrate)

    i = sub.add_parser("info", help="summarise a dataset folder")
    i.add_argument("dataset", type=Path)
    i.set_defaults(func=run_info)


# -- collect ------------------------------------------------------------------------------
def run_collect(args) -> int:
    from kinlearn.calibration.rts_smoother import SmootherSettings
    from kinlearn.cli.progress import Progress
    from kinlearn.collect.collector import collect
    from kinlearn.collect.progress import CollectProgress
    from kinlearn.hal.registry import load_robot_config

    config = load_robot_config(args.robot)
    motions = args.motions or config.excitation.motions
    samples = args.samples or config.excitation.samples_per_motion
    bar = Progress(
        total=motions * samples, desc="collect", unit="sample", enabled=not args.no_progress
    )
    last = {"samples": 0, "kept": 0}

    def progress(p: CollectProgress) -> None:
        where = f"motion {p.motion + 1}/{p.motions_total}"
        if p.event == "set_aside":
            bar.note(f"kinlearn collect: warning: {p.note}")
        elif p.event == "skipped":
            bar.update(p.samples_per_motion, postfix=f"{where} kept")
            last["kept"] += 1
        elif p.event == "start":
            if last["kept"]:
                bar.stage(f"{last['kept']} finished motions kept (--resume)")
                last["kept"] = 0
            last["samples"] = 0
            bar.update(0, postfix=where)
        elif p.event == "sample":
            bar.update(p.samples_done - last["samples"])
            last["samples"] = p.samples_done
        elif p.event == "done":
            bar.stage(f"{where} recorded ({p.samples_per_motion} samples)")

    start = time.perf_counter()
    try:
        dataset = collect(
            config,
            args.output,
            motions=args.motions,
            samples_per_motion=args.samples,
            seed=args.seed,
            calibration=args.calibration,
            resume=args.resume,
            force=args.force,
            rerecord_damaged=args.rerecord_damaged,
            progress=progress,
            smoother=SmootherSettings(engine=args.smoother_engine),
            excitation=args.excitation,
            tracker_clock=None if args.tracker_clock is None else tuple(args.tracker_clock),
            workers=args.workers,
            settle=args.settle,
        )
    finally:
        bar.close()
    elapsed = time.perf_counter() - start
    print(summary_text(dataset, elapsed=elapsed))
    if args.plot is not None:
        png = Path(args.plot) if args.plot else args.output / "collect.png"
        plot_motions(dataset, png)
        print(f"plot: {png}")
    return 0


def summary_text(dataset, *, elapsed: float | None = None) -> str:
    meta = dataset.meta
    n_samples = sum(m["samples"] for m in meta["motions"])
    n_valid = sum(m["valid"] for m in meta["motions"])
    cov = dataset.coverage() if dataset.num_motions else np.zeros(len(dataset.control_names))
    aligns = [
        v
        for m in meta["motions"]
        for v in (m["max_align_error"]["theta"], m["max_align_error"]["pose"])
        if v is not None
    ]
    lines = [
        f"dataset:     {dataset.path}",
        f"robot:       {meta['robot_identity']['name']} ({meta['robot_config']['backend']}), "
        f"{len(dataset.control_names)} controls",
        f"motions:     {meta['motions_finished']}/{meta['motions_planned']} finished"
        + ("" if meta["complete"] else "  (incomplete: --resume continues)"),
        f"samples:     {n_samples} ({n_valid} valid, {n_samples - n_valid} invalid kept and "
        f"marked), {meta['sample_period'] * 1000:g} ms apart, seed {meta['seed']}",
        "coverage:    "
        + ", ".join(f"{n} {c:.0%}" for n, c in zip(dataset.control_names, cov, strict=True)),
        f"alignment:   max |reading time - sample instant| = "
        f"{(max(aligns) if aligns else 0) * 1000:.3g} ms",
        *_clock_lines(meta),
        f"smoother:    KF+RTS {meta['smoother']['model']}, Q by {meta['smoother']['q_method']},"
        f" R from {meta['calibration_file']}",
        f"checksum:    {dataset.checksum[:16]}",
    ]
    qs = meta.get("quasi_static")
    if qs:
        speeds = [m["settled"]["tip_speed_max"] for m in meta["motions"] if m.get("settled")]
        above = sum(m["settled"]["above_tolerance"] or 0 for m in meta["motions"])
        lines.append(
            f"settled:     held {qs['settle'] * 1000:g} ms at every sample (robot's settle time "
            f"{qs['settle_time'] * 1000:g} ms); tip speed max "
            f"{max((v for v in speeds if v is not None), default=float('nan')) * 1000:.3g} mm/s, "
            f"{above} samples above {qs['tip_speed_tolerance'] * 1000:g} mm/s (no label)"
        )
    if elapsed is not None and n_samples:
        settled = [m["settled"]["robot_seconds"] for m in meta["motions"] if m.get("settled")]
        robot_time = sum(settled) if settled else n_samples * meta["sample_period"]
        lines.append(
            f"time:        {elapsed:.1f} s wall for {robot_time:.0f} s of robot time "
            f"({n_samples / max(elapsed, 1e-9):.0f} samples/s)"
        )
    return "\n".join(lines)


def _clock_lines(meta: dict) -> list[str]:
    """The own-clock tracker's clock model, if the dataset has one. A 1σ is missing where
    it is not estimated (a given clock; a drift from a single motion)."""
    ta = meta.get("time_alignment")
    if not ta:
        return []

    def sigma(key: str, scale: float, digits: int) -> str:
        v = ta.get(key)
        return "not estimated" if v is None else f"{v * scale:.{digits}f}"

    return [
        f"tracker:     clock {ta['method']}: shift {ta['shift_at_t_ref'] * 1e3:.3f} ms "
        f"(1σ {sigma('sigma_shift_at_t_ref', 1e3, 3)} ms) at t = {ta['t_ref']:.1f} s, drift "
        f"{ta['d'] * 1e6:.2f} ppm (1σ {sigma('sigma_d', 1e6, 2)})"
    ]


def plot_motions(dataset, png: Path, *, count: int = 3) -> None:
    """Raw (dots) vs smoothed (lines) θ, tip position and RPY of the first motions."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    indices = dataset.motion_indices[:count]
    if not indices:
        raise DatasetError("no finished motion to plot", file=dataset.path)
    rows = (("theta", "theta_raw", "θ (rad)"), ("position", "position_raw", "P (m)"))
    rows += (("rpy", "rpy_raw", "RPY (rad)"),)
    fig, axes = plt.subplots(
        len(rows), len(indices), figsize=(5 * len(indices), 8), squeeze=False, sharex=True
    )
    for col, idx in enumerate(indices):
        rec = dataset.motion(idx)
        for row, (smooth_key, raw_key, label) in enumerate(rows):
            ax = axes[row, col]
            smooth, raw = getattr(rec, smooth_key), getattr(rec, raw_key)
            if smooth_key == "rpy":  # break the line where the angle wraps at ±π
                smooth = smooth.copy()
                jump = np.abs(np.diff(smooth, axis=0)) > np.pi
                smooth[1:][jump] = np.nan
            for c in range(raw.shape[1]):
                (line,) = ax.plot(rec.t, smooth[:, c], lw=1.2)
                ax.plot(rec.t, raw[:, c], ".", ms=1.5, color=line.get_color(), alpha=0.6)
            if col == 0:
                ax.set_ylabel(label)
            if row == 0:
                ax.set_title(f"motion {idx}")
            if row == len(rows) - 1:
                ax.set_xlabel("t (s)")
            ax.grid(alpha=0.3)
    fig.suptitle(
        f"{dataset.meta['robot_identity']['name']}: excitation motions, raw (dots) vs "
        "RTS-smoothed (lines)"
    )
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


# -- calibrate ------------------------------------------------------------------------------
def run_calibrate(args) -> int:
    from kinlearn.collect.noise_hold import estimate_noise
    from kinlearn.fileio import write_atomic
    from kinlearn.hal.registry import load_robot_config, open_robot

    if args.samples < 10:
        raise ConfigError("must be at least 10", field="--samples")
    out: Path = args.output
    if out.exists() and not args.force:
        raise ConfigError("exists: use --force to overwrite", file=out)
    if not out.parent.is_dir():
        raise ConfigError("folder does not exist", file=out.parent)
    config = load_robot_config(args.robot)
    with open_robot(config) as handle:
        calib = estimate_noise(handle, samples=args.samples)
    try:
        write_atomic(out, calib.to_yaml().encode())
    except OSError as err:
        raise ConfigError(f"cannot write: {err.strerror}", file=out) from None
    print(f"calibration of {calib.robot} from {calib.samples} readings -> {out}")
    print("  theta σ:    " + " ".join(f"{v:.3g}" for v in calib.theta_sigma))
    print("  position σ: " + " ".join(f"{v:.3g}" for v in calib.position_sigma) + " m")
    print("  RPY σ:      " + " ".join(f"{v:.3g}" for v in calib.rpy_sigma) + " rad")
    if calib.rotation_sigma is not None:
        print("  rotation σ: " + " ".join(f"{v:.3g}" for v in calib.rotation_sigma) + " rad")
    print(f"  dropped:    {calib.drop_fraction:.2%}")
    return 0


# -- info -------------------------------------------------------------------------------------
def run_info(args) -> int:
    from kinlearn.data.dataset import Dataset

    dataset = Dataset.open(args.dataset)
    print(summary_text(dataset))
    meta = dataset.meta
    print(f"software:    kinlearn {meta['software_version']}, schema {meta['schema_version']}")
    print(f"rpy:         {meta['rpy_convention']} (R = Rz(yaw) Ry(pitch) Rx(roll))")
    print(
        f"controls:    {', '.join(dataset.control_names)} ({', '.join(meta['controls']['units'])})"
    )
    sys.stdout.flush()
    return 0
