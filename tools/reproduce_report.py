"""The reproduction report: ``report.md``, ``report.json`` and ``figures/`` of a run folder.

    .venv/bin/python tools/reproduce_report.py RUN_DIR      # rebuild from the stored results

Reads what ``tools/reproduce.py`` stored (``settings.json``, ``state.json``,
``tasks/tasks.json``, ``models/**/seed_<k>.fit.json``, ``exec/**/<task>.json``) and
writes:

- a table per condition: for each task and model the **median over the trainings of
  the per-run mean** ε_P (mm), ε_RPY and geodesic angle (deg), next to the paper's
  medians (:data:`PAPER_REFERENCE`, the only typed-in figures, labelled "paper
  (reference)") and their ratio; the execute issue's accuracy targets
  (:data:`EXECUTE_TARGETS`, labelled as such) for our conditions;
- the IK floor (the robot's exact model in place of the learned one), training time and
  held-out accuracy against ground truth, IK and execution time, the smoother ablation;
- box plots like the paper's Fig. 5 and tracking plots like its Fig. 6;
- the machine, the exact command(s) and the wall time.

Every table cell that is not a label is a finite number computed by the run.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

# The paper's medians over 5 trainings (FACTS.md): (eps_P mm, eps_RPY) per task and method.
PAPER_REFERENCE = {
    "7dof": {
        "infinity": {"augnet": (35.56, 0.02), "ffnet": (41.62, 0.04)},
        "regulation": {"augnet": (163.88, 0.49), "ffnet": (167.47, 0.48)},
    },
    "soft": {
        "infinity": {"augnet": (0.86, None), "ffnet": (1.35, None)},
        "regulation": {"augnet": (18.5, None), "ffnet": (19.45, None)},
    },
}
PAPER_ROBOT = {"paper7dof": "7dof", "iiwa14": "7dof", "soft3cc": "soft"}
# The execute issue's accuracy targets for the default-preset AugNet (issue 5):
# (max mean eps_P mm, max mean geodesic deg or None).
EXECUTE_TARGETS = {
    "iiwa14": {"infinity": (2.0, 0.5), "regulation": (10.0, None)},
    "soft3cc": {"infinity": (0.1, None), "regulation": (1.0, None)},
}
METHOD_LABEL = {"augnet": "AugNet", "ffnet": "FFNet", "exact": "exact model"}
TASK_LABEL = {"infinity": "infinity path", "regulation": "regulation"}
TASKS = ("infinity", "regulation")
METHODS = ("augnet", "ffnet")


# -- loading ----------------------------------------------------------------------------------


def _load_json(path: Path):
    return json.loads(path.read_text())


def load_run(run: Path) -> dict:
    run = Path(run)
    data = {
        "settings": _load_json(run / "settings.json"),
        "state": _load_json(run / "state.json"),
        "tasks": _load_json(run / "tasks" / "tasks.json")
        if (run / "tasks" / "tasks.json").is_file()
        else {},
        "fits": [_load_json(p) for p in sorted((run / "models").glob("*/*/seed_*.fit.json"))],
        "execs": [_load_json(p) for p in sorted((run / "exec").glob("**/*.json"))],
    }
    return data


def _mean_of(rec: dict, metric: str) -> float:
    ev = rec.get("evaluation", {})
    v = ev.get(metric, {}).get("mean") if isinstance(ev.get(metric), dict) else None
    return float(v) if v is not None else math.nan


def _median(values) -> float:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.median(v)) if v else math.nan


def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:.4g}"


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(c if isinstance(c, str) else _fmt(c) for c in r) + " |")
    return "\n".join(lines)


# -- aggregation ------------------------------------------------------------------------------


def completed(execs: list[dict]) -> list[dict]:
    return [r for r in execs if r.get("status") == "completed" and "evaluation" in r]


def select(execs, *, condition, method=None, task=None) -> list[dict]:
    return [
        r
        for r in execs
        if r["condition"] == condition
        and (method is None or r["method"] == method)
        and (task is None or r["task"] == task)
    ]


def cell_stats(records: list[dict]) -> dict:
    """Median over trainings of the per-run mean metrics (and the per-run values)."""
    out = {"n": len(records)}
    for metric in ("eps_p_mm", "eps_rpy", "geodesic_deg"):
        vals = [_mean_of(r, metric) for r in records]
        out[metric] = _median(vals)
        out[metric + "_runs"] = vals
    return out


def median_record(records: list[dict]) -> dict | None:
    """The run whose mean eps_P is the median (lower middle for an even count)."""
    recs = [r for r in records if math.isfinite(_mean_of(r, "eps_p_mm"))]
    if not recs:
        return None
    recs.sort(key=lambda r: _mean_of(r, "eps_p_mm"))
    return recs[(len(recs) - 1) // 2]


def aggregate(data: dict) -> dict:
    """All the report's numbers as one JSON-ready dict."""
    conds = data["state"].get("conditions", [])
    execs = completed(data["execs"])
    res: dict = {"conditions": {}, "training": {}, "timing": {}, "ablation": {}}
    for c in conds:
        key, robot = c["key"], c["robot"]
        ref_robot = PAPER_ROBOT.get(robot)
        cells = {}
        for task in TASKS:
            for method in (*METHODS, "exact"):
                recs = select(execs, condition=key, method=method, task=task)
                tried = select(data["execs"], condition=key, method=method, task=task)
                if not recs:
                    continue
                st = cell_stats(recs)
                st["not_completed"] = len(tried) - len(recs)
                ref = PAPER_REFERENCE.get(ref_robot, {}).get(task, {}).get(method)
                if ref is not None:
                    st["paper_eps_p_mm"], st["paper_eps_rpy"] = ref
                tgt = EXECUTE_TARGETS.get(robot, {}).get(task) if c["group"] == "ours" else None
                if tgt is not None and method == "augnet":
                    st["target_eps_p_mm"], st["target_geodesic_deg"] = tgt
                    ok = st["eps_p_mm"] <= tgt[0] and (
                        tgt[1] is None or st["geodesic_deg"] <= tgt[1]
                    )
                    st["meets_target"] = bool(ok)
                cells[f"{task}/{method}"] = st
        res["conditions"][key] = {"condition": c, "cells": cells}
        # training
        for method in METHODS:
            fits = [f for f in data["fits"] if f["condition"] == key and f["method"] == method]
            if not fits:
                continue
            gt = [f.get("test_ground_truth", {}) for f in fits]
            res["training"][f"{key}/{method}"] = {
                "n": len(fits),
                "epochs": fits[0]["epochs"],
                "train_rows": fits[0]["samples"]["train"],
                "test_rows": fits[0]["samples"]["test"],
                "train_seconds": _median([f["train_seconds"] for f in fits]),
                "train_seconds_total": float(sum(f["train_seconds"] for f in fits)),
                "tip_error_mm": _median([g.get("tip_error_mm", {}).get("median") for g in gt]),
                "tip_error_mean_mm": _median([g.get("tip_error_mm", {}).get("mean") for g in gt]),
                "orientation_deg": _median(
                    [g.get("orientation_deg", {}).get("median") for g in gt]
                ),
                "jacobian_rel_error": _median(
                    [g.get("jacobian_rel_error", {}).get("median") for g in gt]
                ),
            }
        # timing
        for task in TASKS:
            for method in (*METHODS, "exact"):
                recs = select(execs, condition=key, method=method, task=task)
                if not recs:
                    continue
                steps = [r["ik_steps"] for r in recs]
                res["timing"][f"{key}/{task}/{method}"] = {
                    "n": len(recs),
                    "ik_seconds": _median([r["ik_seconds"] for r in recs]),
                    "ik_steps": _median(steps),
                    "ik_us_per_step": _median(
                        [r["ik_seconds"] / max(r["ik_steps"], 1) * 1e6 for r in recs]
                    ),
                    "plan_seconds": _median([r["plan_seconds"] for r in recs]),
                    "run_seconds": _median([r["run_seconds"] for r in recs]),
                    "time_scale": _median([r["plan"]["time_scale"] for r in recs]),
                    "model_space_eps_p_mm": _median(
                        [
                            r["plan"]["model_space_errors"].get("eps_p_mm", {}).get("mean")
                            for r in recs
                        ]
                    ),
                }
    # smoother ablation: ours-iiwa14 (smoothed) vs ablation-iiwa14-raw
    on, off = res["conditions"].get("ours-iiwa14"), res["conditions"].get("ablation-iiwa14-raw")
    if on and off:
        for method in METHODS:
            row = {}
            for name, block, tkey in (
                ("smoothed", on, "ours-iiwa14"),
                ("raw", off, "ablation-iiwa14-raw"),
            ):
                for task in TASKS:
                    cell = block["cells"].get(f"{task}/{method}", {})
                    row[f"{name}.{task}.eps_p_mm"] = cell.get("eps_p_mm", math.nan)
                    row[f"{name}.{task}.geodesic_deg"] = cell.get("geodesic_deg", math.nan)
                tr = res["training"].get(f"{tkey}/{method}", {})
                row[f"{name}.tip_error_mm"] = tr.get("tip_error_mm", math.nan)
                row[f"{name}.orientation_deg"] = tr.get("orientation_deg", math.nan)
                row[f"{name}.jacobian_rel_error"] = tr.get("jacobian_rel_error", math.nan)
            res["ablation"][method] = row
    res["not_completed"] = [
        {k: r.get(k) for k in ("condition", "method", "seed", "task", "status", "message")}
        for r in data["execs"]
        if r.get("status") != "completed"
    ]
    return res


# -- figures ----------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def box_plots(run: Path, data: dict, agg: dict) -> list[Path]:
    """Like the paper's Fig. 5: per condition, the per-training mean errors, AugNet vs FFNet."""
    plt = _plt()
    out = []
    for key, block in agg["conditions"].items():
        robot = block["condition"]["robot"]
        metrics = [("eps_p_mm", "mean ε_P (mm)")]
        if robot != "soft3cc":
            metrics.append(("eps_rpy", "mean ε_RPY"))
        panels = [(t, m, lab) for t in TASKS for m, lab in metrics]
        fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.4))
        axes = np.atleast_1d(axes)
        for ax, (task, metric, label) in zip(axes, panels, strict=True):
            vals, names = [], []
            for method in METHODS:
                cell = block["cells"].get(f"{task}/{method}")
                runs = [v for v in (cell or {}).get(metric + "_runs", []) if math.isfinite(v)]
                vals.append(runs if runs else [math.nan])
                names.append(METHOD_LABEL[method])
            ax.boxplot(vals, tick_labels=names, widths=0.5)
            for i, v in enumerate(vals):
                ax.plot(np.full(len(v), i + 1.0), v, "o", color="tab:blue", ms=3, alpha=0.6)
            refkey = "paper_eps_p_mm" if metric == "eps_p_mm" else "paper_eps_rpy"
            refs = [(block["cells"].get(f"{task}/{m}") or {}).get(refkey) for m in METHODS]
            if all(r is not None for r in refs):
                ax.plot([1, 2], refs, "r*", ms=10, label="paper (reference) median")
                ax.legend(fontsize=7, loc="best")
            ax.set_title(f"{TASK_LABEL[task]}", fontsize=9)
            ax.set_ylabel(label)
        fig.suptitle(block["condition"]["label"], fontsize=10)
        fig.tight_layout()
        path = run / "figures" / f"fig5_{key}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        out.append(path)
    return out


def tracking_plots(run: Path, data: dict, agg: dict) -> list[Path]:
    """Like the paper's Fig. 6: the infinity path, desired vs executed, median training."""
    plt = _plt()
    execs = completed(data["execs"])
    out = []
    for key, block in agg["conditions"].items():
        robot = block["condition"]["robot"]
        runs = {
            m: median_record(select(execs, condition=key, method=m, task="infinity"))
            for m in METHODS
        }
        runs = {m: r for m, r in runs.items() if r is not None}
        if not runs:
            continue
        plane = (0, 1) if robot == "soft3cc" else (1, 2)
        axis_names = "xyz"
        angles = robot != "soft3cc"
        fig, axes = plt.subplots(1, 3 if angles else 2, figsize=(13 if angles else 9, 4))
        first = next(iter(runs.values()))
        desired = np.asarray(first["desired"], dtype=float)
        axes[0].plot(
            desired[:, plane[0]] * 1e3, desired[:, plane[1]] * 1e3, "k-", lw=2, label="desired"
        )
        colours = {"augnet": "tab:red", "ffnet": "tab:blue"}
        for m, r in runs.items():
            act = np.array(
                [
                    [np.nan] * 6 if a is None else [np.nan if v is None else v for v in a]
                    for a in r["actual"]
                ],
                dtype=float,
            )
            t = np.asarray(r["times"], dtype=float)
            lab = f"{METHOD_LABEL[m]} (seed {r['seed']}, median)"
            axes[0].plot(
                act[:, plane[0]] * 1e3,
                act[:, plane[1]] * 1e3,
                "-",
                color=colours[m],
                lw=1,
                label=lab,
            )
            mask = np.asarray(r["mask"], dtype=bool)
            pm = mask[:3]
            ep = np.linalg.norm((desired[:, :3] - act[:, :3])[:, pm], axis=1) * 1e3
            axes[1].plot(t, ep, "-", color=colours[m], lw=1, label=METHOD_LABEL[m])
            if angles:
                from kinlearn.geometry.metrics import geodesic_deg

                ok = np.all(np.isfinite(act[:, 3:]), axis=1)
                axes[2].plot(
                    t[ok],
                    geodesic_deg(desired[ok, 3:], act[ok, 3:]),
                    "-",
                    color=colours[m],
                    lw=1,
                    label=METHOD_LABEL[m],
                )
        axes[0].set_xlabel(f"{axis_names[plane[0]]} (mm)")
        axes[0].set_ylabel(f"{axis_names[plane[1]]} (mm)")
        axes[0].set_aspect("equal", adjustable="datalim")
        axes[0].legend(fontsize=7)
        axes[0].set_title("tip path (ground truth)", fontsize=9)
        axes[1].set_xlabel("path time (s)")
        axes[1].set_ylabel("ε_P (mm)")
        axes[1].legend(fontsize=7)
        if angles:
            axes[2].set_xlabel("path time (s)")
            axes[2].set_ylabel("geodesic orientation error (deg)")
            axes[2].legend(fontsize=7)
        fig.suptitle(block["condition"]["label"] + ": infinity path", fontsize=10)
        fig.tight_layout()
        path = run / "figures" / f"fig6_{key}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        out.append(path)
    return out


# -- the Markdown -----------------------------------------------------------------------------


def _model_kind(preset_name: str, robot: str) -> str:
    """The model a preset trains for ``robot`` (its model_hints applied, as reproduce does)."""
    from kinlearn.hal.registry import load_robot_config
    from kinlearn.train.settings import preset, with_overrides

    s = with_overrides(preset(preset_name), load_robot_config(robot).model_hints.settings())
    if s.architecture == "chain":
        text = f"chain model, rank {s.chain_rank}, {s.chain_columns} columns"
        text += f", harmonics {s.chain_harmonics}"
        if s.chain_order:
            text += f", cores {', '.join(s.chain_order)}"
        return text
    return "the paper's four MLP cells"


def _condition_section(key: str, block: dict, agg: dict) -> list[str]:
    c = block["condition"]
    robot = c["robot"]
    arm = robot != "soft3cc"
    lines = [f"### {c['label']}", ""]
    lines.append(
        f"Dataset `{c['dataset']}` ({'default noise' if c['noisy'] else 'noise-free'}), "
        f"preset `{c['preset']}` ({_model_kind(c['preset'], robot)}), training rates: "
        f"{'RTS-smoothed' if c['smoothed'] else 'raw central differences'}, "
        f"IK gain K = {c['gain']:g} 1/s."
    )
    lines.append("")
    paper_label = "paper (reference)" if robot != "iiwa14" else "paper (reference, its 7-DOF arm)"
    header = ["Task", "Model", "runs", "runs not completed", "ε_P mm (median of means)"]
    if arm:
        header += ["ε_RPY (median of means)", "geodesic deg (median of means)"]
    header += [f"{paper_label} ε_P mm"]
    if arm:
        header += [f"{paper_label} ε_RPY"]
    header += ["ours / paper ε_P"]
    rows = []
    notes = []
    for task in TASKS:
        for method in METHODS:
            cell = block["cells"].get(f"{task}/{method}")
            if cell is None:
                continue
            row = [
                TASK_LABEL[task],
                METHOD_LABEL[method],
                float(cell["n"]),
                float(cell["not_completed"]),
                cell["eps_p_mm"],
            ]
            if arm:
                row += [cell["eps_rpy"], cell["geodesic_deg"]]
            ref_p = cell.get("paper_eps_p_mm", math.nan)
            # the paper's figures exactly as published
            row += [f"{ref_p:g}"]
            if arm:
                row += [f"{cell.get('paper_eps_rpy', math.nan):g}"]
            row += [cell["eps_p_mm"] / ref_p if ref_p else math.nan]
            rows.append(row)
            if "meets_target" in cell:
                tg = f"≤ {cell['target_eps_p_mm']:g} mm"
                if cell["target_geodesic_deg"] is not None:
                    tg += f" and ≤ {cell['target_geodesic_deg']:g}°"
                got = f"{_fmt(cell['eps_p_mm'])} mm"
                if cell["target_geodesic_deg"] is not None:
                    got += f", {_fmt(cell['geodesic_deg'])}°"
                notes.append(
                    f"- {TASK_LABEL[task]}, AugNet: target (execute issue, reference) {tg}; "
                    f"got {got}: **{'met' if cell['meets_target'] else 'NOT met'}**."
                )
    lines.append(_table(header, rows))
    lines.append("")
    # computed comparison sentences
    for task in TASKS:
        a, f = block["cells"].get(f"{task}/augnet"), block["cells"].get(f"{task}/ffnet")
        if a and f and math.isfinite(a["eps_p_mm"]) and math.isfinite(f["eps_p_mm"]):
            ahead = a["eps_p_mm"] < f["eps_p_mm"]
            paper_ahead = (a.get("paper_eps_p_mm") or 0) < (f.get("paper_eps_p_mm") or 0)
            lines.append(
                f"- {TASK_LABEL[task]}: AugNet {_fmt(a['eps_p_mm'])} mm vs FFNet "
                f"{_fmt(f['eps_p_mm'])} mm: AugNet {'ahead' if ahead else 'behind'} by "
                f"{_fmt(abs(f['eps_p_mm'] - a['eps_p_mm']))} mm "
                f"({'as in' if ahead == paper_ahead else 'unlike'} the paper, whose AugNet was "
                f"{'ahead' if paper_ahead else 'behind'})."
            )
            for m, cell in (("AugNet", a), ("FFNet", f)):
                ref = cell.get("paper_eps_p_mm")
                if ref:
                    d = cell["eps_p_mm"] - ref
                    lines.append(
                        f"  - {m}: {_fmt(cell['eps_p_mm'])} mm vs the paper's {ref:g} mm "
                        f"(reference): {_fmt(abs(d))} mm {'lower' if d < 0 else 'higher'} "
                        f"({_fmt(cell['eps_p_mm'] / ref)}×)."
                    )
    lines.extend(notes)
    exact = [(t, block["cells"].get(f"{t}/exact")) for t in TASKS]
    exact = [(t, e) for t, e in exact if e]
    if exact:
        lines += [
            "",
            "IK floor: the robot's exact model in place of the learned one "
            "(same IK, smoother, HAL):",
            "",
        ]
        header = ["Task", "Model", "ε_P mm"] + (["ε_RPY", "geodesic deg"] if arm else [])
        rows = []
        for t, e in exact:
            rows.append(
                [TASK_LABEL[t], "exact model", e["eps_p_mm"]]
                + ([e["eps_rpy"], e["geodesic_deg"]] if arm else [])
            )
        lines.append(_table(header, rows))
    lines += ["", f"![Fig. 5 style box plots](figures/fig5_{key}.png)", ""]
    lines += [f"![Fig. 6 style tracking plot](figures/fig6_{key}.png)", ""]
    return lines


def render_markdown(data: dict, agg: dict) -> str:
    s = data["settings"]
    st = data["state"]
    invs = st.get("invocations", [])
    last = invs[-1] if invs else {}
    m = last.get("machine", {})
    total_wall = sum(i.get("wall_seconds", 0.0) for i in invs)
    L = ["# AugNet reproduction: the paper's experiment and ours, side by side", ""]
    L.append(
        "Generated by `tools/reproduce.py`; every number below is computed by this run except "
        "the columns and lines labelled **paper (reference)** (the paper's medians, FACTS.md) and "
        "**target (execute issue, reference)**."
    )
    if s.get("quick"):
        L += [
            "",
            "**Quick run (smoke test): tiny data, 1 training, few epochs. The numbers show the "
            "pipeline works; they are not a reproduction.**",
        ]
    L += ["", "## Run", ""]
    for inv in invs:
        L.append(
            f"- command{' (resumed)' if inv.get('resumed') else ''}: `{inv.get('command')}` "
            f"(started {inv.get('started_utc')} UTC, {inv.get('jobs')} job(s), "
            f"wall time {_fmt(inv.get('wall_seconds', math.nan))} s)"
        )
    L.append(
        f"- total wall time: {_fmt(total_wall)} s ({_fmt(total_wall / 60)} min) "
        f"over {len(invs)} invocation(s)"
    )
    L.append(
        f"- machine: {m.get('platform')}, {m.get('processor')}, {m.get('cpu_count')} CPUs; "
        f"Python {m.get('python')}, torch {m.get('torch')}, numpy {m.get('numpy')}, "
        f"kinlearn {m.get('kinlearn')}"
    )
    ep = lambda v: "preset's" if v is None else str(v)  # noqa: E731
    L.append(
        f"- data: {s['arm_motions']} motions (arms), {s['soft_motions']} (soft) × "
        f"{s['samples_per_motion']} samples; {s['seeds']} training(s) per model; "
        "epochs: paper preset "
        f"{ep(s['epochs_paper'])}, default preset {ep(s['epochs_default'])}; "
        f"paper-condition rates: {s['paper_rates']}"
    )
    for name, t in data["tasks"].items():
        L.append(
            f"- {name}: {t['used']} targets, FK of random controls within "
            f"{t['fraction_of_range']:.0%} of each range (seed {t['seed']}); {t['kept']} of "
            f"{t['drawn']} drawn were reachable from home by IK "
            f"on the exact model ({t['acceptance']})"
        )
    stages = {}
    for inv in invs:
        for k, v in inv.get("stages", {}).items():
            stages[k] = stages.get(k, 0.0) + v.get("seconds", 0.0)
    L += ["", _table(["Stage", "seconds"], [[k, v] for k, v in stages.items()])]

    L += ["", "## Datasets", ""]
    rows = [
        [
            n,
            float(d["motions"]),
            float(d["samples_per_motion"]),
            float(d["valid_smoothed"]),
            float(d["valid_raw"]),
            d["coverage_min"],
        ]
        for n, d in st.get("datasets", {}).items()
    ]
    L.append(
        _table(
            [
                "Dataset",
                "motions",
                "samples/motion",
                "rows (smoothed)",
                "rows (raw)",
                "min range coverage",
            ],
            rows,
        )
    )

    rows = []
    for n, d in st.get("datasets", {}).items():
        for kind, e in d.get("against_ground_truth", {}).items():
            rows.append([n, kind, e["position_mm"], e["rotation_deg"], e["rate_rel_error"]])
    if rows:
        L += [
            "",
            "Training sets against the exact kinematics at their θ (what the smoother buys: "
            "values and same-instant rates vs raw samples with central differences):",
            "",
        ]
        L.append(
            _table(
                [
                    "Dataset",
                    "Training set",
                    "position error mm (median)",
                    "rotation error deg (median)",
                    "rate rel. error",
                ],
                rows,
            )
        )
    L += [
        "",
        "## Task results",
        "",
        "Each execution: IK on the learned model only, Ruckig-smoothed, streamed open loop "
        "through the HAL to the simulated robot, measured with the simulator's ground truth at "
        "the desired samples. ε_P = mean ‖P_d − P‖ (mm), ε_RPY = mean ‖1 − cos(ψ_d − ψ)‖ "
        "(unitless), geodesic = mean rotation "
        "angle (deg); each cell is the median over the trainings of these per-run means.",
        "",
    ]
    for key, block in agg["conditions"].items():
        L += _condition_section(key, block, agg)

    L += [
        "## Training",
        "",
        "Held-out rows of each training (the preset's split) against the simulator's ground truth: "
        "median over the trainings of each training's median.",
        "",
    ]
    rows = []
    for k, t in agg["training"].items():
        cond, method = k.split("/")
        rows.append(
            [
                cond,
                METHOD_LABEL[method],
                float(t["n"]),
                float(t["epochs"]),
                float(t["train_rows"]),
                t["train_seconds"],
                t["train_seconds_total"],
                t["tip_error_mm"],
                t["orientation_deg"],
                t["jacobian_rel_error"],
            ]
        )
    L.append(
        _table(
            [
                "Condition",
                "Model",
                "trainings",
                "epochs",
                "train rows",
                "s per training (median)",
                "s all trainings",
                "held-out tip error mm",
                "held-out orientation deg",
                "Jacobian rel. error",
            ],
            rows,
        )
    )

    L += [
        "",
        "## IK and execution time",
        "",
        "IK: the executor's IK run again on its own and timed (path: start pose + tracking at "
        "the plan's "
        "step; regulation: the whole batch from home). Plan: IK + Ruckig smoothing + checks. Run: "
        "streaming through the HAL in lockstep simulation. Medians over the trainings.",
        "",
    ]
    rows = []
    for k, t in agg["timing"].items():
        cond, task, method = k.split("/")
        rows.append(
            [
                cond,
                TASK_LABEL[task],
                METHOD_LABEL[method],
                t["ik_seconds"],
                t["ik_steps"],
                t["ik_us_per_step"],
                t["plan_seconds"],
                t["run_seconds"],
                t["time_scale"],
                t["model_space_eps_p_mm"],
            ]
        )
    L.append(
        _table(
            [
                "Condition",
                "Task",
                "Model",
                "IK s",
                "IK steps/iterations",
                "IK µs per step",
                "plan s",
                "run s",
                "time scale",
                "model-space ε_P mm",
            ],
            rows,
        )
    )

    if agg["ablation"]:
        L += [
            "",
            "## Smoother ablation (iiwa14, default preset, noisy data)",
            "",
            "The same noisy datasets, trained on the Kalman/RTS-smoothed training set "
            "(`training_set(smoothed=True)`) vs the raw samples with central-difference rates "
            "(`smoothed=False`).",
            "",
        ]
        rows = []
        for method, r in agg["ablation"].items():
            for q, label in (
                ("infinity.eps_p_mm", "infinity ε_P mm"),
                ("infinity.geodesic_deg", "infinity geodesic deg"),
                ("regulation.eps_p_mm", "regulation ε_P mm"),
                ("regulation.geodesic_deg", "regulation geodesic deg"),
                ("tip_error_mm", "held-out tip error mm"),
                ("orientation_deg", "held-out orientation deg"),
                ("jacobian_rel_error", "held-out Jacobian rel. error"),
            ):
                a, b = r[f"smoothed.{q}"], r[f"raw.{q}"]
                if not (math.isfinite(a) and math.isfinite(b)):
                    continue  # a side without completed runs (listed below)
                rows.append([METHOD_LABEL[method], label, a, b, b / a if a else math.nan])
        L.append(_table(["Model", "Quantity", "smoothed", "raw", "raw / smoothed"], rows))
    if agg["not_completed"]:
        L += ["", "## Executions that did not complete (left out of the tables above)", ""]
        for r in agg["not_completed"]:
            L.append(
                f"- {r['condition']} {r['method']} seed {r['seed']} {r['task']}: "
                f"{r['status']}: {r['message']}"
            )
    L.append("")
    return "\n".join(L)


def build_report(run: str | Path) -> Path:
    """Write ``report.md``, ``report.json`` and ``figures/`` for a run folder; return report.md."""
    run = Path(run)
    data = load_run(run)
    agg = aggregate(data)
    (run / "figures").mkdir(exist_ok=True)
    box_plots(run, data, agg)
    tracking_plots(run, data, agg)
    (run / "report.json").write_text(json.dumps(_clean(agg), indent=1))
    path = run / "report.md"
    path.write_text(render_markdown(data, agg))
    return path


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print("usage: reproduce_report.py RUN_DIR", file=sys.stderr)
        sys.exit(2)
    print(build_report(sys.argv[1]))
