"""``kinlearn fit`` / ``kinlearn eval`` end to end on a tiny simulated iiwa14 dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from kinlearn.cli.main import main
from kinlearn.model.folder import load_model, save_model

torch.set_num_threads(1)
# one model unless a test asks for the default's ensemble (a later --set wins)
FAST = ["--set", "position_layers=16", "--set", "angle_layers=16", "--set", "threads=1"]
FAST += ["--set", "ensemble_members=1"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("data") / "iiwa14"
    args = ["collect", "--robot", "iiwa14", "-o", str(folder), "--motions", "4", "--samples", "60"]
    assert main([*args, "--no-progress"]) == 0
    return folder


@pytest.fixture(scope="module")
def model(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "m"
    args = ["fit", str(dataset), "-o", str(out), "--epochs", "3", "--no-progress", *FAST]
    assert main([*args, "--set", "ensemble_members=5"]) == 0
    return out


def test_fit_writes_a_model_and_reports_against_ground_truth(model, dataset, capsys):
    assert (model / "model.json").is_file() and (model / "model.safetensors").is_file()
    doc = json.loads((model / "model.json").read_text())
    assert doc["robot_identity"]["name"] == "iiwa14"
    assert doc["meta"]["method"] == "augnet" and doc["settings"]["epochs"] == 3
    gt = doc["metrics"]["test_ground_truth"]
    assert gt["reference"] == "ground_truth" and "jacobian_rel_error" in gt
    assert doc["metrics"]["test_measured"]["reference"] == "measured"
    m = load_model(model)
    assert m.pose(np.zeros(7)).shape == (6,)
    assert main(["eval", str(model), str(dataset), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["reference"] == "ground_truth"
    for key in (
        "tip_error_mm",
        "orientation_deg",
        "eps_rpy",
        "rate_error_mm",
        "jacobian_rel_error",
    ):
        assert {"mean", "median", "p95"} <= set(rep[key])
    # an ensemble: eval adds its calibration and the drift check
    assert doc["ensemble"]["members"] == 5 and doc["ensemble"]["calibration"]["tip"]["scale"] > 0
    u = rep["uncertainty"]
    assert u["reference"] == "measured" and u["drift"]["threshold"] == 2.0
    assert set(u["tip"]["coverage"]) == {"68", "95"} and u["tip"]["table"]
    assert main(["eval", str(model), str(dataset)]) == 0
    text = capsys.readouterr().out
    assert "tip position error" in text and "Jacobian" in text
    assert "inside the predicted 68 % interval" in text and "drift: D = " in text
    assert main(["pose", "--model", str(model), "--q", "home"]) == 0
    text = capsys.readouterr().out
    assert "95 % bound" in text and "ensemble of 5" in text


def test_fit_seeds_and_ffnet(dataset, tmp_path, capsys):
    out = tmp_path / "many"
    args = ["fit", str(dataset), "-o", str(out), "--seeds", "2", "--method", "ffnet"]
    assert main([*args, "--epochs", "2", "--no-progress", *FAST]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [r["seed"] for r in summary["seeds"]] == [0, 1]
    a, b = load_model(out / "seed_0"), load_model(out / "seed_1")
    assert a.meta["method"] == "ffnet" and a.meta["seed"] == 0 and b.meta["seed"] == 1
    assert not np.array_equal(a.pose(np.zeros(7)), b.pose(np.zeros(7)))
    assert "seed 1" in capsys.readouterr().out


def test_fit_saves_each_model_and_the_summary_once(dataset, tmp_path, monkeypatch):
    import kinlearn.model.folder as folder
    import kinlearn.train.fitting as fitting

    saves, summaries = [], []
    save, summary = folder.save_model, fitting.write_summary

    def counted_save(path, model, *, meta):
        saves.append(path.name)
        return save(path, model, meta=meta)

    def counted_summary(*args, **kwargs):
        summaries.append(1)
        return summary(*args, **kwargs)

    monkeypatch.setattr(folder, "save_model", counted_save)
    monkeypatch.setattr(fitting, "write_summary", counted_summary)
    out = tmp_path / "two"
    args = ["fit", str(dataset), "-o", str(out), "--seeds", "2", "--epochs", "1"]
    assert main([*args, "--no-progress", *FAST]) == 0
    assert saves == ["seed_0", "seed_1"] and summaries == [1]
    # the ground-truth report is in that one save
    doc = json.loads((out / "seed_1" / "model.json").read_text())
    assert doc["metrics"]["test_ground_truth"]["reference"] == "ground_truth"


def test_bad_input_exits_2_with_one_line(dataset, model, tmp_path, capsys):
    cases = [
        ["fit", str(dataset), "-o", str(tmp_path / "x"), "--set", "bogus=1"],
        ["fit", str(dataset), "-o", str(tmp_path / "x"), "--set", "epochs"],
        ["fit", str(dataset), "-o", str(tmp_path / "x"), "--method", "svm"],
        ["fit", str(dataset), "-o", str(tmp_path / "x"), "--preset", "quick"],
        ["fit", str(tmp_path / "no-such-dataset"), "-o", str(tmp_path / "x")],
        ["fit", str(dataset), "-o", str(model)],  # exists
        ["eval", str(tmp_path / "no-model"), str(dataset)],
    ]
    empty = tmp_path / "empty"
    empty.mkdir()
    cases.append(["fit", str(empty), "-o", str(tmp_path / "y")])
    for argv in cases:
        capsys.readouterr()
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's own errors (unknown choice)
            code = exc.code
        assert code == 2, argv
        err = capsys.readouterr().err.strip()
        assert err and "Traceback" not in err and len(err.splitlines()) == 1, (argv, err)


def test_eval_refuses_other_robot_and_tampered_model(dataset, model, tmp_path, capsys):
    m = load_model(model)
    other = tmp_path / "other"
    m._identity = {**m.robot_identity, "limits_hash": "0000000000000000"}
    save_model(other, m, meta=m.meta)
    assert main(["eval", str(other), str(dataset)]) == 2
    assert "identity" in capsys.readouterr().err
    doc = json.loads((model / "model.json").read_text())
    doc["training_range"]["upper"][0] += 1.0
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "model.json").write_text(json.dumps(doc))
    (bad / "model.safetensors").write_bytes((model / "model.safetensors").read_bytes())
    assert main(["eval", str(bad), str(dataset)]) == 2
    assert "edited" in capsys.readouterr().err


def test_fit_on_an_incomplete_dataset_warns(tmp_path, capsys):
    """Issue #15 item 6: one warning line on stderr, then the fit runs on what is there."""
    from kinlearn.collect.collector import collect

    class Stop(Exception):
        pass

    def progress(p):
        if p.event == "done" and p.motion == 2:
            raise Stop

    data = tmp_path / "partial"
    with pytest.raises(Stop):
        collect("iiwa14", data, motions=5, samples_per_motion=40, seed=1, progress=progress)
    out = tmp_path / "m"
    argv = ["fit", str(data), "-o", str(out), "--epochs", "1", "--no-progress", *FAST]
    assert main(argv) == 0
    err = capsys.readouterr().err
    warning = [line for line in err.splitlines() if "incomplete" in line]
    assert warning == [
        f"kinlearn fit: warning: dataset {data} is incomplete: 3 of 5 planned motions "
        "finished (`kinlearn collect ... --resume` continues it)"
    ]
    assert (out / "model.json").is_file()


def test_a_finished_training_is_kept_when_its_folder_cannot_be_written(
    dataset, tmp_path, monkeypatch, capsys
):
    """Issue #15 item 1: a model folder that fails after training (disk full, removed)
    no longer throws the training away: the models go to a rescue folder, named on one
    stderr line, exit 1."""
    import errno
    import re
    import tempfile

    import kinlearn.model.folder as folder

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the rescue folder: in tmp_path
    out = tmp_path / "full"
    save = folder.save_model

    def disk_full(path, model, *, meta):
        if out in (path, *path.parents):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return save(path, model, meta=meta)

    monkeypatch.setattr(folder, "save_model", disk_full)
    args = ["fit", str(dataset), "-o", str(out), "--seeds", "2", "--epochs", "1"]
    assert main([*args, "--no-progress", *FAST]) == 1
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    found = re.fullmatch(
        rf"kinlearn fit: error: {re.escape(str(out))}: --output: cannot save the model folder "
        r"\(No space left on device \(.*\)\); the trained models are kept in the rescue "
        r"folder (.*kinlearn-rescue-full-.*)",
        lines[0],
    )
    assert found, lines[0]
    rescue = Path(found.group(1))
    assert rescue.parent == tmp_path
    assert [load_model(rescue / f"seed_{k}").meta["seed"] for k in (0, 1)] == [0, 1]
    summary = json.loads((rescue / "summary.json").read_text())
    assert [r["seed"] for r in summary["seeds"]] == [0, 1]
    assert f"summary: {rescue / 'summary.json'}" in captured.out
    assert not out.exists()  # created for the fit, left empty: removed
