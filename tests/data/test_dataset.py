"""The dataset folder: validation on open, typed records, the TrainingSet it gives."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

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
    assert meta["schema_version"] == 4 and meta["pose_frame"] == "base"
    assert "time_alignment" not in meta and "raw" not in meta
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


# -- issue #15 item 4: meta.json validated, covered by the checksum, cross-checked ---------
def _edit_meta(folder, edit):
    meta = json.loads((folder / META_FILE).read_text())
    edit(meta)
    (folder / META_FILE).write_text(json.dumps(meta, indent=1))
    return meta


def _identity_of(config_dict):
    from kinlearn.hal.config import RobotConfig

    return RobotConfig.model_validate(config_dict).robot_description().identity()


@pytest.mark.parametrize(
    ("edit", "says"),
    [
        (lambda m: m.update(sample_period="0.1"), r"meta.json: sample_period: .*valid number"),
        (lambda m: m.pop("seed"), r"meta.json: seed: required field is missing"),
        (lambda m: m.update(seed=1.5), r"meta.json: seed: .*valid integer"),
        (lambda m: m.update(surprise=1), r"meta.json: surprise: unknown field"),
        (lambda m: m["robot_config"]["limits"].update(lower=["-1"] * 7), r"robot_config.limits"),
        (lambda m: m["motions"][0].update(sha256="x"), r"meta.json: motions.0.sha256"),
        (lambda m: m["motions"][0].update(file="../x"), r"meta.json: motions.0: file must be"),
        (lambda m: m.update(motions_finished=5), r"meta.json: motions_finished: 5, but 2"),
        (lambda m: m.update(complete=False), r"meta.json: complete"),
        (lambda m: m.update(format="other"), r"meta.json: format: not a kinlearn dataset"),
        (lambda m: m.update(schema_version="2"), r"meta.json: schema_version: .*reads versions"),
        # a limit edited without its identity, an identity edited without the config
        (lambda m: m["robot_config"]["limits"]["upper"].__setitem__(0, 1.0), "limits_hash"),
        (lambda m: m["robot_identity"].update(name="paper7dof"), r"robot_identity.name"),
        (lambda m: m.update(sample_period=0.2), r"meta.json: sample_period: 0.2 differs"),
    ],
)
def test_meta_json_is_validated_naming_the_field(copy, edit, says):
    _edit_meta(copy, edit)
    with pytest.raises(DatasetError, match=says) as info:
        Dataset.open(copy)
    assert "\n" not in str(info.value)


def _consistent(meta, **config_update):
    """Edit the robot config and every field derived from it, so meta.json is consistent."""
    meta["robot_config"].update(config_update)
    meta["robot_identity"] = _identity_of(meta["robot_config"])
    for key in ("sample_period", "control_period"):
        meta[key] = meta["excitation"][key] = meta["robot_config"][key]


@pytest.mark.parametrize(
    ("edit", "field", "recorded"),
    [
        # relabelled as another robot: the motion files still say iiwa14
        (lambda m: _consistent(m, name="paper7dof"), "robot_config.name", "'iiwa14'"),
        (lambda m: _consistent(m, sample_period=0.2), "robot_config.sample_period", "0.1"),
        (
            lambda m: _consistent(m, limits={**m["robot_config"]["limits"], "velocity": [9.0] * 7}),
            "robot_config.limits.velocity.0",
            "",
        ),
        (lambda m: m["noise"].update(seed=12), "noise.seed", ""),
    ],
)
def test_consistent_meta_edit_is_refused_by_the_motion_files(copy, edit, field, recorded):
    """Every motion file carries the recording settings, robot identity included."""
    _edit_meta(copy, edit)
    with pytest.raises(
        DatasetError,
        match=f"meta.json: {field}: .*motion_0000.safetensors was recorded with {recorded}",
    ):
        Dataset.open(copy)


def test_motion_file_carries_identity_and_checksum_covers_meta(dataset_dir, copy):
    ds = Dataset.open(dataset_dir)
    rec = MotionRecord.from_bytes((dataset_dir / "motion_0001.safetensors").read_bytes(), file="x")
    assert rec.recording["robot_identity"] == ds.robot_identity
    assert rec.recording["sample_period"] == ds.sample_period
    # the checksum a model records covers meta.json (here a provenance field), not only
    # the motion files' SHA-256
    _edit_meta(copy, lambda m: m.update(calibration_file="elsewhere.yaml"))
    assert Dataset.open(copy).checksum != ds.checksum


def test_motion_from_another_dataset_is_named(dataset_dir, copy, tmp_path):
    other = tmp_path / "other"
    collect("iiwa14", other, motions=2, samples_per_motion=SAMPLES, seed=4)
    foreign = (other / "motion_0000.safetensors").read_bytes()
    (copy / "motion_0000.safetensors").write_bytes(foreign)
    _edit_meta(copy, lambda m: m["motions"][0].update(sha256=hashlib.sha256(foreign).hexdigest()))
    with pytest.raises(DatasetError, match=r"meta.json: seed: 3, but motion_0000.*recorded with 4"):
        Dataset.open(copy)


def test_summary_counts_are_checked_against_the_motion(copy):
    _edit_meta(copy, lambda m: m["motions"][1].update(valid=3))
    ds = Dataset.open(copy)
    with pytest.raises(DatasetError, match=r"meta.json: motions.1.valid: 3, but motion_0001"):
        ds.motion(1)


def test_non_utf8_meta_is_one_line(copy):
    (copy / META_FILE).write_bytes(b'{"format": "\xff\xfe"}')
    with pytest.raises(DatasetError, match="meta.json: cannot read: 'utf-8' codec"):
        Dataset.open(copy)


def test_nan_in_meta_is_refused(copy):
    text = (copy / META_FILE).read_text().replace('"tolerance": ', '"tolerance": NaN, "x": ', 1)
    (copy / META_FILE).write_text(text)
    with pytest.raises(DatasetError, match="meta.json: cannot read: NaN is not a JSON number"):
        Dataset.open(copy)


SCHEMA1 = Path(__file__).parent / "fixtures" / "schema1_soft3cc"


def test_schema_1_dataset_still_opens_read_only(tmp_path, caplog):
    """Schema 1 (written by kinlearn before #15): opens, trains; resume is refused by name."""
    ds = Dataset.open(SCHEMA1)
    assert ds.meta["schema_version"] == 1 and ds.num_motions == 2
    assert ds.motion(1).recording is None and len(ds.training_set()) > 0
    target = tmp_path / "old"
    shutil.copytree(SCHEMA1, target)
    with pytest.raises(DatasetError, match=r"meta.json: schema_version: a schema 1 dataset cannot"):
        collect("soft3cc", target, motions=2, samples_per_motion=10, seed=1, resume=True)
    # its meta.json is still validated on its own
    _edit_meta(target, lambda m: m["robot_identity"].update(name="paper7dof"))
    with pytest.raises(DatasetError, match="robot_identity.name"):
        Dataset.open(target)


SCHEMA3 = Path(__file__).parent / "fixtures" / "schema3_soft3cc"


def test_schema_3_dataset_still_opens_read_only(tmp_path):
    """Schema 3 (before the settled samples of #17, written by main's kinlearn): opens and
    trains, its motions without robot_time / tip_speed (NaN); resume is refused by name."""
    ds = Dataset.open(SCHEMA3)
    assert ds.meta["schema_version"] == 3 and ds.num_motions == 2
    assert ds.meta.get("quasi_static") is None
    rec = ds.motion(0)
    assert np.all(np.isnan(rec.robot_time)) and np.all(np.isnan(rec.tip_speed))
    assert len(ds.training_set()) > 0
    target = tmp_path / "old"
    shutil.copytree(SCHEMA3, target)
    with pytest.raises(DatasetError, match=r"meta.json: schema_version: a schema 3 dataset cannot"):
        collect("soft3cc", target, motions=2, samples_per_motion=10, seed=3, resume=True)


def test_schema_4_records_robot_time_and_tip_speed(dataset_dir):
    """Every schema-4 sample says when it was taken on the robot clock and how fast the
    tip was; a robot that is not quasi-static records no settle wait."""
    ds = Dataset.open(dataset_dir)
    assert ds.meta["schema_version"] == 4 and ds.meta["quasi_static"] is None
    rec = ds.motion(0)
    assert np.allclose(np.diff(rec.robot_time), ds.meta["sample_period"])
    assert np.all(np.isfinite(rec.tip_speed)) and np.all(rec.tip_speed >= 0)
    entry = ds.meta["motions"][0]["settled"]
    assert entry["above_tolerance"] is None and entry["tip_speed_max"] == max(rec.tip_speed)
    again = MotionRecord.from_bytes(rec.to_bytes(), file="x")
    assert np.array_equal(again.robot_time, rec.robot_time)
