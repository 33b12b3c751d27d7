"""kinlearn.geometry.so3: the exp and log maps the IK's rotation errors use."""

from __future__ import annotations

import numpy as np

from kinlearn.geometry import so3


def test_log_inverts_exp_everywhere_including_near_pi():
    rng = np.random.default_rng(0)
    axes = rng.standard_normal((400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, 300), [0, 1e-9, 1e-5, np.pi - 1e-7, np.pi]])
    angles = np.resize(angles, 400)
    w = axes * angles[:, None]
    R = so3.exp(w)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    back = so3.log(R)
    # the same rotation (at π, w and −w are one rotation)
    assert np.allclose(so3.exp(back), R, atol=1e-9)
    ok = angles < np.pi - 1e-6
    assert np.allclose(back[ok], w[ok], atol=1e-8)
    for Ri, wi in zip(R[:50], back[:50], strict=True):
        assert np.allclose(so3.log_one(Ri), wi, atol=1e-12)
