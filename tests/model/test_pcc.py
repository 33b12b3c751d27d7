"""The PCC baseline (kinlearn.model.pcc): the tendon → arc mapping against hand
computations, the fit recovering its constants, the model folder round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pcc_robot import IDENTITY, TRUE, pcc_training_set

from kinlearn.model.folder import load_model, read_model_json, save_model
from kinlearn.model.pcc import arcs
from kinlearn.model.pcc.evaluator import PCCPoseModel
from kinlearn.model.pcc.spec import PCCSpec
from kinlearn.train.fitting import fit
from kinlearn.train.settings import TrainSettings


def _model(S: int, *, radius=0.01, length=0.1) -> PCCPoseModel:
    tensors = {
        "pcc.radius": np.full(S, radius),
        "pcc.length": np.full(S, length),
        "pcc.angle": np.zeros(S),
        "pcc.bend_offset": np.zeros((S, 2)),
        "pcc.base": np.zeros(6),
        "pcc.marker": np.zeros(6),
    }
    spec = PCCSpec(n_inputs=3 * S, sections=S)
    ident = {**IDENTITY, "controls": IDENTITY["controls"][: 3 * S]}
    return PCCPoseModel(
        spec, tensors, robot_identity=ident, training_range=(np.full(3 * S, -1), np.ones(3 * S))
    )


def _pull(theta: float, r: float = 0.01) -> np.ndarray:
    """Tendons at 0°, 120°, 240° of a bend θ toward 0°: q_i = r θ cos(σ_i)."""
    return r * theta * np.cos(np.radians([0.0, 120.0, 240.0]))


def test_a_single_section_bend_matches_the_hand_computation():
    theta, L = 0.5, 0.1
    pose = _model(1).pose(_pull(theta))
    expect = L / theta * np.array([1 - math.cos(theta), 0.0, math.sin(theta)])
    np.testing.assert_allclose(pose[:3], expect, atol=1e-12)
    np.testing.assert_allclose(pose[3:], [0.0, theta, 0.0], atol=1e-12)  # Ry(θ): pitch θ
    # the same bend in the plane at 90° (toward tendon angle 90°): y instead of x
    q90 = 0.01 * theta * np.cos(np.radians([0.0, 120.0, 240.0]) - math.pi / 2)
    np.testing.assert_allclose(_model(1).pose(q90)[:3], expect[[1, 0, 2]], atol=1e-12)
    # straight: the series, no division by θ
    np.testing.assert_allclose(_model(1).pose(np.zeros(3))[:3], [0, 0, L], atol=1e-15)


def test_a_distal_tendon_sums_its_length_changes_over_the_proximal_section():
    theta, L, m = 0.4, 0.1, _model(2)
    # Section 1 bent, section 2 straight: section 2's tendons pass section 1 and so show
    # the same displacement pattern as section 1's.
    q = np.concatenate([_pull(theta), _pull(theta)])
    u = m.bends(q)[0]
    np.testing.assert_allclose(u, [[theta, 0.0], [0.0, 0.0]], atol=1e-12)
    p1 = L / theta * np.array([1 - math.cos(theta), 0.0, math.sin(theta)])
    tangent = np.array([math.sin(theta), 0.0, math.cos(theta)])
    np.testing.assert_allclose(m.pose(q)[:3], p1 + L * tangent, atol=1e-12)
    # Only section 2's tendons pulled: section 1 straight, section 2 bent.
    q = np.concatenate([np.zeros(3), _pull(theta)])
    np.testing.assert_allclose(m.bends(q)[0], [[0.0, 0.0], [theta, 0.0]], atol=1e-12)
    np.testing.assert_allclose(m.pose(q)[:3], p1 + [0, 0, L], atol=1e-12)


def test_the_jacobian_is_the_derivative_of_the_pose():
    m = _model(2)
    q = np.concatenate([_pull(0.3), _pull(-0.2)]) + 1e-4
    _, J = m.pose_and_jacobian(q)
    h = 1e-7
    fd = np.stack([(m.pose(q + h * e) - m.pose(q - h * e)) / (2 * h) for e in np.eye(6)], axis=1)
    np.testing.assert_allclose(J, fd, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("direction", [1, -1])
def test_the_fit_recovers_its_constants_on_pcc_data(direction, tmp_path):
    ts = pcc_training_set(motions=8, samples=60, direction=direction)
    settings = TrainSettings(architecture="pcc", test_fraction=0.25, val_fraction=0.125)
    result = fit(ts, settings=settings, seed=0)
    m = result.model
    assert m.spec.direction == direction
    p = m.params
    np.testing.assert_allclose(p["radius"], TRUE["pcc.radius"], rtol=1e-6)
    np.testing.assert_allclose(p["length"], TRUE["pcc.length"], rtol=1e-6)
    # σ_1 and the base turn about z are one gauge: the angles are known relative to σ_1
    np.testing.assert_allclose(np.diff(p["angle"]), np.diff(TRUE["pcc.angle"]), atol=1e-6)
    np.testing.assert_allclose(p["base"][3:], TRUE["pcc.base"][3:], atol=1e-8)
    o, o_true = p["marker"][3:], TRUE["pcc.marker"][3:]
    np.testing.assert_allclose(
        [np.hypot(*o[:2]), o[2]], [np.hypot(*o_true[:2]), o_true[2]], atol=1e-8
    )
    assert result.test_metrics["tip_error_mm"]["max"] < 1e-6
    assert result.meta["direct_fit"]["constants"]["tendon_direction"] == direction
    # the model folder round trip
    save_model(tmp_path / "m", m, meta=result.meta)
    assert read_model_json(tmp_path / "m")["architecture"]["kind"] == "pcc"
    back = load_model(tmp_path / "m")
    np.testing.assert_array_equal(back.pose(ts.theta[:7]), m.pose(ts.theta[:7]))
    np.testing.assert_allclose(back.zero_offsets(), m.zero_offsets())


def test_zero_offsets_and_bend_offsets_are_the_same_constants():
    S, rng = 3, np.random.default_rng(0)
    radius, angle = np.array([0.01, 0.008, 0.006]), rng.uniform(0, 6, S)
    c = rng.normal(0, 0.1, (S, 2))
    z = arcs.zero_offsets(radius=radius, angle=angle, bend_offset=c, tendons=3, direction=1)
    q = rng.normal(0, 0.003, (4, 9))
    kw = {"tendons": 3, "direction": 1, "radius": radius, "angle": angle}
    with_c = arcs.bend_vectors(q, bend_offset=c, **kw)
    shifted = arcs.bend_vectors(q - z, bend_offset=np.zeros((S, 2)), **kw)
    np.testing.assert_allclose(with_c, shifted, atol=1e-12)
