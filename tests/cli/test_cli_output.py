"""What the CLI prints and how it ends (#15 items 14, 15, 16): a line per stage off a
terminal, no traceback into a closed pipe, SIGTERM as a controlled stop with exit 143."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from kinlearn.cli.main import main
from kinlearn.data.dataset import Dataset

COLLECT = ["collect", "--robot", "soft3cc", "--motions", "3", "--samples", "20", "--seed", "1"]


def test_no_progress_bar_off_a_terminal_but_a_line_per_stage(tmp_path, capsys):
    assert main([*COLLECT, "-o", str(tmp_path / "d")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err and "%|" not in err, err  # no bar redrawn into a log
    assert err.splitlines() == [f"collect: motion {i}/3 recorded (20 samples)" for i in (1, 2, 3)]
    fit = ["fit", str(tmp_path / "d"), "-o", str(tmp_path / "m"), "--epochs", "8"]
    fit += ["--set", "threads=1", "--set", "ensemble_members=1"]
    assert main(fit) == 0
    err = capsys.readouterr().err
    assert "\r" not in err and "%|" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("fit seed 0: ")]
    assert [ln.split(",")[0] for ln in lines] == [f"fit seed 0: epoch {e}/8" for e in (2, 4, 6, 8)]


def test_sigterm_during_collect_keeps_the_finished_motions(tmp_path, capsys, monkeypatch):
    from kinlearn.collect.collector import Collector

    real = Collector.record_motion

    def record_motion(self, index, **kw):
        if index == 1:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(self, index, **kw)

    monkeypatch.setattr(Collector, "record_motion", record_motion)
    assert main([*COLLECT, "-o", str(tmp_path / "d"), "--no-progress"]) == 143
    assert capsys.readouterr().err.strip() == "kinlearn collect: terminated"
    assert Dataset.open(tmp_path / "d").motion_indices == [0]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


class _ClosedPipe:
    def write(self, text):
        raise BrokenPipeError(32, "Broken pipe")

    def flush(self):
        raise BrokenPipeError(32, "Broken pipe")


def test_output_into_a_closed_pipe_in_process(monkeypatch, capsys):
    monkeypatch.setattr(sys, "stdout", _ClosedPipe())
    assert main(["robots"]) == 141
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.multiprocess
def test_output_into_a_closed_pipe_no_traceback():
    """``kinlearn robots | head -0``: the reader is gone before anything is written."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "kinlearn.cli.main", "robots", "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # as `head` does once it has what it wants
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141
    assert err == "", err


def test_a_result_that_cannot_be_saved_anywhere_is_a_runtime_failure(tmp_path, monkeypatch):
    """Rescue folder (#15 items 1, 14): the result goes there when its folder fails; when
    the rescue folder fails too, a failure while running (exit 1, not 2: the input was
    fine), naming both, and no empty rescue folder is left behind."""
    import errno
    import re
    import tempfile
    from pathlib import Path

    from kinlearn.cli.outputs import save_with_rescue
    from kinlearn.errors import RuntimeFailure

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))  # rescue folders: here
    (tmp_path / "tmp").mkdir()
    out = tmp_path / "run"
    written = []

    def fails_in_out(folder: Path):
        if folder == out:
            raise OSError(errno.ENOSPC, "No space left on device", str(folder))
        (folder / "metrics.json").write_text("{}")
        written.append(folder)

    rescue, reason = save_with_rescue(out, fails_in_out)
    assert written == [rescue] and rescue.name.startswith("kinlearn-rescue-run-")
    assert rescue.parent == tmp_path / "tmp"
    assert reason == f"No space left on device ({out})"
    (rescue / "metrics.json").unlink()
    rescue.rmdir()

    def disk_full(folder: Path):
        raise OSError(errno.ENOSPC, "No space left on device", str(folder))

    with pytest.raises(RuntimeFailure) as caught:
        save_with_rescue(out, disk_full)
    assert caught.value.exit_code == 1
    assert re.fullmatch(
        rf"{re.escape(str(out))}: --output: cannot save \(No space left on device \(.*\)\), "
        r"nor in the rescue folder .*kinlearn-rescue-run-\w+: No space left on device .*",
        str(caught.value),
    ), str(caught.value)
    assert list((tmp_path / "tmp").iterdir()) == []  # no empty rescue folder left


def test_collect_summary_clock_line_without_a_drift_sigma():
    """One motion estimates no drift 1σ (None): the summary says so instead of crashing."""
    from kinlearn.cli.collect import _clock_lines

    ta = {"method": "estimated", "shift_at_t_ref": 3.209, "sigma_shift_at_t_ref": 3.9e-5,
          "t_ref": 1.0, "d": 3.0e-5, "sigma_d": None}  # fmt: skip
    (line,) = _clock_lines({"time_alignment": ta})
    assert "shift 3209.000 ms (1σ 0.039 ms)" in line and "(1σ not estimated)" in line
