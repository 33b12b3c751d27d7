"""``kinlearn execute`` and ``kinlearn pose`` never import torch (a model folder is loaded by
its kind's numpy evaluator; torch is for training only)."""

from __future__ import annotations

import subprocess
import sys

from dh_arm import dh_chain_model

from kinlearn.hal.registry import open_robot, shipped_paths
from kinlearn.model.folder import save_model

SCRIPT = """
import sys
from kinlearn.cli.main import main
execute = main(["execute", {path!r}, "--model", {model!r}, "--dry-run", "-o", {out!r}])
pose = main(["pose", "--robot", "iiwa14", "--q=0,0.785,0,-1.571,0,0,0", "--json"])
print("RESULT", execute, pose, "torch" in sys.modules)
"""


def test_execute_and_pose_never_import_torch(tmp_path):
    with open_robot("iiwa14") as handle:
        identity = handle.robot.ground_truth().robot_identity
    # the analytic iiwa14 written exactly as a chain model: the dry run plans for real
    save_model(tmp_path / "model", dh_chain_model(robot_identity=identity), meta={})
    code = SCRIPT.format(
        path=str(shipped_paths()["iiwa14/infinity"]),
        model=str(tmp_path / "model"),
        out=str(tmp_path / "run"),
    )
    run = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "RESULT 0 0 False", run.stdout + run.stderr
    assert (tmp_path / "run" / "metrics.json").is_file()
