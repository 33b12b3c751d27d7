"""The dataset folder: validation on open, typed records, the TrainingSet it gives."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from kinlearn.collect.collector import collect
from kinlearn.data.dataset import META_FILE, Dataset
from kinlearn.data.motion_record import MotionRecord
from kinlearn.errors import DatasetError
from kinlearn.geometry.rotations import RPY_CONVENTION

SAMPLES = 80


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("ds") / "iiwa"
    collect("iiwa14", path, motions=2, samples_per_motion=SAMPLES, seed=3)
    return path


@pytest.fixture
def copy(dataset_dir, tmp_path):
    target = tmp_path / "copy"
    shutil.copytree(dataset_dir, target)
    return target


def test_meta_is_self_describing(dataset_dir):
    ds = Dataset.open(dataset_dir)
    meta = ds.meta
    assert meta["schema_version"] == 1
    assert meta["rpy_convention"] == RPY_CONVENTION == "ZYX"
    assert ds.robot_identity["name"] == "iiwa14"
    assert meta["robot_config"]["name"] == "iiwa14"
    assert meta["controls"]["names"] == [f"joint{i}" for i in range(1, 8)]
    assert meta["controls"]["units"] == ["rad"] * 7
    assert ds.sample_period == pytest.approx(0.1)
    assert meta["control_period"] == pytest.approx(0.005)
    assert meta["seed"] == 3 and meta["software_version"]
    assert meta["smoother"]["calibration"]["theta_sigma"]
    assert meta["calibration_file"].endswith("iiwa14.yaml")
    assert meta["motions_planned"] == 2 and meta["motions_finished"] == 2 and meta["complete"]
    assert ds.num_motions == 2 and ds.motion_indices == [0, 1]
    assert len(ds.checksum) == 64
    for entry in meta["motions"]:
        assert len(entry["sha256"]) == 64 and (dataset_dir / entry["file"]).is_file()
        assert entry["max_align_error"]["theta"] < 1e-6


def test_motion_record_columns(dataset_dir):
    ds = Dataset.open(dataset_dir)
    rec = ds.motion(1)
    assert isinstance(rec, MotionRecord) and rec.index == 1
    assert rec.num_samples == SAMPLES
    np.testing.assert_allclose(np.diff(rec.t), 0.1)
    for key in ("theta_raw", "theta", "dtheta", "theta_cmd", "dtheta_cmd"):
        assert getattr(rec, key).shape == (SAMPLES, 7)
    for key in ("position_raw", "rpy_raw", "position", "rpy", "dposition", "drpy"):
        assert getattr(rec, key).shape == (SAMPLES, 3)
    assert rec.theta_valid.dtype == bool
    # invalid samples are kept, marked and NaN; valid ones are finite
    assert np.all(np.isnan(rec.theta_raw[~rec.theta_valid]))
    assert np.all(np.isfinite(rec.theta_raw[rec.theta_valid]))
    assert np.all(np.abs(rec.rpy[rec.valid]) <= np.pi)
    again = MotionRecord.from_bytes(rec.to_bytes(), file="x")
    for key, value in rec.arrays().items():
        np.testing.assert_array_equal(getattr(again, key), value)


def test_training_set_smoothed_and_raw(dataset_dir):
    ds = Dataset.open(dataset_dir)
    ts = ds.training_set()
    valid = np.concatenate([ds.motion(i).valid for i in ds.motion_indices])
    assert len(ts) == int(valid.sum())
    assert ts.theta.shape == (len(ts), 7) and ts.dposition.shape == (len(ts), 3)
    assert ts.checksum == ds.checksum and ts.robot_identity == ds.robot_identity
    assert np.all(np.isfinite(ts.theta)) and np.all(np.isfinite(ts.drpy))
    assert ts.sincos.shape == (len(ts), 3, 2)
    raw = ds.training_set(smoothed=False)
    assert 0 < len(raw) < len(ts)
    assert np.all(np.isfinite(raw.dtheta)) and np.all(np.isfinite(raw.dposition))
    # no row at either end of a motion: central differences never cross a boundary
    for i in ds.motion_indices:
        rec = ds.motion(i)
        rows = raw.theta[raw.motion == i]
        assert not np.any(np.all(rows == rec.theta_raw[0], axis=1))
        assert not np.any(np.all(rows == rec.theta_raw[-1], axis=1))
    one = ds.training_set(motions=[1])
    assert set(one.motion.tolist()) == {1}


def test_truncated_motion_file_is_named(copy):
    f = copy / "motion_0001.safetensors"
    f.write_bytes(f.read_bytes()[:-100])
    with pytest.raises(DatasetError, match="motion_0001.safetensors.*checksum"):
        Dataset.open(copy)


def test_edited_motion_file_is_named(copy):
    f = copy / "motion_0000.safetensors"
    data = bytearray(f.read_bytes())
    data[-9] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="motion_0000.safetensors"):
        Dataset.open(copy)


def test_missing_motion_and_broken_meta(copy):
    (copy / "motion_0001.safetensors").unlink()
    with pytest.raises(DatasetError, match="missing"):
        Dataset.open(copy)
    (copy / META_FILE).write_text("{ not json")
    with pytest.raises(DatasetError, match="meta.json"):
        Dataset.open(copy)


def test_wrong_schema_version(copy):
    meta = json.loads((copy / META_FILE).read_text())
    meta["schema_version"] = 99
    (copy / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="schema_version"):
        Dataset.open(copy)


def test_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="no meta.json"):
        Dataset.open(tmp_path)
    with pytest.raises(DatasetError, match="not found"):
        Dataset.open(tmp_path / "nope")
