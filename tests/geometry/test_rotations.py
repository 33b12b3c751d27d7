import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from kinlearn.geometry.metrics import eps_rpy, geodesic_deg, jacobian_rel_error
from kinlearn.geometry.rotations import (
    geodesic_angle,
    matrix_from_rpy,
    rpy_from_matrix,
    rpy_rate_matrix,
    wrap_angle,
)


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.eye(3)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    if axis == 1:  # Ry has the sign flipped
        R[i, j], R[j, i] = s, -s
    return R


angles = st.floats(-3.1, 3.1)


@settings(max_examples=200, deadline=None)
@given(angles, st.floats(-1.5, 1.5), angles)
def test_zyx_convention_and_round_trip(roll, pitch, yaw):
    R = matrix_from_rpy(np.array([roll, pitch, yaw]))
    expected = _rot(2, yaw) @ _rot(1, pitch) @ _rot(0, roll)
    np.testing.assert_allclose(R, expected, atol=1e-12)
    np.testing.assert_allclose(rpy_from_matrix(R), [roll, pitch, yaw], atol=1e-9)


def test_rate_matrix_matches_finite_difference_angular_velocity():
    rng = np.random.default_rng(0)
    for _ in range(50):
        rpy = rng.uniform([-3, -1.4, -3], [3, 1.4, 3])
        rate = rng.normal(size=3)
        h = 1e-6
        R0, R1 = matrix_from_rpy(rpy - h * rate), matrix_from_rpy(rpy + h * rate)
        W = (R1 - R0) / (2 * h) @ matrix_from_rpy(rpy).T  # skew(ω)
        omega = np.array([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(rpy_rate_matrix(rpy) @ rate, omega, atol=1e-6)


def test_geodesic_angle_small_and_large():
    R = matrix_from_rpy(np.array([0.3, -0.2, 1.0]))
    for angle in (1e-7, 1e-3, 0.5, 3.0):
        Q = R @ _rot(0, angle)
        assert abs(geodesic_angle(R, Q) - angle) < 1e-9
    assert abs(geodesic_deg(np.zeros(3), np.array([0.0, 0.0, np.radians(10)])) - 10) < 1e-9


def test_eps_rpy_is_wrap_safe_and_quadratic():
    a = np.array([np.pi - 0.01, 0.0, 0.0])
    b = np.array([-np.pi + 0.01, 0.0, 0.0])
    assert eps_rpy(a, b) < 1e-3  # 0.02 rad apart across ±π, not 2π
    assert abs(eps_rpy(np.zeros(3), np.array([0.01, 0, 0])) - 0.01**2 / 2) < 1e-8
    assert abs(wrap_angle(np.pi + 0.1) - (-np.pi + 0.1)) < 1e-12


def test_jacobian_rel_error():
    J = np.ones((6, 7))
    assert jacobian_rel_error(J, J) == 0
    assert abs(jacobian_rel_error(1.1 * J, J) - 0.1) < 1e-12
