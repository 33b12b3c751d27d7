"""The constant-curvature soft robot: closed form, limits at ρ → 0, Jacobian, its MuJoCo chain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinlearn.geometry.rotations import geodesic_angle
from kinlearn.hal.registry import load_robot_config, open_robot, robots_dir
from kinlearn.robots.constant_curvature import ConstantCurvature
from kinlearn.robots.mjcf_generator import SOFT3CC_LENGTHS, SOFT3CC_PIECES
from kinlearn.robots.soft_scene import SoftScene, soft_mjcf

L = 0.08 / 3


@pytest.fixture(scope="module")
def cc() -> ConstantCurvature:
    return open_robot("soft3cc").robot.ground_truth()


def random_configs(n: int, seed: int = 0) -> np.ndarray:
    d = load_robot_config("soft3cc").robot_description()
    return np.random.default_rng(seed).uniform(d.lower, d.upper, size=(n, 6))


def test_straight_at_zero_bend(cc):
    rng = np.random.default_rng(1)
    Q = np.zeros((20, 6))
    Q[:, 1::2] = rng.uniform(-np.pi / 2, np.pi / 2, size=(20, 3))  # any plane: still straight
    P, R = cc.fk(Q)
    np.testing.assert_allclose(P, np.tile([0.0, 0.0, 0.08], (20, 1)), atol=1e-15)
    np.testing.assert_allclose(R, np.broadcast_to(np.eye(3), R.shape), atol=1e-15)


def test_one_segment_matches_webster_jones():
    # Independent formula (FACTS.md): L/θ [cos φ (1 − cos θ), sin φ (1 − cos θ), sin θ].
    one = ConstantCurvature([0.05], robot_identity={})
    for th, ph in [(0.7, 0.3), (-1.2, 1.0), (1.5, -0.4)]:
        P, R = one.fk(np.array([[th, ph]]))
        ref = (
            0.05
            / th
            * np.array(
                [math.cos(ph) * (1 - math.cos(th)), math.sin(ph) * (1 - math.cos(th)), math.sin(th)]
            )
        )
        np.testing.assert_allclose(P[0], ref, atol=1e-15)
        # the end tangent is the rotated z axis
        ref_t = [math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)]
        np.testing.assert_allclose(R[0][:, 2], ref_t, atol=1e-15)


def test_arc_length_is_preserved(cc):
    # A fine polyline through the exact backbone frames has the arc length, 80 mm.
    for q in random_configs(5, seed=2):
        P, R = cc.arc_frames(q, pieces=400)
        length = np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))
        assert length == pytest.approx(0.08, rel=1e-5)
        assert length < 0.08  # chords are shorter than arcs
        # consecutive frames: rotation by the sub-arc's bend, position along its chord
        np.testing.assert_allclose(P[-1], cc.fk(q[None])[0][0], atol=1e-15)
    # and the chord of a single bent segment is exactly 2 ℓ sin(ρ/2)/ρ
    one = ConstantCurvature([L], robot_identity={})
    rho = 1.1
    assert np.linalg.norm(one.fk(np.array([[rho, 0.4]]))[0][0]) == pytest.approx(
        2 * L * math.sin(rho / 2) / rho, rel=1e-14
    )


def test_continuous_across_zero_bend(cc):
    base = random_configs(1, seed=3)[0]
    for k in (0, 2, 4):
        rhos = np.array([-1e-2, -1e-3, -1e-6, -1e-9, 0.0, 1e-9, 1e-6, 1e-3, 9.9999e-3, 1.00001e-2])
        Q = np.tile(base, (rhos.size, 1))
        Q[:, k] = rhos
        P, R = cc.fk(Q)
        # No jump anywhere near 0, including the series/exact switch at |ρ| = 1e-2: a jump δ
        # would show in the third differences on a fine grid, which are rounding-level here.
        dense = np.linspace(-2e-2, 2e-2, 4001)
        Qd = np.tile(base, (dense.size, 1))
        Qd[:, k] = dense
        Pd, Rd = cc.fk(Qd)
        assert np.abs(np.diff(Pd, 3, axis=0)).max() < 1e-14
        assert np.abs(np.diff(Rd, 3, axis=0)).max() < 1e-12
        assert np.all(np.isfinite(P)) and np.all(np.isfinite(R))
        # symmetric limit: from both sides to the value at 0
        # from both sides to the value at 0, at the rate of the Jacobian (|∂p/∂ρ| < 0.08 m)
        assert np.linalg.norm(P[3] - P[4]) < 0.08 * 1e-9
        assert np.linalg.norm(P[5] - P[4]) < 0.08 * 1e-9
        assert geodesic_angle(R[3], R[4]) < 1.01e-9
        assert geodesic_angle(R[5], R[4]) < 1.01e-9


def test_scalar_fk_is_the_batched_fk(cc):
    Q = random_configs(50, seed=6)
    Q[:10, ::2] *= 1e-3  # some in the series branch
    P, R = cc.fk(Q)
    for q, p, r in zip(Q, P, R, strict=True):
        p1, r1 = cc.fk_one(q)
        np.testing.assert_allclose(p1, p, atol=1e-16)
        np.testing.assert_allclose(r1, r, atol=1e-15)


def test_signed_bend_equals_flipped_plane():
    one = ConstantCurvature([L], robot_identity={})
    P1, R1 = one.fk(np.array([[0.8, 0.3]]))
    P2, R2 = one.fk(np.array([[-0.8, 0.3 + math.pi]]))
    np.testing.assert_allclose(P1, P2, atol=1e-15)
    np.testing.assert_allclose(R1, R2, atol=1e-15)


def test_jacobian_matches_finite_differences(cc):
    Q = random_configs(8, seed=4)
    Q[0, ::2] = 0.0  # straight: Ψ columns vanish
    Q[1, 0] = 1e-4  # inside the series branch
    Jp, Jw = cc.geometric_jacobian(Q)
    h = 1e-6
    for i, q in enumerate(Q):
        fd_p = np.zeros((3, 6))
        fd_w = np.zeros((3, 6))
        R0 = cc.fk(q[None])[1][0]
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            (Pp, Rp), (Pm, Rm) = cc.fk((q + e)[None]), cc.fk((q - e)[None])
            fd_p[:, k] = (Pp[0] - Pm[0]) / (2 * h)
            S = (Rp[0] - Rm[0]) / (2 * h) @ R0.T
            fd_w[:, k] = [S[2, 1], S[0, 2], S[1, 0]]
        np.testing.assert_allclose(Jp[i], fd_p, atol=1e-9)
        np.testing.assert_allclose(Jw[i], fd_w, atol=1e-8)
    np.testing.assert_allclose(Jp[0][:, 1::2], 0.0, atol=1e-15)
    np.testing.assert_allclose(Jw[0][:, 1::2], 0.0, atol=1e-15)


def test_mujoco_chain_follows_the_arcs(cc):
    scene = SoftScene(SOFT3CC_LENGTHS, pieces=SOFT3CC_PIECES)
    for q in random_configs(20, seed=5):
        p, R = scene.tip(q)
        P, RR = cc.fk(q[None])
        assert np.linalg.norm(p - P[0]) < 1e-12
        assert geodesic_angle(R, RR[0]) < 1e-12
        # every link origin lies on the backbone
        nodes, _ = cc.arc_frames(q, pieces=SOFT3CC_PIECES)
        body = [scene.model.body(f"piece{j}").id for j in range(3 * SOFT3CC_PIECES)]
        np.testing.assert_allclose(scene.data.xpos[body], nodes[:-1], atol=1e-12)


def test_shipped_scene_is_the_generator_output():
    shipped = (robots_dir() / "soft3cc" / "soft3cc.xml").read_text()
    assert shipped == soft_mjcf(SOFT3CC_LENGTHS, pieces=SOFT3CC_PIECES)


def test_home_is_not_singular():
    robot = open_robot("soft3cc").robot
    home = robot.config.robot_description().home
    Jp, Jw = robot.ground_truth().geometric_jacobian(home[None])
    assert np.linalg.svd(np.concatenate([Jp[0], Jw[0]]), compute_uv=False)[-1] > 1e-3
