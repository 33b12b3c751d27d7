"""The bad-input corpus of issue #15: every case, run in process (the CLI's ``main`` called
directly, no new Python per case).

A case is an argument list (built from the shared fixtures), the exit code it must give,
and a regular expression the **one** line it prints on stderr must match (it names the
file and the field). No case may print a traceback. ``item`` is the issue's item number;
``held`` marks cases that were already handled before #15 (kept so they stay handled).
The driver's cases (items 2, 10-CAN, 13) live in tests/drivers/test_driver_cli.py with the
same rules.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from kinlearn.cli.main import main
from kinlearn.hal.config import RobotConfig


@dataclass(frozen=True)
class Env:
    """What a case builds its arguments from: shared fixtures and a fresh folder."""

    dataset: Path  # a finished soft3cc dataset (never modified: cases edit copies)
    tmp: Path  # this case's own empty folder

    def dataset_copy(self, edit: Callable[[dict], object] | None = None) -> str:
        """A copy of the dataset, its meta.json edited by ``edit(meta)``."""
        target = self.tmp / "dataset"
        shutil.copytree(self.dataset, target)
        if edit is not None:
            meta = json.loads((target / "meta.json").read_text())
            edit(meta)
            (target / "meta.json").write_text(json.dumps(meta, indent=1))
        return str(target)


@dataclass(frozen=True)
class Case:
    id: str
    item: str
    argv: Callable[[Env], list[str]]
    says: str
    code: int = 2


def _relabel(meta: dict, **config) -> None:
    """Edit the robot config and every field derived from it: a consistent meta.json."""
    meta["robot_config"].update(config)
    desc = RobotConfig.model_validate(meta["robot_config"]).robot_description()
    meta["robot_identity"] = desc.identity()
    for key in ("sample_period", "control_period"):
        meta[key] = meta["excitation"][key] = meta["robot_config"][key]


def _on_dataset(command: str, edit, says: str, item: str, name: str) -> list[Case]:
    """The same edited dataset given to ``info`` and to ``fit``: both refuse it."""
    commands = {
        "info": lambda e: ["info", e.dataset_copy(edit)],
        "fit": lambda e: ["fit", e.dataset_copy(edit), "-o", str(e.tmp / "m"), "--no-progress"],
    }
    return [Case(f"{c} {name}", item, commands[c], says) for c in command.split(",")]


META = r"/dataset/meta.json: "
CASES: list[Case] = [
    # -- item 4: meta.json validated, cross-checked against the motion files ------------
    *_on_dataset(
        "info,fit",
        lambda m: m.update(sample_period="0.1"),
        META + r"sample_period: Input should be a valid number",
        "4",
        "sample_period as a string",
    ),
    *_on_dataset(
        "info,fit",
        lambda m: m.pop("robot_identity"),
        META + r"robot_identity: required field is missing",
        "4",
        "robot_identity missing",
    ),
    *_on_dataset(
        "info,fit",
        lambda m: m.update(sample_period=0.2),
        META + r"sample_period: 0.2 differs from the robot config",
        "4",
        "sample_period edited",
    ),
    *_on_dataset(
        "info,fit",
        lambda m: m["robot_config"]["limits"]["upper"].__setitem__(0, 9.0),
        META + r"robot_identity.limits_hash: .* \(the limits in robot_config were edited\?\)",
        "4",
        "a limit edited",
    ),
    *_on_dataset(
        "info,fit",
        lambda m: _relabel(m, name="paper7dof"),
        META + r"robot_config.name: 'paper7dof', but motion_0000.safetensors was recorded "
        r"with 'soft3cc'",
        "4",
        "relabelled as paper7dof",
    ),
    *_on_dataset(
        "info,fit",
        lambda m: _relabel(m, sample_period=0.2),
        META + r"robot_config.sample_period: 0.2, but motion_0000.safetensors was recorded",
        "4",
        "sample_period edited consistently",
    ),
    Case(
        "info meta.json not UTF-8",
        "4 held",
        lambda e: ["info", _write(e.dataset_copy(), "meta.json", b'{"x": "\xff"}')],
        META + r"cannot read: 'utf-8' codec can't decode",
    ),
    Case(
        "info truncated motion",
        "4 held",
        lambda e: ["info", _truncate(e.dataset_copy(), "motion_0001.safetensors")],
        r"/dataset/motion_0001.safetensors: checksum mismatch",
    ),
    # -- item 5: resume refuses a damaged motion unless asked to record it again ---------
    Case(
        "collect --resume damaged motion",
        "5",
        lambda e: [
            "collect",
            *SMALL,
            "-o",
            _truncate(e.dataset_copy(), "motion_0000.safetensors"),
            "--resume",
            "--no-progress",
        ],
        r"/dataset/motion_0000.safetensors: checksum mismatch.*--rerecord-damaged moves it",
    ),
    Case(
        "collect --rerecord-damaged without --resume",
        "5",
        lambda e: [
            "collect",
            *SMALL,
            "-o",
            e.dataset_copy(),
            "--rerecord-damaged",
            "--no-progress",
        ],
        r"--rerecord-damaged: --rerecord-damaged needs --resume",
    ),
    Case(
        "collect --resume other seed",
        "5 held",
        lambda e: [
            "collect",
            *SMALL[:-1],
            "9",
            "-o",
            e.dataset_copy(),
            "--resume",
            "--no-progress",
        ],
        META + r"seed: cannot resume: the dataset was recorded with 2, this run has 9",
    ),
]

SMALL = ["--robot", "soft3cc", "--motions", "2", "--samples", "20", "--seed", "2"]


def _write(folder: str, name: str, data: bytes) -> str:
    (Path(folder) / name).write_bytes(data)
    return folder


def _truncate(folder: str, name: str) -> str:
    f = Path(folder) / name
    f.write_bytes(f.read_bytes()[:-64])
    return folder


@pytest.fixture(scope="module")
def env_dataset(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("corpus") / "soft3cc"
    assert main(["collect", *SMALL, "-o", str(folder), "--no-progress"]) == 0
    return folder


def _run(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exit_:  # argparse's own errors
        return exit_.code


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, env_dataset, tmp_path, capsys):
    env = Env(dataset=env_dataset, tmp=tmp_path)
    argv = case.argv(env)
    capsys.readouterr()
    code = _run(argv)
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err, err
    assert code == case.code, (code, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert re.search(case.says, lines[0]), lines[0]
