"""``tools/reproduce.py --quick``: the paper reproduction end to end, as a CI smoke test.

One quick run (tiny data, 1 training per model, few epochs) is made for the module;
the tests check that its report exists and is sane: every table cell that is not a
label is a finite number, the numbers trace back to the stored executions, the paper's
figures appear only in columns labelled "paper (reference)", the plots exist, and a
``--resume`` re-run skips every finished stage.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "reproduce.py"
LABEL_COLUMNS = {"Task", "Model", "Dataset", "Stage", "Condition", "Quantity", "Training set"}
PAPER_FIGURES = ("35.56", "41.62", "163.88", "167.47", "0.86", "1.35", "18.5", "19.45")
CONDITIONS = (
    "paper-paper7dof",
    "paper-soft3cc",
    "ours-iiwa14",
    "ours-soft3cc",
    "ablation-iiwa14-raw",
)


def _run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("reproduce") / "run"
    proc = _run("--quick", "-o", str(run), "--jobs", "2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run


def tables(markdown: str) -> list[tuple[str, list[str], list[list[str]]]]:
    """``(heading, header, rows)`` for every Markdown table."""
    out, heading, lines = [], "", markdown.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            heading = line.strip("# ").strip()
        if line.startswith("|") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            header = [c.strip() for c in line.strip("|").split("|")]
            rows = []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append([c.strip() for c in lines[i].strip("|").split("|")])
                i += 1
            out.append((heading, header, rows))
            continue
        i += 1
    return out


def test_report_tables_hold_only_finite_numbers(quick_run):
    text = (quick_run / "report.md").read_text()
    found = tables(text)
    assert len(found) >= 10
    for heading, header, rows in found:
        assert rows, f"empty table under {heading!r}"
        for row in rows:
            assert len(row) == len(header), (heading, row)
            for name, cell in zip(header, row, strict=True):
                if name in LABEL_COLUMNS:
                    continue
                value = float(cell)  # raises on "n/a" or text
                assert math.isfinite(value), (heading, name, cell)


def test_every_condition_has_results_and_paper_references_are_labelled(quick_run):
    text = (quick_run / "report.md").read_text()
    found = tables(text)
    result_tables = [t for t in found if any(h.startswith("ε_P mm (median") for h in t[1])]
    assert len(result_tables) == len(CONDITIONS)
    for heading, header, rows in result_tables:
        models = {(r[0], r[1]) for r in rows}
        # regulation always executes; the paper conditions' K = 0 paths too
        assert ("regulation", "AugNet") in models and ("regulation", "FFNet") in models, heading
        if heading.startswith("paper's setting"):
            assert ("infinity path", "AugNet") in models and ("infinity path", "FFNet") in models
        ref_cols = [i for i, h in enumerate(header) if "paper (reference" in h]
        assert ref_cols, heading
        for row in rows:
            for i, cell in enumerate(row):
                if cell in PAPER_FIGURES:
                    assert i in ref_cols, f"paper figure {cell} in unlabelled column {header[i]!r}"
    assert "paper (reference)" in text
    assert "IK floor" in text and "Smoother ablation" in text


def test_numbers_trace_back_to_the_executions(quick_run):
    """report.json medians = the stored runs' means = the metric recomputed from their poses."""
    from kinlearn.geometry import metrics

    agg = json.loads((quick_run / "report.json").read_text())
    execs = [json.loads(p.read_text()) for p in (quick_run / "exec").glob("**/*.json")]
    done = [r for r in execs if r["status"] == "completed"]
    assert len(done) >= 20
    for r in done:
        desired, actual = np.array(r["desired"], dtype=float), np.array(r["actual"], dtype=float)
        mask = np.array(r["mask"], dtype=bool)
        e = metrics.eps_p(desired[:, :3][:, mask[:3]], actual[:, :3][:, mask[:3]]) * 1e3
        assert np.isclose(np.mean(e), r["evaluation"]["eps_p_mm"]["mean"], rtol=1e-9)
    text = (quick_run / "report.md").read_text()
    for key in CONDITIONS:
        cells = agg["conditions"][key]["cells"]
        for name, cell in cells.items():
            task, method = name.split("/")
            runs = [
                r
                for r in done
                if r["condition"] == key and r["task"] == task and r["method"] == method
            ]
            assert cell["n"] == len(runs) >= 1
            want = float(np.median([r["evaluation"]["eps_p_mm"]["mean"] for r in runs]))
            assert np.isclose(cell["eps_p_mm"], want)
            assert f"{cell['eps_p_mm']:.4g}" in text
    # the exact model (IK floor) is far better than any quick model: the chain adds little
    for key in ("paper-paper7dof", "ours-iiwa14"):
        assert agg["conditions"][key]["cells"]["infinity/exact"]["eps_p_mm"] < 2.0


def test_smoother_effect_on_the_training_data_is_measured(quick_run):
    state = json.loads((quick_run / "state.json").read_text())
    errors = state["datasets"]["iiwa14-noisy"]["against_ground_truth"]
    assert errors["smoothed"]["rate_rel_error"] < errors["raw"]["rate_rel_error"]
    assert errors["smoothed"]["position_mm"] < errors["raw"]["position_mm"]
    clean = state["datasets"]["paper7dof-clean"]["against_ground_truth"]["raw"]
    assert clean["position_mm"] < 1e-6  # noise-free raw samples are exact


def test_plots_machine_command_and_wall_time(quick_run):
    text = (quick_run / "report.md").read_text()
    for key in CONDITIONS:
        png = quick_run / "figures" / f"fig5_{key}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"figures/fig5_{key}.png" in text
    assert (quick_run / "figures" / "fig6_paper-paper7dof.png").is_file()
    assert (quick_run / "figures" / "fig6_paper-soft3cc.png").is_file()
    import torch

    assert f"torch {torch.__version__}" in text
    assert "tools/reproduce.py --quick" in text
    m = re.search(r"total wall time: ([0-9.e+]+) s", text)
    assert m and float(m.group(1)) > 0


def test_resume_skips_finished_stages_and_refuses_a_reused_folder(quick_run):
    proc = _run("-o", str(quick_run), "--quick")
    assert proc.returncode == 2 and "--resume" in proc.stderr
    proc = _run("-o", str(quick_run), "--quick", "--resume", "--seeds", "2")
    assert proc.returncode == 2 and "other settings" in proc.stderr
    before = json.loads((quick_run / "report.json").read_text())
    proc = _run("-o", str(quick_run), "--quick", "--resume", "--jobs", "1")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "train: 0 models (10 kept)" in proc.stdout
    assert re.search(r"execute: 0 runs \(\d+ kept\)", proc.stdout)
    after = json.loads((quick_run / "report.json").read_text())
    assert after["conditions"] == before["conditions"]
    assert "(resumed)" in (quick_run / "report.md").read_text()


def test_condition_selection_and_settings_round_trip():
    sys.path.insert(0, str(ROOT / "tools"))
    import reproduce

    from kinlearn.errors import ConfigError

    s = reproduce.settings_from_args(reproduce.parse_args(["--only", "paper,ablation"]))
    keys = [c.key for c in reproduce.conditions(s)]
    assert keys == ["paper-paper7dof", "paper-soft3cc", "ablation-iiwa14-raw"]
    assert json.loads(json.dumps(s.to_dict())) == s.to_dict()
    assert s.arm_motions == 30 and s.soft_motions == 20 and s.samples_per_motion == 443
    assert s.seeds == 5 and s.epochs_default is None  # the full run: the presets' epochs
    with pytest.raises(ConfigError):
        reproduce.settings_from_args(reproduce.parse_args(["--only", "nothing"]))
    q = reproduce.settings_from_args(reproduce.parse_args(["--quick", "--motions", "10"]))
    assert q.arm_motions == 10 and q.seeds == 1
