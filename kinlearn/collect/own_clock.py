"""Collecting with an own-clock tracker (motion capture): record raw, align, then smooth.

A tracker with its own clock and rate (``PoseSensor.own_clock``) cannot be merged onto the
joint readings by time stamp: its clock runs apart from the robot's by an offset, a drift
and a latency that only the whole collection pins down
(:mod:`kinlearn.collect.time_alignment`). So the collector works in three steps:

1. **Record** each motion (:func:`record_raw`): the joint readings on the reading grid, as
   for every robot, and every tracker frame from :data:`LEAD` s before the motion's first
   command on (read at the sample period from the sensor's history; the last command is
   held for :data:`TAIL` s so the last frames arrive). A simulated robot's clock is set to
   ``index × slot`` first (:func:`clock_slot`), so its clock, and its tracker's, run on
   across motions as a real controller's would. The raw readings are kept
   (:class:`~kinlearn.data.raw_record.RawMotion`).
2. **Align** once all motions are recorded: one clock model for the collection, estimated
   (:func:`~kinlearn.collect.time_alignment.estimate_clock`) or given.
3. **Smooth** each motion (:func:`process`): frames to robot time through the clock model
   (regular frame times from the frame numbers where the tracker is periodic), outliers
   gated, positions (Catmull-Rom) and rotations (slerp) interpolated onto the joint
   readings' instants (:mod:`kinlearn.collect.pose_resampling`), the same smoother as every
   robot, and the sample instants kept. A sample's pose is a label only if no frame near
   it is missing or an outlier (``pose_valid`` is that).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from kinlearn.collect.pose_resampling import ResampledPoses, frames_clear, gate_frames, resample
from kinlearn.collect.progress import CollectProgress
from kinlearn.collect.sample_merger import MergedSamples, SampleMerger
from kinlearn.collect.time_alignment import ClockEstimate, JointTrack, TrackerTrack
from kinlearn.data.raw_record import RawMotion
from kinlearn.geometry.quaternions import make_continuous, matrix_from_quat, quat_from_matrix
from kinlearn.geometry.rotations import rpy_from_matrix
from kinlearn.hal.registry import open_robot


@dataclass(frozen=True)
class TrackerProcessing:
    """How frames become poses; each remedy can be switched off (benchmarks' ablation)."""

    gating: bool = True  # outliers gated (calibration.robust_gating)
    interpolation: str = "hermite"  # or "nearest": the nearest usable frame, as it is
    label_margin_frames: float = 2.5  # a label needs every frame this near usable

    def __post_init__(self):
        if self.interpolation not in ("hermite", "nearest"):
            raise ValueError(f"interpolation {self.interpolation!r}: hermite or nearest")

    def to_dict(self) -> dict:
        return {
            "gating": self.gating,
            "interpolation": "Catmull-Rom positions, slerp rotations"
            if self.interpolation == "hermite"
            else "nearest usable frame",
            "label_margin_frames": self.label_margin_frames,
        }


#: s of the last command held after a motion so late tracker frames arrive
TAIL = 0.1
#: s of tracker frames kept from before the motion's first command
LEAD = 0.1


def clock_slot(samples_per_motion: int, sample_period: float) -> float:
    """Robot-clock seconds reserved per motion: the motion plus a minute, in whole 10 s."""
    return 10.0 * math.ceil((samples_per_motion * sample_period + 60.0) / 10.0)


@dataclass(frozen=True)
class _CommandSamples:
    sample_theta: np.ndarray
    sample_velocity: np.ndarray
    waypoints: np.ndarray

    def coverage(self, description) -> np.ndarray:
        span = description.upper - description.lower
        return np.ptp(self.sample_theta, axis=0) / span


def record_raw(collector, index: int, *, progress=None, observer=None) -> RawMotion:
    """Drive motion ``index`` and keep its raw joint readings and tracker frames.

    ``observer(index, robot, raw)`` (benchmarks, tests) is called with the robot before it
    closes, e.g. to ask a simulator's ground truth about the instants just recorded.
    """
    motion = collector.excitation.motion(index)
    config = collector.config
    cfg = collector.motion_config(index)
    N, sched = collector.samples_per_motion, collector.schedule
    stride, period = sched.stride, sched.period
    frames: list = []
    with open_robot(cfg) as handle:
        robot, sensor = handle.robot, handle.sensor
        if hasattr(robot, "set_clock") and not robot.realtime:
            robot.set_clock(index * clock_slot(N, config.sample_period))
        collector.start_motion(robot, sensor, motion)
        merger: SampleMerger | None = None
        realtime = robot.realtime
        seen = [0, 0]  # newest joint reading merged, newest frame kept

        def take_frames() -> None:
            new = sensor.read_since(seen[1])
            if new:
                frames.extend(new)
                seen[1] = new[-1].seq

        def on_tick(k: int) -> None:
            nonlocal merger
            if merger is None:
                js = robot.read()
                merger = SampleMerger(
                    collector.description.dof,
                    t0=js.t,
                    sample_period=collector.reading_period,
                    num_samples=sched.num_readings,
                    tolerance=0.5 * config.control_period,
                )
                merger.context = f"motion {index}: "
                merger.add_joint(js)
                # frames from just before the first command on (the arm rests there): the
                # first sample instant then has frames on both sides
                history = sensor.read_since(0)
                if history:
                    newest = history[-1].t
                    frames.extend(f for f in history if f.t >= newest - LEAD)
                    seen[1] = history[-1].seq
                return
            if realtime or k % stride == 0:
                for js in robot.read_since(seen[0]):
                    merger.add_joint(js)
                    seen[0] = js.seq
            if k % period == sched.hold % period:
                take_frames()
                if progress is not None:
                    done = (k - sched.hold) // period + 1
                    progress(CollectProgress("sample", index, collector.motions, done, N))

        collector._stream(robot, sched.stream(motion.theta), on_tick)
        hold = motion.theta[-1]
        tail = max(1, round(TAIL / config.control_period))
        collector._stream(robot, np.repeat(hold[None], tail, axis=0))
        if realtime:
            time.sleep(3 * config.control_period)
        for js in robot.read_since(seen[0]):
            merger.add_joint(js)
        take_frames()
        robot.deactivate()
        raw = _raw(collector, index, motion, merger, frames)
        if observer is not None:
            observer(index, robot, raw)
    return raw


_WORKER_COLLECTOR = None  # the collector a forked worker records with


def _record_in_worker(index: int) -> bytes:
    return record_raw(_WORKER_COLLECTOR, index).to_bytes()


def record_many(collector, indices: list[int], *, progress=None):
    """Record motions ``indices``, yielding each :class:`RawMotion` as it is done.

    With ``collector.workers > 1`` (lockstep simulators only) they run side by side in
    forked processes: each motion depends on ``(seed, index)`` alone, so the result is the
    same as one after another, in less wall time on a machine with the cores.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    n = collector.samples_per_motion
    workers = min(collector.workers, len(indices))
    if workers <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        for i in indices:
            if progress is not None:
                progress(CollectProgress("start", i, collector.motions, 0, n))
            yield record_raw(collector, i, progress=progress, observer=collector.observer)
        return
    global _WORKER_COLLECTOR
    _WORKER_COLLECTOR = collector
    try:
        ctx = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            for i, data in zip(indices, pool.map(_record_in_worker, indices), strict=True):
                raw, _ = RawMotion.from_bytes(data, file=f"raw motion {i}")
                if progress is not None:
                    progress(CollectProgress("start", i, collector.motions, 0, n))
                    progress(CollectProgress("sample", i, collector.motions, n, n))
                yield raw
    finally:
        _WORKER_COLLECTOR = None


def _raw(collector, index, motion, merger, frames) -> RawMotion:
    config = collector.config
    fine = merger.result()
    grid = merger.t0 + np.arange(merger.num) * merger.h
    valid = np.array([f.valid for f in frames], dtype=bool)
    pos = np.array([f.position for f in frames]).reshape(-1, 3)
    rot = np.array([f.rotation for f in frames]).reshape(-1, 3, 3)
    quat = np.full((len(frames), 4), np.nan)
    if valid.any():
        quat[valid] = make_continuous(quat_from_matrix(rot[valid]), np.ones(valid.sum(), bool))
    h = config.sample_period
    return RawMotion(
        index=int(index),
        t=grid,
        theta=fine.theta,
        theta_valid=fine.theta_valid,
        align_theta=fine.align_theta,
        frame_stamp=np.array([f.t for f in frames], dtype=np.float64),
        frame_seq=np.array([f.seq for f in frames], dtype=np.int64),
        frame_valid=valid,
        frame_position=np.where(valid[:, None], pos, np.nan),
        frame_quaternion=quat,
        theta_cmd=np.ascontiguousarray(motion.sample_theta),
        dtheta_cmd=np.ascontiguousarray(motion.sample_velocity * h),
    )


def tracks(raws: list[RawMotion]) -> tuple[list[JointTrack], list[TrackerTrack]]:
    """The clock estimator's inputs from raw motions."""
    joints = [JointTrack(r.t, r.theta, r.theta_valid) for r in raws]
    trackers = [
        TrackerTrack(
            r.frame_stamp,
            r.frame_seq,
            r.frame_position,
            np.where(
                r.frame_valid[:, None, None],
                matrix_from_quat(np.where(r.frame_valid[:, None], r.frame_quaternion, 1.0)),
                np.nan,
            ),
            r.frame_valid,
        )
        for r in raws
    ]
    return joints, trackers


def _nearest(t, position, R, usable, at, margin, outlier, period) -> ResampledPoses:
    """The nearest usable frame's pose at each instant (within half a period), as it is."""
    good = np.flatnonzero(usable)
    N = len(at)
    pos = np.full((N, 3), np.nan)
    rot = np.full((N, 3, 3), np.nan)
    valid = np.zeros(N, dtype=bool)
    if good.size:
        i = np.clip(np.searchsorted(t[good], at), 1, max(good.size - 1, 1))
        left, right = good[i - 1], good[np.minimum(i, good.size - 1)]
        pick = np.where(np.abs(t[left] - at) <= np.abs(t[right] - at), left, right)
        valid = np.abs(t[pick] - at) <= 0.5 * period + 1e-12
        pos[valid], rot[valid] = position[pick[valid]], R[pick[valid]]
    label = valid & frames_clear(t, usable, at, margin)
    quat = np.full((N, 4), np.nan)
    return ResampledPoses(pos, quat, rot, valid, label, outlier, usable)


class _Merged:
    """What ``Collector._record`` reads from a merger."""

    def __init__(self, samples: MergedSamples) -> None:
        self._samples = samples

    def result(self) -> MergedSamples:
        return self._samples


def process(collector, raw: RawMotion, clock: ClockEstimate, tau: np.ndarray) -> tuple:
    """Smooth one raw motion with the clock model: ``(MotionRecord, summary)``.

    ``tau``: the frames' times on the tracker clock (the regular frame times of
    :func:`~kinlearn.collect.time_alignment.frame_times`, or the stamps).
    """
    from dataclasses import replace

    h = collector.config.sample_period
    t_frames = clock.to_robot(tau)
    R = np.full((raw.num_frames, 3, 3), np.nan)
    v = raw.frame_valid
    if v.any():
        R[v] = matrix_from_quat(raw.frame_quaternion[v])
    cal = collector.calibration
    how: TrackerProcessing = collector.processing
    outlier = np.zeros(raw.num_frames, dtype=bool)
    if how.gating:
        outlier = gate_frames(
            t_frames,
            raw.frame_position,
            R,
            v,
            position_sigma=float(np.mean(cal.position_sigma)),
            quaternion_sigma=cal.quaternion_sigma,
            settings=collector.gating,
        )
    usable = v & ~outlier
    period = float(np.median(np.diff(t_frames))) if raw.num_frames > 1 else h
    margin = how.label_margin_frames * period
    if how.interpolation == "hermite":
        out = resample(
            t_frames, raw.frame_position, R, usable, raw.t, margin=margin, outlier=outlier
        )
    else:
        out = _nearest(t_frames, raw.frame_position, R, usable, raw.t, margin, outlier, period)
    rpy = np.full((len(raw.t), 3), np.nan)
    if out.valid.any():
        rpy[out.valid] = rpy_from_matrix(out.rotation[out.valid])
    quasi = collector.quasi_static is not None
    merged = MergedSamples(
        theta=raw.theta,
        theta_valid=raw.theta_valid,
        align_theta=raw.align_theta,
        position=out.position,
        rpy=rpy,
        rotation=out.rotation,
        # a quasi-static sample is the mean over its settled window: labels only there
        pose_valid=out.label if quasi else out.valid,
        align_pose=np.where(out.valid, 0.0, np.nan),
    )
    commands = _CommandSamples(raw.theta_cmd, raw.dtheta_cmd / h, np.zeros((0, 1)))
    record = collector._record(raw.index, commands, _Merged(merged), raw.t)
    at = collector.schedule.sample_rows()
    if not quasi:  # a label: no frame near it missing or an outlier
        record = replace(record, pose_valid=out.label[at].copy())
    summary = collector._summary(commands, record)
    N = record.num_samples
    summary["tracker"] = {
        "frames": int(raw.num_frames),
        "occluded": int(np.sum(~v)),
        "outliers": int(np.sum(outlier)),
        "samples_with_pose": int(np.sum(out.valid[at])),
        "labels": int(np.sum(out.label[at])),
        "of": int(N),
    }
    return record, summary
