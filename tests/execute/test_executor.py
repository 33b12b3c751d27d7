"""The executor and ``kinlearn execute``: identity checks, tracking, lost links, Ctrl-C.

The simulated iiwa14 is the robot; its ground truth stands in for the learned model
where the point is that the IK and executor add no error of their own.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from kinlearn.cli.main import main
from kinlearn.errors import ConfigError, InputError, LinkLostError
from kinlearn.execute.executor import ExecuteSettings, Executor
from kinlearn.execute.run_folder import write_run_folder
from kinlearn.execute.tasks import load_path, parse_path
from kinlearn.hal.registry import load_robot_config, open_robot, shipped_paths
from kinlearn.hal.samples import JointSample

PATHS = shipped_paths()

SHORT = {
    "robot": "iiwa14",
    "path": {
        "duration": 3.0,
        "samples": 60,
        "generator": {"type": "infinity", "centre": [0.55, 0.0, 0.45], "size": [0.3, 0.15],
                      "plane": "yz", "rpy": [3.141593, 0.0, 3.141593]},
    },
}  # fmt: skip


def _ground_truth(name="iiwa14"):
    with open_robot(name) as h:
        return h.robot.ground_truth()


class _RangeModel:
    """A model with a training range (the ground truth, restricted)."""

    def __init__(self, inner, lower, upper):
        self.inner, self.training_range = inner, (np.asarray(lower), np.asarray(upper))

    @property
    def robot_identity(self):
        return self.inner.robot_identity

    def pose(self, theta):
        return self.inner.pose(theta)

    def pose_and_jacobian(self, theta):
        return self.inner.pose_and_jacobian(theta)


def _write(tmp_path, data, name="path.yaml"):
    file = tmp_path / name
    file.write_text(yaml.safe_dump(data))
    return file


@pytest.fixture
def gt_model(monkeypatch):
    """``kinlearn execute`` with the robot's ground truth in place of a model folder."""
    import kinlearn.cli.execute as cli

    monkeypatch.setattr(cli, "_load_model", lambda folder: _ground_truth(Path(folder).name))


# -- tracking -----------------------------------------------------------------------------


def test_ground_truth_model_tracks_infinity_to_1mm(gt_model, tmp_path):
    """With the exact model the whole chain (IK, Ruckig, HAL, sim) adds ≤ 1 mm."""
    out = tmp_path / "run"
    code = main(["execute", str(PATHS["iiwa14/infinity"]), "--model", "iiwa14",
                 "-o", str(out), "--plot"])  # fmt: skip
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    ev = m["evaluation"]
    assert ev["samples_reached"] == 100 and ev["status"] == "completed"
    assert ev["eps_p_mm"]["mean"] <= 1.0 and ev["eps_p_mm"]["max"] <= 1.0
    assert ev["geodesic_deg"]["mean"] < 0.05 and ev["eps_rpy"]["mean"] < 1e-6
    for name in ("config.yaml", "desired_path.csv", "commanded.csv", "measured.csv",
                 "planned.csv", "path.png", "error.png"):  # fmt: skip
        assert (out / name).is_file(), name
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["robot"]["name"] == "iiwa14" and cfg["path"]["robot"] == "iiwa14"
    desired = np.genfromtxt(out / "desired_path.csv", delimiter=",", names=True)
    assert desired.shape == (100,)


def test_square_with_varying_yaw_and_regulation(tmp_path):
    gt = _ground_truth()
    with open_robot("iiwa14") as h:
        ex = Executor(h, gt)
        ex.connect()
        plan = ex.plan(load_path(PATHS["iiwa14/square"]))
        rec = ex.run(plan)
        ev = ex.evaluate(plan, rec)
    assert rec.status == "completed"
    assert ev["eps_p_mm"]["mean"] < 1.0 and ev["geodesic_deg"]["max"] < 0.1
    # regulation: 10 of the example's targets, one batch, executed one after the other
    spec = load_path(PATHS["iiwa14/regulation"])
    content = dict(spec.content)
    content["regulation"] = {**content["regulation"],
                             "targets": content["regulation"]["targets"][:10]}  # fmt: skip
    spec = parse_path(content)
    with open_robot("iiwa14") as h:
        ex = Executor(h, gt)
        ex.connect()
        plan = ex.plan(spec)
        rec = ex.run(plan)
        ev = ex.evaluate(plan, rec)
    assert rec.status == "completed" and ev["samples_reached"] == 10
    assert ev["eps_p_mm"]["max"] < 0.1


def test_dry_run_moves_nothing(gt_model, tmp_path, monkeypatch):
    import kinlearn.hal.registry as registry

    handles = []
    real = registry.open_robot

    def spy(config):
        handles.append(real(config))
        return handles[-1]

    monkeypatch.setattr(registry, "open_robot", spy)
    out = tmp_path / "dry"
    code = main(["execute", str(_write(tmp_path, SHORT)), "--model", "iiwa14", "--dry-run",
                 "-o", str(out)])  # fmt: skip
    assert code == 0
    robot = handles[0].robot
    assert robot.sim_time == 0.0  # no write() ever happened
    assert (out / "planned.csv").is_file() and not (out / "commanded.csv").exists()


# -- identity and bad input: nothing moves ------------------------------------------------


def test_model_for_another_robot_is_refused():
    with open_robot("iiwa14") as h:
        ex = Executor(h, _ground_truth("paper7dof"))
        with pytest.raises(InputError, match="robot identity mismatch on 'name'"):
            ex.connect()
        assert h.robot.state.value == "unconfigured"


def test_reported_limits_must_match_the_config(monkeypatch):
    from dataclasses import replace

    with open_robot("iiwa14") as h:
        real = h.robot._configure
        monkeypatch.setattr(
            h.robot, "_configure", lambda: replace(real(), velocity=real().velocity * 2)
        )
        ex = Executor(h, _ground_truth())
        with pytest.raises(InputError, match="limits_hash"):
            ex.connect()
        assert h.robot.state.value != "active" and h.robot.sim_time == 0.0


@pytest.mark.parametrize(
    "change,field",
    [
        ({"robot": "soft3cc"}, "robot"),
        ({"regulation": {"targets": [{"position": [2.5, 0, 0.5], "rpy": [0, 0, 0]}]}, "path": None},
         "regulation.targets.0"),
        ({"path": {**SHORT["path"], "generator": {**SHORT["path"]["generator"],
                                                  "centre": [1.2, 0, 0.45]}}}, "path"),
    ],
    ids=["another robot", "unreachable target", "unreachable path"],
)  # fmt: skip
def test_bad_tasks_exit_2_before_motion(gt_model, tmp_path, capsys, change, field):
    data = {**SHORT, **change}
    data = {k: v for k, v in data.items() if v is not None}
    file = _write(tmp_path, data)
    code = main(["execute", str(file), "--model", "iiwa14", "-o", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and str(file) in err and f": {field}: " in err, err
    assert not (tmp_path / "run").exists()


def test_unreachable_regulation_target_can_be_run_as_the_paper_did():
    targets = [
        {"position": [0.5, 0.1, 0.5], "rpy": [3.141593, 0.0, 3.141593]},
        {"position": [2.5, 0.0, 0.5], "rpy": [0.0, 0.0, 0.0]},  # beyond reach
    ]
    data = {"robot": "iiwa14", "regulation": {"targets": targets, "settle": 0.05}}
    with open_robot("iiwa14") as h:
        ex = Executor(h, _ground_truth())
        ex.connect()
        with pytest.raises(ConfigError, match="target 1 is unreachable"):
            ex.plan(parse_path(data))
        data["regulation"]["on_unreachable"] = "run"
        plan = ex.plan(parse_path(data))
        assert any("run anyway" in w for w in plan.warnings)
        rec = ex.run(plan)
        ev = ex.evaluate(plan, rec)
    assert rec.status == "completed" and ev["samples_reached"] == 2
    assert ev["eps_p_mm"]["max"] > 500  # the unreachable one is counted, not hidden


def test_training_range_is_checked_before_motion(tmp_path):
    d = load_robot_config("iiwa14").robot_description()
    narrow = _RangeModel(_ground_truth(), d.lower * 0.1, d.upper * 0.1)
    spec = parse_path(SHORT, file="short.yaml")
    with open_robot("iiwa14") as h:
        ex = Executor(h, narrow)  # default: the IK stays inside the training range
        ex.connect()
        with pytest.raises(ConfigError, match="short.yaml.*within the model's training range"):
            ex.plan(spec)
        ex = Executor(h, narrow, settings=ExecuteSettings(ik_range="limits"))
        with pytest.raises(ConfigError, match="training range.*--allow-extrapolation"):
            ex.plan(spec)
        limits = ExecuteSettings(ik_range="limits", allow_extrapolation=True)
        plan = Executor(h, narrow, settings=limits).plan(spec)
        assert "joint2" in plan.extrapolation
        assert any("outside the training range" in w for w in plan.warnings)


def test_ik_searches_only_the_training_range():
    """A redundant robot (soft3cc, 6 controls for 3 coordinates) whose model was trained on
    90 % of each range: free to use the limits, the IK drifts out of that range to reach
    its targets; by default it reaches them all from inside it."""
    spec = load_path(PATHS["soft3cc/regulation"])
    content = dict(spec.content)
    content["regulation"] = {**content["regulation"],
                             "targets": content["regulation"]["targets"][:12]}  # fmt: skip
    spec = parse_path(content)
    d = load_robot_config("soft3cc").robot_description()
    lo, hi = 0.9 * d.lower, 0.9 * d.upper
    model = _RangeModel(_ground_truth("soft3cc"), lo, hi)
    with open_robot("soft3cc") as h:
        free = ExecuteSettings(ik_range="limits", allow_extrapolation=True)
        ex = Executor(h, model, settings=free)
        ex.connect()
        assert ex.plan(spec).extrapolation  # the unrestricted solution leaves the range
        ex = Executor(h, model)
        ex.connect()
        plan = ex.plan(spec)
    assert not plan.extrapolation and not plan.warnings
    q = plan.stream.position
    assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
    assert plan.model_errors()["eps_p_mm"]["max"] < 1e-3  # every target reached


# -- lost link and Ctrl-C -----------------------------------------------------------------


def _dying(handle, *, after: int, mode: str):
    robot = handle.robot
    writes = {"n": 0}
    real_write, real_read = robot._write, robot._read

    def write(theta):
        writes["n"] += 1
        if mode == "raise" and writes["n"] > after:
            raise LinkLostError("simulated cable pull")
        if mode in ("sigint", "sigterm") and writes["n"] == after:
            os.kill(os.getpid(), signal.SIGINT if mode == "sigint" else signal.SIGTERM)
        real_write(theta)

    def read():
        if mode == "silent" and writes["n"] > after:
            return JointSample(robot.sim_time, np.full(7, np.nan), valid=False)
        return real_read()

    robot._write, robot._read = write, read
    return writes


@pytest.mark.parametrize("mode", ["raise", "silent"])
def test_link_dies_mid_path(tmp_path, mode):
    spec = parse_path(SHORT)
    with open_robot("iiwa14") as h:
        ex = Executor(h, _ground_truth())
        ex.connect()
        plan = ex.plan(spec)
        _dying(h, after=300, mode=mode)
        rec = ex.run(plan)
        ev = ex.evaluate(plan, rec)
        assert h.robot.state.value == "inactive"  # deactivated after the failure
    assert rec.status == "link_lost" and rec.exit_code == 1
    assert "link lost" in rec.message
    assert len(rec.t) < len(plan.stream)  # motion stopped early
    assert 0 < ev["samples_reached"] < 60
    out = write_run_folder(tmp_path / "partial", resolved_config={}, plan=plan, record=rec,
                           evaluation=ev)  # fmt: skip
    m = json.loads((out / "metrics.json").read_text())
    assert m["run"]["status"] == "link_lost"
    assert (out / "commanded.csv").read_text().count("\n") == len(rec.t) + 1


def test_link_lost_from_the_cli_saves_the_partial_run(gt_model, tmp_path, monkeypatch, capsys):
    import kinlearn.hal.registry as registry

    real = registry.open_robot

    def failing(config):
        h = real(config)
        _dying(h, after=400, mode="raise")  # past the approach to the planned start
        return h

    monkeypatch.setattr(registry, "open_robot", failing)
    out = tmp_path / "run"
    code = main(["execute", str(_write(tmp_path, SHORT)), "--model", "iiwa14", "-o", str(out)])
    assert code == 1
    assert "link lost" in capsys.readouterr().err
    m = json.loads((out / "metrics.json").read_text())
    assert m["run"]["status"] == "link_lost" and m["evaluation"]["samples_reached"] > 0


def test_ctrl_c_makes_a_controlled_stop(gt_model, tmp_path, monkeypatch):
    import kinlearn.hal.registry as registry

    real = registry.open_robot
    handles = []

    def interrupted(config):
        h = real(config)
        _dying(h, after=400, mode="sigint")
        handles.append(h)
        return h

    monkeypatch.setattr(registry, "open_robot", interrupted)
    out = tmp_path / "run"
    code = main(["execute", str(_write(tmp_path, SHORT)), "--model", "iiwa14", "-o", str(out)])
    assert code == 130
    lines = (out / "commanded.csv").read_text().splitlines()[1:]
    phases = [ln.split(",")[0] for ln in lines]
    assert "stop" in phases and phases[-1] == "stop"
    cmd = np.array([[float(v) for v in ln.split(",")[2:]] for ln in lines])
    d = load_robot_config("iiwa14").robot_description()
    v = np.diff(cmd, axis=0) / d.control_period
    assert np.all(np.abs(v) <= d.velocity * 1.0 + 1e-9)  # every step within the limit
    assert np.all(np.abs(v[-1]) < 1e-3)  # came to rest
    robot = handles[0].robot
    assert robot.sim_time < 400 * 0.005 + 1.0  # stopped within a second of Ctrl-C


# -- a learned model, end to end ----------------------------------------------------------


def _local_training_set(gt, d, path, *, motions=8, samples=200, seed=0):
    """Small data around the task: smooth random motions about the path's joint solution.

    Rates are paired at the same instant (Δy = J(θ)·θ̇·T from the exact Jacobian), as a
    smoothed dataset gives them; ground truth only labels the data, the IK never sees it.
    """
    from kinlearn.data.training_set import TrainingSet
    from kinlearn.execute.ik import PathTracker, Regulator

    th0 = Regulator(gt, lower=d.lower, upper=d.upper).solve(path.poses[:1], path.mask, d.home)
    track = PathTracker(gt, lower=d.lower, upper=d.upper).track(path, th0.theta[0], dt=0.05)
    rng = np.random.default_rng(seed)
    T = 0.1
    t = np.arange(samples) * T
    parts = []
    for m in range(motions):
        s = (t / t[-1] + rng.uniform()) % 1.0 * path.duration
        base = np.stack([np.interp(s, track.times, track.theta[:, i]) for i in range(d.dof)], 1)
        f, ph = rng.uniform(0.02, 0.1, (3, d.dof)), rng.uniform(0, 2 * np.pi, (3, d.dof))
        amp = rng.uniform(0.05, 0.2, (3, d.dof))
        arg = 2 * np.pi * f[:, None, :] * t[None, :, None] + ph[:, None, :]
        theta = np.clip(base + np.sum(amp[:, None] * np.sin(arg), 0), d.lower, d.upper)
        rate = np.gradient(base, t, axis=0) + np.sum(
            amp[:, None] * 2 * np.pi * f[:, None] * np.cos(arg), 0
        )
        P, J = gt.pose_and_jacobian(theta)
        dy = np.einsum("nij,nj->ni", J, rate * T)
        parts.append((theta, rate * T, P, dy, np.full(samples, m)))
    th, dth, P, dy, motion = (np.concatenate(x) for x in zip(*parts, strict=True))
    return TrainingSet(theta=th, dtheta=dth, position=P[:, :3], dposition=dy[:, :3], rpy=P[:, 3:],
                       drpy=dy[:, 3:], motion=motion, sample_period=T,
                       robot_identity=gt.robot_identity, control_names=d.control_names,
                       revolute=d.revolute)  # fmt: skip


@pytest.mark.slow
def test_learned_model_tracks_the_infinity_path(tmp_path, capsys):
    """A small AugNet (the default preset's chain model at rank 16, 400 epochs at batch 128,
    1,600 samples near the task) drives the simulated iiwa14 open loop along the shipped infinity
    path with a mean tip error below 15 mm (reached: 6.3 mm; the paper's median was
    35.56 mm) and a mean geodesic orientation error below 2 degrees (reached: 0.70°). The
    data span a narrow band of joint space, so the error is the model's extrapolation
    along the arm's redundancy (a full-range dataset gives 0.63 mm, tools/demo.sh).

    Rank 16, not the preset's 4: on so little, so narrow data rank 4 learns slowly (15.8 mm
    at 400 epochs, 9.0 mm and 1.8° at 1,000), although on a full dataset it is 10x more
    accurate than rank 16 (kinlearn.train.settings)."""
    import dataclasses

    import torch

    from kinlearn.model.folder import save_model
    from kinlearn.train.fitting import fit
    from kinlearn.train.settings import PRESETS

    torch.set_num_threads(2)
    file = PATHS["iiwa14/infinity"]
    with open_robot("iiwa14") as h:
        d = h.robot.configure()
        gt = h.robot.ground_truth()
    ts = _local_training_set(gt, d, load_path(file).task)
    settings = dataclasses.replace(
        PRESETS["default"],
        epochs=400,
        batch_size=128,
        threads=1,
        chain_rank=16,
        # this test is about the executor: train on all but the test motions and a few
        # validation rows (no calibration motions, no uncertainty here)
        calib_fraction=0.0,
        val_split="samples",
        ensemble_members=1,
        train_row_stride=1,
    )
    result = fit(ts, method="augnet", settings=settings, seed=0)
    folder = save_model(tmp_path / "model", result.model, meta=result.meta)
    out = tmp_path / "run"
    # the task-local data has a narrow training range: the IK on the learned model may
    # leave it by a little along the redundancy, which the executor would refuse
    code = main(
        ["execute", str(file), "--model", str(folder), "-o", str(out), "--allow-extrapolation"]
    )
    printed = capsys.readouterr().out
    assert code == 0, printed
    ev = json.loads((out / "metrics.json").read_text())["evaluation"]
    assert ev["samples_reached"] == 100
    assert ev["eps_p_mm"]["mean"] < 15.0, ev
    assert ev["geodesic_deg"]["mean"] < 2.0, ev
    assert "mean eps_P" in printed


def test_render_writes_frames(tmp_path):
    from kinlearn.execute.plots import render_frames

    with open_robot("iiwa14") as h:
        d = h.robot.configure()
        files = render_frames(tmp_path, h.robot, np.array([d.home, d.home * 0.5]), frames=2)
    assert [f.name for f in files] == ["frame_00.png", "frame_01.png"]
    assert all(f.stat().st_size > 1000 for f in files)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# sharp corners on tight limits: the QP scheme cannot track it within the tolerance and the
# executor falls back to DLS + the time warp (it refused the path as unreachable before)
@example(slow=0.904, duration=1.455, width=1 / 3, sharp=True)
@given(
    slow=st.floats(0.2, 1.0),
    duration=st.floats(1.0, 4.0),
    width=st.floats(0.05, 0.4),
    sharp=st.booleans(),
)
def test_property_streamed_commands_respect_random_limits(slow, duration, width, sharp):
    """Random paths on an iiwa14 with random (lowered) limits: the HAL never refuses a
    command, and what was streamed is within every limit (time scaling does the rest)."""
    base = load_robot_config("iiwa14")
    lim = base.limits
    config = base.model_copy(
        update={
            "limits": lim.model_copy(
                update={
                    "velocity": [v * slow for v in lim.velocity],
                    "acceleration": [a * slow for a in lim.acceleration],
                    "jerk": [j * slow for j in lim.jerk],
                }
            )
        }
    )
    gen = {"type": "square", "side": width} if sharp else {"type": "infinity",
                                                           "size": [width, width / 2]}  # fmt: skip
    gen.update(centre=[0.55, 0.0, 0.45], plane="yz", rpy=[3.141593, 0.0, 3.141593])
    data = {"robot": "iiwa14", "path": {"duration": duration, "samples": 50, "generator": gen,
                                        "timing": "constant" if sharp else "smooth"}}  # fmt: skip
    with open_robot(config) as h:
        ex = Executor(h, h.robot.ground_truth())
        d = ex.connect()
        plan = ex.plan(parse_path(data))
        rec = ex.run(plan)
    assert rec.status == "completed", rec.message  # a LimitError would show as "failed"
    cmd = rec.commanded
    dt = d.control_period
    v = np.diff(cmd, axis=0) / dt
    a = np.diff(cmd, 2, axis=0) / dt**2
    assert np.all(cmd >= d.lower) and np.all(cmd <= d.upper)
    assert np.all(np.abs(v) <= d.velocity + 1e-9)
    assert np.all(np.abs(a) <= d.acceleration + d.jerk * dt + 1e-6)


# -- issue #15 items 1 and 14: outputs checked before motion, rescue, SIGTERM ------------
def _counting(monkeypatch):
    """Count what reaches the robot: (activations, writes)."""
    import kinlearn.hal.registry as registry

    real = registry.open_robot
    seen = {"activate": 0, "write": 0}

    def counting(config):
        h = real(config)
        activate, write = h.robot.activate, h.robot._write

        def counted_activate():
            seen["activate"] += 1
            return activate()

        def counted_write(theta):
            seen["write"] += 1
            write(theta)

        h.robot.activate, h.robot._write = counted_activate, counted_write
        return h

    monkeypatch.setattr(registry, "open_robot", counting)
    return seen


@pytest.mark.parametrize(
    ("output", "says"),
    [
        ("a_file", "a_file: --output: exists and is not a folder"),
        ("a_file/sub", "a_file/sub: --output: cannot write the run folder: Not a directory"),
        ("/proc/kinlearn-run", "/proc/kinlearn-run: --output: cannot write the run folder"),
        ("old_run", "old_run: --output: holds a run already (--force replaces it)"),
    ],
)
def test_bad_output_is_refused_before_anything_moves(
    gt_model, tmp_path, monkeypatch, capsys, output, says
):
    seen = _counting(monkeypatch)
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "old_run").mkdir()
    (tmp_path / "old_run" / "metrics.json").write_text("{}")
    out = output if output.startswith("/") else str(tmp_path / output)
    code = main(["execute", str(_write(tmp_path, SHORT)), "--model", "iiwa14", "-o", out])
    err = capsys.readouterr().err.strip()
    assert code == 2 and says in err and len(err.splitlines()) == 1, err
    assert seen == {"activate": 0, "write": 0}
    assert (tmp_path / "old_run" / "metrics.json").read_text() == "{}"


def test_failed_save_after_the_motion_keeps_the_run_in_a_rescue_folder(
    gt_model, tmp_path, monkeypatch, capsys
):
    import tempfile

    import kinlearn.cli.execute as cli

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the rescue folder: in tmp_path
    real = cli.write_run_folder
    out = tmp_path / "run"

    def disk_full(folder, **kw):
        if Path(folder) == out:
            raise OSError(28, "No space left on device", str(folder / "measured.csv"))
        return real(folder, **kw)

    monkeypatch.setattr(cli, "write_run_folder", disk_full)
    code = main(["execute", str(_write(tmp_path, SHORT)), "--model", "iiwa14", "-o", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    (line,) = [e for e in err if "rescue" in e]
    assert "cannot save the run (No space left on device" in line
    rescue = Path(line.rsplit("rescue folder ", 1)[1])
    assert rescue.parent == tmp_path and rescue.name.startswith("kinlearn-rescue-run-")
    m = json.loads((rescue / "metrics.json").read_text())
    assert m["run"]["status"] == "completed" and m["evaluation"]["samples_reached"] == 60


def test_sigterm_makes_a_controlled_stop_and_exits_143(gt_model, tmp_path, monkeypatch):
    import kinlearn.hal.registry as registry

    real = registry.open_robot

    def terminated(config):
        h = real(config)
        _dying(h, after=400, mode="sigterm")
        return h

    monkeypatch.setattr(registry, "open_robot", terminated)
    out = tmp_path / "run"
    code = main(["execute", str(_write(tmp_path, SHORT)), "--model", "iiwa14", "-o", str(out)])
    assert code == 143
    m = json.loads((out / "metrics.json").read_text())
    assert m["run"]["status"] == "terminated"
    phases = [ln.split(",")[0] for ln in (out / "commanded.csv").read_text().splitlines()[1:]]
    assert phases[-1] == "stop"
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored


def test_a_path_too_fast_for_the_robot_says_by_how_much_it_is_slowed(gt_model, tmp_path, capsys):
    """Issue #15 item 12: 0.1 s for a figure eight is too fast; that is what is said (it
    was "unreachable … IK error 5.5 mm": 20 IK steps of 5 ms), with the factor."""
    fast = {**SHORT, "path": {**SHORT["path"], "duration": 0.1}}
    code = main(["execute", str(_write(tmp_path, fast)), "--model", "iiwa14", "--dry-run",
                 "-o", str(tmp_path / "plan")])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    (line,) = [ln for ln in out.splitlines() if "too fast" in ln]
    factor = float(line.split("slowed by ")[1].split("x")[0])
    assert factor > 5 and f"0.100 s -> {0.1 * factor:.3f} s" in line
