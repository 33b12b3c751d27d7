"""``backend: tendon`` — a tendon-driven continuum robot, simulated in MuJoCo.

The robot (:mod:`kinlearn.robots.tendon_mjcf`): a NiTi rod as a chain of short rigid
links with 2-DOF bending joints of stiffness ``N E I / L``, spacer discs with routing
sites, three tendons per section at 120° as spatial tendons through the sites (a distal
section's tendons run through the proximal sections, so the sections couple), gravity
(mounted horizontally: gravity along the base frame's −x), joint and tendon damping. No
tendon friction (so no hysteresis: the settled shape is a function of the command).

Controls are the tendon displacements ``u`` (m, pulled in) of the drives. Each tendon is
a pull-only position servo of stiffness ``kp`` (tendon + drive) and damping ``kv`` on its
length, ``f = clamp(kp (ℓ_0 − u − F_pre/kp − ℓ) − kv ℓ̇, −F_max, 0)``: the pretension
``F_pre`` (``feasible_set.pretension``) at ``u = 0`` on the straight rod, slack (``f = 0``)
when let out by more than ``F_pre / kp``, never pushing. The commands must lie in the
robot's feasible set (:mod:`kinlearn.hal.feasible_set`: the common mode of each section's
three tendons in a band, its bend within the backbone's strain limit); ``write()`` refuses
any other.

Simulation: ``write()`` holds the command for one control period of MuJoCo dynamics
(``control_period / timestep`` steps): the robot moves with its own dynamics and lags a
moving command, so a sample is a settled shape only if the command is held long enough
(``quasi_static.settle_time`` in the robot config; ``kinlearn collect`` waits it at every
sample). ``read()`` returns the commanded displacements plus encoder noise (the drives'
position). :meth:`pose_sensor` is the lab arm's motion-capture tracker
(:class:`~kinlearn.robots.mocap_tracker.MocapTracker`) watching a marker on the distal disc.

Ground truth (:class:`TendonTruth`, evaluation only): the **settled** marker pose of a
command (static equilibrium by damped relaxation: MuJoCo steps from the previous settled
shape until the tip is still, FACTS.md), in the tracker's frame, its Jacobian by
differences of settled poses, and the true (dynamic) marker pose at past instants.

``backend_options`` (:class:`TendonOptions`): the rod's material and discretisation, disc
masses, damping, the tendons' stiffness and force limit, the timestep, the tracker.
The geometry (section lengths, rod diameter, routing radius and angles, pretension)
is the config's ``feasible_set``.
"""

from __future__ import annotations

import math
from typing import Literal

import mujoco
import numpy as np
from pydantic import Field

from kinlearn.errors import ConfigError, LifecycleError
from kinlearn.hal.config import RobotConfig, StrictModel
from kinlearn.hal.ground_truth import GroundTruth
from kinlearn.hal.robot import LifecycleState
from kinlearn.robots.lockstep_robot import LockstepRobot
from kinlearn.robots.measurement_noise import POSE_STREAM
from kinlearn.robots.mocap_tracker import MocapGeometry, MocapOptions, MocapTracker, TrackerClock
from kinlearn.robots.scene_renderer import render_scene
from kinlearn.robots.step_history import StepHistory
from kinlearn.robots.tendon_mjcf import TendonRobotSpec, tendon_mjcf


class RelaxationOptions(StrictModel):
    """Statics by damped relaxation (ground truth): step until the tip is still."""

    tip_speed: float = Field(2.0e-5, gt=0, description="m/s, the tip is still below this")
    joint_speed: float = Field(2.0e-3, gt=0, description="rad/s, every hinge below this")
    max_time: float = Field(10.0, gt=0, description="s of simulated relaxation at most")
    check_every: int = Field(5, ge=1, le=1000, description="steps between checks")


class TendonOptions(StrictModel):
    links_per_section: int = Field(12, ge=2, le=64)
    youngs_modulus: float = Field(60e9, gt=0, description="Pa, NiTi (austenite)")
    rod_density: float = Field(6450.0, gt=0, description="kg/m^3")
    disc_mass: float = Field(0.5e-3, ge=0, description="kg, a spacer disc")
    end_disc_mass: float = Field(1.5e-3, ge=0, description="kg, a section's end disc")
    tip_mass: float = Field(3.0e-3, ge=0, description="kg, the marker body on the last disc")
    disc_radius: float = Field(7.0e-3, gt=0, description="m")
    damping: float = Field(0.03, ge=0, description="N m s/rad per bending hinge")
    armature: float = Field(2.0e-6, ge=0, description="kg m^2 per hinge (mass scaling)")
    tendon_stiffness: float = Field(5000.0, gt=0, description="N/m, tendon + drive (kp)")
    tendon_damping: float = Field(200.0, ge=0, description="N s/m (kv)")
    max_tension: float = Field(30.0, gt=0, description="N, the drives' force limit")
    timestep: float = Field(2.0e-3, gt=0, le=0.01, description="s, MuJoCo")
    gravity: list[float] = Field(
        default_factory=lambda: [-9.81, 0.0, 0.0],
        min_length=3,
        max_length=3,
        description="m/s^2 in the base frame (mounted horizontally: -x)",
    )
    relaxation: RelaxationOptions = RelaxationOptions()
    tracker: MocapOptions = MocapOptions()
    tracker_kind: Literal["mocap", "ideal"] = Field(
        "mocap",
        description="mocap: the tracker above; ideal: the tip site in the base frame, "
        "read with the robot's state (noise.position_sigma / orientation_sigma)",
    )
    clock_start: float = Field(0.0, ge=0, description="s, the robot clock when opened")
    history: float = Field(
        900.0, gt=1, description="s of tip poses kept for the true pose at past instants"
    )


def spec_from_config(config: RobotConfig, options: TendonOptions) -> TendonRobotSpec:
    """The MJCF generator's spec: geometry from ``feasible_set``, physics from the options."""
    fs = config.feasible_set
    if fs is None:
        raise ConfigError(
            "the tendon backend needs a feasible_set (kind: tendon_sections)",
            file=config.source,
            field="feasible_set",
        )
    angles = [s.tendon_angles_deg for s in fs.sections]
    return TendonRobotSpec(
        name=config.name,
        section_lengths=tuple(s.length for s in fs.sections),
        links_per_section=options.links_per_section,
        rod_diameter=fs.rod_diameter,
        youngs_modulus=options.youngs_modulus,
        rod_density=options.rod_density,
        disc_mass=options.disc_mass,
        end_disc_mass=options.end_disc_mass,
        tip_mass=options.tip_mass,
        disc_radius=options.disc_radius,
        tendon_radius=fs.tendon_radius,
        tendon_angles_deg=tuple(tuple(a) for a in angles),
        damping=options.damping,
        armature=options.armature,
        tendon_stiffness=options.tendon_stiffness,
        tendon_damping=options.tendon_damping,
        max_tension=options.max_tension,
        timestep=options.timestep,
        gravity=tuple(options.gravity),
    )


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(9))
    return q


class TendonModel:
    """The MuJoCo model and the map from displacements to the servos' target lengths."""

    def __init__(self, config: RobotConfig, options: TendonOptions) -> None:
        self.spec = spec_from_config(config, options)
        self.model = mujoco.MjModel.from_xml_string(tendon_mjcf(self.spec))
        m = self.model
        fs = config.feasible_set
        controls = list(config.controls)
        if sorted(c for s in fs.sections for c in s.controls) != sorted(controls):
            raise ConfigError(
                "the tendon backend needs every control in exactly one feasible_set section",
                file=config.source,
                field="feasible_set.sections",
            )
        # actuator of each control (a<k>_<i>: section k, tendon i of the section's list)
        order = []
        for c in controls:
            for k, s in enumerate(fs.sections):
                if c in s.controls:
                    order.append(int(m.actuator(f"a{k + 1}_{s.controls.index(c) + 1}").id))
        self.actuator = np.array(order)
        self.tip = int(m.site("tip").id)
        self.kp = float(options.tendon_stiffness)
        self.pretension = float(fs.pretension)
        data = mujoco.MjData(m)
        mujoco.mj_forward(m, data)
        tendon = m.actuator_trnid[self.actuator, 0]
        self.rest_length = data.ten_length[tendon].copy()  # straight rod
        self.hinges = m.nv

    def targets(self, u: np.ndarray) -> np.ndarray:
        """The servos' target lengths for displacements ``u`` (control order)."""
        return self.rest_length - np.asarray(u, dtype=np.float64) - self.pretension / self.kp

    def command(self, data: mujoco.MjData, u: np.ndarray) -> None:
        data.ctrl[self.actuator] = self.targets(u)

    def tip_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        return data.site_xpos[self.tip].copy(), data.site_xmat[self.tip].reshape(3, 3).copy()

    def relax(self, data: mujoco.MjData, u: np.ndarray, options: RelaxationOptions) -> float:
        """Step ``data`` with the command ``u`` held until the tip and every hinge are still
        (damped relaxation from where it is); returns the simulated time it took (s)."""
        m = self.model
        self.command(data, u)
        dt = float(m.opt.timestep)
        steps = max(1, int(options.max_time / dt))
        prev = data.site_xpos[self.tip].copy()
        every = options.check_every
        for k in range(1, steps + 1):
            mujoco.mj_step(m, data)
            if k % every == 0:
                now = data.site_xpos[self.tip]
                speed = float(np.linalg.norm(now - prev)) / (every * dt)
                prev = now.copy()
                if speed < options.tip_speed and float(np.max(np.abs(data.qvel))) < (
                    options.joint_speed
                ):
                    return k * dt
        return steps * dt


class TendonTruth(GroundTruth):
    """Ground truth of the tendon robot, in the tracker's frame (evaluation and tests only).

    ``fk``: the settled marker pose of each command (relaxation warm-started from the
    previous row's shape, or from the straight rod); ``geometric_jacobian``: forward
    differences of settled poses (step ``jacobian_step`` m, warm-started at the row's
    shape); :meth:`pose_at`: the true marker pose at robot-clock instants the robot ran
    through (dynamics included).
    """

    jacobian_step = 2.0e-5

    def __init__(self, robot: TendonRobot) -> None:
        super().__init__(robot._spec.identity())
        self._robot = robot
        self._tm = robot.tendon
        self._data = mujoco.MjData(self._tm.model)
        self._relax = robot.options.relaxation
        self.geometry: MocapGeometry = robot.geometry
        self.clock: TrackerClock = robot.clock
        self._ideal = robot.options.tracker_kind == "ideal"
        self._last: np.ndarray | None = None  # the command the private data settled at

    def _settle(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = self._data
        if self._last is None or np.max(np.abs(u - self._last)) > 3e-3:
            d.qpos[:] = 0.0  # far from the last shape: from the straight rod
            d.qvel[:] = 0.0
            mujoco.mj_forward(self._tm.model, d)
        self._tm.relax(d, u, self._relax)
        self._last = np.array(u, dtype=np.float64)
        return self._tm.tip_pose(d)

    def settled_base(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Settled tip site poses in the base frame, ``(N, 3)`` and ``(N, 3, 3)``."""
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        P = np.empty((theta.shape[0], 3))
        R = np.empty((theta.shape[0], 3, 3))
        for k, u in enumerate(theta):
            P[k], R[k] = self._settle(u)
        return P, R

    def fk(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        P, R = self.settled_base(theta)
        return (P, R) if self._ideal else self.geometry.marker_in_tracker(P, R)

    def geometric_jacobian(self, theta: np.ndarray):
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        N, n = theta.shape
        h = self.jacobian_step
        Jp = np.empty((N, 3, n))
        Jw = np.empty((N, 3, n))
        for k, u in enumerate(theta):
            P0, R0 = self.fk(u[None])
            qpos, qvel = self._data.qpos.copy(), self._data.qvel.copy()
            for j in range(n):
                self._data.qpos[:] = qpos
                self._data.qvel[:] = qvel
                v = u.copy()
                v[j] += h
                P1, R1 = self.fk(v[None])
                Jp[k, :, j] = (P1[0] - P0[0]) / h
                dR = R1[0] @ R0[0].T
                Jw[k, :, j] = (
                    0.5
                    * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
                    / h
                )
            self._data.qpos[:] = qpos
            self._data.qvel[:] = qvel
            self._last = u.copy()
        return Jp, Jw

    def pose_at(self, t) -> tuple[np.ndarray, np.ndarray]:
        """True marker pose ``(N, 3)``, ``(N, 3, 3)`` at robot-clock instants ``t`` (s)
        (the tip site in the base frame with the ideal tracker)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return self._robot.tip_at(t) if self._ideal else self._robot.marker_at(t)

    def backbone_strain(self, theta: np.ndarray) -> np.ndarray:
        """``(N, sections)`` the largest bending strain of each section's rod when settled."""
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        spec = self._tm.spec
        out = np.empty((theta.shape[0], len(spec.section_lengths)))
        L = spec.links_per_section
        for k, u in enumerate(theta):
            self._settle(u)
            q = self._data.qpos.reshape(-1, 2)  # (links, [bx, by])
            bend = np.linalg.norm(q, axis=1)
            for s, length in enumerate(spec.section_lengths):
                h = length / L
                out[k, s] = float(np.max(bend[s * L : (s + 1) * L])) / h * spec.rod_diameter / 2
        return out


class TendonRobot(LockstepRobot):
    """The simulated tendon-driven continuum robot (see the module docstring)."""

    Options = TendonOptions

    def __init__(self, config: RobotConfig, options: TendonOptions) -> None:
        super().__init__(config)
        self.options = options
        self.tendon = TendonModel(config, options)
        m = self.tendon.model
        self.model = m
        self._data = mujoco.MjData(m)
        self._dt = float(m.opt.timestep)
        ratio = self._period / self._dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(
                f"control_period {self._period} s is not a whole multiple of the timestep "
                f"{self._dt} s",
                file=config.source,
                field="backend_options.timestep",
            )
        self._substeps = int(round(ratio))
        self.geometry = MocapGeometry.draw(options.tracker)
        self.clock = TrackerClock(options.tracker.clock_offset, options.tracker.clock_drift)
        self._t = float(options.clock_start)
        # the tip position and quaternion after every MuJoCo step
        self._hist = StepHistory(width=7, dt=self._dt, seconds=options.history, t0=self._t)
        self._truth: TendonTruth | None = None
        self._tracker: MocapTracker | None = None
        self._place(self._theta)

    @classmethod
    def from_config(cls, config: RobotConfig, options: TendonOptions) -> TendonRobot:
        return cls(config, options)

    # -- state ------------------------------------------------------------------------
    def _place(self, u: np.ndarray) -> None:
        """Put the robot at rest in its settled shape for ``u`` (the history restarts)."""
        d = self._data
        d.qpos[:] = 0.0
        d.qvel[:] = 0.0
        mujoco.mj_forward(self.model, d)
        self.tendon.relax(d, u, self.options.relaxation)
        d.qvel[:] = 0.0
        mujoco.mj_forward(self.model, d)
        self._theta = np.array(u, dtype=np.float64)
        self._record(self._hist.restart(self._t))

    def _record(self, row: np.ndarray) -> None:
        d = self._data
        row[:3] = d.site_xpos[self.tendon.tip]
        mujoco.mju_mat2Quat(row[3:], d.site_xmat[self.tendon.tip])

    def _activate(self, hold: np.ndarray) -> None:
        self._theta = np.array(hold, dtype=np.float64)
        self.tendon.command(self._data, hold)

    def _write(self, theta: np.ndarray) -> None:
        m, d = self.model, self._data
        self.tendon.command(d, theta)
        for _ in range(self._substeps):
            mujoco.mj_step(m, d)
            self._record(self._hist.next_row())
        if not math.isfinite(float(d.qpos.sum())):
            raise RuntimeError("tendon robot simulation diverged (non-finite state)")
        self._t = self._hist.now
        self._theta = np.array(theta, dtype=np.float64)
        self._tip_dirty = True

    def _set_theta(self, theta: np.ndarray) -> None:
        self._place(np.asarray(theta, dtype=np.float64))

    def reset(self, theta=None) -> None:
        """Simulator only: put the robot at rest at ``theta`` (default home) while not active."""
        if self.state is LifecycleState.ACTIVE:
            raise LifecycleError("reset() refused while active: deactivate() first")
        super().reset(theta)

    def set_clock(self, t: float) -> None:
        """Simulator only: restart the robot clock at ``t`` s while not active (the robot at
        rest where it is; the history and the tracker's frames start anew)."""
        super().set_clock(t)
        self._place(self._theta.copy())
        if self._tracker is not None:
            self._tracker.restart()

    def _tip_pose(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ideal tracker's reading: the tip site now, base frame."""
        P, R = self.tip_at(np.array([self._t]))
        return P[0], R[0]

    # -- the recorded past ------------------------------------------------------------
    def tip_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True tip site pose (base frame) at robot-clock instants ``t`` (linear positions,
        normalised-linear quaternions between MuJoCo steps; at rest before the start)."""
        a, b, s, _ = self._hist.bracket(t)
        P = (1 - s) * a[:, :3] + s * b[:, :3]
        qb = np.where(np.sum(a[:, 3:] * b[:, 3:], axis=1, keepdims=True) < 0, -b[:, 3:], b[:, 3:])
        q = (1 - s) * a[:, 3:] + s * qb
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        R = np.empty((len(q), 9))
        for k in range(len(q)):
            mujoco.mju_quat2Mat(R[k], q[k])
        return P, R.reshape(-1, 3, 3)

    def marker_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True marker pose (tracker frame) at robot-clock instants ``t``."""
        return self.geometry.marker_in_tracker(*self.tip_at(t))

    @property
    def start_time(self) -> float:
        return self._hist.t0

    # -- devices ----------------------------------------------------------------------
    def ground_truth(self) -> TendonTruth:
        if self._truth is None:
            self._truth = TendonTruth(self)
        return self._truth

    def pose_sensor(self):
        """The simulated motion-capture tracker watching the marker on the distal disc (or,
        ``tracker_kind: ideal``, the tip site read with the state, base frame)."""
        if self.options.tracker_kind == "ideal":
            return super().pose_sensor()
        if self._tracker is None:
            self._tracker = MocapTracker(
                self, self.options.tracker, self.config.noise, stream=POSE_STREAM
            )
        return self._tracker

    def render_frame(self, theta=None, *, width: int = 640, height: int = 480) -> np.ndarray:
        """An RGB image ``(H, W, 3)`` of the robot, settled at ``theta`` (default: as it is)."""
        if theta is not None:
            data = mujoco.MjData(self.model)
            mujoco.mj_forward(self.model, data)
            self.tendon.relax(data, np.asarray(theta, dtype=np.float64), self.options.relaxation)
        else:
            data = self._data
        mujoco.mj_forward(self.model, data)
        total = sum(self.tendon.spec.section_lengths)
        return render_scene(
            self.model,
            data,
            lookat=(0.0, 0.0, 0.5 * total),
            distance=1.4 * total,
            width=width,
            height=height,
            azimuth=90.0,
            elevation=-15.0,
        )
