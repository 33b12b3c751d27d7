"""The lab iiwa14: inertials, statics (gravity sag), servo lag, kinematic errors, HAL contract."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from lab_helpers import lab_config, lab_robot

from kinlearn.errors import ConfigError, LimitError
from kinlearn.hal.registry import open_robot, robots_dir
from kinlearn.robots.lab_arm_mjcf import (
    IIWA14_LAB,
    MENAGERIE_IIWA14,
    _rigid_xml,
    lab_mjcf,
)


def stretched() -> np.ndarray:
    """The arm held out horizontally: the largest gravity torque on joint 2."""
    return np.array([0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0])


def test_shipped_mjcf_is_the_generator_output():
    shipped = (robots_dir() / "iiwa14-lab" / "iiwa14-lab.xml").read_text()
    assert shipped == lab_mjcf(IIWA14_LAB), "re-run python -m kinlearn.robots.lab_arm_mjcf"


def _menagerie_rigid() -> mujoco.MjModel:
    """Menagerie's iiwa14 chain, built here from the published table (no DH)."""
    parts = ["<mujoco><worldbody>"]
    for pos, quat, mass, com, diag in MENAGERIE_IIWA14:
        fmt = lambda v: " ".join(str(x) for x in v)  # noqa: E731
        parts.append(
            f"<body pos='{fmt(pos)}' quat='{fmt(quat)}'><inertial mass='{mass}' pos='{fmt(com)}'"
            f" diaginertia='{fmt(diag)}'/><joint axis='0 0 1'/>"
        )
    parts.append("</body>" * len(MENAGERIE_IIWA14) + "</worldbody></mujoco>")
    return mujoco.MjModel.from_xml_string("".join(parts))


def test_inertials_moved_into_dh_frames_keep_the_dynamics():
    """Same mass matrix and gravity torques as Menagerie's own frames, at random q."""
    ours = mujoco.MjModel.from_xml_string(_rigid_xml(IIWA14_LAB))
    theirs = _menagerie_rigid()
    rng = np.random.default_rng(0)
    for q in rng.uniform(-2.0, 2.0, (5, 7)):
        out = []
        for m in (ours, theirs):
            d = mujoco.MjData(m)
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
            M = np.zeros((7, 7))
            mujoco.mj_fullM(m, d, M)
            out.append((M, d.qfrc_bias.copy()))
        np.testing.assert_allclose(out[0][0], out[1][0], atol=1e-10)
        np.testing.assert_allclose(out[0][1], out[1][1], atol=1e-9)


def test_at_rest_the_arm_holds_and_sits_at_its_settled_pose():
    robot = lab_robot()
    robot.activate()
    home = robot.description.home
    for _ in range(100):
        robot.write(home)
    gt = robot.ground_truth()
    np.testing.assert_allclose(robot.true_theta(), home, atol=1e-6)
    P_true, R_true = gt.pose_at([robot.sim_time])
    P_static, R_static = gt.fk(home[None])
    np.testing.assert_allclose(P_true, P_static, atol=1e-6)
    np.testing.assert_allclose(R_true, R_static, atol=1e-6)


def test_gravity_sag_is_millimetres_and_grows_with_payload():
    robot = lab_robot()
    gt = robot.ground_truth()
    q = stretched()[None]
    link = gt.settled_link_angles(q)
    # statics: the spring torque balances gravity at the settled link angles
    lab = robot.lab
    qpos = np.zeros(robot.model.nq)
    qpos[lab.motor], qpos[lab.spring] = q[0], link[0] - q[0]
    np.testing.assert_allclose(
        lab.stiffness * (link[0] - q[0]), -lab.gravity(qpos)[lab.spring], atol=1e-9
    )
    sag = np.linalg.norm(gt.flange_fk(link)[0] - gt.flange_fk(q)[0])
    assert 1e-3 < sag < 5e-3
    assert link[0, 1] - q[0, 1] > 0  # joint 2 sags towards the floor (positive here)
    heavy = lab_robot(payload={"mass": 3.0, "com": [0.0, 0.0, 0.05]}).ground_truth()
    link_heavy = heavy.settled_link_angles(q)
    sag_heavy = np.linalg.norm(heavy.flange_fk(link_heavy)[0] - heavy.flange_fk(q)[0])
    assert sag_heavy > 1.3 * sag
    upright = gt.settled_link_angles(np.zeros((1, 7)))  # straight up: only the small
    assert np.max(np.abs(upright)) < 0.01 * np.max(np.abs(link - q))  # off-axis COMs


def test_kinematic_errors_are_seeded_small_and_switchable():
    exact = lab_robot(kinematic_errors={"length_sigma": 0.0, "angle_sigma": 0.0, "seed": 0})
    nominal = open_robot("iiwa14").robot.ground_truth()
    q = np.random.default_rng(1).uniform(-1.5, 1.5, (20, 7))
    P, R = exact.ground_truth().flange_fk(q)
    P_nom, R_nom = nominal.fk(q)
    np.testing.assert_allclose(P, P_nom, atol=1e-12)
    np.testing.assert_allclose(R, R_nom, atol=1e-12)
    a = lab_robot().ground_truth()
    b = lab_robot().ground_truth()
    c = lab_robot(kinematic_errors={"seed": 1}).ground_truth()
    np.testing.assert_array_equal(a.kinematic_errors, b.kinematic_errors)
    assert not np.array_equal(a.kinematic_errors, c.kinematic_errors)
    err = 1e3 * np.linalg.norm(a.flange_fk(q)[0] - P_nom, axis=1)
    assert 0.2 < np.median(err) < 5.0  # millimetres, as uncalibrated arms of this class


def test_servo_lags_a_ramp_by_tens_of_ms_and_settles():
    robot = lab_robot()
    robot.activate()
    d = robot.description
    q = d.home.copy()
    speed = 0.5  # rad/s on joint 1
    lags = []
    for k in range(300):
        q[0] += speed * d.control_period
        robot.write(q)
        if k > 200:
            lags.append((q[0] - robot.true_theta()[0]) / speed)
    lag = float(np.mean(lags))
    assert 0.008 < lag < 0.03
    for _ in range(200):
        robot.write(q)
    assert abs(robot.true_theta()[0] - q[0]) < 1e-5
    # while moving, the link deflects dynamically: the true pose is not the settled one
    gt = robot.ground_truth()
    t_moving = robot.sim_time - 1.5
    P_true, _ = gt.pose_at([t_moving])
    P_static, _ = gt.fk(gt.motor_at([t_moving]))
    assert np.linalg.norm(P_true - P_static) > 1e-6


def test_hal_contract_limits_and_time():
    robot = lab_robot()
    robot.activate()
    d = robot.description
    before, t0 = robot.true_theta(), robot.sim_time
    outside = d.home.copy()
    outside[1] = d.upper[1] + 0.01
    with pytest.raises(LimitError, match=d.control_names[1]):
        robot.write(outside)
    jump = d.home.copy()
    jump[0] += 3 * d.velocity[0] * d.control_period
    with pytest.raises(LimitError, match="jumps"):
        robot.write(jump)
    np.testing.assert_array_equal(robot.true_theta(), before)
    assert robot.sim_time == t0
    robot.write(d.home)
    assert robot.sim_time == pytest.approx(t0 + d.control_period)
    assert robot.read().t == pytest.approx(t0 + d.control_period)


def test_clock_start_and_bad_options():
    robot = lab_robot(clock_start=1000.0)
    robot.activate()
    robot.write(robot.description.home)
    assert robot.read().t == pytest.approx(1000.0 + robot.description.control_period)
    with pytest.raises(ConfigError, match="payload"):
        open_robot(lab_config(payload={"mass": -1.0}))
    bad = lab_config(model="../iiwa14/iiwa14.xml")
    with pytest.raises(ConfigError, match="lab arm"):
        open_robot(bad)
