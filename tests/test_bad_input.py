"""The bad-input corpus of issue #15: every case, run in process (the CLI's ``main`` called
directly, no new Python per case).

A case is an argument list (built from the shared fixtures), the exit code it must give,
and a regular expression the **one** line it prints on stderr must match (it names the
file and the field). No case may print a traceback. ``item`` is the issue's item number;
``held`` marks cases that were already handled before #15 (kept so they stay handled).
The driver's cases (items 2, 3, 10, 13, from the drvsec branch) are here too; its Ctrl-C
exit code test stays in tests/drivers/test_driver_cli.py.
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
from kinlearn.hal.registry import shipped_paths, shipped_robots

SOFT3CC = shipped_robots()["soft3cc"]
REGULATION = shipped_paths()["soft3cc/regulation"]


def _bytes(x: str | bytes) -> bytes:
    return x if isinstance(x, bytes) else x.encode()


@dataclass(frozen=True)
class Env:
    """What a case builds its arguments from: shared fixtures and a fresh folder."""

    dataset: Path  # a finished soft3cc dataset (never modified: cases edit copies)
    model: Path  # a (tiny) soft3cc model fitted on it
    tmp: Path  # this case's own empty folder

    def file(self, name: str, data: bytes | str) -> str:
        """A file in this case's folder."""
        path = self.tmp / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data if isinstance(data, bytes) else data.encode())
        return str(path)

    def robot_yaml(self, old: str, new: str | bytes) -> str:
        """soft3cc's robot.yaml with ``old`` replaced by ``new``."""
        text = SOFT3CC.read_bytes()
        assert old.encode() in text
        return self.file("robot.yaml", text.replace(old.encode(), _bytes(new)))

    def path_yaml(self, old: str = "", new: str | bytes = "") -> str:
        """soft3cc's shipped regulation path with ``old`` replaced by ``new``."""
        text = REGULATION.read_bytes()
        assert old.encode() in text
        return self.file("path.yaml", text.replace(old.encode(), _bytes(new), 1))

    def execute(self, path: str, *extra: str) -> list[str]:
        return ["execute", path, "--model", str(self.model), *extra]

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
    # -- item 1: outputs checked before anything moves or trains ---------------------------
    Case(
        "execute -o an existing file",
        "1",
        lambda e: e.execute(str(REGULATION), "-o", e.file("a_file", "x")),
        r"/a_file: --output: exists and is not a folder",
    ),
    Case(
        "execute -o FILE/sub",
        "1",
        lambda e: e.execute(str(REGULATION), "-o", e.file("a_file", "x") + "/sub"),
        r"/a_file/sub: --output: cannot write the run folder: Not a directory",
    ),
    Case(
        "execute -o /proc/x",
        "1",
        lambda e: e.execute(str(REGULATION), "-o", "/proc/kinlearn-x"),
        r"^kinlearn execute: error: /proc/kinlearn-x: --output: cannot write the run folder",
    ),
    Case(
        "execute -o a previous run",
        "1",
        lambda e: e.execute(
            str(REGULATION), "-o", str(Path(e.file("run/metrics.json", "{}")).parent)
        ),
        r"/run: --output: holds a run already \(--force replaces it\)",
    ),
    *[
        Case(
            f"fit -o {name}",
            "1",
            lambda e, target=target: ["fit", str(e.dataset), "-o", target(e), "--no-progress"],
            says,
        )
        for name, target, says in (
            ("an existing file", lambda e: e.file("a_file", "x"), r"/a_file: --output: exists and"),
            (
                "FILE/sub",
                lambda e: e.file("a_file", "x") + "/sub",
                r"/a_file/sub: --output: cannot write the model folder: Not a directory",
            ),
            ("/proc/x", lambda e: "/proc/kinlearn-x", r"/proc/kinlearn-x: --output: cannot write"),
        )
    ],
    # -- item 9: every training setting finite and in its range, refused before training ----
    *[
        Case(
            f"fit --set {setting}",
            item,
            lambda e, setting=setting: [
                "fit",
                str(e.dataset),
                "-o",
                str(e.tmp / "m"),
                "--epochs",
                "1",
                "--no-progress",
                "--set",
                setting,
            ],
            r"^kinlearn fit: error: settings: " + says,
        )
        for setting, says, item in (
            ("lr=nan", r"lr: nan must be a finite number in \(0, 1\]$", "9"),
            ("lr=inf", r"lr: inf must be a finite number in \(0, 1\]$", "9"),
            ("lr=0", r"lr: 0.0 must be a finite number in \(0, 1\]$", "9 held"),
            ("lr_final=0.5", r"lr_final: 0.5 is above lr \(0.003\)$", "9"),
            ("w1=nan", r"w1: nan must be a finite number in \[0, 1e\+06\]$", "9"),
            ("w2=inf", r"w2: inf must be a finite number in \[0, 1e\+06\]$", "9"),
            ("w3=-1", r"w3: -1.0 must be a finite number in \[0, 1e\+06\]$", "9"),
            ("rate_gain=nan", r"rate_gain: nan must be a finite number in \(0, 1e\+06\]$", "9"),
            (
                "chain_rank=100000",
                r"chain_rank: 100000 must be a finite number in \[1, 128\]$",
                "9",
            ),
            (
                "chain_harmonics=0",
                r"chain_harmonics: 0 must be a finite number in \[1, 8\]$",
                "9 held",
            ),
            (
                "compliance_start=1",
                r"compliance_start: 1.0 must be a finite number in \[0, 1\)$",
                "16",
            ),
            ("batch_size=0", r"batch_size: 0 must be a finite number in \[1, 1e\+06\]$", "9 held"),
            ("threads=-1", r"threads: -1 must be a finite number in \[0, 256\]$", "9"),
            ("lm_rows=0", r"lm_rows: 0 must be a finite number in \[1, 1e\+06\]$", "19"),
            (
                "optimizer=newton",
                r"optimizer: 'newton' not in \('adam', 'lbfgs', 'lm', 'auto'\)$",
                "19",
            ),
            (
                "ensemble_point=median",
                r"ensemble_point: 'median' not in \('anchor', 'mean'\)$",
                "19",
            ),
            (
                "position_layers=100000",
                r"position_layers: \[100000\]: needs 1..8 layers of 1..1024 units$",
                "9",
            ),
        )
    ],
    Case(
        "fit w1=0 w2=0",
        "9",
        lambda e: [
            "fit",
            str(e.dataset),
            "-o",
            str(e.tmp / "m"),
            "--epochs",
            "1",
            "--no-progress",
            "--set",
            "w1=0",
            "--set",
            "w2=0",
        ],
        r"^kinlearn fit: error: settings: w1 and w2 are both 0 for augnet: the loss has no data",
    ),
    Case(
        "fit optimizer=lm on cells",
        "19",
        lambda e: [
            "fit",
            str(e.dataset),
            "-o",
            str(e.tmp / "m"),
            "--epochs",
            "1",
            "--no-progress",
            "--set",
            "optimizer=lm",
            "--set",
            "architecture=cells",
        ],
        r"^kinlearn fit: error: settings: optimizer: lm needs a least-squares model kind",
    ),
    Case(
        "fit --epochs 0",
        "9 held",
        lambda e: ["fit", str(e.dataset), "-o", str(e.tmp / "m"), "--epochs", "0"],
        r"settings: epochs: 0 must be a finite number in \[1, 1e\+06\]$",
    ),
    Case(
        "fit pcc ensemble",
        "17",
        lambda e: [
            "fit",
            str(e.dataset),
            "-o",
            str(e.tmp / "m"),
            "--no-progress",
            "--set",
            "architecture=pcc",
            "--set",
            "ensemble_members=3",
        ],  # fmt: skip
        r"ensemble_members: pcc: a directly fitted model has no ensemble$",
    ),
    Case(
        "fit form_selection=maybe",
        "17",
        lambda e: ["fit", str(e.dataset), "-o", str(e.tmp / "m"), "--set", "form_selection=maybe"],
        r"settings: form_selection: 'maybe' not in \('auto', 'off'\)$",
    ),
    Case(
        "fit --seeds 100000",
        "9",
        lambda e: ["fit", str(e.dataset), "-o", str(e.tmp / "m"), "--seeds", "100000"],
        r"--seeds: 100000: must be 1..1000$",
    ),
    # -- item 7: a YAML file that is not UTF-8 (robot config, path file, calibration) -------
    Case(
        "robot config not UTF-8",
        "7",
        lambda e: ["pose", "--robot", e.robot_yaml("summary: 3-segment", b"summary: caf\xe9")],
        r"/robot.yaml: line 7: not UTF-8 text \(byte 0xe9 cannot be decoded\)",
    ),
    Case(
        "path file not UTF-8",
        "7",
        lambda e: e.execute(e.file("path.yaml", b"robot: soft3cc\n# \xff\xfe\n")),
        r"/path.yaml: line 2: not UTF-8 text \(byte 0xff",
    ),
    # -- issue #17: settings that would record transients as kinematics ---------------
    Case(
        "collect softtendon --settle too short",
        "17",
        lambda e: ["collect", "--robot", "softtendon", "-o", str(e.tmp / "d"), "--settle", "0.1"],
        r"settle: 0.1 s is shorter than the robot's settle time 0.2 s",
    ),
    Case(
        "collect soft3cc --settle (not quasi-static)",
        "17",
        lambda e: ["collect", *SMALL, "-o", str(e.tmp / "d"), "--settle", "0.2"],
        r"settle: a settle wait is for a quasi-static robot",
    ),
    Case(
        "robot config home outside the feasible set",
        "17",
        lambda e: [
            "collect",
            "--robot",
            e.file(
                "softtendon.yaml",
                shipped_robots()["softtendon"]
                .read_text()
                .replace("home: [0.00025, 0.00025, 0.00025,", "home: [0.0007, 0.0007, 0.0007,"),
            ),
            "-o",
            str(e.tmp / "d"),
        ],
        r"softtendon.yaml: home is outside the feasible set \(section 1 common mode",
    ),
    Case(
        "calibration not UTF-8",
        "7",
        lambda e: [
            "collect",
            *SMALL,
            "-o",
            str(e.tmp / "d"),
            "--calibration",
            e.file("calib.yaml", b"\xef\xbb\xbfrobot: soft3cc\n\x80\n"),
            "--no-progress",
        ],
        r"/calib.yaml: line 2: not UTF-8 text \(byte 0x80",
    ),
    Case(
        "robot config duplicate key",
        "7",
        lambda e: ["pose", "--robot", e.robot_yaml("units: rad", "units: rad\nunits: deg")],
        r"/robot.yaml: line 11: duplicate key 'units' \(also on line 10\)",
    ),
    Case(
        "path file alias bomb",
        "8",
        lambda e: e.execute(e.file("path.yaml", BOMB)),
        r"/path.yaml: line \d+: expands to more than 1000000 values through its aliases",
    ),
    # -- item 8: bounded path files, waypoint CSV ---------------------------------------------
    Case(
        "path file of 300 KiB",
        "8",
        lambda e: e.execute(e.path_yaml("robot:", "#" + "x" * 300_000 + "\nrobot:")),
        r"/path.yaml: file is larger than 256 KiB \(path files are limited: give long "
        r"waypoint lists as waypoints_csv: FILE\)",
    ),
    Case(
        "waypoint CSV with a bad header",
        "8",
        lambda e: e.execute(_csv_path(e, "t,x,y,q\n0,0,0,0.08\n1,0,0,0.07\n")),
        r"/wp.csv: line 1: header 't,x,y,q': expected t,x,y,z or t,x,y,z,roll,pitch,yaw",
    ),
    Case(
        "waypoint CSV of 100001 rows",
        "8",
        lambda e: e.execute(_csv_path(e, "t,x,y,z\n" + "0,0,0,0.08\n" * 100_001)),
        r"/wp.csv: 100001 waypoints, more than 100000",
    ),
    Case(
        "waypoint CSV missing",
        "8",
        lambda e: e.execute(e.file("path.yaml", "robot: soft3cc\npath: {waypoints_csv: no.csv}\n")),
        r"/no.csv: file not found",
    ),
    # -- item 10: numbers that must be numbers, and in range -----------------------------------
    *[
        Case(
            f"execute --gain {g}",
            "10",
            lambda e, g=g: e.execute(str(REGULATION), "--gain", g),
            rf"--gain: {re.escape(g)}: must be a finite 0..1000 \(1/s\)",
        )
        for g in ("inf", "nan", "-1", "1e+09")
    ],
    Case(
        "robot config limit as a string",
        "10",
        lambda e: ["pose", "--robot", e.robot_yaml("velocity: [2.0,", "velocity: ['2.0',")],
        r"/robot.yaml: limits.velocity.0: Input should be a valid number",
    ),
    Case(
        "robot config period as a string",
        "10",
        lambda e: [
            "pose",
            "--robot",
            e.robot_yaml("control_period: 0.01", "control_period: '0.01'"),
        ],
        r"/robot.yaml: control_period: Input should be a valid number",
    ),
    Case(
        "path file tolerance as a string",
        "10",
        lambda e: e.execute(e.path_yaml("position: 0.001", "position: '1'")),
        r"/path.yaml: tolerance.position: Input should be a valid number",
    ),
    Case(
        "render --width 100000",
        "10",
        lambda e: ["render", "--robot", "soft3cc", "-o", str(e.tmp / "f.png"), "--width", "100000"],
        r"--width: 100000: must be 16..4096 pixels",
    ),
    Case(
        "render --height 0",
        "10",
        lambda e: ["render", "--robot", "soft3cc", "-o", str(e.tmp / "f.png"), "--height", "0"],
        r"--height: 0: must be 16..4096 pixels",
    ),
    # -- item 11: a negative vector after a space is a value ----------------------------------
    Case(
        "pose --q -0.5,0.3 (too few)",
        "11",
        lambda e: ["pose", "--robot", "soft3cc", "--q", "-0.5,0.3"],
        r"--q: expected 6 values \(rho1, psi1, rho2, psi2, rho3, psi3\), got 2",
    ),
    Case(
        "pose --q -9,0,0,0,0,0 (outside)",
        "11",
        lambda e: ["pose", "--robot", "soft3cc", "--q", "-9,0,0,0,0,0"],
        r"--q: rho1 = -9 outside \[-1.5708, 1.5708\] rad",
    ),
    # -- held before #15 (kept so they stay held) -----------------------------------------------
    Case(
        "unknown robot",
        "held",
        lambda e: ["pose", "--robot", "nosuchbot"],
        r"unknown robot 'nosuchbot'",
    ),
    Case(
        "path file missing",
        "held",
        lambda e: e.execute(str(e.tmp / "nope.yaml")),
        r"/nope.yaml: file not found",
    ),
    Case(
        "path for another robot",
        "held",
        lambda e: e.execute(str(shipped_paths()["iiwa14/infinity"])),
        r"/infinity.yaml: robot: path is for robot 'iiwa14', but the robot is 'soft3cc'",
    ),
    Case(
        "path file NaN size",
        "held",
        lambda e: e.execute(e.path_yaml("position: 0.001", "position: .nan")),
        r"/path.yaml: tolerance.position: Input should be a finite number",
    ),
    Case(
        "fit --set unknown",
        "held",
        lambda e: ["fit", str(e.dataset), "-o", str(e.tmp / "m"), "--set", "bogus=1"],
        r"bogus",
    ),
    Case(
        "model folder missing",
        "held",
        lambda e: ["execute", str(REGULATION), "--model", str(e.tmp / "no-model")],
        r"/no-model: model folder not found",
    ),
]

# -- the drivers (items 2, 3, 10-CAN, 13; drvsec): exit 2 before anything is opened ------------
Z = ["driver", "zenoh", "--robot", "iiwa14"]
C = ["driver", "can", "--robot", "iiwa14", "--interface", "virtual", "--channel", "bad-input"]
R2 = ["driver", "ros2", "--robot", "iiwa14"]
RT = ["driver", "router"]
WATCHDOG = "--watchdog: .*must be a finite number of seconds from 0.02 to 5"
USERS = "users.txt"  # written into the case's folder, the working directory of every case

# item -> [(arguments, what the one stderr line must say)]
DRIVER_CASES: dict[str, list[tuple[list[str], str]]] = {
    # a watchdog that would never trip, or trip at once
    "2": [
        ([*Z, "--watchdog", "nan"], WATCHDOG),
        ([*Z, "--watchdog", "inf"], WATCHDOG),
        ([*Z, "--watchdog=-inf"], WATCHDOG),
        ([*Z, "--watchdog", "0"], WATCHDOG),
        ([*Z, "--watchdog=-1"], WATCHDOG),
        ([*Z, "--watchdog", "-1"], WATCHDOG),  # a negative value after a space (item 11)
        ([*Z, "--watchdog", "1e9"], WATCHDOG),
        ([*Z, "--watchdog", "0.01"], WATCHDOG),
        ([*Z, "--watchdog", "fast"], WATCHDOG),
        ([*C, "--watchdog", "nan"], WATCHDOG),
        (
            ["driver", "zenoh", "--robot", "soft3cc", "--watchdog", "0.03"],
            "--watchdog: 0.03 s is shorter than 4 control periods of soft3cc",
        ),
    ],
    # the driver's other numbers
    "10": [
        ([*Z, "--duration", "nan"], "--duration: nan: must be a finite number"),
        ([*Z, "--rt-priority", "100"], "--rt-priority: 100: must be 0..99"),
        ([*Z, "--cpu-latency", "-5"], "--cpu-latency: -5: must be 0..1000000"),
    ],
    # the CAN bus settings
    "10-CAN": [
        ([*C, "--bitrate", "0"], "--bitrate: 0: must be 1..1000000 bit/s"),
        ([*C, "--bitrate=-5"], "--bitrate: -5: must be 1..1000000"),
        ([*C, "--bitrate", "2000000"], "--bitrate: 2000000: must be 1..1000000"),
        ([*C, "--data-bitrate", "0"], "--data-bitrate: 0: must be 1..10000000"),
        ([*C, "--node-base", "0"], "--node-base: 0: .*CAN node ids are 1..127: use 1..121"),
        ([*C, "--node-base", "125"], "--node-base: 125: the 7 joints take node ids 125..131"),
        ([*C, "--tracker", "garbage"], "--tracker: 'garbage' is not an endpoint"),
    ],
    # endpoints and output files
    "13": [
        ([*Z, "--listen", "garbage"], "--listen: 'garbage' is not an endpoint of the form tcp/"),
        ([*Z, "--listen", "tcp/127.0.0.1:99999"], "--listen: .*port 99999 is outside 1-65535"),
        ([*Z, "--listen", "tcp/127.0.0.1:0"], "port 0 is outside 1-65535"),
        ([*Z, "--listen", "tcp/0.0.0.0:7447"], "--listen: .*not on loopback"),
        ([*Z, "--listen", "udp/127.0.0.1:7447"], "--listen: .*not an endpoint"),
        ([*Z, "--stats", "/proc/x"], "/proc/x: --stats: cannot write"),
        ([*Z, "--stats", "/"], "/: --stats: cannot write: Is a directory"),
        ([*C, "--stats", "/proc/x"], "/proc/x: --stats: cannot write"),
        ([*Z, "--robot", "iiwa14-zenoh"], "backend: the driver serves a simulated robot"),
        ([*Z, "--robot", "no-such-robot"], "no-such-robot"),
    ],
    # TLS, authentication, access control
    "3": [
        (
            [*Z, "--tls-certificate", "c.pem", "--tls-private-key", "k.pem"],
            "endpoint: tls options need a tls/ endpoint",
        ),
        (
            [*Z, "--listen", "tls/127.0.0.1:7447", "--tls-certificate", "/nonexistent/c.pem"]
            + ["--tls-private-key", "/nonexistent/k.pem"],
            "/nonexistent/c.pem: tls.root_ca_certificate|/nonexistent/c.pem: tls.certificate: file",
        ),
        ([*Z, "--listen", "tls/127.0.0.1:7447"], "tls: a tls/ endpoint needs tls options"),
        ([*Z, "--tls-root-ca", "ca.pem"], "--tls-root-ca: the listener's root CA is for client"),
        ([*Z, "--operator", "alice"], "access: access control matches authenticated names"),
        (
            [*Z, "--auth-dictionary", USERS, "--observer", "bob"],
            "access: observers need named operators",
        ),
        (
            [*Z, "--auth-dictionary", "/nonexistent/users"],
            "/nonexistent/users: auth.dictionary_file",
        ),
    ],
    # the simulated ROS 2 arm and the router stand-in (#20)
    "20": [
        ([*R2, "--watchdog", "nan"], WATCHDOG),
        ([*R2, "--router", "garbage"], "--router: 'garbage' is not an endpoint"),
        ([*R2, "--router", "tcp/10.1.2.3:7447"], "--router: .*not on loopback"),
        ([*R2, "--domain-id", "233"], "--domain-id: 233: must be 0..232"),
        ([*R2, "--robot", "iiwa14-ros2"], "backend: the driver serves a simulated robot"),
        ([*R2, "--joint-names", "a,b"], "--joint-names: expected 7 distinct names"),
        ([*R2, "--joint-names", ","], "--joint-names: expected comma-separated joint names"),
        (
            [*R2, "--controller-joints", "a,b,c,d,e,f,g"],
            "--controller-joints: must be a permutation",
        ),
        ([*R2, "--joint-state-order", "joint1"], "--joint-state-order: must be a permutation"),
        ([*R2, "--auth-user", "kinlearn"], "auth: --auth-user and --auth-password go together"),
        (
            [*R2, "--router", "tls/127.0.0.1:7447", "--tls-root-ca", "/nonexistent/ca.pem"],
            "--mode: a peer over TLS listens too .*use --mode client",
        ),
        (
            [*R2, "--mode", "client", "--router", "tls/127.0.0.1:7447"]
            + ["--tls-root-ca", "/nonexistent/ca.pem"],
            "/nonexistent/ca.pem: tls.root_ca_certificate: file not found",
        ),
        ([*R2, "--stats", "/proc/x"], "/proc/x: --stats: cannot write"),
        ([*R2, "--tracker-topic", "/a-b/pose"], "--tracker-topic: topic '/a-b/pose' is not a"),
        ([*RT, "--listen", "garbage"], "--listen: 'garbage' is not an endpoint"),
        ([*RT, "--listen", "tcp/0.0.0.0:7447"], "--listen: .*not on loopback"),
        ([*RT, "--tls-root-ca", "ca.pem"], "--tls-root-ca: the listener's root CA is for client"),
        ([*RT, "--acl", "/nonexistent/acl.json5"], "/nonexistent/acl.json5: --acl: cannot read"),
        ([*RT, "--acl", USERS], "--acl: invalid access_control"),
        (
            [*RT, "--auth-dictionary", "/nonexistent/users"],
            "/nonexistent/users: auth.dictionary_file",
        ),
    ],
}
CASES += [
    Case(" ".join(argv[1:]), item, lambda e, argv=argv: argv, says)
    for item, cases in DRIVER_CASES.items()
    for argv, says in cases
]

# a "billion laughs": 10 aliases per level, 7 levels = 10^7 values from 200 bytes
BOMB = b"l0: &l0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + b"".join(
    f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 10)}]\n".encode() for i in range(1, 7)
)


def _csv_path(e: Env, csv: str) -> str:
    e.file("wp.csv", csv)
    return e.file(
        "path.yaml", "robot: soft3cc\ncontrolled: [x, y, z]\npath:\n  waypoints_csv: wp.csv\n"
    )


SMALL = ["--robot", "soft3cc", "--motions", "4", "--samples", "20", "--seed", "2"]


def _write(folder: str, name: str, data: bytes) -> str:
    (Path(folder) / name).write_bytes(data)
    return folder


def _truncate(folder: str, name: str) -> str:
    f = Path(folder) / name
    f.write_bytes(f.read_bytes()[:-64])
    return folder


@pytest.fixture(scope="module")
def shared(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("corpus")
    assert main(["collect", *SMALL, "-o", str(root / "soft3cc"), "--no-progress"]) == 0
    fit = ["fit", str(root / "soft3cc"), "-o", str(root / "model"), "--epochs", "2"]
    assert main([*fit, "--set", "threads=1", "--no-progress"]) == 0
    return root / "soft3cc", root / "model"


def _run(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exit_:  # argparse's own errors
        return exit_.code


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, shared, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # relative names (the driver's users.txt) are the case's own
    (tmp_path / USERS).write_text("alice:pw\nbob:pw\n")
    env = Env(dataset=shared[0], model=shared[1], tmp=tmp_path)
    argv = case.argv(env)
    capsys.readouterr()
    code = _run(argv)
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err, err
    assert code == case.code, (code, err)
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("WARNING ")]
    assert len(lines) == 1, err
    assert re.search(case.says, lines[0]), lines[0]
    # refused before anything ran, moved or was served
    assert "moved" not in out and "run folder:" not in out and "serving" not in out
