"""``kinlearn fit`` and ``kinlearn eval``.

- ``fit DATASET -o MODEL_DIR [--method augnet|ffnet] [--preset default|paper] [--seeds N]
  [--epochs N] [--set key=value ...]``: trains, saves one model folder per seed (plus
  ``summary.json`` for several seeds) and prints the test-set report, against the
  simulator's ground truth when the dataset's robot is a shipped simulated one. The default
  preset chooses the model's form from the data (``form_selection``,
  :mod:`kinlearn.train.form_selection`) unless the robot's ``model_hints`` or ``--set``
  name it; ``--set architecture=pcc`` fits the constant-curvature baseline of a tendon
  robot (:mod:`kinlearn.model.pcc`) by least squares.
- ``eval MODEL DATASET [--json]``: the same report for any model on any dataset; for an
  ensemble also its calibration on the dataset's measured values (predicted against
  observed error, coverage of the 68 % and 95 % intervals) and the drift check: the
  statistic ``D = median(error / σ) / 1.538`` (1 where the model's calibration holds),
  the dataset flagged as no longer matching the model (a changed tool, a moved tracker, a
  payload) when ``D > 2`` (:mod:`kinlearn.train.calibrate`).
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from kinlearn.cli.outputs import remove_if_empty, writable_folder
from kinlearn.errors import ConfigError, ModelError

log = logging.getLogger(__name__)

MAX_SEEDS = 1000


def register(sub) -> None:
    p = sub.add_parser("fit", help="train AugNet (or the FFNet baseline) on a dataset")
    p.add_argument("dataset", type=Path, help="dataset folder from `kinlearn collect`")
    p.add_argument("-o", "--output", required=True, type=Path, help="model folder to write")
    p.add_argument("--method", choices=("augnet", "ffnet"), default="augnet")
    p.add_argument("--preset", choices=("default", "paper"), default="default")
    p.add_argument("--seeds", type=int, default=1, help="independent trainings (seed 0..N-1)")
    p.add_argument(
        "--epochs",
        type=int,
        default=None,
        help="override the preset's epochs (with optimizer=auto and LM: at most "
        "lm_adam_epochs + lm_iterations, 90 by default)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a training setting (repeatable), e.g. --set lr=1e-3",
    )
    p.add_argument("--force", action="store_true", help="replace an existing model folder")
    p.add_argument("--json", action="store_true", help="print the final report as JSON")
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress (default: a bar on a terminal, a line per quarter elsewhere)",
    )
    p.set_defaults(func=run_fit)

    e = sub.add_parser("eval", help="report a model's accuracy on a dataset")
    e.add_argument("model", type=Path, help="model folder")
    e.add_argument("dataset", type=Path, help="dataset folder")
    e.add_argument("--json", action="store_true", help="print the report as JSON")
    e.set_defaults(func=run_eval)


def parse_overrides(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"expected KEY=VALUE, got {item!r}", field="--set")
        out[key.strip()] = value.strip()
    return out


def _fmt(summary: dict, unit: str, digits: int = 3) -> str:
    keys = ("mean", "median", "p95", "max")
    return "  ".join(f"{k} {summary[k]:.{digits}g}" for k in keys if k in summary) + f"  {unit}"


def format_report(report: dict, *, title: str) -> str:
    lines = [f"{title}: {report['n_samples']} samples, reference: {report['reference']}"]
    if report["n_samples"] == 0:
        return lines[0]
    lines.append(f"  tip position error     {_fmt(report['tip_error_mm'], 'mm')}")
    lines.append(f"  orientation (geodesic) {_fmt(report['orientation_deg'], 'deg')}")
    lines.append(f"  eps_RPY (paper)        {_fmt(report['eps_rpy'], '')}")
    lines.append(
        f"  rate error (J·Δθ)      {_fmt(report['rate_error_mm'], 'mm/step')}"
        f"  (relative {100 * report['rate_rel_error']:.2f}%)"
    )
    if "jacobian_rel_error" in report:
        lines.append(
            "  Jacobian rel. error    median: position "
            f"{100 * report['jacobian_position_rel_error']['median']:.2f}%, RPY "
            f"{100 * report['jacobian_rpy_rel_error']['median']:.2f}%, all 6 rows "
            f"{100 * report['jacobian_rel_error']['median']:.2f}%"
        )
    return "\n".join(lines)


def run_fit(args) -> int:
    from kinlearn.data.dataset import Dataset
    from kinlearn.model.folder import METADATA

    overrides = parse_overrides(args.set)
    if args.epochs is not None:
        overrides["epochs"] = str(args.epochs)
    if not 1 <= args.seeds <= MAX_SEEDS:  # seeds train side by side: bounded like the settings
        raise ConfigError(f"{args.seeds}: must be 1..{MAX_SEEDS}", field="--seeds")
    out = args.output
    if out.is_dir() and any(out.iterdir()) and not args.force:
        if (out / METADATA).exists() or (out / "summary.json").exists():
            raise ModelError("exists already (use --force to replace it)", file=out)
        raise ModelError("exists and is not empty", file=out)
    dataset = Dataset.open(args.dataset)  # fail early on a bad dataset
    # the model folder must be writable before hours of training, not after
    created = writable_folder(out, option="--output", what="the model folder", error=ModelError)
    try:
        return _fit(args, dataset, overrides)
    except BaseException:
        if created:
            remove_if_empty(out)
        raise


def _fit(args, dataset, overrides) -> int:
    from kinlearn.cli.outputs import DeferSignals, save_with_rescue
    from kinlearn.cli.progress import Progress
    from kinlearn.hal.registry import shipped_ground_truth
    from kinlearn.train.fitting import save_fits, train_dataset

    out = args.output
    if dataset.incomplete_note:
        print(f"kinlearn fit: warning: {dataset.incomplete_note}", file=sys.stderr)

    bars: dict[int, Progress] = {}
    quarter: dict[int, int] = {}

    def progress(seed, epoch, epochs, train_loss, val_loss):
        bar = bars.get(seed)
        if bar is None:
            bar = bars[seed] = Progress(
                total=epochs, desc=f"fit seed {seed}", unit="epoch", enabled=not args.no_progress
            )
            quarter[seed] = 0
        bar.advance_to(epoch, postfix=f"train={train_loss:.3g}, val={val_loss:.3g}")
        # off a terminal: a line per quarter of the training
        while quarter[seed] < 4 and epoch >= epochs * (quarter[seed] + 1) / 4:
            quarter[seed] += 1
            bar.stage(f"epoch {epoch}/{epochs}, train loss {train_loss:.4g}, val {val_loss:.4g}")
        if epoch == epochs:
            bar.close()

    # The report is against the simulator's ground truth when the dataset's robot is a
    # shipped simulated one (training never sees it); each model is saved once, with it.
    with shipped_ground_truth(dataset.robot_identity) as gt:
        results = train_dataset(
            args.dataset,
            method=args.method,
            preset=args.preset,
            seeds=args.seeds,
            overrides=overrides,
            progress=progress,
            ground_truth=gt,
        )
    # A finished training is never thrown away: if the model folder cannot be written now
    # (disk full, the folder removed), the models go to a rescue folder, named on stderr.
    written: list = []
    with DeferSignals():
        folder, failed = save_with_rescue(out, lambda f: written.append(save_fits(f, results)))
    saved = written[-1]
    if failed:
        remove_if_empty(out)
        print(
            f"kinlearn fit: error: {out}: --output: cannot save the model folder ({failed}); "
            f"the trained model{'s are' if len(saved) > 1 else ' is'} kept in the rescue "
            f"folder {folder}",
            file=sys.stderr,
        )
    reports = [
        (s, s.result.meta["metrics"].get("test_ground_truth", s.result.test_metrics)) for s in saved
    ]
    code = 1 if failed else 0
    if args.json:
        print(json.dumps({str(s.folder): rep for s, rep in reports}, indent=2))
        return code
    for s, rep in reports:
        r = s.result
        what = "least squares" if "direct_fit" in r.meta else f"{r.settings.epochs} epochs"
        print(f"{r.method} seed {r.seed}: {what} in {r.train_seconds:.1f} s -> {s.folder}")
        form = r.meta.get("form_selection")
        if form and form.get("selected"):
            tried = "; ".join(
                f"{c['form']} ({c['run']}): {c['val_tip_median_mm']:.3g} mm, "
                f"{c['val_orientation_median_deg']:.3g} deg"
                for c in form["candidates"]
            )
            print(
                f"  form: {form['winner']}, chosen from the data in +{form['seconds']:.1f} s "
                f"(fit {r.meta['fit_seconds_total']:.1f} s in all): {form['why']}; "
                f"validation: {tried}"
            )
        elif form:
            print(f"  form: not selected ({form['why']})")
        print(format_report(rep, title="  test set"))
        metrics = r.meta.get("metrics", {})
        unc = metrics.get("uncertainty_test_ground_truth") or metrics.get(
            "uncertainty_test_measured"
        )
        if unc:
            n = len(r.meta.get("ensemble_members", []))
            parts = [
                f"{name} in 68 % / 95 %: {100 * unc[name]['coverage']['68']:.0f} / "
                f"{100 * unc[name]['coverage']['95']:.0f} %"
                for name in ("tip", "angle")
            ]
            print(
                f"  uncertainty ({n} members, calibrated on "
                f"{len(r.split['calib'])} rows of calibration motions; test vs "
                f"{unc['reference']}): " + ", ".join(parts)
            )
    if len(saved) > 1:
        print(f"summary: {folder / 'summary.json'}")
    return code


def format_uncertainty(report: dict) -> str:
    """The calibration table and the drift verdict of an ensemble on a dataset."""
    lines = [
        f"uncertainty ({report['samples']} samples, against the {report['reference']} values"
        + ("" if report["calibrated"] else "; the model is UNCALIBRATED")
        + "):"
    ]
    for name, label in (("tip", "tip error"), ("angle", "rotation error")):
        r = report[name]
        u = r["unit"]
        c = r["coverage"]
        lines.append(
            f"  {label}: inside the predicted 68 % interval {100 * c['68']:.1f} %, 95 % interval "
            f"{100 * c['95']:.1f} %; rank correlation predicted/observed "
            f"{r['rank_correlation']:.2f}; drift statistic {r['drift_statistic']:.2f}"
        )
        lines.append(
            f"    {'samples':>8} {'σ ' + u:>12} {'pred p95':>10} {'obs p95':>10} "
            f"{'obs med':>10} {'in 68%':>7} {'in 95%':>7}"
        )
        for row in r["table"]:
            lines.append(
                f"    {row['samples']:>8} {row[f'predicted_sigma_{u}']:>12.4g} "
                f"{row[f'predicted_p95_{u}']:>10.4g} {row[f'observed_p95_{u}']:>10.4g} "
                f"{row[f'observed_median_{u}']:>10.4g} {100 * row['coverage']['68']:>6.1f}% "
                f"{100 * row['coverage']['95']:>6.1f}%"
            )
    d = report["drift"]
    verdict = (
        "DRIFT: this dataset no longer matches the model (a changed tool, tracker or payload?); "
        "recalibrate or refit before trusting it"
        if d["drifted"]
        else "no drift: the data match the model's calibration"
    )
    lines.append(f"  drift: D = {d['statistic']:.2f} (threshold {d['threshold']:g}): {verdict}")
    return "\n".join(lines)


def run_eval(args) -> int:
    from kinlearn.data.dataset import Dataset
    from kinlearn.hal.registry import shipped_ground_truth
    from kinlearn.model.ensemble import has_uncertainty
    from kinlearn.model.folder import load_model
    from kinlearn.train.calibrate import uncertainty_report
    from kinlearn.train.evaluate import evaluate

    model = load_model(args.model)
    dataset = Dataset.open(args.dataset)
    with shipped_ground_truth(dataset.robot_identity) as gt:
        report = evaluate(model, dataset, ground_truth=gt)
    if has_uncertainty(model):
        # against the measured values: drift is the data no longer matching the model
        report["uncertainty"] = uncertainty_report(model, dataset.training_set(smoothed=True))
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_report(report, title=f"{args.model} on {args.dataset}"))
        if "uncertainty" in report:
            print(format_uncertainty(report["uncertainty"]))
    return 0
