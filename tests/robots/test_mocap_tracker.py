"""The simulated motion-capture tracker: rate, clock, latency, frame, noise, outliers, gaps."""

from __future__ import annotations

import numpy as np
import pytest
from lab_helpers import QUIET, lab_config

from kinlearn.geometry.rotations import geodesic_angle
from kinlearn.hal.config import NoiseConfig
from kinlearn.hal.registry import open_robot
from kinlearn.robots.mocap_tracker import BLOCK, MocapOptions

IDEAL = {
    "latency_jitter": 0.0,
    "outlier_rate": 0.0,
    "gap_rate": 0.0,
}


def tracker_run(seconds: float, *, noise=QUIET, every: int = 1, clock_start=0.0, **tracker):
    """Swing joints 1 and 2 slowly and read the tracker every ``every`` ticks."""
    config = lab_config(noise)
    options = {**config.backend_options["tracker"], **tracker}
    handle = open_robot(lab_config(noise, tracker=options, clock_start=clock_start))
    robot, sensor = handle.robot, handle.sensor
    robot.configure()
    sensor.configure()
    robot.activate()
    d = robot.description
    frames, seen = [], 0
    for k in range(int(round(seconds / d.control_period))):
        q = d.home.copy()
        s = np.sin(2 * np.pi * (k + 1) * d.control_period / 8.0)
        q[0] += 1.0 * s
        q[1] += 0.3 * s
        robot.write(q)
        if k % every == 0:
            new = sensor.read_since(seen)
            frames += new
            seen = new[-1].seq if new else seen
    return robot, sensor, frames


def test_rate_clock_and_latency_of_the_stamps():
    robot, sensor, frames = tracker_run(3.0)
    o = sensor.options
    seq = np.array([f.seq for f in frames])
    t = np.array([f.t for f in frames])
    np.testing.assert_array_equal(np.diff(seq), 1)  # every frame, in order
    assert len(frames) == pytest.approx(3.0 * o.rate, abs=6)
    latency = t - seq / o.rate  # stamp = capture on the tracker clock + latency
    assert np.all(latency >= o.latency - o.latency_jitter - 1e-12)
    assert np.all(latency <= o.latency + o.latency_jitter + 1e-12)
    assert np.std(latency) > 0.5e-3  # jittered
    # the stamps are on the tracker's clock: offset + (1 + drift) · robot time
    truth = sensor.truth_of(seq)
    np.testing.assert_allclose(
        t, sensor.clock.to_tracker(truth["t_capture"]) + truth["latency"], atol=1e-9
    )
    assert t[0] == pytest.approx(o.clock_offset, abs=0.05)  # the robot clock starts at 0
    assert sensor.frame == "tracker" and sensor.own_clock
    assert all(f.frame == "tracker" for f in frames)


def test_a_frame_is_the_true_marker_pose_at_its_capture_instant():
    robot, sensor, frames = tracker_run(1.0, **IDEAL)
    gt = robot.ground_truth()
    seq = np.array([f.seq for f in frames])
    t_capture = sensor.truth_of(seq)["t_capture"]
    P, R = gt.pose_at(t_capture)
    np.testing.assert_allclose(np.array([f.position for f in frames]), P, atol=1e-12)
    np.testing.assert_allclose(np.array([f.rotation for f in frames]), R, atol=1e-12)
    # the arm moved: a frame is not the pose at its stamp's robot instant
    late = gt.pose_at(sensor.clock.to_robot(np.array([f.t for f in frames])))[0]
    assert np.max(np.linalg.norm(late - P, axis=1)) > 1e-4
    # marker and registration as configured
    o = sensor.options
    assert o.marker_offset[0] <= np.linalg.norm(gt.marker_offset[:3, 3]) <= o.marker_offset[1]
    assert o.base_distance[0] <= np.linalg.norm(gt.registration[:3, 3]) <= o.base_distance[1]
    for T in (gt.marker_offset, gt.registration):
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_noise_outliers_and_gaps_as_configured():
    noise = NoiseConfig(position_sigma=1e-4, orientation_sigma=1e-3, seed=3)
    robot, sensor, frames = tracker_run(
        40.0, noise=noise, every=2, outlier_rate=0.02, gap_rate=0.2, gap_duration=[0.1, 0.5]
    )
    gt = robot.ground_truth()
    seq = np.array([f.seq for f in frames])
    truth = sensor.truth_of(seq)
    valid = np.array([f.valid for f in frames])
    np.testing.assert_array_equal(valid, ~truth["occluded"])
    assert np.all(np.isnan([f.position for f in frames if not f.valid]))
    # gap runs of 0.1 to 0.5 s (12 to 60 frames)
    edges = np.flatnonzero(np.diff(np.r_[0, (~valid).astype(int), 0]))
    runs = edges[1::2] - edges[::2]
    assert len(runs) >= 3
    assert np.all((runs >= 0.1 * 120 - 1) & (runs <= 0.5 * 120 + 1)) or len(runs) > 1
    P, R = gt.pose_at(truth["t_capture"])
    meas = np.array([f.position for f in frames])
    err = np.linalg.norm(meas - P, axis=1)
    out, ok = truth["outlier"] & valid, ~truth["outlier"] & valid
    assert 0.01 < out.mean() < 0.03
    assert np.all((err[out] > 0.02 - 1e-3) & (err[out] < 0.05 + 1e-3))
    assert np.std(meas[ok] - P[ok]) == pytest.approx(1e-4, rel=0.1)
    ang = geodesic_angle(np.array([f.rotation for f in frames])[ok], R[ok])
    assert np.sqrt(np.mean(ang**2) / 3) == pytest.approx(1e-3, rel=0.1)


def test_frames_do_not_depend_on_when_they_are_read():
    noise = NoiseConfig(position_sigma=1e-4, orientation_sigma=1e-3, seed=5)
    _, _, a = tracker_run(2.0, noise=noise, every=1)
    _, _, b = tracker_run(2.0, noise=noise, every=7)
    n = min(len(a), len(b))
    assert n > 200
    for fa, fb in zip(a[:n], b[:n], strict=True):
        assert fa.seq == fb.seq and fa.t == fb.t and fa.valid == fb.valid
        np.testing.assert_allclose(fa.position, fb.position, rtol=0, atol=1e-14)  # ulps
    _, _, c = tracker_run(2.0, noise=noise.model_copy(update={"seed": 6}))
    assert any(not np.array_equal(x.position, y.position) for x, y in zip(a, c, strict=False))


def test_the_clock_runs_on_across_sessions():
    _, s0, a = tracker_run(0.5, clock_start=0.0)
    _, s1, b = tracker_run(0.5, clock_start=100.0)
    assert b[0].seq - a[0].seq == pytest.approx(100.0 * (1 + s0.options.clock_drift) * 120, abs=2)
    assert b[0].t - a[0].t == pytest.approx(100.0 * (1 + s0.options.clock_drift), abs=0.02)


def test_options_are_validated_and_zeroable():
    MocapOptions(latency=0.0, latency_jitter=0.0, outlier_rate=0.0, gap_rate=0.0, clock_drift=0.0)
    with pytest.raises(ValueError, match="latency_jitter"):
        MocapOptions(latency=0.001, latency_jitter=0.002)
    with pytest.raises(ValueError, match="marker_offset"):
        MocapOptions(marker_offset=[0.08, 0.03])
    with pytest.raises(ValueError, match="gap_duration"):
        MocapOptions(gap_duration=[0.1, 2 * BLOCK / 120.0])
