"""The Collector: drives a robot through excitation motions and writes a dataset.

Per motion ``i`` (of ``motions``, each ``samples_per_motion`` samples):

1. the excitation motion ``i`` is generated (:class:`kinlearn.collect.excitation.Excitation`,
   deterministic in ``(seed, i)``; contact-checked when the config has a collision model);
2. a **fresh robot handle** is opened through :func:`kinlearn.hal.registry.open_robot` with
   ``noise.seed`` replaced by ``SeedSequence([noise.seed, seed, i]).generate_state(1)[0]``
   (via ``config.model_copy``): the simulated noise of motion ``i`` then depends on
   ``(seed, i)`` only, so a resumed collection equals an uninterrupted one. Real
   backends ignore the noise seed; reopening per motion costs them a reconnect;
3. the robot is activated (it holds the measured state), brought home along a
   jerk-limited line (not recorded), and the motion's commands are streamed with
   ``write()`` at the control period: as fast as possible on lockstep simulators
   (``realtime = False``), paced by ``time.monotonic`` on real ones;
4. joint and pose readings are taken ``readings_per_sample`` times per sample period
   (the largest divisor of the ticks per sample up to 10: every 10 ms on the iiwa14;
   lockstep: right after the command of that instant; real time: after every command)
   and merged by timestamp onto that reading grid
   (:class:`kinlearn.collect.sample_merger.SampleMerger`: nearest reading within half a
   control period, no interpolation; the alignment error is stored per sample; it is
   0 up to float rounding on the lockstep simulators);
5. all readings are smoothed (KF + RTS, :mod:`kinlearn.calibration.rts_smoother`, R from
   the calibration file; the orientation as a unit quaternion, RPY and its rates
   derived from it, :mod:`kinlearn.geometry.quaternions`), and the dataset keeps the sample
   instants: raw readings at the instant, smoothed values and rate × sample period at
   the instant. Using every reading, not only the one at the instant, is what makes
   the smoothed rates several times better than differences of the samples;
6. the motion is written atomically with its checksum, then the meta
   (:class:`kinlearn.data.writer.DatasetWriter`).

A failure (NaN from the robot, a lost link, Ctrl-C) closes the robot and leaves every
finished motion in place; ``resume=True`` continues from there.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from kinlearn.calibration.noise_calibration import NoiseCalibration, default_calibration_path
from kinlearn.calibration.robust_gating import GatingSettings
from kinlearn.calibration.rts_smoother import RtsSmoother, SmootherSettings
from kinlearn.collect import own_clock
from kinlearn.collect.contact_checker import ContactChecker
from kinlearn.collect.excitation import Excitation, ExcitationMotion, ExcitationSettings
from kinlearn.collect.progress import CollectProgress, ProgressCallback
from kinlearn.collect.sample_merger import MergedSamples, SampleMerger
from kinlearn.collect.sample_schedule import SampleSchedule, tip_speed
from kinlearn.collect.time_alignment import (
    AlignmentSettings,
    estimate_clock,
    fixed_clock,
    frame_times,
)
from kinlearn.data.dataset import Dataset
from kinlearn.data.meta import DATASET_FORMAT, SCHEMA_VERSION
from kinlearn.data.motion_record import MotionRecord
from kinlearn.data.writer import DatasetWriter
from kinlearn.errors import ConfigError, DatasetError
from kinlearn.fileio import to_jsonable
from kinlearn.geometry.quaternions import make_continuous, quat_from_matrix, rpy_and_rates
from kinlearn.geometry.rotations import RPY_CONVENTION
from kinlearn.hal.config import RobotConfig
from kinlearn.hal.description import check_identity
from kinlearn.hal.registry import load_robot_config, open_robot

log = logging.getLogger(__name__)


def noise_seed(config: RobotConfig, seed: int, motion: int) -> int:
    """The simulated-noise seed of one motion: a function of (config seed, seed, motion)."""
    seq = np.random.SeedSequence([int(config.noise.seed), int(seed), int(motion)])
    return int(seq.generate_state(1, np.uint32)[0])


def resolve_calibration(
    config: RobotConfig, calibration: NoiseCalibration | str | Path | None
) -> tuple[NoiseCalibration, str]:
    """The calibration to use and where it came from (a path, or ``"given"``)."""
    if isinstance(calibration, NoiseCalibration):
        calibration.check_robot(config, file=None)
        return calibration, "given"
    if calibration is None:
        path = default_calibration_path(config.name)
        if path is None:
            raise ConfigError(
                f"no shipped calibration for robot {config.name!r}: run "
                f"`kinlearn calibrate --robot ... -o FILE` and pass --calibration FILE",
                field="calibration",
            )
        source = f"kinlearn.calibration/defaults/{path.name}"
    else:
        path = Path(calibration)
        source = str(path)
    calib = NoiseCalibration.load(path)
    calib.check_robot(config, file=path)
    return calib, source


class Collector:
    """Records the motions of one dataset; :func:`collect` is the one-call front end."""

    def __init__(
        self,
        config: RobotConfig,
        *,
        motions: int,
        samples_per_motion: int,
        seed: int,
        calibration: NoiseCalibration,
        calibration_source: str,
        smoother: SmootherSettings | None = None,
        max_readings_per_sample: int = 10,
        excitation: str | None = None,
        tracker_clock: tuple[float, float] | None = None,
        alignment: AlignmentSettings | None = None,
        observer=None,
        workers: int = 2,
        processing: own_clock.TrackerProcessing | None = None,
        settle: float | None = None,
    ) -> None:
        if motions < 1:
            raise ConfigError("must be at least 1", field="motions")
        if samples_per_motion < 8:
            raise ConfigError("must be at least 8", field="samples_per_motion")
        self.config = config
        self.description = config.robot_description()
        self.motions = int(motions)
        self.samples_per_motion = int(samples_per_motion)
        self.seed = int(seed)
        self.calibration = calibration
        self.calibration_source = calibration_source
        self.smoother_settings = smoother or SmootherSettings()
        method = {} if excitation is None else {"method": excitation}
        self.excitation_settings = ExcitationSettings(
            samples_per_motion=self.samples_per_motion,
            sample_period=config.sample_period,
            control_period=config.control_period,
            **method,
        )
        self.checker = ContactChecker.from_config(config)
        self.excitation = Excitation(
            self.description, self.excitation_settings, seed=self.seed, free=self.checker
        )
        self.ticks_per_sample = r = self.excitation.ticks_per_sample
        self.quasi_static = config.quasi_static
        self.settle = self._settle(settle)
        if self.quasi_static is None:
            # Readings per sample period the smoother sees: the largest divisor of the ticks
            # per sample up to max_readings_per_sample (iiwa14: 20 ticks -> 10, every 10 ms).
            m = max(d for d in range(1, min(r, max(1, max_readings_per_sample)) + 1) if r % d == 0)
            self.schedule = SampleSchedule.plain(self.samples_per_motion, r, m)
            smoother_period = config.sample_period / m
        else:  # settled samples: wait at each, smooth only them, along the path (module doc)
            hold = round(self.settle / config.control_period)
            self.schedule = SampleSchedule.settled(self.samples_per_motion, r, hold)
            smoother_period = config.sample_period
        self.readings_per_sample = self.schedule.readings_per_sample
        #: s of robot time between readings on the grid
        self.reading_period = self.schedule.stride * config.control_period
        self.smoother = RtsSmoother(smoother_period, self.smoother_settings)
        # The tracker: one that reads with the robot's state (merged by time stamp), or one
        # with its own clock (motion capture: recorded raw, aligned, then smoothed).
        with open_robot(config) as probe:  # built, not connected
            self.own_clock = bool(probe.sensor.own_clock)
            self.pose_frame = probe.sensor.frame
            probe_realtime = bool(probe.robot.realtime)
        self.tracker_clock = tracker_clock  # (shift s, drift) given instead of estimated
        if alignment is None and self.quasi_static is not None:
            # the coarse line, on speeds over 50 ms (a slow robot's are in the tracker's noise
            # at one frame), trusted to a tenth of the settled window's guard
            guard = 0.25 * self.settle
            alignment = AlignmentSettings(
                joint_fit=False, speed_frames=6, max_scatter=0.1 * guard, max_sigma=0.1 * guard
            )
        self.alignment = alignment or AlignmentSettings()
        self.gating = GatingSettings()
        self.processing = processing or own_clock.TrackerProcessing()
        self.observer = observer  # own-clock recording: observer(index, robot, raw), benches
        self.lockstep = not probe_realtime
        # motions recorded side by side: lockstep simulators only (a real robot is one)
        self.workers = 1 if (not self.lockstep or observer is not None) else max(1, workers)

    def _settle(self, settle: float | None) -> float:
        """The settle wait (s): the robot's ``quasi_static.settle_time`` unless given; a wait
        shorter than that would record transients as kinematics and is refused."""
        qs, period = self.quasi_static, self.config.control_period
        if qs is None:
            if settle:
                raise ConfigError(
                    "a settle wait is for a quasi-static robot (quasi_static in its config)",
                    field="settle",
                )
            return 0.0
        value = qs.settle_time if settle is None else float(settle)
        if not np.isfinite(value) or value < qs.settle_time - 1e-9:
            raise ConfigError(
                f"{value:g} s is shorter than the robot's settle time {qs.settle_time:g} s "
                "(quasi_static.settle_time): the samples would record transients as kinematics",
                field="settle",
            )
        ticks = value / period
        if abs(ticks - round(ticks)) > 1e-6:
            raise ConfigError(
                f"{value:g} s is not a whole number of control periods ({period:g} s)",
                field="settle",
            )
        return value

    # -- meta -------------------------------------------------------------------------
    def settings(self) -> dict:
        """The dataset meta without progress: what a resume must match."""
        d = self.description
        cal = self.calibration
        return {
            "format": DATASET_FORMAT,
            "schema_version": SCHEMA_VERSION,
            "robot_identity": d.identity(),
            "robot_config": self.config.to_dict(),
            "controls": {
                "names": list(d.control_names),
                "units": list(d.units),
                "revolute": list(d.revolute),
            },
            "sample_period": self.config.sample_period,
            "control_period": self.config.control_period,
            "rpy_convention": RPY_CONVENTION,
            "pose_frame": self.pose_frame,
            "seed": self.seed,
            "calibration_file": self.calibration_source,
            "motions_planned": self.motions,
            "samples_per_motion": self.samples_per_motion,
            "noise": {
                **self.config.noise.model_dump(mode="json"),
                "per_motion_seed": "SeedSequence([noise.seed, seed, motion]).generate_state(1)[0]",
            },
            "excitation": {
                **self.excitation_settings.to_dict(),
                "contact_check": self.checker is not None,
                "workspace_box": self.config.workspace_box,
                "home": d.home.tolist(),
            },
            "merge": self._merge_settings(),
            "quasi_static": self._quasi_static_settings(),
            "smoother": {
                **self.smoother_settings.to_dict(),
                "rate": "smoothed velocity x sample_period, same sample for every channel",
                "r_from": "calibration_file",
                "orientation": "smoothed as a sign-continuous unit quaternion; RPY and its "
                "rates from it: omega = 2 vec(dq/dt * conj(q)), d(rpy)/dt = E(rpy)^-1 omega",
                "calibration": {
                    "theta_sigma": cal.theta_sigma,
                    "position_sigma": cal.position_sigma,
                    "rpy_sigma": cal.rpy_sigma,
                    "quaternion_sigma": cal.quaternion_sigma,
                },
            },
        }

    def _quasi_static_settings(self) -> dict | None:
        qs = self.quasi_static
        if qs is None:
            return None
        return {
            "settle": self.settle,
            "settle_time": qs.settle_time,
            "tip_speed_tolerance": qs.tip_speed,
            **self.schedule.to_dict(),
            "robot_time_per_sample": self.schedule.period * self.config.control_period,
            "stream": "per sample: the path's moves, then its command held `settle` s; the "
            "sample is the reading at the end of the hold",
            "tip_speed": "norm of the least-squares slope of the tip position over the last "
            "half of the hold; a sample above the tolerance is no label",
            "rates": "smoothed across the settled samples along the path (t = k x "
            "sample_period), not in robot time",
        }

    def _merge_settings(self) -> dict:
        joints = {
            "method": "nearest reading to each sample instant, within the tolerance",
            "tolerance": 0.5 * self.config.control_period,
            "reads": "at the sample instants (lockstep), after every command (real time)",
        }
        if not self.own_clock:
            return joints
        given = self.tracker_clock
        return {
            **joints,
            "tracker": {
                "own_clock": True,
                "frame": self.pose_frame,
                "recording": "every frame from the motion's first command, raw/ kept; the "
                f"last command held {own_clock.TAIL} s; a simulator's clock set to "
                "index x slot",
                "clock": "estimated over the collection (kinlearn.collect.time_alignment)"
                if given is None
                else {"given_shift": given[0], "given_drift": given[1]},
                "alignment": self.alignment.to_dict(),
                "gating": self.gating.to_dict(),
                "poses": "frames to robot time by the clock model, onto the joint readings' "
                "instants",
                "processing": self.processing.to_dict(),
            },
        }

    # -- one motion --------------------------------------------------------------------
    def motion_config(self, index: int) -> RobotConfig:
        """The config motion ``index`` opens the robot with: its own noise seed."""
        noise = self.config.noise.model_copy(
            update={"seed": noise_seed(self.config, self.seed, index)}
        )
        return self.config.model_copy(update={"noise": noise})

    def start_motion(self, robot, sensor, motion: ExcitationMotion) -> None:
        """Configure (the robot must be the one the config names), activate from the measured
        state and move to the motion's first configuration: every motion starts so."""
        reported = robot.configure()
        check_identity(
            self.description.identity(),
            reported.identity(),
            what="the robot config",
            against="the robot",
        )
        sensor.configure()
        robot.activate()
        self._stream(robot, self.excitation.move(robot.last_command, motion.theta[0]))

    def _stream(self, robot, commands: np.ndarray, on_tick=None) -> None:
        period = self.config.control_period
        next_time = time.monotonic()
        for k, cmd in enumerate(commands):
            if robot.realtime:
                next_time += period
                delay = next_time - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            robot.write(cmd)
            if on_tick is not None:
                on_tick(k)

    def record_motion(
        self, index: int, *, progress: ProgressCallback | None = None
    ) -> tuple[MotionRecord, dict]:
        """Drive motion ``index`` and return its record and its meta summary."""
        motion = self.excitation.motion(index)
        cfg = self.motion_config(index)
        N, sched = self.samples_per_motion, self.schedule
        stride, period = sched.stride, sched.period
        with open_robot(cfg) as handle:
            robot, sensor = handle.robot, handle.sensor
            self.start_motion(robot, sensor, motion)
            merger: SampleMerger | None = None
            realtime = robot.realtime
            seen = [0, 0]  # seq of the newest joint and pose reading merged

            def merge_new() -> None:
                # Everything since the last tick: a collector descheduled for a few
                # cycles loses none, and a pose that arrived after its cycle's state
                # (another connection) still lands in its slot.
                joints, poses = robot.read_since(seen[0]), sensor.read_since(seen[1])
                for js in joints:
                    merger.add_joint(js)
                for ps in poses:
                    merger.add_pose(ps)
                seen[0] = joints[-1].seq if joints else seen[0]
                seen[1] = poses[-1].seq if poses else seen[1]

            def on_tick(k: int) -> None:
                nonlocal merger
                if not realtime and k % stride:
                    return
                if merger is None:
                    js, ps = robot.read(), sensor.read()
                    merger = SampleMerger(
                        self.description.dof,
                        t0=js.t,
                        sample_period=self.reading_period,
                        num_samples=sched.num_readings,
                        tolerance=0.5 * self.config.control_period,
                    )
                    merger.context = f"motion {index}: "
                    merger.add_joint(js)
                    merger.add_pose(ps)
                    # seen stays 0: the next tick merges the whole history, so the first
                    # instant's pose still lands if it arrived after this read.
                else:
                    merge_new()
                if progress is not None and k % period == sched.hold % period:
                    done = (k - sched.hold) // period + 1
                    progress(CollectProgress("sample", index, self.motions, done, N))

            self._stream(robot, sched.stream(motion.theta), on_tick)
            if realtime and merger is not None:
                time.sleep(3 * self.config.control_period)  # the last cycles' late poses
                merge_new()
            robot.deactivate()
        assert merger is not None
        grid = merger.t0 + np.arange(sched.num_readings) * self.reading_period
        record = self._record(index, motion, merger, grid)
        summary = self._summary(motion, record)
        return record, summary

    def _record(
        self, index: int, motion: ExcitationMotion, merger: SampleMerger, grid: np.ndarray
    ) -> MotionRecord:
        """Smooth the readings (all of them, at the reading grid; a quasi-static robot's
        settled ones only) and keep the sample instants. ``grid``: the readings' robot-clock
        instants."""
        fine = merger.result()
        rows = self.schedule.sample_rows()
        windows = self.schedule.hold_rows()
        speed = tip_speed(grid, fine.position, fine.pose_valid, windows)
        m = self.readings_per_sample
        if self.quasi_static is not None:
            fine, m = _settled_of(fine, rows, windows), 1
        h = self.config.sample_period
        cal = self.calibration
        n = self.description.dof
        # The orientation is smoothed as a sign-continuous unit quaternion (no wrap, no
        # RPY singularity); RPY and its rates come from the smoothed q and q̇.
        quat = make_continuous(quat_from_matrix(fine.rotation), fine.pose_valid)
        # One call for all channels (joint and pose readings have their own validity).
        valid = np.concatenate(
            [np.repeat(fine.theta_valid[:, None], n, 1), np.repeat(fine.pose_valid[:, None], 7, 1)],
            axis=1,
        )
        sigma = np.concatenate(
            [
                np.asarray(cal.theta_sigma, dtype=np.float64),
                np.asarray(cal.position_sigma, dtype=np.float64),
                np.full(4, cal.quaternion_sigma),
            ]
        )
        out = self.smoother.smooth(
            np.concatenate([fine.theta, fine.position, quat], axis=1), valid, sigma, q_stride=m
        )
        rpy, rpy_rate = rpy_and_rates(out.value[:, n + 3 :], out.rate[:, n + 3 :])
        value = np.concatenate([out.value[:, : n + 3], rpy], axis=1)
        rate = np.concatenate([out.rate[:, : n + 3], rpy_rate], axis=1)
        N = self.samples_per_motion
        at = slice(None, None, m)  # the sample instants on the reading grid
        pose_valid = fine.pose_valid[at].copy()
        if self.quasi_static is None:  # the tip's speed at the sample, from the smoother
            speed = np.linalg.norm(rate[at, n : n + 3], axis=1)
        else:  # a label only where the tip was still
            pose_valid &= speed <= self.quasi_static.tip_speed
        return MotionRecord(
            index=int(index),
            t=np.arange(N) * h,
            theta_raw=fine.theta[at].copy(),
            theta_valid=fine.theta_valid[at].copy(),
            position_raw=fine.position[at].copy(),
            rpy_raw=fine.rpy[at].copy(),
            pose_valid=pose_valid,
            align_theta=fine.align_theta[at].copy(),
            align_pose=fine.align_pose[at].copy(),
            theta_cmd=np.ascontiguousarray(motion.sample_theta),
            dtheta_cmd=np.ascontiguousarray(motion.sample_velocity * h),
            theta=value[at, :n].copy(),
            position=value[at, n : n + 3].copy(),
            rpy=value[at, n + 3 :].copy(),
            dtheta=rate[at, :n] * h,
            dposition=rate[at, n : n + 3] * h,
            drpy=rate[at, n + 3 :] * h,
            q_theta=out.q[:n].copy(),
            q_pose=out.q[n:].copy(),
            robot_time=grid[rows].copy(),
            tip_speed=speed,
        )

    def _summary(self, motion: ExcitationMotion, record: MotionRecord) -> dict:
        def max_abs(a):
            a = a[np.isfinite(a)]
            return float(np.max(np.abs(a))) if a.size else None

        finite = record.tip_speed[np.isfinite(record.tip_speed)]
        qs = self.quasi_static
        settled = {
            "tip_speed_median": float(np.median(finite)) if finite.size else None,
            "tip_speed_max": float(np.max(finite)) if finite.size else None,
            "above_tolerance": None if qs is None else int(np.sum(finite > qs.tip_speed)),
            "robot_seconds": float(
                record.robot_time[-1] - record.robot_time[0] + self.config.control_period
            ),
        }
        return {
            "settled": settled,
            "samples": record.num_samples,
            "valid": int(record.valid.sum()),
            "theta_valid": int(record.theta_valid.sum()),
            "pose_valid": int(record.pose_valid.sum()),
            "waypoints": int(motion.waypoints.shape[0]),
            "coverage": [round(float(c), 4) for c in motion.coverage(self.description)],
            "max_align_error": {
                "theta": max_abs(record.align_theta),
                "pose": max_abs(record.align_pose),
            },
        }

    # -- the dataset ---------------------------------------------------------------------
    def run(
        self,
        out_dir: str | Path,
        *,
        resume: bool = False,
        force: bool = False,
        rerecord_damaged: bool = False,
        progress: ProgressCallback | None = None,
    ) -> Dataset:
        writer = DatasetWriter.start(
            out_dir,
            self.settings(),
            resume=resume,
            force=force,
            rerecord_damaged=rerecord_damaged,
        )
        reported = 0

        def report_set_aside() -> None:
            nonlocal reported
            for moved in writer.set_aside[reported:]:
                if progress is not None:
                    progress(
                        CollectProgress(
                            "set_aside",
                            moved.index,
                            self.motions,
                            0,
                            self.samples_per_motion,
                            note=moved.note(),
                        )
                    )
            reported = len(writer.set_aside)

        report_set_aside()
        if self.own_clock:
            return self._run_own_clock(writer, Path(out_dir), progress=progress)
        done = writer.finished
        for i in range(self.motions):
            if i in done:
                if progress is not None:
                    progress(
                        CollectProgress("skipped", i, self.motions, 0, self.samples_per_motion)
                    )
                continue
            if progress is not None:
                progress(CollectProgress("start", i, self.motions, 0, self.samples_per_motion))
            record, summary = self.record_motion(i, progress=progress)
            writer.write_motion(record, summary)
            report_set_aside()
            log.info("motion %d: %d/%d samples valid", i, summary["valid"], summary["samples"])
            if progress is not None:
                progress(
                    CollectProgress(
                        "done", i, self.motions, self.samples_per_motion, self.samples_per_motion
                    )
                )
        return Dataset.open(out_dir)

    def _run_own_clock(self, writer, out_dir: Path, *, progress=None) -> Dataset:
        """Record raw (kept in raw/), align once, smooth: see :mod:`kinlearn.collect.own_clock`."""
        from kinlearn.data.raw_record import RawMotion, raw_file_name

        recording = self.settings()
        raws: dict[int, RawMotion] = {}
        missing = []
        for i in range(self.motions):
            path = out_dir / raw_file_name(i)
            if not path.is_file():
                missing.append(i)
                continue
            try:  # kept from an interrupted collection (resume): used if it is ours
                data = path.read_bytes()
                raw, meta = RawMotion.from_bytes(data, file=path)
                if meta.get("recording") != json.loads(json.dumps(recording)):
                    raise DatasetError("recorded with other settings", file=path)
            except DatasetError as err:
                log.warning("%s: recording motion %d again", err, i)
                missing.append(i)
                continue
            writer.write_raw(i, data, readings=len(raw.t), frames=raw.num_frames)
            raws[i] = raw
            if progress is not None:
                progress(CollectProgress("skipped", i, self.motions, 0, self.samples_per_motion))
        for raw in own_clock.record_many(self, missing, progress=progress):
            data = raw.to_bytes(recording=recording)
            writer.write_raw(raw.index, data, readings=len(raw.t), frames=raw.num_frames)
            raws[raw.index] = raw
        raws = [raws[i] for i in range(self.motions)]
        joints, trackers = own_clock.tracks(raws)
        if self.alignment.frame_numbers:
            taus, period, jitter = frame_times(trackers)
        else:
            taus, period, jitter = [tr.stamp for tr in trackers], None, float("nan")
        d = self.description
        if self.tracker_clock is None:
            clock = estimate_clock(
                joints,
                trackers,
                revolute=d.revolute,
                lower=d.lower,
                upper=d.upper,
                settings=self.alignment,
            )
        else:
            clock = fixed_clock(*self.tracker_clock)
        # as JSON has it (NaN, ±inf: null), so the meta validates before it is written
        writer.meta["time_alignment"] = to_jsonable(
            {**clock.to_dict(), "frame_period": period, "frame_jitter": jitter}
        )
        for raw, tau in zip(raws, taus, strict=True):
            record, summary = own_clock.process(self, raw, clock, tau)
            writer.write_motion(record, summary)
            if progress is not None:
                n = self.samples_per_motion
                progress(CollectProgress("done", raw.index, self.motions, n, n))
        return Dataset.open(out_dir)


def collect(
    robot_config: RobotConfig | str | Path,
    out_dir: str | Path,
    *,
    motions: int | None = None,
    samples_per_motion: int | None = None,
    seed: int = 0,
    calibration: NoiseCalibration | str | Path | None = None,
    resume: bool = False,
    force: bool = False,
    rerecord_damaged: bool = False,
    progress: ProgressCallback | None = None,
    smoother: SmootherSettings | None = None,
    excitation: str | None = None,
    tracker_clock: tuple[float, float] | None = None,
    alignment: AlignmentSettings | None = None,
    workers: int = 2,
    processing: own_clock.TrackerProcessing | None = None,
    settle: float | None = None,
) -> Dataset:
    """Record a dataset (see the module docstring); returns it opened and validated.

    ``excitation``: the motion method, ``"cosines"`` or ``"waypoints"``
    (:class:`kinlearn.collect.excitation.ExcitationSettings`; None: its default), in the meta.
    ``motions``/``samples_per_motion`` default to the config's ``excitation`` section;
    ``calibration`` (R of the smoother) defaults to the robot's shipped calibration.
    An existing dataset in ``out_dir`` is a ``DatasetError`` unless ``resume`` or ``force``;
    ``rerecord_damaged`` (with ``resume``) records a damaged motion again, its file kept in
    ``out_dir/damaged/`` (:class:`kinlearn.data.writer.DatasetWriter`).
    With an own-clock tracker: ``tracker_clock = (shift, drift)`` gives its clock instead
    of estimating it (``alignment``: the estimator's settings); ``workers`` motions are
    recorded side by side on a lockstep simulator with an own-clock tracker. ``settle``
    (s; quasi-static robots only, default and minimum their ``quasi_static.settle_time``):
    the wait at every sample (:mod:`kinlearn.collect.sample_schedule`).
    """
    config = robot_config
    if not isinstance(config, RobotConfig):
        config = load_robot_config(config)
    calib, source = resolve_calibration(config, calibration)
    collector = Collector(
        config,
        motions=motions if motions is not None else config.excitation.motions,
        samples_per_motion=(
            samples_per_motion
            if samples_per_motion is not None
            else config.excitation.samples_per_motion
        ),
        seed=seed,
        calibration=calib,
        calibration_source=source,
        smoother=smoother,
        excitation=excitation,
        tracker_clock=tracker_clock,
        alignment=alignment,
        workers=workers,
        processing=processing,
        settle=settle,
    )
    return collector.run(
        out_dir, resume=resume, force=force, rerecord_damaged=rerecord_damaged, progress=progress
    )


def _settled_of(fine: MergedSamples, rows: np.ndarray, windows: list) -> MergedSamples:
    """A quasi-static robot's samples: per sample the mean of the readings in its settled
    window (valid only if every one is; rotations as the sign-aligned quaternion mean),
    the alignment errors of the reading at the sample instant."""
    from kinlearn.geometry.quaternions import matrix_from_quat

    N, n = len(rows), fine.theta.shape[1]
    theta, position = np.full((N, n), np.nan), np.full((N, 3), np.nan)
    rotation = np.full((N, 3, 3), np.nan)
    theta_valid, pose_valid = np.zeros(N, bool), np.zeros(N, bool)
    for k, idx in enumerate(windows):
        if fine.theta_valid[idx].all():
            theta_valid[k] = True
            theta[k] = fine.theta[idx].mean(axis=0)
        if fine.pose_valid[idx].all():
            pose_valid[k] = True
            position[k] = fine.position[idx].mean(axis=0)
            q = quat_from_matrix(fine.rotation[idx])
            q = np.where((q @ q[0])[:, None] < 0, -q, q).mean(axis=0)
            rotation[k] = matrix_from_quat(q / np.linalg.norm(q))
    rpy = np.full((N, 3), np.nan)
    if pose_valid.any():
        from kinlearn.geometry.rotations import rpy_from_matrix

        rpy[pose_valid] = rpy_from_matrix(rotation[pose_valid])
    return MergedSamples(
        theta=theta,
        theta_valid=theta_valid,
        align_theta=fine.align_theta[rows],
        position=position,
        rpy=rpy,
        rotation=rotation,
        pose_valid=pose_valid,
        align_pose=fine.align_pose[rows],
    )
