"""The executor: plan on the learned model, check, stream to the robot open loop, record.

Order of work (nothing moves before step 4):

1. **Identity** (:meth:`Executor.connect`): the model's robot identity (name,
   control names, limits hash) must equal the robot config's, and the
   description the robot reports on ``configure()`` must equal its config
   (identity, home, control period). Else :class:`~kinlearn.errors.ConfigError`.
2. **Plan** (:meth:`Executor.plan`): IK on the model only
   (:mod:`kinlearn.execute.ik`): the path's first pose (or every regulation target, one
   batch) from home, then path tracking; targets the model cannot reach within the
   path file's tolerance are input errors. Ruckig smoothing
   (:mod:`kinlearn.execute.trajectory_smoother`) with time scaling; the whole command
   stream is checked against every limit as the HAL checks it.
   The IK searches only the model's training range (intersected with the joint
   limits; on a robot with a feasible set, inside it too:
   :mod:`kinlearn.execute.feasible_model`) unless ``ik_range="limits"``: a redundant
   robot has many solutions, and
   the one the IK drifts to need not lie where the model was trained (on the soft
   robot, regulation targets solved at the limits were off by up to 12 mm).
   Two IK schemes (``ik_scheme``): ``"qp"`` (default) plans the redundancy over the
   whole path (:func:`kinlearn.execute.ik_plan.plan_path`: distinct start solutions, one
   QP per IK step with the position, velocity, acceleration and jerk limits,
   :mod:`kinlearn.execute.ik_qp`) and regulates with the QP, the LM as fallback;
   ``"dls"`` is the damped least-squares tracker from the regulation's start with
   clamping at the limits (:class:`kinlearn.execute.ik.PathTracker`; ``gain = 0`` is the
   paper's scheme, and ``tools/reproduce.py`` uses it).
3. **Warnings and the guard before motion**: gimbal lock on the desired or planned
   path; the guard (:mod:`kinlearn.execute.guard`): samples where the model's predicted
   error exceeds the path's limits or a joint leaves the model's training range are
   refused unless ``allow_extrapolation`` (the model does not know them, so its commands
   there are guesses).
4. **Run** (:meth:`Executor.run`): activate, a single-target move from the
   measured state to the plan's start, the planned stream with ``write()``,
   ``read()`` after each command, deactivate. Ctrl-C (SIGINT), SIGTERM or a lost link
   (``LinkLostError``, or ``lost_link_reads`` invalid reads in a row) stops the
   motion: a Ruckig brake to zero velocity within the limits if the link still
   takes commands, then deactivate; the partial record is kept (exit codes 130, 143,
   1). A second signal during the brake stops at once.
5. **Evaluate** (:meth:`Executor.evaluate`, simulated robots): the paper's mean
   ε_P and ε_RPY and the mean geodesic angle, from the ground-truth tip pose at
   the desired samples' times (after time scaling), over the controlled
   components only (ε_P over the controlled axes; geodesic only when all three
   angles are controlled). A robot without ground truth is evaluated with its
   pose sensor, read at the same instants, and the run says which.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from dataclasses import dataclass, field, fields, replace

import numpy as np

from kinlearn.errors import ConfigError, IKError, LinkLostError, RuntimeFailure, Terminated
from kinlearn.execute import guard
from kinlearn.execute.feasible_model import FeasibleModel
from kinlearn.execute.ik import IKSettings, PathTracker, gimbal_lock, pose_error, solve_within
from kinlearn.execute.ik_plan import PlanSettings, plan_staged
from kinlearn.execute.ik_plan import regulate as regulate_qp
from kinlearn.execute.ik_qp import JointLimits, QPSettings
from kinlearn.execute.servo_lag import advance, excursion, identify
from kinlearn.execute.task_frame import ToolPoint, relative_to
from kinlearn.execute.tasks import COMPONENTS, DesiredPath, PathSpec, RegulationTask, check_robot
from kinlearn.execute.trajectory_smoother import JointTrajectory, TrajectorySmoother, check_commands
from kinlearn.geometry import metrics
from kinlearn.geometry.rotations import rpy_from_matrix
from kinlearn.hal.description import RobotDescription, check_identity
from kinlearn.hal.ground_truth import ground_truth_of

log = logging.getLogger(__name__)

IK_SCHEMES = ("qp", "dls")


@dataclass(frozen=True)
class ExecuteSettings:
    ik: IKSettings = QPSettings()  # an IKSettings is widened to QPSettings for "qp"
    # "qp": whole-path redundancy planning + the QP step; "dls": today's PathTracker (paper)
    ik_scheme: str = "qp"
    ik_plan: PlanSettings = PlanSettings()  # "qp": the start search and repair
    # "qp": if the smoother deviates more than this (rad) from the IK's joint path, the path
    # is slowed uniformly by the first of follow_scales that brings it within
    follow_tolerance: float = 1e-4
    follow_scales: tuple[float, ...] = (1.1, 1.25, 1.5, 2.0)
    smoother_margin: float = 0.95  # fraction of each limit the smoother plans to
    # s: the time warp differences accelerations and jerks on this grid (real time): fine
    # enough to see a burst of a few IK steps (the path's 0.1 s samples hid a 0.2 rad step
    # that Ruckig then rounded off by 0.37 rad), coarse enough to be a smooth estimate
    warp_grid: float = 0.02
    max_ik_steps: int = 20000  # the IK step is a multiple of the control period under this
    # ... and a path gets at least this many IK steps, however short: the IK is geometric
    # (the time scaling slows a path too fast for the limits afterwards), so a 0.1 s path
    # must be solved as finely as its 3 s version (20 steps at 5 ms left 5 mm of IK error)
    min_ik_steps: int = 300
    ik_period: float | None = None  # force the IK step (s, rounded to control periods)
    allow_extrapolation: bool = False
    # "trained": the IK's box is the model's training range ∩ the limits; "limits": the limits
    ik_range: str = "trained"
    lost_link_reads: int = 20  # this many invalid reads in a row = link lost
    # identify the servos' lag on a small excursion after activation and stream the plan
    # that much early (kinlearn.execute.servo_lag)
    compensate_lag: bool = False

    def __post_init__(self) -> None:
        if self.ik_range not in ("trained", "limits"):
            raise ValueError(f"ik_range: 'trained' or 'limits', not {self.ik_range!r}")
        if self.ik_scheme not in IK_SCHEMES:
            raise ValueError(f"ik_scheme: one of {IK_SCHEMES}, not {self.ik_scheme!r}")
        if not isinstance(self.ik, IKSettings):
            raise TypeError(f"ik: an IKSettings, not {type(self.ik).__name__}")
        if not self.follow_tolerance > 0:
            raise ValueError(f"follow_tolerance: > 0, not {self.follow_tolerance!r}")
        if any(
            not b > a for a, b in zip((1.0, *self.follow_scales), self.follow_scales, strict=False)
        ):
            raise ValueError(f"follow_scales: increasing, > 1, not {self.follow_scales!r}")
        if not isinstance(self.ik_plan, PlanSettings):
            raise TypeError(f"ik_plan: a PlanSettings, not {type(self.ik_plan).__name__}")

    @property
    def qp(self) -> QPSettings:
        """``ik`` as :class:`~kinlearn.execute.ik_qp.QPSettings` (the QP's defaults added)."""
        if isinstance(self.ik, QPSettings):
            return self.ik
        return QPSettings(**{f.name: getattr(self.ik, f.name) for f in fields(IKSettings)})

    def ik_period_for(self, control_period: float, duration: float) -> float:
        """The IK step: ``ik_period`` rounded to control periods, or the control period
        coarsened so a path of ``duration`` takes at most ``max_ik_steps`` steps, refined
        so that it takes at least ``min_ik_steps``."""
        if self.ik_period is not None:
            return control_period * max(1, round(self.ik_period / control_period))
        coarse = control_period * max(
            1, int(np.ceil(duration / (control_period * self.max_ik_steps)))
        )
        return min(coarse, duration / self.min_ik_steps)


def in_control_units(settings: ExecuteSettings, d: RobotDescription) -> ExecuteSettings:
    """The settings given in radians (the IK's limit margin and regulation step, the
    smoother's follow tolerance) for a robot whose controls are not all revolute (a tendon
    robot's displacements, m): scaled by ``span / 2π`` (the median span of its other
    controls), so one radian of a full-turn joint maps to a prismatic control's span."""
    rev = np.asarray(d.revolute, dtype=bool)
    if rev.all():
        return settings
    k = float(np.median((d.upper - d.lower)[~rev])) / (2.0 * np.pi)
    ik = replace(settings.ik, limit_margin=settings.ik.limit_margin * k,
                 max_step=settings.ik.max_step * k)  # fmt: skip
    return replace(settings, ik=ik, follow_tolerance=settings.follow_tolerance * k)


@dataclass
class Plan:
    """Everything decided before motion."""

    kind: str  # "path" | "regulation"
    description: RobotDescription
    start: np.ndarray  # (n,) first planned configuration (path start / first target)
    stream: JointTrajectory  # commands from ``start`` (row 0) on
    phases: list[tuple[str, int, int]]  # (name, first row, last row) of ``stream``
    desired: np.ndarray  # (N, 6)
    desired_times: np.ndarray  # (N,) s, path time (regulation: target index)
    sample_rows: np.ndarray  # (N,) float: row of ``stream`` at which sample k is due
    mask: np.ndarray  # (6,)
    predicted: np.ndarray  # (N, 6) model pose of the planned commands at the samples
    time_scale: float = 1.0  # stream duration of the path / the path's duration
    max_local_time_scale: float = 1.0  # largest local slow-down (time warp, see smoother)
    max_deviation: float = 0.0
    ik_period: float = 0.0
    warnings: list[str] = field(default_factory=list)
    extrapolation: dict = field(default_factory=dict)
    gain: float = 0.0
    tool: tuple[float, float, float] | None = None  # the path's tool point (path.yaml tool)
    ik_scheme: str = "dls"
    ik_plan: dict | None = None  # "qp" paths: PathPlan.summary (chosen start, margins, ...)
    ik_regulation: dict | None = None  # "qp" regulation: what the QP and the LM solved
    time_warp_share: float = 0.0  # share of the path's time the time warp slowed
    guard: dict = field(default_factory=dict)  # kinlearn.execute.guard.assess

    def model_errors(self) -> dict:
        """The plan's own error on the model (what the IK + smoother add, model space)."""
        return task_metrics(self.desired, self.predicted, self.mask)

    def summary(self) -> dict:
        return {
            "kind": self.kind,
            "samples": int(self.desired.shape[0]),
            "controlled": [c for c, m in zip(COMPONENTS, self.mask, strict=True) if m],
            "gain": self.gain,
            "ik_period_s": self.ik_period,
            "time_scale": self.time_scale,
            "max_local_time_scale": self.max_local_time_scale,
            "max_smoothing_deviation": self.max_deviation,
            "stream_duration_s": float(self.stream.duration),
            "phases": [{"name": n, "first": a, "last": b} for n, a, b in self.phases],
            "model_space_errors": self.model_errors(),
            "warnings": list(self.warnings),
            "extrapolation": self.extrapolation,
            "ik_scheme": self.ik_scheme,
            "ik_plan": self.ik_plan,
            "ik_regulation": self.ik_regulation,
            "time_warp_share": self.time_warp_share,
            "guard": guard.summary(self.guard),
        }


@dataclass
class RunRecord:
    """What was commanded and measured, one row per control cycle (row 0 = activation)."""

    status: str  # "completed" | "interrupted" | "terminated" | "link_lost" | "failed"
    message: str
    t: np.ndarray  # (M,) robot clock of each read
    commanded: np.ndarray  # (M, n)
    measured: np.ndarray  # (M, n), NaN where invalid
    valid: np.ndarray  # (M,)
    phase: list[str]
    true_theta: np.ndarray | None  # (M, n) simulated robots only (evaluation)
    approach_rows: int  # rows before the plan's stream starts
    sensor: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    servo_lag: dict | None = None  # identified and compensated (compensate_lag)

    @property
    def exit_code(self) -> int:
        return {"completed": 0, "interrupted": 130, "terminated": 143}.get(self.status, 1)


def task_metrics(desired: np.ndarray, actual: np.ndarray, mask: np.ndarray) -> dict:
    """Mean ε_P (mm), ε_RPY and geodesic angle (deg) over the controlled components."""
    mask = np.asarray(mask, dtype=bool)
    out: dict = {"samples": int(desired.shape[0])}
    if desired.shape[0] == 0:
        return out
    pm, am = mask[:3], mask[3:]
    if pm.any():
        e = metrics.eps_p(desired[:, :3][:, pm], actual[:, :3][:, pm])
        out["eps_p_mm"] = metrics.summary(e, scale=1e3)
    if am.any():
        e = metrics.eps_rpy(desired[:, 3:][:, am], actual[:, 3:][:, am])
        out["eps_rpy"] = metrics.summary(e)
    if am.all():
        out["geodesic_deg"] = metrics.summary(metrics.geodesic_deg(desired[:, 3:], actual[:, 3:]))
    return out


class Executor:
    """Plans on ``model`` and drives ``handle`` (a :class:`~kinlearn.hal.registry.RobotHandle`)."""

    def __init__(self, handle, model, *, settings: ExecuteSettings | None = None) -> None:
        self.handle = handle
        self.model = model
        self.settings = settings or ExecuteSettings()
        self.description: RobotDescription | None = None
        self._stop = threading.Event()
        self._stop_reason = "interrupted"  # or "terminated" (SIGTERM)

    # -- 1. identity --------------------------------------------------------------------
    def connect(self) -> RobotDescription:
        cfg = self.handle.config
        expected = cfg.robot_description()
        check_identity(
            self.model.robot_identity,
            expected.identity(),
            what="the model",
            against=f"robot config {cfg.source or cfg.name}",
        )
        robot = self.handle.robot
        reported = robot.configure() if robot.state.value == "unconfigured" else robot.description
        self.handle.sensor.configure()
        _check_reported(expected, reported, file=cfg.source)
        self.description = reported
        self.settings = in_control_units(self.settings, reported)
        return reported

    # -- 2. plan -------------------------------------------------------------------------
    def task_model(self, spec: PathSpec):
        """The model of what the path controls: the tracked body, or its ``tool`` point;
        ``frame: base`` only where the model's frame is the base (a tracker that reports
        there) — a base registration in the model is not implemented yet."""
        frame = getattr(self.handle.sensor, "frame", "base")
        if spec.frame == "base" and frame != "base":
            raise ConfigError(
                f"frame: base, but the model learned the pose in the tracker's frame "
                f"({frame!r}) and carries no base registration: give the path in the "
                "tracker frame (frame: tracker, e.g. with relative_to: home)",
                file=spec.source,
                field="frame",
            )
        return self.model if spec.tool is None else ToolPoint(self.model, spec.tool)

    def plan(self, spec: PathSpec) -> Plan:
        d = self.description or self.connect()
        check_robot(spec, d.name)
        s = self.settings
        model = self.task_model(spec)
        if spec.relative_to == "home":
            spec = replace(spec, task=relative_to(spec.task, model.pose(d.home)))
        if d.feasible is not None:  # the IK searches the feasible set ∩ its box
            model = FeasibleModel(model, d.feasible, *self.ik_box(d))
        learned, self.model = self.model, model  # the planning below sees the task's model
        try:
            if isinstance(spec.task, DesiredPath):
                plan = self._plan_path(spec, d)
            else:
                plan = self._plan_regulation(spec, d)
        finally:
            self.model = learned
        plan.tool = spec.tool
        if d.feasible is not None:  # before the checks: they see the commands sent
            self._into_feasible(plan, d, self.ik_box(d))
        self._check_before_motion(spec, plan)
        if d.feasible is not None:
            self._into_feasible(plan, d, self.ik_box(d))
        problem = check_commands(d, plan.stream.position)
        if problem is None and d.feasible is not None:
            outside = np.flatnonzero(~d.feasible.contains(plan.stream.position))
            if outside.size:
                k = int(outside[0])
                why = d.feasible.first_violation(plan.stream.position[k])
                problem = f"command {k} outside the feasible set: {why}"
        if problem:
            raise IKError(f"planned commands break a limit: {problem}")
        guard.assess(self.model, plan, spec.guard)
        if not s.allow_extrapolation:
            guard.refuse(plan, file=spec.source)
        return plan

    @staticmethod
    def _into_feasible(plan: Plan, d: RobotDescription, box) -> None:
        """The IK's commands are inside the feasible set (less a margin); the smoother's
        moves between them are not straight lines (Ruckig synchronises in time), so they may
        leave it by a little: those rows are projected back (into the IK's ``box`` too), and
        the plan says by how much (a step that then breaks a limit is still refused by the
        check after)."""
        pos = plan.stream.position
        lo, hi = box
        out = ~d.feasible.contains(pos) | np.any((pos < lo) | (pos > hi), axis=1)
        if not out.any():
            return
        back = d.feasible.project(pos[out], lower=lo, upper=hi)
        moved = float(np.max(np.abs(back - pos[out])))
        pos[out] = back
        plan.warnings.append(
            f"feasible set: {int(out.sum())} smoothed commands projected back into it (by at "
            f"most {moved:.3g} {d.units[0]})"
        )

    def _kept_range(self):
        """The model's training range when the IK keeps to it, else ``None``."""
        if self.settings.ik_range == "limits":
            return None
        return getattr(self.model, "training_range", None)

    def ik_box(self, d: RobotDescription) -> tuple[np.ndarray, np.ndarray]:
        """The joint range the IK may search: the limits, narrowed to the model's training
        range unless ``ik_range == "limits"`` (or the model records none)."""
        lower, upper = np.asarray(d.lower, dtype=float), np.asarray(d.upper, dtype=float)
        rng = self._kept_range()
        if rng is None:
            return lower, upper
        lo, hi = (np.asarray(a, dtype=float) for a in rng)
        return np.maximum(lower, lo), np.minimum(upper, hi)

    def regulate(self, targets: np.ndarray, mask: np.ndarray, d: RobotDescription):
        """Targets from home inside :meth:`ik_box` (:func:`kinlearn.execute.ik.solve_within`)."""
        box = self.ik_box(d)
        limits = (np.asarray(d.lower, dtype=float), np.asarray(d.upper, dtype=float))
        s = self.settings
        if s.ik_scheme == "qp":  # the QP, then the LM where it did not converge
            solve, settings = regulate_qp, s.qp
        else:
            solve, settings = solve_within, s.ik
        return solve(self.model, targets, mask, d.home, box=box, limits=limits, settings=settings)

    def _track_qp(self, spec: PathSpec, d: RobotDescription, dt_ik: float):
        """The "qp" path IK: the redundancy planned over the whole path
        (:func:`kinlearn.execute.ik_plan.plan_path`). Returns ``(track, start, ik_plan)``."""
        path: DesiredPath = spec.task
        s = self.settings
        lower, upper = self.ik_box(d)
        limits = JointLimits(lower, upper, d.velocity, d.acceleration, d.jerk)
        args = dict(limits=limits, home=d.home, dt=dt_ik, settings=s.qp, plan=s.ik_plan)
        pp, info = plan_staged(self.model, path, **args)
        if pp.solutions_found == 0:  # no start from the search: the regulation's, or refuse
            start = self.regulate(path.poses[:1], path.mask, d)
            _check_reached(
                start,
                path.tolerance,
                file=spec.source,
                field="path",
                what="the path's first pose",
                hint=self._unreachable_hint(),
            )
            pp, info = plan_staged(self.model, path, starts=start.theta[:1], **args)
        summary = pp.summary(JointLimits(lower, upper), names=list(d.control_names))
        summary.update(info)
        return pp.track, pp.start, summary

    def _follow_scale(self, smoother: TrajectorySmoother, warped, theta) -> float:
        """ "qp": the least uniform slow-down (of ``follow_scales``) at which the smoother
        follows the track within ``follow_tolerance`` rad. Ruckig's online following can fall
        behind a reference well within the limits (a joint braking before a limit later than
        the follower's own estimate: 0.21 rad behind on a tool-down circle within 79 % of the
        velocity limits, 5e-6 rad at 1.1x); the time scaling is then the last resort."""
        s = self.settings
        best, dev = 1.0, smoother.follow(warped, theta)[1].max_deviation
        for scale in s.follow_scales:
            if dev <= s.follow_tolerance:
                break
            d = smoother.follow(warped, theta, scale=scale)[1].max_deviation
            if d < dev:
                best, dev = scale, d
        return best

    def _check_track(self, spec: PathSpec, path: DesiredPath, track, hint: str) -> None:
        """Refuse a track that diverged or is far off the path on the model (unreachable)."""
        if not np.all(np.isfinite(track.theta)):
            raise IKError("path tracking diverged (non-finite joint values)")
        th_k = _interp_rows(path.times, track.times, track.theta)
        e = pose_error(path.poses, self.model.pose(th_k))
        _check_errors(
            e, path.mask, path.tolerance, spec.source, "path", path.times,
            unit="t = {:.3f} s", hint=hint,
        )  # fmt: skip

    def _unreachable_hint(self) -> str:
        if self._kept_range() is None:
            return ""
        return " within the model's training range (--ik-range limits searches all limits)"

    def _ik_period(self, d: RobotDescription, duration: float) -> float:
        return self.settings.ik_period_for(d.control_period, duration)

    def _plan_path(self, spec: PathSpec, d: RobotDescription) -> Plan:
        path: DesiredPath = spec.task
        s = self.settings
        tol = path.tolerance
        lower, upper = self.ik_box(d)
        hint = self._unreachable_hint()
        dt_ik = self._ik_period(d, path.duration)
        ik_plan = None
        scheme = s.ik_scheme
        if scheme == "qp":
            try:
                track, theta0, ik_plan = self._track_qp(spec, d, dt_ik)
                self._check_track(spec, path, track, hint)
            except (IKError, ConfigError) as err:
                # never worse than the DLS scheme: a path the QP cannot track within the
                # tolerance (e.g. sharp corners on tight limits) goes to DLS + the time warp
                log.warning("QP path IK: %s; planning with the DLS scheme instead", err)
                scheme = "dls"
                ik_plan = {"fallback": "dls", "qp_error": str(err).splitlines()[0]}
        if scheme == "dls":
            start = self.regulate(path.poses[:1], path.mask, d)
            _check_reached(
                start, tol, file=spec.source, field="path", what="the path's first pose", hint=hint
            )
            tracker = PathTracker(self.model, lower=lower, upper=upper, settings=s.ik)
            track = tracker.track(path, start.theta[0], dt=dt_ik)
            theta0 = start.theta[0]
            self._check_track(spec, path, track, hint)
        project = getattr(self.model, "project", None)
        if project is not None:  # a feasible set: command the projections (FeasibleModel)
            track.theta = project(track.theta)
            theta0 = project(theta0)
        smoother = TrajectorySmoother(d, margin=s.smoother_margin)
        warped = smoother.time_warp(track.times, track.theta, coarse_period=s.warp_grid)
        if scheme == "qp":
            warped = self._follow_scale(smoother, warped, track.theta) * warped
        lam = float(warped[-1] / track.times[-1]) if track.times[-1] > 0 else 1.0
        stretch = np.diff(warped) / np.diff(track.times)
        local = float(np.max(stretch, initial=1.0))
        slowed = float(np.sum(np.diff(track.times)[stretch > 1.0 + 1e-6]))
        warp_share = slowed / track.times[-1] if track.times[-1] > 0 else 0.0
        stream, report = smoother.follow(warped, track.theta)
        rows = np.interp(path.times, track.times, warped) / d.control_period
        commanded_k = _interp_rows(rows, np.arange(len(stream)), stream.position)
        plan = Plan(
            kind="path",
            description=d,
            start=theta0,
            stream=stream,
            phases=[("path", 0, len(stream) - 1)],
            desired=path.poses,
            desired_times=path.times,
            sample_rows=rows,
            mask=path.mask,
            predicted=self.model.pose(commanded_k),
            time_scale=lam,
            max_local_time_scale=local,
            max_deviation=report.max_deviation,
            ik_period=dt_ik,
            gain=min(s.ik.gain, 1.0 / dt_ik),
            ik_scheme=scheme,
            ik_plan=ik_plan,
            time_warp_share=warp_share,
        )
        if lam > 1.0 + 1e-9:
            plan.warnings.append(
                f"time scaling: the path is too fast for the joint limits and is slowed by "
                f"{lam:.3f}x overall (up to {local:.3f}x locally): {path.duration:.3f} s -> "
                f"{path.duration * lam:.3f} s"
            )
        if report.max_deviation > 1e-6:
            plan.warnings.append(
                f"smoothing: commands deviate up to {report.max_deviation:.3g} rad from the IK "
                "solution where it exceeds the acceleration/jerk limits (e.g. corners)"
            )
        if ik_plan is not None and "fallback" in ik_plan:
            plan.warnings.append(
                f"IK: the QP scheme could not track the path ({ik_plan['qp_error']}); planned "
                "with the DLS scheme and the time warp"
            )
        if scheme == "qp" and ik_plan is not None:
            if ik_plan["min_limit_margin"] <= 1e-6:
                plan.warnings.append(
                    "joint limits: the planned path reaches a joint's limit margin"
                )
        elif track.limit_steps:
            plan.warnings.append(
                f"joint limits: {track.limit_steps} IK steps held a joint on its limit margin"
            )
        if track.gimbal_desired.size or track.gimbal_predicted.size:
            plan.warnings.append(
                f"gimbal lock: pitch within {s.ik.gimbal_deg:g} deg of +-90 deg on "
                f"{track.gimbal_desired.size} desired samples and {track.gimbal_predicted.size} "
                "planned IK steps; roll and yaw are ill-defined there (the damping keeps the "
                "step bounded)"
            )
        return plan

    def _plan_regulation(self, spec: PathSpec, d: RobotDescription) -> Plan:
        task: RegulationTask = spec.task
        s = self.settings
        sol = self.regulate(task.targets, task.mask, d)
        if not np.all(np.isfinite(sol.theta)):
            raise IKError("regulation diverged (non-finite joint values)")
        project = getattr(self.model, "project", None)
        if project is not None:  # a feasible set: command the projections (FeasibleModel)
            sol.theta = project(sol.theta)
        unreached: list[str] = []
        try:
            _check_reached(
                sol,
                task.tolerance,
                file=spec.source,
                field="regulation.targets",
                what=None,
                hint=self._unreachable_hint(),
            )
        except ConfigError as err:
            if task.on_unreachable != "run":
                raise
            unreached.append(
                f"unreachable on the model, run anyway (on_unreachable: run): {err.message}"
            )
        smoother = TrajectorySmoother(d, margin=s.smoother_margin)
        parts: list[JointTrajectory] = []
        phases: list[tuple[str, int, int]] = []
        rows = []
        row = 0
        current = sol.theta[0]
        parts.append(smoother.hold(current, 0.0))
        for i, target in enumerate(sol.theta):
            move = smoother.move_to(current, target) if i else smoother.hold(current, 0.0)
            settle = smoother.hold(target, task.settle)
            for name, seg in ((f"move {i}", move), (f"settle {i}", settle)):
                if len(seg) > 1:
                    parts.append(_drop_first(seg))
                    phases.append((name, row + 1, row + len(seg) - 1))
                    row += len(seg) - 1
            rows.append(row)
            current = target
        stream = _concat(parts, d.control_period)
        mask = task.mask
        plan = Plan(
            kind="regulation",
            description=d,
            start=sol.theta[0],
            stream=stream,
            phases=phases,
            desired=task.targets,
            desired_times=np.arange(task.targets.shape[0], dtype=float),
            sample_rows=np.array(rows, dtype=float),
            mask=mask,
            predicted=sol.predicted,
            ik_period=0.0,
            ik_scheme=s.ik_scheme,
            ik_regulation=sol.solver or None,
        )
        plan.warnings.extend(unreached)
        if mask[3:].any():
            gl = gimbal_lock(task.targets[:, 3:], within_deg=s.ik.gimbal_deg)
            if gl.any():
                plan.warnings.append(
                    f"gimbal lock: {int(gl.sum())} targets have pitch within "
                    f"{s.ik.gimbal_deg:g} deg of +-90 deg (roll and yaw ill-defined)"
                )
        return plan

    def _check_before_motion(self, spec: PathSpec, plan: Plan) -> None:
        rng = getattr(self.model, "training_range", None)
        if rng is None:
            return
        lo, hi = (np.asarray(a, dtype=float) for a in rng)
        p = plan.stream.position
        pmin, pmax = p.min(axis=0), p.max(axis=0)
        names = plan.description.control_names
        for i in np.flatnonzero((pmin < lo - 1e-9) | (pmax > hi + 1e-9)):
            plan.extrapolation[names[i]] = {
                "min": float(pmin[i]),
                "max": float(pmax[i]),
                "trained": [float(lo[i]), float(hi[i])],
            }
        if plan.extrapolation:
            plan.warnings.append(
                "outside the training range: " + ", ".join(plan.extrapolation) + " (extrapolation)"
            )

    # -- 4. run ---------------------------------------------------------------------------
    def request_stop(self, reason: str = "interrupted") -> None:
        """Ask a running :meth:`run` for a controlled stop (thread- and signal-safe);
        ``reason``: ``"interrupted"`` (Ctrl-C, exit 130) or ``"terminated"`` (SIGTERM, 143)."""
        self._stop_reason = reason
        self._stop.set()

    def run(self, plan: Plan) -> RunRecord:
        robot = self.handle.robot
        d = plan.description
        s = self.settings
        smoother = TrajectorySmoother(d, margin=s.smoother_margin)
        self._stop.clear()
        rec_t, rec_cmd, rec_meas, rec_valid, rec_phase, rec_true = [], [], [], [], [], []
        sensor: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        true_fn = getattr(robot, "true_theta", None)
        status, message = "completed", ""
        approach_rows = 0
        servo = None

        def record(sample, command, phase):
            rec_t.append(sample.t)
            rec_cmd.append(np.array(command, dtype=float))
            rec_meas.append(
                np.array(sample.theta, dtype=float) if sample.valid else np.full(d.dof, np.nan)
            )
            rec_valid.append(bool(sample.valid))
            rec_phase.append(phase)
            if true_fn is not None:
                rec_true.append(np.array(true_fn(), dtype=float))

        self._stop_reason = "interrupted"
        previous_handlers = _install_stop_handlers(self)
        try:
            first = robot.activate()
            hold = np.clip(first.theta, d.lower, d.upper)
            record(first, hold, "activate")
            body, lag_rows = plan.stream, 0
            if s.compensate_lag:
                lag, lag_rows = self._identify_lag(robot, hold, record)
                if lag is not None:
                    body = _advanced(plan.stream, lag.delay, d.control_period)
                    servo = lag.to_dict()
                else:
                    servo = {"delay_s": None, "method": "too little motion to identify"}
                hold = np.clip(robot.last_command, d.lower, d.upper)
            approach = smoother.move_to(hold, body.position[0])
            stream = _concat([approach, _drop_first(body)], d.control_period)
            phases = ["approach"] * (len(approach) - 1) + _phase_names(plan)
            approach_rows = lag_rows + len(approach) - 1
            problem = check_commands(d, stream.position[1:], previous=robot.last_command)
            if problem:
                raise IKError(f"commands break a limit: {problem}")
            sample_at = {int(round(r)) + len(approach) - 1 for r in plan.sample_rows}
            bad_reads = 0
            t0 = time.monotonic()
            for j in range(1, len(stream)):
                if self._stop.is_set():
                    status = self._stop_reason
                    message = f"{status}: controlled stop"
                    self._controlled_stop(smoother, stream, j - 1, record)
                    break
                if robot.realtime:
                    _sleep_until(t0 + j * d.control_period)
                command = stream.position[j]
                try:
                    robot.write(command)
                    sample = robot.read()
                except LinkLostError as err:
                    status, message = "link_lost", f"robot link lost: {err}"
                    break
                record(sample, command, phases[j - 1])
                bad_reads = 0 if sample.valid else bad_reads + 1
                if bad_reads >= s.lost_link_reads:
                    status = "link_lost"
                    message = f"robot link lost: {bad_reads} invalid reads in a row"
                    self._controlled_stop(smoother, stream, j, record)
                    break
                if j in sample_at:
                    try:
                        ps = self.handle.sensor.read()
                        if ps.valid:
                            sensor[lag_rows + j] = (ps.position.copy(), ps.rotation.copy())
                    except LinkLostError:
                        pass  # the tracker is only for evaluation
        except RuntimeFailure as err:
            status, message = (
                ("link_lost" if isinstance(err, LinkLostError) else "failed"),
                str(err),
            )
        finally:
            _restore_handlers(previous_handlers)
            try:
                if robot.state.value == "active":
                    robot.deactivate()
            except Exception as err:  # the link may be gone; the run is saved regardless
                log.warning("deactivate failed: %s", err)
        n = d.dof
        return RunRecord(
            status=status,
            message=message,
            t=np.array(rec_t, dtype=float),
            commanded=np.array(rec_cmd).reshape(-1, n),
            measured=np.array(rec_meas).reshape(-1, n),
            valid=np.array(rec_valid, dtype=bool),
            phase=rec_phase,
            true_theta=np.array(rec_true).reshape(-1, n) if rec_true else None,
            approach_rows=approach_rows,
            sensor=sensor,
            servo_lag=servo,
        )

    def _identify_lag(self, robot, hold: np.ndarray, record):
        """A small excursion from ``hold`` and back; the servos' delay from it (or None)."""
        d = self.description
        cmds = excursion(
            hold,
            lower=np.asarray(d.lower),
            upper=np.asarray(d.upper),
            velocity=np.asarray(d.velocity),
            dt=d.control_period,
        )
        problem = check_commands(d, cmds[1:], previous=robot.last_command)
        if problem:
            raise IKError(f"the servo-lag excursion breaks a limit: {problem}")
        t, meas, ok = [], [], []
        for q in cmds[1:]:
            if self._stop.is_set():
                break
            robot.write(q)
            sample = robot.read()
            record(sample, q, "servo_lag")
            t.append(sample.t)
            meas.append(sample.theta if sample.valid else np.full(d.dof, np.nan))
            ok.append(bool(sample.valid))
        if len(t) < 10:
            return None, len(t)
        lag = identify(np.array(t), cmds[1 : len(t) + 1], np.array(meas), np.array(ok))
        log.info("servo lag: %s", "not identified" if lag is None else f"{lag.delay * 1e3:.1f} ms")
        return lag, len(t)

    def _controlled_stop(self, smoother, stream: JointTrajectory, j: int, record) -> None:
        """Brake from the state of command ``j`` to rest, within the limits."""
        robot = self.handle.robot
        p, v, a = stream.position[j], stream.velocity[j], stream.acceleration[j]
        if np.all(np.abs(v) < 1e-12):
            return
        brake = smoother.stop(p, v, a)
        try:
            for k in range(1, len(brake)):
                if robot.realtime:
                    time.sleep(smoother.dt)
                robot.write(brake.position[k])
                record(robot.read(), brake.position[k], "stop")
        except LinkLostError as err:
            log.warning("link lost during the controlled stop: %s", err)

    # -- 5. evaluate --------------------------------------------------------------------------
    def evaluate(self, plan: Plan, record: RunRecord) -> dict:
        """Metrics of the executed task at the desired samples that were reached."""
        robot = self.handle.robot
        rows = plan.sample_rows + record.approach_rows
        reached = rows <= (len(record.t) - 1) + 1e-9
        if record.status != "completed":
            # samples after the stop began were not tracked
            stopped = next(
                (i for i, ph in enumerate(record.phase) if ph == "stop"), len(record.phase)
            )
            reached &= rows <= stopped - 1 + 1e-9
        out: dict = {"status": record.status, "samples_reached": int(reached.sum())}
        gt = ground_truth_of(robot)
        idx = np.flatnonzero(reached)
        actual = np.full((plan.desired.shape[0], 6), np.nan)
        if gt is not None and record.true_theta is not None and idx.size:
            theta = _interp_rows(rows[idx], np.arange(len(record.t)), record.true_theta)
            truth = gt if plan.tool is None else ToolPoint(gt, plan.tool)
            actual[idx] = truth.pose(theta)
            out["source"] = "ground truth (simulator's true state)"
            if hasattr(gt, "pose_at"):  # a simulator with dynamics: the true pose in time
                self._dynamic_parts(plan, record, gt, truth, rows, idx, actual, out)
        elif idx.size and record.sensor:
            for i in idx:
                j = int(round(rows[i]))
                if j in record.sensor:
                    pos, R = record.sensor[j]
                    if plan.tool is not None:
                        pos = pos + R @ np.asarray(plan.tool)
                    actual[i] = np.concatenate([pos, rpy_from_matrix(R)])
            out["source"] = "pose sensor"
        ok = np.all(np.isfinite(actual), axis=1)
        out.update(task_metrics(plan.desired[ok], actual[ok], plan.mask))
        if record.servo_lag is not None:
            out["servo_lag"] = record.servo_lag
        out["time_scale"] = plan.time_scale
        out["max_local_time_scale"] = plan.max_local_time_scale
        predicted_vs_measured = guard.compare(plan, actual)
        if predicted_vs_measured:
            out["uncertainty"] = predicted_vs_measured
        out["actual"] = actual
        return out

    @staticmethod
    def _dynamic_parts(plan, record, gt, truth, rows, idx, actual, out) -> None:
        """Against the true pose at each desired sample's robot-clock time (``actual``
        becomes it), with the parts apart: ``lag`` = settled pose at the planned commands vs
        at the true motor angles (the servos behind the plan), ``dynamic`` = settled vs true
        pose at the motor angles (deflection and vibration while moving)."""
        t_k = np.interp(rows[idx], np.arange(len(record.t)), record.t)
        P, R = gt.pose_at(t_k)
        if plan.tool is not None:
            P = P + R @ np.asarray(plan.tool)
        true = np.concatenate([P, rpy_from_matrix(R)], axis=1)
        settled = actual[idx].copy()
        planned = _interp_rows(
            plan.sample_rows[idx], np.arange(len(plan.stream)), plan.stream.position
        )  # the plan's commands at the samples (before any lag compensation advanced them)
        commanded = truth.pose(planned)
        out["settled_at_motor"] = task_metrics(plan.desired[idx], settled, plan.mask)
        out["lag"] = task_metrics(commanded, settled, plan.mask)
        out["dynamic"] = task_metrics(settled, true, plan.mask)
        out["source"] = "ground truth: the true pose at each desired sample's time"
        actual[idx] = true

    def ground_truth_poses(self, theta: np.ndarray) -> np.ndarray | None:
        gt = ground_truth_of(self.handle.robot)
        return None if gt is None else gt.pose(theta)


# -- helpers ----------------------------------------------------------------------------------


def _check_reported(expected: RobotDescription, reported: RobotDescription, *, file) -> None:
    check_identity(
        expected.identity(), reported.identity(), what="the robot config", against="the robot"
    )
    if abs(expected.control_period - reported.control_period) > 1e-12:
        raise ConfigError(
            f"the robot reports a control period of {reported.control_period} s, "
            f"its config {expected.control_period} s",
            file=file,
            field="control_period",
        )
    if not np.allclose(expected.home, reported.home, atol=1e-9):
        raise ConfigError("the robot reports another home than its config", file=file, field="home")


def _check_reached(result, tol, *, file, field: str, what: str | None, hint: str = "") -> None:
    bad = np.flatnonzero(
        (result.position_error > tol.position) | (result.angle_error > np.radians(tol.angle_deg))
    )
    if bad.size == 0:
        return
    i = int(bad[0])
    where = what or f"target {i}"
    fld = field if what else f"{field}.{i}"
    more = f" ({bad.size} targets in all)" if what is None and bad.size > 1 else ""
    raise ConfigError(
        f"{where} is unreachable on the model{hint}: IK residual "
        f"{result.position_error[i] * 1e3:.1f} mm, "
        f"{np.degrees(result.angle_error[i]):.2f} deg (tolerance {tol.position * 1e3:g} mm, "
        f"{tol.angle_deg:g} deg){more}",
        file=file,
        field=fld,
    )


def _check_errors(e, mask, tol, file, field, times, *, unit: str, hint: str = "") -> None:
    mask = np.asarray(mask, dtype=bool)
    pe = np.linalg.norm(e[:, :3][:, mask[:3]], axis=1) if mask[:3].any() else np.zeros(len(e))
    ae = np.max(np.abs(e[:, 3:][:, mask[3:]]), axis=1) if mask[3:].any() else np.zeros(len(e))
    bad = np.flatnonzero((pe > tol.position) | (ae > np.radians(tol.angle_deg)))
    if bad.size:
        i = int(bad[0])
        raise ConfigError(
            f"the path is unreachable on the model{hint} from {unit.format(times[i])} on: "
            f"IK error {pe[i] * 1e3:.1f} mm, {np.degrees(ae[i]):.2f} deg "
            f"(tolerance {tol.position * 1e3:g} mm, {tol.angle_deg:g} deg)",
            file=file,
            field=field,
        )


def _interp_rows(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, dtype=float), xp[0], xp[-1])
    return np.stack([np.interp(x, xp, fp[:, i]) for i in range(fp.shape[1])], axis=1)


def _advanced(t: JointTrajectory, delay: float, dt: float) -> JointTrajectory:
    """The same trajectory ``delay`` s early (:func:`kinlearn.execute.servo_lag.advance`)."""
    return JointTrajectory(
        t.times, *(advance(x, delay, dt) for x in (t.position, t.velocity, t.acceleration))
    )


def _drop_first(t: JointTrajectory) -> JointTrajectory:
    return JointTrajectory(t.times[1:], t.position[1:], t.velocity[1:], t.acceleration[1:])


def _concat(parts: list[JointTrajectory], dt: float) -> JointTrajectory:
    P = np.concatenate([p.position for p in parts])
    V = np.concatenate([p.velocity for p in parts])
    A = np.concatenate([p.acceleration for p in parts])
    return JointTrajectory(np.arange(len(P)) * dt, P, V, A)


def _phase_names(plan: Plan) -> list[str]:
    names = ["hold"] * (len(plan.stream) - 1)
    for name, a, b in plan.phases:
        for r in range(max(a, 1), b + 1):
            names[r - 1] = name
    return names


def _sleep_until(deadline: float) -> None:
    delay = deadline - time.monotonic()
    if delay > 0:
        time.sleep(delay)


_STOP_SIGNALS = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated"}


def _install_stop_handlers(executor: Executor) -> dict | None:
    """SIGINT and SIGTERM ask for a controlled stop; a second one stops at once."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        if executor._stop.is_set():  # a second signal: stop at once
            raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt
        executor.request_stop(_STOP_SIGNALS[signum])

    return {s: signal.signal(s, handler) for s in _STOP_SIGNALS}


def _restore_handlers(previous: dict | None) -> None:
    for s, handler in (previous or {}).items():
        signal.signal(s, handler)
