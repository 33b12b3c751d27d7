"""Collecting with an own-clock tracker (iiwa14-lab): raw kept, one clock model, labels clear
of gaps and outliers and on the truth, forked workers byte-identical, the CLI's given clock."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from lab_helpers import lab_config

from kinlearn.collect.collector import Collector, resolve_calibration
from kinlearn.collect.own_clock import tracks
from kinlearn.collect.time_alignment import AlignmentError, AlignmentSettings, estimate_clock
from kinlearn.data.dataset import Dataset
from kinlearn.data.raw_record import RAW_DIR
from kinlearn.errors import DatasetError
from kinlearn.geometry.rotations import geodesic_angle, matrix_from_rpy

MOTIONS, SAMPLES = 3, 100  # 10 s motions


def true_shift(config, t):
    o = config.backend_options["tracker"]
    return o["clock_offset"] + o["latency"] + o["clock_drift"] * np.asarray(t)


def collector(config, *, motions=MOTIONS, samples=SAMPLES, **kw):
    calib, source = resolve_calibration(config, None)
    return Collector(
        config,
        motions=motions,
        samples_per_motion=samples,
        seed=3,
        calibration=calib,
        calibration_source=source,
        **kw,
    )


@pytest.fixture(scope="module")
def given(tmp_path_factory):
    """3 short motions with the tracker's true clock given; the dynamic truth at the samples."""
    config = lab_config()
    o = config.backend_options["tracker"]
    truth = {}

    def observer(index, robot, raw):
        t = raw.t[:: (len(raw.t) - 1) // (SAMPLES - 1)]
        truth[index] = (t, *robot.ground_truth().pose_at(t))

    out = tmp_path_factory.mktemp("own_clock") / "data"
    c = collector(config, tracker_clock=(o["clock_offset"] + o["latency"], o["clock_drift"]))
    c.observer = observer
    c.workers = 1
    ds = c.run(out)
    return config, ds, truth


def test_raw_kept_and_the_clock_recorded(given):
    config, ds, _ = given
    meta = ds.meta
    assert meta["schema_version"] == 4 and meta["pose_frame"] == "tracker"
    assert meta["merge"]["tracker"]["own_clock"] and meta["merge"]["tracker"]["frame"] == "tracker"
    files = [f"raw/motion_{i:04d}.safetensors" for i in range(MOTIONS)]
    assert [r["file"] for r in meta["raw"]] == files
    raw = ds.raw_motion(1)
    assert raw.index == 1 and raw.num_frames == meta["raw"][1]["frames"] > 0
    ta = meta["time_alignment"]
    assert ta["method"] == "given"
    assert ta["shift_at_t_ref"] == pytest.approx(float(true_shift(config, ta["t_ref"])))


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda m: m.pop("time_alignment"), "time_alignment: missing"),
        (lambda m: m.update(pose_frame="base"), "pose_frame: 'base', but the tracker reports"),
        (lambda m: m["raw"].pop(2), "raw: no raw recording listed for motion 2"),
        (lambda m: m["time_alignment"].update(cov=[[0.0]]), "time_alignment: .*2 x 2"),
        (lambda m: m["merge"].pop("tracker"), "time_alignment: only for a tracker"),
    ],
)
def test_schema3_own_clock_fields_are_checked(given, tmp_path, edit, field):
    _, ds, _ = given
    target = tmp_path / "copy"
    shutil.copytree(ds.path, target)
    meta = json.loads((target / "meta.json").read_text())
    edit(meta)
    (target / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=field):
        Dataset.open(target)


def test_an_edited_raw_recording_is_refused(given, tmp_path):
    _, ds, _ = given
    target = tmp_path / "copy"
    shutil.copytree(ds.path, target)
    raw = target / "raw" / "motion_0000.safetensors"
    raw.write_bytes(raw.read_bytes()[:-8])
    with pytest.raises(DatasetError, match="checksum mismatch"):
        Dataset.open(target).raw_motion(0)


def test_labels_are_on_the_truth_and_clear_of_gaps(given):
    config, ds, truth = given
    sp, sr = config.noise.position_sigma, config.noise.orientation_sigma
    valid = total = 0
    for i in ds.motion_indices:
        rec = ds.motion(i)
        t, P, R = truth[i]
        ok = rec.valid
        valid, total = valid + ok.sum(), total + len(ok)
        dp = np.linalg.norm(rec.position[ok] - P[ok], axis=1)
        ang = geodesic_angle(matrix_from_rpy(rec.rpy[ok]), R[ok])
        assert dp.max() < 5 * sp, f"motion {i}: label {dp.max() * 1e3:.3f} mm off the truth"
        assert ang.max() < 5 * sr
    # the shipped tracker loses ~0.3 % to outliers and has 0.1–1 s gaps: most labels stay
    assert 0.8 * total < valid < total


def recorded(ds):
    return [ds.raw_motion(i) for i in ds.motion_indices]


def test_clock_estimate_from_the_raw_recording(given):
    """From the recorded data alone. Three 10 s motions land within ~1 ms (the 1 ms target
    is for paper-size data: tools/bench_lab.py clock), but their scatter about the clock line
    has one degree of freedom, so the shipped trust limit refuses them."""
    config, ds, _ = given
    joints, trackers = tracks(recorded(ds))
    d = config.robot_description()
    kw = dict(revolute=d.revolute, lower=d.lower, upper=d.upper)
    clock = estimate_clock(joints, trackers, settings=AlignmentSettings(max_sigma=1.0), **kw)
    t = np.concatenate([j.t for j in joints])
    assert np.abs(clock.shift(t) - true_shift(config, t)).max() < 2e-3
    assert abs(clock.d - config.backend_options["tracker"]["clock_drift"]) < 20e-6
    with pytest.raises(AlignmentError, match="allowing for 3 motions' scatter"):
        estimate_clock(joints, trackers, settings=AlignmentSettings(), **kw)


def test_clock_estimate_refuses_tracker_recordings_of_other_motions(given):
    config, ds, _ = given
    joints, trackers = tracks(recorded(ds))
    d = config.robot_description()
    kw = dict(revolute=d.revolute, lower=d.lower, upper=d.upper, settings=AlignmentSettings())
    with pytest.raises(AlignmentError, match="overlap its joint readings"):
        estimate_clock(joints, trackers[1:] + trackers[:1], **kw)
    with pytest.raises(AlignmentError, match="record at least 3"):
        estimate_clock(joints[:2], trackers[:2], **kw)


@pytest.mark.multiprocess
def test_forked_workers_record_the_same_bytes(tmp_path):
    config = lab_config()
    o = config.backend_options["tracker"]
    clock = (o["clock_offset"] + o["latency"], o["clock_drift"])
    one = collector(config, motions=2, samples=30, tracker_clock=clock, workers=1)
    two = collector(config, motions=2, samples=30, tracker_clock=clock, workers=2)
    a, b = one.run(tmp_path / "a"), two.run(tmp_path / "b")
    assert a.checksum == b.checksum
    for pa in sorted((a.path / RAW_DIR).glob("*.safetensors")):
        assert pa.read_bytes() == (b.path / RAW_DIR / pa.name).read_bytes()


def test_cli_tracker_clock_option(tmp_path, capsys):
    from kinlearn.cli.main import main

    config = lab_config()
    o = config.backend_options["tracker"]
    shift = o["clock_offset"] + o["latency"]
    args = ["collect", "--robot", "iiwa14-lab", "-o", str(tmp_path / "d"), "--motions", "1"]
    args += ["--samples", "30", "--no-progress", "--workers", "1"]
    args += ["--tracker-clock", repr(shift), repr(o["clock_drift"])]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "tracker:     clock given" in out
    assert f"shift {shift * 1e3:.3f} ms" in out
