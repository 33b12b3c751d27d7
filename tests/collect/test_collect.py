"""Collection end to end on the simulated robots: pairing, smoothing gain, kill + resume, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from kinlearn.calibration.noise_calibration import NoiseCalibration
from kinlearn.cli.main import main as cli_main
from kinlearn.collect.collector import collect
from kinlearn.data.dataset import META_FILE, Dataset
from kinlearn.errors import RuntimeFailure
from kinlearn.geometry.rotations import wrap_angle
from kinlearn.hal.config import NoiseConfig
from kinlearn.hal.registry import load_robot_config, open_robot


def _noise_free(robot: str = "iiwa14"):
    config = load_robot_config(robot)
    config = config.model_copy(update={"noise": NoiseConfig()})
    d = config.robot_description()
    calib = NoiseCalibration(
        robot=d.name,
        robot_identity=d.identity(),
        theta_sigma=[0.0] * d.dof,
        position_sigma=[0.0] * 3,
        rpy_sigma=[0.0] * 3,
    )
    return config, calib


def _ground_truth(config):
    with open_robot(config) as handle:
        return handle.robot.ground_truth()


@pytest.mark.slow
def test_pairing_bound_on_noise_free_data(tmp_path):
    """Σ‖ΔP − J_true(θ)Δθ‖ / Σ‖ΔP‖ ≤ 1 % (backward differences: about 13 %, FACTS.md)."""
    config, calib = _noise_free()
    ds = collect(config, tmp_path / "nf", motions=3, samples_per_motion=200, calibration=calib)
    gt = _ground_truth(config)
    ts = ds.training_set()
    _, J = gt.pose_and_jacobian(ts.theta)
    pred = np.einsum("nij,nj->ni", J[:, :3], ts.dtheta)
    ratio = np.sum(np.linalg.norm(ts.dposition - pred, axis=1)) / np.sum(
        np.linalg.norm(ts.dposition, axis=1)
    )
    # the same quantity for the paper's backward differences, for the report
    num = den = 0.0
    for rec in ds.records():
        dth = np.diff(rec.theta_raw, axis=0)
        dp = np.diff(rec.position_raw, axis=0)
        _, Jb = gt.pose_and_jacobian(rec.theta_raw[1:])
        num += np.sum(np.linalg.norm(dp - np.einsum("nij,nj->ni", Jb[:, :3], dth), axis=1))
        den += np.sum(np.linalg.norm(dp, axis=1))
    print(f"pairing error: smoothed same-instant {ratio:.3%}, backward differences {num / den:.2%}")
    assert ratio <= 0.01
    # the RPY increments pair too, away from the RPY singularity (|pitch| < 60°)
    ok = np.abs(ts.rpy[:, 1]) < np.radians(60)
    pred_rpy = np.einsum("nij,nj->ni", J[ok, 3:], ts.dtheta[ok])
    rpy_ratio = np.sum(np.linalg.norm(ts.drpy[ok] - pred_rpy, axis=1)) / np.sum(
        np.linalg.norm(ts.drpy[ok], axis=1)
    )
    assert rpy_ratio <= 0.02, rpy_ratio


@pytest.mark.slow
def test_smoothed_rates_beat_raw_differences_on_noisy_sim(tmp_path):
    config = load_robot_config("iiwa14")  # its default noise, the shipped calibration
    ds = collect(config, tmp_path / "noisy", motions=2, samples_per_motion=200, seed=5)
    gt = _ground_truth(config)
    err = {"raw": {"dtheta": [], "dposition": []}, "smooth": {"dtheta": [], "dposition": []}}
    for rec in ds.records():
        v = rec.valid
        k = np.flatnonzero(np.r_[False, v[:-2] & v[1:-1] & v[2:], False])
        _, J = gt.pose_and_jacobian(rec.theta_cmd[k])
        true_dp = np.einsum("nij,nj->ni", J[:, :3], rec.dtheta_cmd[k])
        err["raw"]["dtheta"].append(
            (rec.theta_raw[k + 1] - rec.theta_raw[k - 1]) / 2 - rec.dtheta_cmd[k]
        )
        err["raw"]["dposition"].append(
            (rec.position_raw[k + 1] - rec.position_raw[k - 1]) / 2 - true_dp
        )
        err["smooth"]["dtheta"].append(rec.dtheta[k] - rec.dtheta_cmd[k])
        err["smooth"]["dposition"].append(rec.dposition[k] - true_dp)
    for key in ("dtheta", "dposition"):
        raw = np.sqrt(np.mean(np.concatenate(err["raw"][key]) ** 2))
        smooth = np.sqrt(np.mean(np.concatenate(err["smooth"][key]) ** 2))
        ratio = raw / smooth
        print(f"{key}: RMS central differences {raw:.3g}, smoothed {smooth:.3g}, ratio {ratio:.1f}")
        assert raw / smooth >= 2.5, (key, raw, smooth)


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "kinlearn.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def _file_state(path: Path) -> dict:
    return {
        f.name: (f.read_bytes(), f.stat().st_mtime_ns, f.stat().st_ino)
        for f in sorted(path.glob("motion_*.safetensors"))
    }


@pytest.mark.slow
@pytest.mark.multiprocess
def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    out = tmp_path / "killed"
    args = ["collect", "--robot", "iiwa14", "--motions", "12", "--samples", "60", "--seed", "4"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "kinlearn.cli.main", *args, "-o", str(out), "--no-progress"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 90
    finished = 0
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            finished = json.loads((out / META_FILE).read_text())["motions_finished"]
        except (OSError, ValueError, KeyError):
            finished = 0
        if finished >= 2:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the collector finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    partial = Dataset.open(out)  # every finished motion loads
    assert 2 <= partial.num_motions < 12 and not partial.complete
    for i in partial.motion_indices:
        assert partial.motion(i).num_samples == 60
    before = _file_state(out)
    kept = {partial.meta["motions"][j]["file"] for j in range(partial.num_motions)}

    result = _run_cli(*args, "-o", str(out), "--resume", "--no-progress")
    assert result.returncode == 0, result.stderr
    after = _file_state(out)
    for name in kept:
        assert after[name] == before[name], f"{name} was touched by --resume"
    resumed = Dataset.open(out)
    assert resumed.complete and resumed.num_motions == 12

    fresh = collect("iiwa14", tmp_path / "fresh", motions=12, samples_per_motion=60, seed=4)
    assert [m["sha256"] for m in resumed.meta["motions"]] == [
        m["sha256"] for m in fresh.meta["motions"]
    ]
    assert resumed.checksum == fresh.checksum


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err and "\n" not in err and "Traceback" not in err, err
    return err


def test_bad_input_unknown_robot(tmp_path, capsys):
    code = cli_main(["collect", "--robot", "nosuchbot", "-o", str(tmp_path / "x")])
    assert code == 2
    assert "unknown robot" in _one_line_error(capsys)


def test_bad_input_unwritable_output(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    code = cli_main(["collect", "--robot", "soft3cc", "-o", str(blocker / "sub"), "--no-progress"])
    assert code == 2
    assert "a_file" in _one_line_error(capsys)


def test_existing_dataset_needs_resume_or_force(tmp_path, capsys):
    out = tmp_path / "ds"
    base = ["collect", "--robot", "soft3cc", "--motions", "1", "--samples", "30", "-o", str(out)]
    assert cli_main([*base, "--no-progress"]) == 0
    capsys.readouterr()
    state = _file_state(out)
    meta = (out / META_FILE).read_bytes()
    assert cli_main([*base, "--no-progress"]) == 2
    assert "--resume" in _one_line_error(capsys)
    assert _file_state(out) == state and (out / META_FILE).read_bytes() == meta
    # resume with other settings is refused and names the field
    assert cli_main([*base, "--seed", "9", "--resume", "--no-progress"]) == 2
    assert "seed" in _one_line_error(capsys)
    assert _file_state(out) == state
    # --force replaces it
    assert cli_main([*base, "--seed", "9", "--force", "--no-progress"]) == 0
    assert Dataset.open(out).meta["seed"] == 9


def test_nan_from_the_robot_keeps_finished_motions(tmp_path, monkeypatch, capsys):
    """A reading marked valid that holds NaN stops the run; finished motions stay."""
    from kinlearn.hal.samples import JointSample
    from kinlearn.robots.lockstep_robot import LockstepRobot

    state = {"armed": False}
    original = LockstepRobot._read

    def read(self):
        sample = original(self)
        if state["armed"] and self.sim_time > 1.0:  # after activation, inside a motion
            return JointSample(sample.t, np.full(sample.theta.shape, np.nan), True, sample.seq)
        return sample

    monkeypatch.setattr(LockstepRobot, "_read", read)

    def progress(p):
        state["armed"] = p.motion == 1

    out = tmp_path / "nan"
    with pytest.raises(RuntimeFailure, match="motion 1.*NaN"):
        collect("soft3cc", out, motions=3, samples_per_motion=40, progress=progress)
    ds = Dataset.open(out)
    assert ds.motion_indices == [0] and not ds.complete
    files = _file_state(out)
    # the CLI reports it as one line with exit code 1, and loses nothing
    state["armed"] = True
    argv = ["collect", "--robot", "soft3cc", "--motions", "3", "--samples", "40", "-o", str(out)]
    assert cli_main([*argv, "--resume", "--no-progress"]) == 1
    assert "NaN" in _one_line_error(capsys)
    assert _file_state(out) == files
    assert Dataset.open(out).motion_indices == [0]


def test_calibrate_info_and_plot(tmp_path, capsys):
    calib = tmp_path / "calib.yaml"
    assert cli_main(["calibrate", "--robot", "soft3cc", "-o", str(calib), "--samples", "60"]) == 0
    loaded = NoiseCalibration.load(calib)
    config = load_robot_config("soft3cc")
    assert loaded.robot == "soft3cc" and len(loaded.theta_sigma) == 6
    # the estimate is close to the simulated noise
    assert np.allclose(loaded.theta_sigma, config.noise.theta_sigma, rtol=0.4)
    assert np.allclose(loaded.position_sigma, config.noise.position_sigma, rtol=0.4)
    assert cli_main(["calibrate", "--robot", "soft3cc", "-o", str(calib)]) == 2  # exists
    capsys.readouterr()
    out = tmp_path / "ds"
    png = tmp_path / "fig.png"
    code = cli_main(
        [
            "collect",
            "--robot",
            "soft3cc",
            "--motions",
            "2",
            "--samples",
            "40",
            "-o",
            str(out),
            "--calibration",
            str(calib),
            "--plot",
            str(png),
            "--no-progress",
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "2/2 finished" in text and "coverage" in text
    assert png.is_file() and png.read_bytes()[:4] == b"\x89PNG"
    assert Dataset.open(out).meta["calibration_file"] == str(calib)
    assert cli_main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "soft3cc" in info and "ZYX" in info
    other = tmp_path / "other.yaml"
    other.write_text(calib.read_text().replace("robot: soft3cc", "robot: soft3cc\n#"))
    bad = calib.read_text().replace("name: soft3cc", "name: iiwa14")
    other.write_text(bad)
    code = cli_main(
        [
            "collect",
            "--robot",
            "soft3cc",
            "-o",
            str(tmp_path / "ds2"),
            "--calibration",
            str(other),
            "--no-progress",
        ]
    )
    assert code == 2
    assert "calibration is for robot" in _one_line_error(capsys)


def test_angle_channels_are_wrapped_and_smooth(tmp_path):
    """Recorded roll/yaw wrap at ±π on the iiwa14 home pose; the smoothed rate has no spike."""
    config, calib = _noise_free()
    ds = collect(config, tmp_path / "w", motions=1, samples_per_motion=150, calibration=calib)
    rec = ds.motion(0)
    gt = _ground_truth(config)
    _, J = gt.pose_and_jacobian(rec.theta_cmd)
    true = np.einsum("nij,nj->ni", J[:, 3:], rec.dtheta_cmd)
    ok = rec.valid & (np.abs(rec.rpy_raw[:, 1]) < np.radians(60))
    wraps = np.abs(np.diff(rec.rpy_raw[:, [0, 2]], axis=0)) > np.pi
    assert wraps.any()  # the test passes through ±π
    err = np.abs(wrap_angle(rec.drpy - true))[ok]
    assert err.max() < 0.05 * max(np.abs(true[ok]).max(), 1e-3) + 1e-3


def test_sample_merger_nearest_reading_and_invalid_marks():
    from kinlearn.collect.sample_merger import MeasurementError, SampleMerger
    from kinlearn.hal.samples import JointSample, PoseSample

    m = SampleMerger(2, t0=10.0, sample_period=0.1, num_samples=4, tolerance=0.01)
    rot = np.eye(3)
    # jittered readings; the one nearest each instant wins, a valid one over an invalid one
    m.add_joint(JointSample(10.004, [1.0, 1.0]))
    m.add_joint(JointSample(9.998, [2.0, 2.0]))
    m.add_joint(JointSample(10.1, [np.nan, np.nan], valid=False))
    m.add_joint(JointSample(10.107, [3.0, 3.0]))
    m.add_joint(JointSample(10.25, [9.0, 9.0]))  # between instants: beyond the tolerance
    m.add_pose(PoseSample(10.3, [0.0, 0.0, 1.0], rot))
    out = m.result()
    np.testing.assert_array_equal(out.theta[0], [2.0, 2.0])
    assert out.align_theta[0] == pytest.approx(-0.002)
    np.testing.assert_array_equal(out.theta[1], [3.0, 3.0])
    assert out.theta_valid.tolist() == [True, True, False, False]
    assert np.all(np.isnan(out.theta[2:]))
    assert out.pose_valid.tolist() == [False, False, False, True]
    np.testing.assert_allclose(out.rpy[3], 0.0)
    with pytest.raises(MeasurementError, match="NaN"):
        m.add_joint(JointSample(10.2, [np.nan, 0.0], valid=True))


@pytest.mark.realtime
def test_real_time_backend_is_paced_and_read_every_period(tmp_path, monkeypatch):
    """A real-time robot: commands paced at the control period, a reading after each."""
    from kinlearn.robots.lockstep_robot import LockstepRobot

    monkeypatch.setattr(LockstepRobot, "realtime", True)
    config = load_robot_config("soft3cc")
    start = time.monotonic()
    ds = collect(config, tmp_path / "rt", motions=1, samples_per_motion=15)
    elapsed = time.monotonic() - start
    ticks = 14 * round(config.sample_period / config.control_period)
    assert elapsed >= 0.9 * ticks * config.control_period
    rec = ds.motion(0)
    assert rec.valid.sum() >= 13 and np.nanmax(np.abs(rec.align_theta)) < 1e-6


# -- issue #15 item 5: resume re-records a damaged motion, keeping the damaged file ------
def test_resume_rerecords_a_damaged_motion_only_when_asked(tmp_path, capsys):
    out = tmp_path / "ds"
    base = ["collect", "--robot", "soft3cc", "--motions", "3", "--samples", "20", "--seed", "2"]
    base += ["-o", str(out), "--no-progress"]
    assert cli_main(base) == 0
    capsys.readouterr()
    original = Dataset.open(out)
    good = (out / "motion_0001.safetensors").read_bytes()
    damaged = bytearray(good)
    damaged[-5] ^= 0x10
    (out / "motion_0001.safetensors").write_bytes(bytes(damaged))
    (out / "motion_0002.safetensors").unlink()
    state, meta = _file_state(out), (out / META_FILE).read_bytes()
    # plain resume refuses, names the file and the option, touches nothing
    assert cli_main([*base, "--resume"]) == 2
    err = _one_line_error(capsys)
    assert "motion_0001.safetensors: checksum mismatch" in err and "--rerecord-damaged" in err
    assert _file_state(out) == state and (out / META_FILE).read_bytes() == meta
    assert cli_main([*base, "--rerecord-damaged"]) == 2  # needs --resume
    assert "--rerecord-damaged needs --resume" in _one_line_error(capsys)
    # with the option: the damaged file is kept aside, the motions recorded again
    assert cli_main([*base, "--resume", "--rerecord-damaged"]) == 0
    err = capsys.readouterr().err
    assert "motion 1: checksum mismatch" in err and "damaged/motion_0001.safetensors" in err
    assert "motion 2: motion file listed in meta.json is missing" in err
    assert (out / "damaged" / "motion_0001.safetensors").read_bytes() == bytes(damaged)
    assert (out / "motion_0001.safetensors").read_bytes() == good  # deterministic
    again = Dataset.open(out)
    assert again.complete and again.checksum == original.checksum


def test_resume_keeps_an_unlisted_motion_file_that_differs(tmp_path):
    """A motion file meta.json does not list is replaced only by the same bytes."""
    out = tmp_path / "ds"
    stop_after = 0

    class Stop(Exception):
        pass

    def progress(p):
        if p.event == "done" and p.motion == stop_after:
            raise Stop

    with pytest.raises(Stop):
        collect("soft3cc", out, motions=3, samples_per_motion=20, seed=2, progress=progress)
    (out / "motion_0001.safetensors").write_bytes(b"not ours")
    (out / "motion_0002.safetensors").write_bytes(b"")
    ds = collect("soft3cc", out, motions=3, samples_per_motion=20, seed=2, resume=True)
    assert ds.complete
    assert (out / "damaged" / "motion_0001.safetensors").read_bytes() == b"not ours"
    assert (out / "damaged" / "motion_0002.safetensors").read_bytes() == b""
