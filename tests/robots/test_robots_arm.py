"""The simulated arms against an independent standard-DH computation, and their Jacobians."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinlearn.geometry.rotations import geodesic_angle
from kinlearn.hal.registry import load_robot_config, open_robot, robots_dir
from kinlearn.robots.mjcf_generator import ARMS, mjcf_from_dh
from kinlearn.robots.mujoco_kinematics import collision_checker

PI = math.pi
# Written here from FACTS.md, sharing nothing with the MJCF generator: rows (d, theta0, a, alpha).
DH = {
    "iiwa14": [
        (0.36, 0.0, 0.0, -PI / 2),
        (0.0, 0.0, 0.0, PI / 2),
        (0.42, 0.0, 0.0, PI / 2),
        (0.0, 0.0, 0.0, -PI / 2),
        (0.40, 0.0, 0.0, -PI / 2),
        (0.0, 0.0, 0.0, PI / 2),
        (0.126, 0.0, 0.0, 0.0),
    ],
    "paper7dof": [
        (0.5, PI, 0.0, PI / 2),
        (0.0, PI, 0.0, PI / 2),
        (0.5, 0.0, 0.0, PI / 2),
        (0.0, PI, 0.0, PI / 2),
        (0.5, 0.0, 0.0, PI / 2),
        (0.0, PI, 0.0, PI / 2),
        (0.125, 0.0, 0.0, 0.0),
    ],
}
LIMITS_DEG = {
    "iiwa14": [170, 120, 170, 120, 170, 120, 175],
    "paper7dof": [180, 120, 120, 120, 120, 120, 120],
}


def dh_fk(rows, q) -> np.ndarray:
    """Standard DH: T = Π Rz(q + θ0) Tz(d) Tx(a) Rx(α)."""
    T = np.eye(4)
    for (d, th0, a, al), qi in zip(rows, q, strict=True):
        ct, st = math.cos(qi + th0), math.sin(qi + th0)
        ca, sa = math.cos(al), math.sin(al)
        T = T @ np.array(
            [
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return T


def random_configs(name: str, n: int, seed: int = 0) -> np.ndarray:
    lim = np.radians(LIMITS_DEG[name])
    return np.random.default_rng(seed).uniform(-lim, lim, size=(n, 7))


@pytest.mark.parametrize("name", ["iiwa14", "paper7dof"])
def test_config_limits_match_facts(name):
    d = load_robot_config(name).robot_description()
    np.testing.assert_allclose(d.upper, np.radians(LIMITS_DEG[name]), atol=1e-12)
    np.testing.assert_allclose(d.lower, -np.radians(LIMITS_DEG[name]), atol=1e-12)


@pytest.mark.parametrize("name", ["iiwa14", "paper7dof"])
def test_tip_pose_equals_standard_dh(name):
    robot = open_robot(name).robot
    gt = robot.ground_truth()
    Q = random_configs(name, 250)
    P, R = gt.fk(Q)
    ref = np.array([dh_fk(DH[name], q) for q in Q])
    assert np.max(np.linalg.norm(P - ref[:, :3, 3], axis=1)) <= 1e-9
    assert np.max(geodesic_angle(R, ref[:, :3, :3])) <= 1e-9
    # The robot's own simulated tip (what its pose sensor reads) is the same pose.
    robot.reset(Q[0])
    _, p, Rt = robot.true_tip()
    assert np.linalg.norm(p - ref[0, :3, 3]) <= 1e-9
    assert geodesic_angle(Rt, ref[0, :3, :3]) <= 1e-9


@pytest.mark.parametrize(("name", "height"), [("iiwa14", 1.306), ("paper7dof", 1.625)])
def test_stretched_height(name, height):
    P, R = open_robot(name).robot.ground_truth().fk(np.zeros((1, 7)))
    np.testing.assert_allclose(P[0], [0.0, 0.0, height], atol=1e-12)


def _angular_fd(gt, q, h=1e-6):
    cols = []
    for k in range(q.size):
        e = np.zeros_like(q)
        e[k] = h
        _, Rp = gt.fk((q + e)[None])
        _, Rm = gt.fk((q - e)[None])
        S = (Rp[0] - Rm[0]) / (2 * h) @ gt.fk(q[None])[1][0].T  # Ṙ Rᵀ = [ω]×
        cols.append([S[2, 1], S[0, 2], S[1, 0]])
    return np.array(cols).T


@pytest.mark.parametrize("name", ["iiwa14", "paper7dof"])
def test_jacobian_matches_finite_differences(name):
    gt = open_robot(name).robot.ground_truth()
    h = 1e-6
    for q in random_configs(name, 10, seed=1):
        Jp, Jw = gt.geometric_jacobian(q[None])
        fd_p = np.array(
            [
                (gt.tip_positions((q + h * e)[None])[0] - gt.tip_positions((q - h * e)[None])[0])
                / (2 * h)
                for e in np.eye(7)
            ]
        ).T
        np.testing.assert_allclose(Jp[0], fd_p, atol=1e-7)
        np.testing.assert_allclose(Jw[0], _angular_fd(gt, q), atol=1e-7)


def test_rpy_jacobian_matches_finite_differences():
    gt = open_robot("iiwa14").robot.ground_truth()
    q = load_robot_config("iiwa14").robot_description().home + 0.1
    pose, J = gt.pose_and_jacobian(q)
    h = 1e-6
    fd = np.array([(gt.pose(q + h * e) - gt.pose(q - h * e)) / (2 * h) for e in np.eye(7)]).T
    np.testing.assert_allclose(J, fd, atol=1e-6)


def test_tool_offset_moves_the_tip_in_the_flange_frame(tmp_path):
    config = load_robot_config("iiwa14")
    options = dict(config.backend_options, tool_offset=[0.01, -0.02, 0.1])
    model_path = str(robots_dir() / "iiwa14" / "iiwa14.xml")
    options["model"] = model_path
    tooled = config.model_copy(update={"backend_options": options})
    plain = open_robot(config).robot.ground_truth()
    gt = open_robot(tooled).robot.ground_truth()
    Q = random_configs("iiwa14", 20, seed=2)
    P0, R0 = plain.fk(Q)
    P1, R1 = gt.fk(Q)
    np.testing.assert_allclose(P1, P0 + R0 @ np.array([0.01, -0.02, 0.1]), atol=1e-12)
    np.testing.assert_allclose(R1, R0, atol=1e-12)
    robot = open_robot(tooled).robot
    robot.reset(Q[3])
    np.testing.assert_allclose(robot.true_tip()[1], P1[3], atol=1e-12)


@pytest.mark.parametrize("name", ["iiwa14", "paper7dof"])
def test_shipped_mjcf_is_the_generator_output(name):
    shipped = (robots_dir() / name / f"{name}.xml").read_text()
    assert shipped == mjcf_from_dh(ARMS[name]), "re-run python -m kinlearn.robots.mjcf_generator"


@pytest.mark.parametrize("name", ["iiwa14", "paper7dof"])
def test_collisions(name):
    robot = open_robot(name).robot
    gt = robot.ground_truth()
    home = robot.config.robot_description().home
    assert not gt.in_collision(np.stack([home, np.zeros(7)])).any()
    # Shoulder at 120°: the straight arm dives into the floor.
    floor = np.array([0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert gt.in_collision(floor[None])[0]
    assert any("floor" in pair[:2] for pair in gt.contacts(floor))
    # Within the limits these capsule arms rarely touch themselves; folded to 172° (beyond
    # the elbow limit, to show self-contacts are reported), the forearm hits link 1.
    folded = np.array([0.0, 0.3, 0.0, -3.0, 0.0, -1.0, 0.0])
    contacts = gt.contacts(folded)
    assert ("link1", "link5") in [pair[:2] for pair in contacts], contacts
    assert all("floor" not in pair[:2] for pair in contacts), contacts
    assert gt.in_collision(folded[None])[0]
    # A clearance turns near-misses into collisions.
    assert gt.in_collision(home[None], clearance=2.0)[0]


def test_collision_checker_from_config():
    config = load_robot_config("iiwa14")
    checker = collision_checker(config)
    Q = random_configs("iiwa14", 200, seed=5)
    np.testing.assert_array_equal(
        checker.in_collision(Q), open_robot(config).robot.ground_truth().in_collision(Q)
    )
    assert collision_checker(load_robot_config("soft3cc")) is None
