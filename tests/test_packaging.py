"""Build the wheel, install it into a fresh venv outside the repo, run the CLI from there."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> tuple[Path, str]:
    """The wheel and the build's output (warnings included)."""
    out = tmp_path_factory.mktemp("dist")
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(REPO),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(out),
        ],
        check=True,
        cwd=out,
        capture_output=True,
        text=True,
    )
    (whl,) = out.glob("kinlearn-*.whl")
    return whl, run.stdout + run.stderr


@pytest.fixture(scope="module")
def wheel(built) -> Path:
    return built[0]


def test_build_declares_its_data_no_setuptools_warning(built):
    # data folders (robots/iiwa14, …) taken for packages warned on every install
    assert "absent from the `packages` configuration" not in built[1], built[1]


def test_editable_install_prints_nothing(tmp_path):
    """Issue #15 item 17: `make setup` (an editable install) printed setuptools warnings;
    the data-folder ones are gone (above), and the Makefile's EDITABLE_ENV hides the one
    note every editable install with a package-dir mapping prints."""
    import re
    import shlex

    makefile = (REPO / "Makefile").read_text()
    (line,) = re.findall(r"^EDITABLE_ENV := (.*)$", makefile, flags=re.M)
    assert "$(EDITABLE_ENV) $(BIN)/pip install --quiet -e" in makefile
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    env.update(dict(item.split("=", 1) for item in shlex.split(line)))
    build = f"from setuptools import build_meta as b; b.build_editable({str(tmp_path)!r})"
    run = subprocess.run(
        [sys.executable, "-c", build], cwd=REPO, env=env, capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    assert list(tmp_path.glob("kinlearn-*.whl"))
    warnings = [ln for ln in run.stderr.splitlines() if "Warning" in ln or "!!" in ln]
    assert warnings == [], run.stderr


def test_every_subpackage_is_in_the_wheel(wheel: Path):
    names = set(zipfile.ZipFile(wheel).namelist())
    for init in sorted((REPO / "kinlearn").rglob("__init__.py")):
        rel = init.relative_to(REPO).as_posix()
        assert rel in names, f"{rel} missing: add its package to pyproject's packages"


def test_wheel_maps_everything_under_kinlearn(wheel: Path):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"kinlearn"}, tops
    # robot descriptions and calibration defaults ship as package data
    assert any(n.startswith("kinlearn/robots/iiwa14/") and n.endswith(".xml") for n in names)
    assert any(n.startswith("kinlearn/robots/") and n.endswith("robot.yaml") for n in names)
    assert any(n.startswith("kinlearn/calibration/defaults/") for n in names)
    # and so do the path files, with their robot
    for robot in ("iiwa14", "paper7dof", "soft3cc"):
        assert f"kinlearn/robots/{robot}/paths/infinity.yaml" in names


@pytest.mark.slow
def test_wheel_installs_and_runs_outside_the_repo(wheel: Path, tmp_path: Path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q"]
    subprocess.run([*pip, "torch==2.13.0"], check=True)
    subprocess.run([*pip, str(wheel)], check=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    exe = venv / "bin" / "kinlearn"
    work = tmp_path / "elsewhere"
    work.mkdir()
    help_ = subprocess.run([str(exe), "--help"], cwd=work, env=env, capture_output=True, text=True)
    assert help_.returncode == 0, help_.stderr
    assert "collect" in help_.stdout and "fit" in help_.stdout and "execute" in help_.stdout
    robots = subprocess.run([str(exe), "robots"], cwd=work, env=env, capture_output=True, text=True)
    assert robots.returncode == 0, robots.stderr
    for name in ("iiwa14", "paper7dof", "soft3cc"):
        assert name in robots.stdout
    # the installed package resolves its data inside the venv, not in this repo
    where = subprocess.run(
        [
            str(venv / "bin" / "python"),
            "-c",
            "import kinlearn.robots as r, kinlearn.calibration as c;"
            "from kinlearn.hal.registry import shipped_paths;"
            "print(r.__file__); print(c.__file__); print(shipped_paths()['iiwa14/infinity'])",
        ],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    lines = where.stdout.split()
    assert len(lines) == 3, where.stdout
    for line in lines:
        assert str(venv) in line and str(REPO) not in line
    site = Path(
        subprocess.run(
            [
                str(venv / "bin" / "python"),
                "-c",
                "import sysconfig; print(sysconfig.get_paths()['purelib'])",
            ],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    for generic in ("robots", "drivers", "calibration", "tools", "tests"):
        assert not (site / generic).exists(), f"{generic} leaked into site-packages"
