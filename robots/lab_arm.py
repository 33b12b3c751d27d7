"""``backend: mujoco_lab`` — a serial arm with dynamics, elastic joints and servos, in MuJoCo.

What the ideal ``mujoco`` backend leaves out, as a lab arm has it:

- **Dynamics**: link masses, centres of mass and inertias, gravity, motor-side viscous
  and Coulomb friction, the rotors' reflected inertia (``armature``), integrated by
  MuJoCo (``implicitfast``, the MJCF's timestep, ``control_period / timestep`` steps
  per ``write()``).
- **Elastic transmissions** (:mod:`kinlearn.robots.lab_arm_mjcf`): the link angle is the
  motor angle plus a deflection ``δ = −τ/K``; the encoders read the **motor side**
  (plus ``noise.theta_sigma``), so the pose sags under gravity and deflects while moving.
- **Servos**: per joint a cascade as on industrial drives, a position loop
  ``v_ref = (kp/kv)(u − θ_m)`` feeding a PI velocity loop of gain ``kv``:
  ``τ = kp (u − θ_m) − kv θ̇_m + τ_I``, ``τ̇_I = ki (v_ref − θ̇_m)``, ``ki = kv / integral_time``.
  The PD half is MuJoCo's position actuator (every step), the integral is updated at the
  control period and clamped to the torque limits. The integral removes the static error
  (gravity, friction), the position loop leaves a lag of about ``kv/kp`` (≈ 17 ms) while
  moving; the servos' bandwidth is 10–20 Hz.
- **Kinematic errors**: the true arm differs from the nominal MJCF by seeded small errors
  of each joint's DH row, ``Rz(δθ)·Tz(δd)·A·Tx(δa)·Rx(δα)`` (zero offsets and twists of
  ``angle_sigma``, lengths of ``length_sigma``), drawn from ``kinematic_errors.seed``.
- **Payload**: a point mass at ``payload.com`` in the flange frame.
- **Tracker**: :meth:`pose_sensor` is a simulated motion-capture system
  (:class:`~kinlearn.robots.mocap_tracker.MocapTracker`) with its own clock, frame,
  latency, noise, outliers and occlusions, reading a marker fixed to the flange.

Clock: the robot clock starts at ``clock_start`` (s) and advances one control period per
``write()``; a collector that opens the robot per motion sets it so the clock (and the
tracker's) runs on across motions.

Ground truth (:meth:`ground_truth`, evaluation only): the *settled* marker pose for
given motor angles (static equilibrium ``K δ = τ_g(θ_m + δ)``, what a kinematic model can
learn) and the *true* marker pose at any recorded robot-clock instant (servo lag and
dynamic deflection included), both in the tracker's frame.

``backend_options`` (:class:`LabArmOptions`)::

    model: iiwa14-lab.xml
    kinematic_errors: {length_sigma: 5.0e-4, angle_sigma: 8.7e-4, seed: 0}
    payload: {mass: 0.0, com: [0, 0, 0]}
    servo: {integral_time: 0.05, torque_limit: [...]}
    tracker: {...}             # MocapOptions
    clock_start: 0.0
"""

from __future__ import annotations

import math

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
from kinlearn.robots.mujoco_kinematics import load_mjcf
from kinlearn.robots.step_history import StepHistory


class KinematicErrors(StrictModel):
    """Seeded errors of the true arm against its nominal MJCF, per joint row."""

    length_sigma: float = Field(5.0e-4, ge=0, le=0.01, description="m, on d and a")
    angle_sigma: float = Field(
        math.radians(0.05), ge=0, le=0.05, description="rad, on the zero offset θ and twist α"
    )
    seed: int = 0


class Payload(StrictModel):
    mass: float = Field(0.0, ge=0, le=50, description="kg")
    com: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0],
        min_length=3,
        max_length=3,
        description="m, in the flange frame",
    )


class ServoOptions(StrictModel):
    integral_time: float = Field(
        0.05, ge=0, description="s, of the velocity loop's integral; 0 switches it off"
    )
    torque_limit: list[float] | None = Field(
        None, description="Nm per joint: actuator saturation and anti-windup (default: MJCF)"
    )


class LabArmOptions(StrictModel):
    model: str = Field(description="MJCF (lab_arm_mjcf layout), relative to the robot config")
    flange_site: str = "flange"
    kinematic_errors: KinematicErrors = KinematicErrors()
    payload: Payload = Payload()
    servo: ServoOptions = ServoOptions()
    compliance: bool = Field(
        True, description="elastic transmissions (false: rigid, no sag, no deflection)"
    )
    tracker: MocapOptions = MocapOptions()
    clock_start: float = Field(0.0, ge=0, description="s, the robot clock when opened")
    history: float = Field(
        600.0, gt=1, description="s of state kept for the true pose at past instants"
    )


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _homogeneous(R: np.ndarray, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(9))
    return q


def _rot(quat) -> np.ndarray:
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=np.float64))
    return R.reshape(3, 3)


class LabArmModel:
    """The true arm's MuJoCo model: nominal MJCF + kinematic errors + payload.

    Joint ``i`` has hinges ``motor<i>`` and ``joint<i>`` (see :mod:`lab_arm_mjcf`);
    ``motor`` / ``spring`` index their ``qpos`` (= ``dof``) addresses.
    """

    def __init__(self, model: mujoco.MjModel, options: LabArmOptions, *, dof: int, file=None):
        self.model = model
        self.dof = dof
        try:
            self.motor = np.array([model.joint(f"motor{i + 1}").qposadr[0] for i in range(dof)])
            self.spring = np.array([model.joint(f"joint{i + 1}").qposadr[0] for i in range(dof)])
            self.flange = int(model.site(options.flange_site).id)
            self.payload = int(model.body("payload").id)
            self.children = [int(model.body(f"rotor{i + 2}").id) for i in range(dof - 1)]
        except KeyError as err:
            raise ConfigError(
                f"MJCF is not a lab arm ({err}): expected rotor<i>/link<i> bodies with hinges "
                "motor<i>/joint<i>, a 'payload' body and the flange site",
                file=file,
                field="backend_options.model",
            ) from None
        if model.nq != 2 * dof or model.nv != 2 * dof or model.nu != dof:
            raise ConfigError(
                f"MJCF has {model.nq} coordinates and {model.nu} actuators, a lab arm of {dof} "
                f"controls needs {2 * dof} and {dof}",
                file=file,
                field="backend_options.model",
            )
        self.stiffness = model.jnt_stiffness[[model.joint(f"joint{i + 1}").id for i in range(dof)]]
        if np.any(self.stiffness <= 0):
            raise ConfigError(
                "every transmission hinge joint<i> needs a stiffness > 0",
                file=file,
                field="backend_options.model",
            )
        self.compliance = options.compliance
        self.errors = self._apply_errors(options.kinematic_errors)
        self._apply_payload(options.payload)
        self.data = mujoco.MjData(model)
        mujoco.mj_setConst(model, self.data)
        self._bias = np.zeros(model.nv)

    def _apply_errors(self, errors: KinematicErrors) -> np.ndarray:
        """Perturb each row's placement of the next frame; returns (dof, 4) [δd, δθ, δa, δα]."""
        m, n = self.model, self.dof
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(errors.seed)))
        draw = rng.standard_normal((n, 4))
        scale = np.array(
            [errors.length_sigma, errors.angle_sigma, errors.length_sigma, errors.angle_sigma]
        )
        e = draw * scale
        for i in range(n):
            dd, dth, da, dal = e[i]
            pre = _homogeneous(_rot_z(dth), [0.0, 0.0, dd])
            post = _homogeneous(_rot_x(dal), [da, 0.0, 0.0])
            if i < n - 1:
                targets = [("body", self.children[i])]
            else:
                targets = [("site", self.flange), ("body", self.payload)]
            for kind, idx in targets:
                pos = m.body_pos[idx] if kind == "body" else m.site_pos[idx]
                quat = m.body_quat[idx] if kind == "body" else m.site_quat[idx]
                T = pre @ _homogeneous(_rot(quat), pos) @ post
                pos[:] = T[:3, 3]
                quat[:] = _quat(T[:3, :3])
        return e

    def _apply_payload(self, payload: Payload) -> None:
        m, b = self.model, self.payload
        if payload.mass <= 0:
            return
        m.body_mass[b] = payload.mass
        m.body_ipos[b] = payload.com
        m.body_iquat[b] = [1.0, 0.0, 0.0, 0.0]
        # a 5 cm sphere of that mass: a point mass would make a degenerate inertia
        m.body_inertia[b] = 0.4 * payload.mass * 0.05**2

    # -- statics ------------------------------------------------------------------------
    def gravity(self, qpos: np.ndarray) -> np.ndarray:
        """Generalised gravity force ``c(q)`` (nv,) at rest: ``M q̈ = τ − c``."""
        m, d = self.model, self.data
        d.qpos[:] = qpos
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_rne(m, d, 0, self._bias)
        return self._bias.copy()

    def settle(
        self, motor: np.ndarray, *, start: np.ndarray | None = None, tol: float = 1e-11
    ) -> np.ndarray:
        """Deflections ``δ`` with ``K δ = −c_δ(θ_m + δ)`` (the arm at rest, motors held).

        Fixed-point iteration ``δ ← −K⁻¹ c_δ``: it contracts by about ``‖∂c/∂q‖ / K``
        (≈ 0.01 here) per step; ``start`` (a nearby solution) saves most of the steps.
        """
        if not self.compliance:
            return np.zeros(self.dof)
        qpos = np.zeros(self.model.nq)
        qpos[self.motor] = motor
        delta = np.zeros(self.dof) if start is None else np.array(start, dtype=np.float64)
        for _ in range(60):
            qpos[self.spring] = delta
            new = -self.gravity(qpos)[self.spring] / self.stiffness
            if np.max(np.abs(new - delta)) < tol:
                return new
            delta = new
        return delta

    def settle_jacobian(self, motor: np.ndarray, delta: np.ndarray, *, step: float = 1e-7):
        """``dL/dθ_m`` of the settled link angles ``L = θ_m + δ``: differentiating
        ``K δ + c_δ(L) = 0`` gives ``dL/dθ = (I + K⁻¹ ∂c_δ/∂L)⁻¹`` (∂c/∂L by differences)."""
        if not self.compliance:
            return np.eye(self.dof)
        qpos = np.zeros(self.model.nq)
        qpos[self.motor] = motor
        qpos[self.spring] = delta
        c0 = self.gravity(qpos)[self.spring]
        dc = np.empty((self.dof, self.dof))
        for j in range(self.dof):
            qpos[self.spring[j]] += step
            dc[:, j] = (self.gravity(qpos)[self.spring] - c0) / step
            qpos[self.spring[j]] -= step
        return np.linalg.inv(np.eye(self.dof) + dc / self.stiffness[:, None])

    def flange_jacobian(self, link: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flange position (3,), rotation (3, 3) and geometric Jacobian ``(6, dof)`` (linear
        then angular, base frame) with respect to the link angles."""
        m, d = self.model, self.data
        d.qpos[:] = 0.0
        d.qpos[self.motor] = link
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, jacr, self.flange)
        dofs = m.jnt_dofadr[[m.joint(f"motor{i + 1}").id for i in range(self.dof)]]
        J = np.concatenate([jacp[:, dofs], jacr[:, dofs]], axis=0)
        return d.site_xpos[self.flange].copy(), d.site_xmat[self.flange].reshape(3, 3).copy(), J

    def flange_pose(self, link: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, dof)`` link angles (motor + deflection) → flange ``(N, 3)``, ``(N, 3, 3)``."""
        link = np.atleast_2d(link)
        m, d = self.model, self.data
        P = np.empty((link.shape[0], 3))
        R = np.empty((link.shape[0], 3, 3))
        d.qpos[self.spring] = 0.0
        for k, q in enumerate(link):
            d.qpos[self.motor] = q
            mujoco.mj_kinematics(m, d)
            P[k] = d.site_xpos[self.flange]
            R[k] = d.site_xmat[self.flange].reshape(3, 3)
        return P, R


class LabArmTruth(GroundTruth):
    """Ground truth of a lab arm, in the tracker's frame (evaluation and tests only).

    ``fk`` / ``pose`` / ``geometric_jacobian``: the **settled** marker pose of given motor
    angles (what a kinematic model can learn and an exact-model IK uses); the Jacobian
    by central differences of the settled pose (ω from ``log(R₊ R₋ᵀ)``).
    :meth:`pose_at`: the **true** marker pose at robot-clock instants the arm has run
    through (servo lag and dynamic deflection included).
    """

    def __init__(self, arm: LabArm) -> None:
        super().__init__(arm._spec.identity())
        self._arm = arm
        self._model = arm.lab
        self.geometry: MocapGeometry = arm.geometry
        self.clock: TrackerClock = arm.clock

    @property
    def registration(self) -> np.ndarray:
        """4x4 ``T_tracker←base``: the robot base in the tracker's frame."""
        return self.geometry.base.copy()

    @property
    def marker_offset(self) -> np.ndarray:
        """4x4 ``T_flange←marker``: the marker in the flange frame."""
        return self.geometry.marker.copy()

    @property
    def kinematic_errors(self) -> np.ndarray:
        """``(dof, 4)`` per-row errors ``[δd, δθ, δa, δα]`` (m, rad) of the true arm."""
        return self._model.errors.copy()

    def settled_link_angles(self, theta: np.ndarray) -> np.ndarray:
        """``(N, dof)`` motor angles → link angles at rest (motor + gravity deflection)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        out = np.empty_like(theta)
        delta = None
        for k, q in enumerate(theta):
            # warm start from the previous row when it is near (consecutive samples)
            near = delta is not None and np.max(np.abs(q - theta[k - 1])) < 0.2
            delta = self._model.settle(q, start=delta if near else None)
            out[k] = q + delta
        return out

    def flange_fk(self, link: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True (kinematic errors included) flange pose of link angles, base frame."""
        return self._model.flange_pose(link)

    def fk(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        P, R = self._model.flange_pose(self.settled_link_angles(theta))
        return self.geometry.marker_in_tracker(P, R)

    def geometric_jacobian(self, theta: np.ndarray):
        """Marker ``J_p``, ``J_ω`` (tracker frame) of the settled pose with respect to the
        motor angles: the flange Jacobian at the settled link angles, moved to the marker
        (``J_p − [R o]× J_ω``), times ``dL/dθ``."""
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        N, n = theta.shape
        lab = self._model
        Rb = self.geometry.base[:3, :3]
        o = self.geometry.marker[:3, 3]
        link = self.settled_link_angles(theta)
        Jp = np.empty((N, 3, n))
        Jw = np.empty((N, 3, n))
        for k in range(N):
            dL = lab.settle_jacobian(theta[k], link[k] - theta[k])
            _, R, J = lab.flange_jacobian(link[k])
            r = R @ o
            skew = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
            Jp[k] = Rb @ (J[:3] - skew @ J[3:]) @ dL
            Jw[k] = Rb @ J[3:] @ dL
        return Jp, Jw

    def pose_at(self, t) -> tuple[np.ndarray, np.ndarray]:
        """True marker pose ``(N, 3)``, ``(N, 3, 3)`` at robot-clock instants ``t`` (s)."""
        P, R = self._arm.flange_at(np.atleast_1d(np.asarray(t, dtype=np.float64)))
        return self.geometry.marker_in_tracker(P, R)

    def motor_at(self, t) -> np.ndarray:
        """True motor angles at robot-clock instants ``t`` (encoder without noise)."""
        return self._arm.state_at(np.atleast_1d(np.asarray(t, dtype=np.float64)))[0]


class LabArm(LockstepRobot):
    """The simulated lab arm (see the module docstring). Lockstep, in process."""

    Options = LabArmOptions

    def __init__(self, config: RobotConfig, options: LabArmOptions, model: mujoco.MjModel):
        super().__init__(config)
        self.options = options
        n = self._spec.dof
        self.lab = LabArmModel(model, options, dof=n, file=config.source)
        m = self.lab.model
        self.model = m
        self._data = mujoco.MjData(m)
        # views into MjData (the binding makes a new one per attribute access)
        self._qpos, self._qvel, self._ctrl = self._data.qpos, self._data.qvel, self._data.ctrl
        self._dt = float(m.opt.timestep)
        self._nq = int(m.nq)
        ratio = self._period / self._dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(
                f"control_period {self._period} s is not a whole multiple of the MJCF timestep "
                f"{self._dt} s",
                file=config.source,
                field="backend_options.model",
            )
        self._substeps = int(round(ratio))
        act_joint = m.actuator_trnid[:, 0]
        order = [int(np.flatnonzero(act_joint == m.joint(f"motor{i + 1}").id)[0]) for i in range(n)]
        self._act = np.array(order)
        self._kp = m.actuator_gainprm[self._act, 0].copy()
        limit = (
            np.asarray(options.servo.torque_limit, dtype=np.float64)
            if options.servo.torque_limit is not None
            else np.where(
                m.actuator_forcelimited[self._act].astype(bool),
                m.actuator_forcerange[self._act, 1],
                np.inf,
            )
        )
        if limit.shape != (n,) or np.any(limit <= 0):
            raise ConfigError(
                f"needs {n} positive values", file=config.source, field="backend_options.servo"
            )
        self._torque_limit = limit
        if options.servo.torque_limit is not None:
            m.actuator_forcelimited[self._act] = 1
            m.actuator_forcerange[self._act, 0] = -limit
            m.actuator_forcerange[self._act, 1] = limit
        # cascade: velocity reference kp/kv (u - θm), PI velocity loop of gain kv and
        # integral time Ti; the PD half is the actuator, the integral is ours
        self._kv = -m.actuator_biasprm[self._act, 2].copy()
        if np.any(self._kp <= 0) or np.any(self._kv <= 0):
            raise ConfigError(
                "servo<i> must be position actuators with kp > 0 and kv > 0",
                file=config.source,
                field="backend_options.model",
            )
        Ti = options.servo.integral_time
        self._ki = self._kv / Ti if Ti > 0 else np.zeros(n)
        self._use_integral = Ti > 0
        self._pos_gain = self._kp / self._kv  # 1/s, the position loop
        self.geometry = MocapGeometry.draw(options.tracker)
        self.clock = TrackerClock(options.tracker.clock_offset, options.tracker.clock_drift)
        self._t = float(options.clock_start)
        # qpos and qvel after every MuJoCo step, for the true pose at past instants
        # (tracker frames, ground truth): cubic Hermite between steps
        self._hist = StepHistory(width=2 * m.nv, dt=self._dt, seconds=options.history, t0=self._t)
        self._truth: LabArmTruth | None = None
        self._tracker: MocapTracker | None = None
        self._place(self._theta)

    @classmethod
    def from_config(cls, config: RobotConfig, options: LabArmOptions) -> LabArm:
        """``options``: ``backend_options`` as the registry validated them."""
        model = load_mjcf(
            config.resolve(options.model), file=config.source, field="backend_options.model"
        )
        return cls(config, options, model)

    # -- state ----------------------------------------------------------------------------
    def _place(self, motor: np.ndarray) -> None:
        """Put the arm at rest at motor angles ``motor`` (settled), the servo holding it."""
        lab, d = self.lab, self._data
        delta = lab.settle(motor)
        d.qpos[:] = 0.0
        d.qvel[:] = 0.0
        d.qpos[lab.motor] = motor
        d.qpos[lab.spring] = delta
        hold = lab.gravity(d.qpos)[lab.motor]  # the motors' holding torque
        # the integral already carries it (the servo was holding the arm)
        self._integral = hold if self._use_integral else np.zeros(self._spec.dof)
        self._target = np.array(motor, dtype=np.float64)
        self._prev_motor = self._target.copy()
        d.ctrl[self._act] = self._target + self._integral / self._kp
        d.time = 0.0
        mujoco.mj_forward(self.model, d)
        self._theta = np.array(motor, dtype=np.float64)
        self._record(self._hist.restart(self._t))

    def _record(self, row: np.ndarray) -> None:
        row[: self._nq] = self._qpos
        row[self._nq :] = self._qvel

    def _activate(self, hold: np.ndarray) -> None:
        self._target = np.array(hold, dtype=np.float64)

    def _write(self, theta: np.ndarray) -> None:
        """One control period: servo update (integral at the period), then MuJoCo steps.

        ``τ = kp (u − θm) − kv θ̇m + τ_I``, ``τ_I += ki (kp/kv (u − θm) T − Δθm)``: the
        integral of the velocity loop's error, clamped to the torque limits.
        """
        motor = self._qpos[self.lab.motor]
        target = np.array(theta, dtype=np.float64)
        if self._use_integral:
            verr = self._pos_gain * (target - motor) * self._period - (motor - self._prev_motor)
            integral = self._integral + self._ki * verr
            np.minimum(integral, self._torque_limit, out=integral)
            np.maximum(integral, -self._torque_limit, out=integral)
            self._integral = integral
        self._prev_motor = motor
        self._target = target
        self._ctrl[self._act] = target + self._integral / self._kp
        m, d = self.model, self._data
        spring = None if self.lab.compliance else self.lab.spring
        for _ in range(self._substeps):
            mujoco.mj_step(m, d)
            if spring is not None:  # rigid transmissions: the deflection stays zero
                self._qpos[spring] = 0.0
                self._qvel[spring] = 0.0
            self._record(self._hist.next_row())
        if not math.isfinite(float(self._qpos.sum())):
            raise RuntimeError("lab arm simulation diverged (non-finite state)")
        self._t = self._hist.now
        self._theta = self._qpos[self.lab.motor]
        self._tip_dirty = True

    def _set_theta(self, theta: np.ndarray) -> None:
        self._place(np.asarray(theta, dtype=np.float64))

    def reset(self, theta=None) -> None:
        """Simulator only: put the arm at rest at ``theta`` (default home) while not active."""
        if self.state is LifecycleState.ACTIVE:
            raise LifecycleError("reset() refused while active: deactivate() first")
        super().reset(theta)

    def set_clock(self, t: float) -> None:
        """Simulator only: restart the robot clock at ``t`` s while not active; the arm stays
        at rest where it is, the recorded history and the tracker's frames start anew."""
        super().set_clock(t)
        self._place(self._theta.copy())
        if self._tracker is not None:
            self._tracker.restart()

    def _tip_pose(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The true marker pose now (tracker frame), as the ideal sensors read it."""
        P, R = self.flange_at(np.array([self._t]))
        P, R = self.geometry.marker_in_tracker(P, R)
        return P[0], R[0]

    # -- the recorded past ------------------------------------------------------------
    def state_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Motor and link angles ``(N, dof)`` at robot-clock instants ``t``.

        Cubic Hermite between MuJoCo steps (positions and velocities of both ends); before
        the first recorded instant the arm was at rest where it started. Raises for
        instants in the future or older than ``history``.
        """
        a, b, s, h = self._hist.bracket(t)
        nq, lab = self._nq, self.lab
        s2, s3 = s * s, s * s * s
        h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
        q = h00 * a[:, :nq] + h10 * h * a[:, nq:] + h01 * b[:, :nq] + h11 * h * b[:, nq:]
        motor = q[:, lab.motor]
        return motor, motor + q[:, lab.spring]

    def flange_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True flange pose (base frame) at robot-clock instants ``t``."""
        return self.lab.flange_pose(self.state_at(t)[1])

    def marker_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True marker pose (tracker frame) at robot-clock instants ``t``."""
        return self.geometry.marker_in_tracker(*self.flange_at(t))

    # -- devices ------------------------------------------------------------------------------
    def ground_truth(self) -> LabArmTruth:
        if self._truth is None:
            self._truth = LabArmTruth(self)
        return self._truth

    def pose_sensor(self) -> MocapTracker:
        """The simulated motion-capture tracker watching this arm's marker."""
        if self._tracker is None:
            self._tracker = MocapTracker(
                self, self.options.tracker, self.config.noise, stream=POSE_STREAM
            )
        return self._tracker

    @property
    def start_time(self) -> float:
        """Robot-clock instant the history starts at (the arm was at rest before it)."""
        return self._hist.t0
