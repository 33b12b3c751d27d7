"""A X = Y B registration: recovers X and Y, and its bootstrap σ is of the right size."""

from __future__ import annotations

import numpy as np

from kinlearn.calibration.hand_eye import _exp, register
from kinlearn.geometry.quaternions import matrix_from_quat


def _random_pose(rng, scale: float) -> np.ndarray:
    T = np.eye(4)
    q = rng.standard_normal(4)
    T[:3, :3] = matrix_from_quat(q / np.linalg.norm(q))
    T[:3, 3] = scale * rng.standard_normal(3)
    return T


def test_registration_recovers_both_transforms_with_an_honest_sigma():
    rng = np.random.default_rng(0)
    X, Y = _random_pose(rng, 0.05), _random_pose(rng, 2.0)
    N = 600
    A = np.stack([_random_pose(rng, 0.5) for _ in range(N)])
    B = np.linalg.inv(Y) @ A @ X
    for i in range(N):  # tracker noise: 0.1 mm, 1 mrad
        B[i, :3, 3] += 1e-4 * rng.standard_normal(3)
        B[i, :3, :3] = _exp(1e-3 * rng.standard_normal(3)) @ B[i, :3, :3]
    he = register(A, B, np.arange(N) // 50, bootstrap=10)
    err_X = np.abs(he.X[:3, 3] - X[:3, 3])
    err_Y = np.abs(he.Y[:3, 3] - Y[:3, 3])
    assert np.max(err_X) < 5e-5 and np.max(err_Y) < 5e-5
    np.testing.assert_allclose(he.X[:3, :3], X[:3, :3], atol=2e-4)
    np.testing.assert_allclose(he.Y[:3, :3], Y[:3, :3], atol=2e-4)
    assert np.all(he.sigma_X[:3] < 5e-5) and np.all(he.sigma_X[:3] > 1e-7)
    assert np.max(err_Y) < 10 * np.max(he.sigma_Y[:3])
    assert 0.5e-4 < he.rms_position < 3e-4
