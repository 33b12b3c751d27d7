"""Write the MJCF of a lab arm: a serial arm with link inertias, elastic joints and servos.

Each joint ``i`` of the standard-DH chain (see :mod:`kinlearn.robots.mjcf_generator`) is
two hinges about the same axis, the usual flexible-joint model (Spong 1987)::

    link<i-1> ── rotor<i> [hinge motor<i>: armature, damping, friction; servo<i>]
                    └── link<i> [hinge joint<i>: spring K_i, structural damping]

``motor<i>`` is the motor-side angle θ_m (what the encoder reads), ``joint<i>`` the
elastic deflection δ of the transmission, so the link angle is ``θ_m + δ`` and the
spring torque ``−K δ`` is the joint torque. The rotor's reflected inertia (rotor
inertia × gear ratio²) is MuJoCo's ``armature`` on ``motor<i>``; the rotor body itself
carries only a token mass. At rest ``K δ = τ_g(θ_m + δ)``: the gravity sag.

Servo ``servo<i>`` is a position actuator on ``motor<i>`` (force ``kp (u − θ_m) −
kv θ̇_m``, D on the measured velocity) whose gains put the rigid-body closed loop at
``servo_frequency`` Hz with damping ratio ``servo_damping`` for the joint inertia at home
(armature plus the diagonal of the link mass matrix there); the backend adds the
integral term at the control period (:mod:`kinlearn.robots.lab_arm`).

Link masses, centres of mass and inertias are MuJoCo Menagerie's ``kuka_iiwa_14``
(copied from Drake's iiwa14 URDF), given there in Menagerie's own link frames; they are
moved into our DH body frames by the rigid transform between the two frames at q = 0,
which is a rotation about and a translation along the shared joint axis, so it holds at
every q (checked when the table is converted). The flange carries a ``payload`` body
(massless in the file; the backend sets mass and centre of mass from the config) and the
``flange`` site. Contacts are disabled: excitation keeps the arm clear of them, checked
on the kinematic model.

Re-run ``python -m kinlearn.robots.lab_arm_mjcf`` to rewrite the shipped
``robots/iiwa14-lab/iiwa14-lab.xml``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinlearn.robots.mjcf_generator import IIWA14, ArmSpec, DHRow, _fmt, _remainder


@dataclass(frozen=True)
class LinkInertial:
    """Mass (kg), centre of mass (m) and inertia about it (kg m², 3x3) in a link frame."""

    mass: float
    com: tuple[float, float, float]
    inertia: tuple[tuple[float, float, float], ...]


@dataclass(frozen=True)
class ElasticJoint:
    """Transmission and motor of one joint (output side units).

    ``stiffness`` Nm/rad and ``spring_damping`` Nm s/rad of the transmission;
    ``armature`` kg m² the rotor's reflected inertia; ``damping`` Nm s/rad and
    ``friction`` Nm (Coulomb) of the motor side (bearings, gear).
    """

    stiffness: float
    spring_damping: float
    armature: float
    damping: float
    friction: float


@dataclass(frozen=True)
class LabArmSpec:
    name: str
    arm: ArmSpec
    links: tuple[LinkInertial, ...]
    joints: tuple[ElasticJoint, ...]
    torque_limit: tuple[float, ...]  # Nm per joint, the servos' saturation
    servo_frequency: float  # Hz
    servo_damping: float  # damping ratio of the rigid-body closed loop
    timestep: float  # s, MuJoCo step
    comment: str = ""


# -- the published iiwa14 inertial table ------------------------------------------------
#: MuJoCo Menagerie ``kuka_iiwa_14/iiwa14.xml`` (from Drake's URDF): per link, the body's
#: position and quaternion (w, x, y, z, unnormalised) in its parent, then mass (kg), centre
#: of mass (m) and diagonal inertia (kg m²) in the body frame. Joint i is about body z.
MENAGERIE_IIWA14 = (
    ((0, 0, 0.1575), (1, 0, 0, 0), 5.76, (0, -0.03, 0.12), (0.0333, 0.033, 0.0123)),
    ((0, 0, 0.2025), (0, 0, 1, 1), 6.35, (0.0003, 0.059, 0.042), (0.0305, 0.0304, 0.011)),
    ((0, 0.2045, 0), (0, 0, 1, 1), 3.5, (0, 0.03, 0.13), (0.025, 0.0238, 0.0076)),
    ((0, 0, 0.2155), (1, 1, 0, 0), 3.5, (0, 0.067, 0.034), (0.017, 0.0164, 0.006)),
    ((0, 0.1845, 0), (0, 0, 1, 1), 3.5, (0.0001, 0.021, 0.076), (0.01, 0.0087, 0.00449)),
    ((0, 0, 0.2155), (1, 1, 0, 0), 1.8, (0, 0.0006, 0.0004), (0.0049, 0.0047, 0.0036)),
    ((0, 0.081, 0), (0, 0, 1, 1), 1.2, (0, 0, 0.02), (0.001, 0.001, 0.001)),
)


def _rot_from_quat(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def dh_transform(row: DHRow, q: float = 0.0) -> np.ndarray:
    """``A(q) = Rz(q + θ) Tz(d) Tx(a) Rx(α)`` as a 4x4 matrix."""
    ct, st = math.cos(q + row.theta), math.sin(q + row.theta)
    ca, sa = math.cos(row.alpha), math.sin(row.alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, row.a * ct],
            [st, ct * ca, -ct * sa, row.a * st],
            [0.0, sa, ca, row.d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def inertials_in_dh_frames(arm: ArmSpec, table=MENAGERIE_IIWA14) -> tuple[LinkInertial, ...]:
    """The table's inertials moved into the DH body frames of ``arm`` (body i = frame i−1).

    ``T = T_dh⁻¹ T_table`` at q = 0 per link; it must be ``Rz(φ)`` plus a shift along z
    (the frames share the joint axis), else the two chains are not the same arm.
    """
    if len(table) != len(arm.rows):
        raise ValueError(f"table has {len(table)} links, the arm {len(arm.rows)}")
    T_tab = np.eye(4)
    T_dh = np.eye(4)
    out = []
    for i, (pos, quat, mass, com, diag) in enumerate(table):
        step = np.eye(4)
        step[:3, :3] = _rot_from_quat(quat)
        step[:3, 3] = pos
        T_tab = T_tab @ step
        if i > 0:
            T_dh = T_dh @ dh_transform(arm.rows[i - 1])
        T = np.linalg.inv(T_dh) @ T_tab
        R, p = T[:3, :3], T[:3, 3]
        if abs(R[2, 2] - 1.0) > 1e-9 or np.hypot(p[0], p[1]) > 1e-9:
            raise ValueError(f"link {i + 1}: the table's frame is not on our joint axis")
        # rounded to 1e-12: the transform adds nothing but float noise to the table
        c = np.round(R @ np.asarray(com, dtype=np.float64) + p, 12) + 0.0
        inertia = np.round(R @ np.diag(diag) @ R.T, 12) + 0.0
        out.append(
            LinkInertial(
                mass=float(mass),
                com=tuple(float(v) for v in c),
                inertia=tuple(tuple(float(v) for v in r) for r in inertia),
            )
        )
    return tuple(out)


#: The simulated lab iiwa14. Stiffnesses are our choice, of the order FACTS.md gives
#: (1e4 Nm/rad), stiffer at the base: they put the gravity sag at the flange at 1–5 mm over
#: the workspace (``tools/bench_lab_arm.py`` measures it). Reflected inertias are of a
#: harmonic drive of ratio 100–160 on a small servo motor; friction and damping are of the
#: order identified on arms of this class.
IIWA14_LAB = LabArmSpec(
    name="iiwa14-lab",
    arm=IIWA14,
    links=inertials_in_dh_frames(IIWA14),
    # Transmission damping is high enough that the stiff modes of the light distal links
    # stay stable at a 2.5 ms step (damping >= 2 K dt); on the big joints it is a damping
    # ratio of about 0.2-0.3 at the arm's inertia, as identified on harmonic drives.
    joints=(
        ElasticJoint(
            stiffness=3.0e4, spring_damping=150.0, armature=1.0, damping=2.0, friction=1.0
        ),
        ElasticJoint(
            stiffness=2.5e4, spring_damping=125.0, armature=1.0, damping=2.0, friction=1.0
        ),
        ElasticJoint(stiffness=1.5e4, spring_damping=75.0, armature=0.5, damping=1.0, friction=0.5),
        ElasticJoint(stiffness=1.5e4, spring_damping=75.0, armature=0.5, damping=1.0, friction=0.5),
        ElasticJoint(stiffness=6.0e3, spring_damping=30.0, armature=0.2, damping=0.5, friction=0.3),
        ElasticJoint(stiffness=6.0e3, spring_damping=30.0, armature=0.2, damping=0.5, friction=0.3),
        ElasticJoint(stiffness=3.0e3, spring_damping=15.0, armature=0.1, damping=0.3, friction=0.2),
    ),
    # KUKA's maximum joint torques of the LBR iiwa 14 R820
    torque_limit=(320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0),
    servo_frequency=15.0,
    servo_damping=0.8,
    timestep=0.0025,
    comment="KUKA LBR iiwa 14 R820 as a lab arm: standard DH, Menagerie/Drake inertials, "
    "elastic joints, position servos",
)


def _rigid_inertia_at(spec: LabArmSpec, q: np.ndarray) -> np.ndarray:
    """Diagonal of the rigid arm's joint-space mass matrix at ``q`` (numpy, Newton–Euler free)."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(_rigid_xml(spec))
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    return np.diag(M).copy()


def _rigid_xml(spec: LabArmSpec) -> str:
    """A rigid 7-hinge copy (same inertials) for the servo gains."""
    lines = ['<mujoco><compiler angle="radian"/><worldbody>']
    rows = spec.arm.rows
    for i, link in enumerate(spec.links):
        pos_q = "" if i == 0 else _pos_quat(rows[i - 1])
        lines.append(f"<body{pos_q}>{_inertial(link)}<joint axis='0 0 1'/>")
    lines.append("</body>" * len(spec.links) + "</worldbody></mujoco>")
    return "".join(lines)


def _pos_quat(row: DHRow) -> str:
    pos, quat = _remainder(row)
    return f' pos="{_fmt(pos)}" quat="{_fmt(quat)}"'


def _inertial(link: LinkInertial) -> str:
    I = np.array(link.inertia)
    full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
    full = [0.0 if abs(v) < 1e-15 else v for v in full]
    return (
        f'<inertial pos="{_fmt(link.com)}" mass="{_fmt([link.mass])}" fullinertia="{_fmt(full)}"/>'
    )


def servo_gains(spec: LabArmSpec) -> tuple[np.ndarray, np.ndarray]:
    """``kp`` (Nm/rad) and ``kv`` (Nm s/rad) per joint: ``ω_n = 2π f``, ``ζ`` at home."""
    J = _rigid_inertia_at(spec, np.array(_IIWA14_HOME)) + np.array(
        [j.armature for j in spec.joints]
    )
    w = 2.0 * math.pi * spec.servo_frequency
    kp = np.round(J * w * w, 1)
    kv = np.round(2.0 * spec.servo_damping * J * w, 2)
    return kp, kv


_IIWA14_HOME = (0.0, math.pi / 4, 0.0, -math.pi / 2, 0.0, 0.0, 0.0)


def lab_mjcf(spec: LabArmSpec) -> str:
    """The MJCF text of ``spec`` (see the module docstring for its layout)."""
    arm = spec.arm
    n = len(arm.rows)
    r = arm.radius
    lengths = [math.hypot(row.a, row.d) for row in arm.rows]
    kp, kv = servo_gains(spec)
    total = sum(lengths)
    lines = [
        f'<mujoco model="{spec.name}">',
        f"  <!-- {spec.comment}. Generated by kinlearn.robots.lab_arm_mjcf: do not edit. -->",
        "  <!-- Joint i: hinge motor<i> (motor side, encoder, servo<i>) then hinge joint<i>",
        "       (transmission spring); link angle = motor<i> + joint<i>. Standard DH",
        "       A_i = Rz(q_i + theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i); site 'flange' = frame n. -->",
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{_fmt([spec.timestep])}" integrator="implicitfast"'
        ' gravity="0 0 -9.81">',
        '    <flag contact="disable"/>',
        "  </option>",
        "  <visual>",
        '    <global offwidth="1280" offheight="960"/>',
        '    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>',
        "  </visual>",
        "  <asset>",
        '    <texture name="grid" type="2d" builtin="checker" rgb1="0.85 0.85 0.85"'
        ' rgb2="0.7 0.7 0.72" width="256" height="256"/>',
        '    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0"/>',
        '    <material name="link" rgba="0.92 0.48 0.12 1"/>',
        '    <material name="joint" rgba="0.25 0.25 0.28 1"/>',
        "  </asset>",
        "  <default>",
        '    <joint type="hinge" axis="0 0 1"/>',
        '    <geom contype="0" conaffinity="0" group="1" material="joint"/>',
        "  </default>",
        "  <worldbody>",
        f'    <light name="key" pos="{_fmt([1.5 * total, -1.5 * total, 2.5 * total])}"'
        ' dir="-0.5 0.5 -1" diffuse="0.6 0.6 0.6"/>',
        f'    <geom name="floor" type="plane" size="{_fmt([2 * total, 2 * total, 0.05])}"'
        ' material="floor"/>',
    ]
    indent = "    "
    for i in range(n):
        k = i + 1
        joint = spec.joints[i]
        pos_q = "" if i == 0 else _pos_quat(arm.rows[i - 1])
        lines.append(f'{indent}<body name="rotor{k}"{pos_q}>')
        indent += "  "
        lines.append(
            f'{indent}<inertial pos="0 0 0" mass="0.001" diaginertia="1e-06 1e-06 1e-06"/>'
        )
        lines.append(
            f'{indent}<joint name="motor{k}" armature="{_fmt([joint.armature])}"'
            f' damping="{_fmt([joint.damping])}" frictionloss="{_fmt([joint.friction])}"/>'
        )
        lines.append(f'{indent}<body name="link{k}">')
        indent += "  "
        lines.append(
            f'{indent}<joint name="joint{k}" stiffness="{_fmt([joint.stiffness])}"'
            f' damping="{_fmt([joint.spring_damping])}"/>'
        )
        lines.append(f"{indent}{_inertial(spec.links[i])}")
        lines.append(
            f'{indent}<geom name="housing{k}" type="cylinder" size="{_fmt([1.1 * r, 0.9 * r])}"/>'
        )
        if lengths[i] > 0:
            row = arm.rows[i]
            end = [row.a * math.cos(row.theta), row.a * math.sin(row.theta), row.d]
            lines.append(
                f'{indent}<geom name="link{k}" type="capsule" size="{_fmt([r])}"'
                f' fromto="0 0 0 {_fmt(end)}" material="link"/>'
            )
    last = _pos_quat(arm.rows[-1])
    lines.append(f'{indent}<site name="flange"{last} size="0.01"/>')
    lines.append(f'{indent}<body name="payload"{last}/>')
    for _ in range(2 * n):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    lines.append("  </worldbody>")
    lines.append("  <actuator>")
    for i in range(n):
        limit = spec.torque_limit[i]
        lines.append(
            f'    <position name="servo{i + 1}" joint="motor{i + 1}" kp="{_fmt([kp[i]])}"'
            f' kv="{_fmt([kv[i]])}" forcerange="{_fmt([-limit, limit])}"/>'
        )
    lines.append("  </actuator>")
    lines.append("</mujoco>")
    return "\n".join(lines) + "\n"


LAB_ARMS: dict[str, LabArmSpec] = {IIWA14_LAB.name: IIWA14_LAB}


def write_shipped(root: Path | None = None) -> list[Path]:
    """Rewrite ``robots/<name>/<name>.xml`` for every arm in :data:`LAB_ARMS`."""
    root = Path(__file__).resolve().parent if root is None else Path(root)
    written = []
    for spec in LAB_ARMS.values():
        path = root / spec.name / f"{spec.name}.xml"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(lab_mjcf(spec))
        written.append(path)
    return written


if __name__ == "__main__":
    for p in write_shipped():
        print(p)
