"""The run folder of ``kinlearn execute`` (DESIGN.md): ``config.yaml`` (the resolved
config), ``desired_path.csv`` (desired, planned-on-the-model and, when evaluated, actual
poses; with an ensemble model its predicted 95 % error bounds and the guard's flags),
``planned.csv`` (the smoothed command stream), ``commanded.csv`` and
``measured.csv`` (what was sent and read, with times) and ``metrics.json`` (plan summary,
run status, evaluation; strict JSON, NaN as null).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kinlearn.execute.executor import Plan, RunRecord
from kinlearn.execute.tasks import COMPONENTS
from kinlearn.fileio import write_json


def _csv(path: Path, header: list[str], rows: np.ndarray, *, extra: list | None = None) -> None:
    """Numbers as the shortest text that reads back to the same float (``repr``): a driver's
    time is an epoch stamp (~1.8e9 s), which a fixed number of significant digits rounds to
    whole seconds."""
    with path.open("w") as f:
        f.write(",".join(header) + "\n")
        for i, row in enumerate(rows):
            cells = [] if extra is None else [str(extra[i])]
            cells += [repr(float(v)) for v in row]
            f.write(",".join(cells) + "\n")


def write_run_folder(
    folder: str | Path,
    *,
    resolved_config: dict,
    plan: Plan,
    record: RunRecord | None,
    evaluation: dict | None,
) -> Path:
    """Write the run folder (see DESIGN.md): config, desired path, trajectories, metrics."""
    import yaml

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.yaml").write_text(yaml.safe_dump(resolved_config, sort_keys=False))
    d = plan.description
    names = list(d.control_names)
    dt = d.control_period
    offset = record.approach_rows if record is not None else 0
    desired = np.column_stack(
        [plan.desired_times, (plan.sample_rows + offset) * dt, plan.desired, plan.predicted]
    )
    header = ["t_path", "t_exec", *[f"desired_{c}" for c in COMPONENTS]]
    header += [f"model_{c}" for c in COMPONENTS]
    g = plan.guard
    if g and g.get("uncertainty"):
        desired = np.column_stack(
            [desired, g["predicted_tip_mm_95"], g["predicted_angle_deg_95"], g["flagged"]]
        )
        header += ["predicted_tip_mm_95", "predicted_angle_deg_95", "flagged"]
    if evaluation is not None and "actual" in evaluation:
        desired = np.column_stack([desired, evaluation["actual"]])
        header += [f"actual_{c}" for c in COMPONENTS]
    _csv(folder / "desired_path.csv", header, desired)
    _csv(
        folder / "planned.csv",
        ["t", *[f"cmd_{c}" for c in names], *[f"vel_{c}" for c in names]],
        np.column_stack([plan.stream.times, plan.stream.position, plan.stream.velocity]),
    )
    result: dict = {"plan": plan.summary()}
    if record is not None:
        _csv(
            folder / "commanded.csv",
            ["phase", "t", *[f"cmd_{c}" for c in names]],
            np.column_stack([record.t, record.commanded]),
            extra=record.phase,
        )
        cols = [record.t, record.valid.astype(float), record.measured]
        header = ["t", "valid", *[f"meas_{c}" for c in names]]
        if record.true_theta is not None:
            cols.append(record.true_theta)
            header += [f"true_{c}" for c in names]
        _csv(folder / "measured.csv", header, np.column_stack(cols))
        result["run"] = {
            "status": record.status,
            "message": record.message,
            "cycles": len(record.t),
        }
    if evaluation is not None:
        result["evaluation"] = {k: v for k, v in evaluation.items() if k != "actual"}
    write_json(folder / "metrics.json", result, indent=2)
    return folder
