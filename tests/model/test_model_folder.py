"""Cell / AugNet / LearnedPoseModel / model folder: gradients, JVP vs explicit, pose Jacobian,
I/O (the analytic iiwa14 the learning tests use is ``tests/dh_arm.py``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from dh_arm import IIWA_IDENTITY, DHArm, dh_training_set, fd_pose_jacobian

from kinlearn.errors import InputError, ModelError
from kinlearn.geometry.rotations import rpy_from_matrix
from kinlearn.model.cells.evaluator import LearnedPoseModel
from kinlearn.model.cells.net import AugNet
from kinlearn.model.cells.objective import Targets, cell_losses, make_spec, make_targets
from kinlearn.model.folder import load_model, save_model
from kinlearn.train.settings import TrainSettings


# -- helpers -----------------------------------------------------------------------------
def small_net(*, sincos: bool, layers=(16, 12), angle_layers=None, dtype=torch.float64, seed=0):
    ts = dh_training_set(motions=2, samples=30)
    settings = TrainSettings(
        position_layers=layers,
        angle_layers=angle_layers or layers,
        activation="silu",
        sincos_inputs=sincos,
    )
    spec = make_spec(ts, settings)
    net = AugNet(spec, dtype=dtype, generator=torch.Generator().manual_seed(seed))
    return ts, spec, net


def random_model(*, sincos=True, layers=(16, 12), angle_layers=None, activation="silu", seed=0):
    ts = dh_training_set(motions=2, samples=30)
    settings = TrainSettings(
        position_layers=layers,
        angle_layers=angle_layers or layers,
        activation=activation,
        sincos_inputs=sincos,
    )
    spec = make_spec(ts, settings)
    net = AugNet(spec, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    layers_np = {
        "+".join(n): [(w.numpy(), b.numpy()) for w, b in c.arrays()]
        for n, c in zip(net.group_names, net.cell_groups, strict=True)
    }
    lo, hi = ts.theta.min(0), ts.theta.max(0)
    return LearnedPoseModel(
        spec, layers_np, robot_identity=ts.robot_identity, training_range=(lo, hi)
    ), net


# -- the derivative term trains the weights ----------------------------------------------------
@pytest.mark.parametrize("mode", ["jvp", "tangent"])
@pytest.mark.parametrize("sincos", [False, True])
def test_rate_term_gradient_nonzero_and_matches_finite_differences(sincos, mode):
    ts, spec, net = small_net(sincos=sincos)
    batch = make_targets(ts, spec, rate_gain=1.0, dtype=torch.float64)
    # Only the rate term: w1 = 0, w3 = 0.
    losses = cell_losses(net, batch, weights=(0.0, 1.0, 0.0), rate=mode)
    loss = sum(losses.values())
    params = list(net.parameters())
    grads = torch.autograd.grad(loss, params)
    # J·Δθ does not depend on the output biases; every other tensor must get a gradient.
    out_biases = {id(c.biases[-1]) for c in net.cell_groups}
    for p, g in zip(params, grads, strict=True):
        if id(p) in out_biases:
            assert torch.count_nonzero(g) == 0
        else:
            assert torch.count_nonzero(g) > 0, "a layer got no gradient from the rate term"
    rng = np.random.default_rng(1)
    with torch.no_grad():
        for p, g in zip(params, grads, strict=True):
            for _ in range(3):
                idx = tuple(int(rng.integers(s)) for s in p.shape)
                h = 1e-6
                old = p[idx].item()
                p[idx] = old + h
                up = float(sum(cell_losses(net, batch, weights=(0, 1, 0), rate=mode).values()))
                p[idx] = old - h
                down = float(sum(cell_losses(net, batch, weights=(0, 1, 0), rate=mode).values()))
                p[idx] = old
                fd = (up - down) / (2 * h)
                assert abs(fd - g[idx].item()) <= 1e-6 * max(1.0, abs(fd)), (idx, fd, g[idx])


@pytest.mark.parametrize("mode", ["jvp", "tangent"])
@pytest.mark.parametrize("sincos", [False, True])
def test_jvp_equals_explicit_jacobian_and_same_gradients(sincos, mode):
    ts, spec, net = small_net(sincos=sincos, layers=(10, 8), angle_layers=(9,))
    batch = make_targets(ts, spec, rate_gain=1.0, dtype=torch.float64).rows(slice(0, 12))
    _, r_jvp = net.value_and_rate(batch.theta, batch.dtheta, mode=mode)
    r_exp = net.explicit_rate(batch.theta, batch.dtheta)
    for a, b in zip(r_jvp, r_exp, strict=True):
        rel = (a - b).norm() / b.norm()
        assert rel <= 1e-8
    params = list(net.parameters())
    w = (0.1, 1.0, 1e-2)
    g_jvp = torch.autograd.grad(sum(cell_losses(net, batch, weights=w, rate=mode).values()), params)
    g_exp = torch.autograd.grad(
        sum(cell_losses(net, batch, weights=w, rate="explicit").values()), params
    )
    for a, b in zip(g_jvp, g_exp, strict=True):
        assert (a - b).norm() <= 1e-8 * max(b.norm(), 1e-30)


def test_each_cell_loss_only_moves_its_own_cell():
    ts, spec, net = small_net(sincos=True)
    batch = make_targets(ts, spec, rate_gain=1.0, dtype=torch.float64)
    losses = cell_losses(net, batch, weights=(0.1, 1.0, 1e-2))
    cell = net.cell_groups[0]  # one stack of all four cells
    grads = torch.autograd.grad(losses["pitch"], list(cell.parameters()))
    for g in grads:
        assert torch.count_nonzero(g[2]) > 0  # pitch is copy 2
        assert torch.count_nonzero(g[[0, 1, 3]]) == 0


# -- numpy model: pose and Jacobian ----------------------------------------------------------
@pytest.mark.parametrize(
    "sincos,layers,angle_layers,activation",
    [(True, (16, 12), None, "silu"), (False, (14, 10, 6), (12,), "sigmoid")],
)
def test_numpy_model_matches_torch(sincos, layers, angle_layers, activation):
    model, net = random_model(
        sincos=sincos, layers=layers, angle_layers=angle_layers, activation=activation
    )
    theta = np.random.default_rng(2).uniform(-2, 2, (9, 7))
    outs = net(torch.as_tensor(theta))
    pose = model.pose(theta)
    s = model.sincos(theta)
    spec = model.spec
    for g, names in enumerate(net.group_names):
        for i, name in enumerate(names):
            y = outs[g][i].detach().numpy()
            if name == "position":
                p = y[:, :3] * np.asarray(spec.position_scale) + np.asarray(spec.position_offset)
                np.testing.assert_allclose(pose[:, :3], p, rtol=0, atol=1e-12)
            else:
                j = ["roll", "pitch", "yaw"].index(name)
                np.testing.assert_allclose(s[:, j], y[:, :2], rtol=0, atol=1e-12)


@pytest.mark.parametrize("sincos", [False, True])
def test_pose_jacobian_matches_finite_differences(sincos):
    model, _ = random_model(sincos=sincos, angle_layers=(11, 7))
    rng = np.random.default_rng(3)
    for theta in rng.uniform(-2.5, 2.5, (5, 7)):
        pose, J = model.pose_and_jacobian(theta)
        np.testing.assert_allclose(J, fd_pose_jacobian(model, theta), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(pose, model.pose(theta), rtol=0, atol=1e-13)
    # Batched call agrees with single calls.
    th = rng.uniform(-2, 2, (4, 7))
    P, JJ = model.pose_and_jacobian(th)
    for k in range(4):
        p1, j1 = model.pose_and_jacobian(th[k])
        np.testing.assert_allclose(P[k], p1, atol=1e-14)
        np.testing.assert_allclose(JJ[k], j1, atol=1e-13)


def test_pose_jacobian_near_pi():
    """Angles near ±π: atan2 wraps, the Jacobian (eq. 9) must not."""
    model, _ = random_model(sincos=True)
    rng = np.random.default_rng(4)
    theta = rng.uniform(-1, 1, 7)
    # Rotate the yaw cell's (s, c) outputs so that yaw(θ) = π − 1e-4 exactly at θ:
    # [s', c'] = [s cos ρ + c sin ρ, c cos ρ − s sin ρ].
    s, c = model.sincos(theta)[0, 2]
    rot = (np.pi - 1e-4) - np.arctan2(s, c)
    M = np.array([[np.cos(rot), np.sin(rot)], [-np.sin(rot), np.cos(rot)]])
    (key,) = model.layers
    layers = {key: [(w.copy(), b.copy()) for w, b in model.layers[key]]}
    w, b = layers[key][-1]
    w[3, :2] = M @ w[3, :2]  # yaw is copy 3 of the single stack
    b[3, :2] = M @ b[3, :2]
    model = LearnedPoseModel(
        model.spec, layers, robot_identity=IIWA_IDENTITY, training_range=model.training_range
    )
    pose, J = model.pose_and_jacobian(theta)
    assert abs(abs(pose[5]) - np.pi) < 1e-3
    Jfd = fd_pose_jacobian(model, theta, h=1e-5)
    np.testing.assert_allclose(J, Jfd, rtol=1e-5, atol=1e-6)
    # Points on both sides of the cut give finite, continuous derivatives.
    step = J[5] / np.linalg.norm(J[5]) ** 2 * 2e-4  # moves yaw by +2e-4: across π
    p2, J2 = model.pose_and_jacobian(theta + step)
    assert p2[5] < 0  # wrapped
    np.testing.assert_allclose(J2, J, rtol=1e-2, atol=1e-3)


def test_bad_theta_shape():
    model, _ = random_model()
    with pytest.raises(InputError):
        model.pose(np.zeros(6))
    with pytest.raises(InputError):
        model.pose_and_jacobian(np.zeros((3, 8)))


# -- save / load -----------------------------------------------------------------------------
def _meta():
    return {"method": "augnet", "seed": 0, "dataset_checksum": "sha256:test", "metrics": {}}


def test_save_load_bit_identical(tmp_path):
    model, _ = random_model(angle_layers=(9, 5))
    save_model(tmp_path / "m", model, meta=_meta())
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["model.json", "model.safetensors"]
    loaded = load_model(tmp_path / "m")
    theta = np.random.default_rng(5).uniform(-2, 2, (20, 7))
    p0, J0 = model.pose_and_jacobian(theta)
    p1, J1 = loaded.pose_and_jacobian(theta)
    assert np.array_equal(p0, p1) and np.array_equal(J0, J1)
    assert loaded.robot_identity == model.robot_identity
    assert all(
        np.array_equal(a, b)
        for a, b in zip(loaded.training_range, model.training_range, strict=True)
    )
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    for key in (
        "architecture",
        "normalization",
        "robot_identity",
        "training_range",
        "dataset_checksum",
        "settings",
        "metrics",
        "software_version",
        "weights_sha256",
    ):
        assert key in doc, key
    assert set(doc["training_range"]) == {"lower", "upper"}


def test_tampering_refused(tmp_path):
    model, _ = random_model()
    folder = tmp_path / "m"
    save_model(folder, model, meta=_meta())
    original = (folder / "model.json").read_text()
    weights = (folder / "model.safetensors").read_bytes()

    # Metadata edited (a normalisation constant).
    doc = json.loads(original)
    doc["normalization"]["position_scale"][0] *= 1.01
    (folder / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ModelError):
        load_model(folder)
    # Metadata edited (robot name) and the weights hash left alone.
    doc = json.loads(original)
    doc["robot_identity"]["name"] = "other"
    (folder / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ModelError):
        load_model(folder)
    (folder / "model.json").write_text(original)
    load_model(folder)  # restored: fine

    # One byte of the weights flipped.
    flipped = bytearray(weights)
    flipped[-3] ^= 0x01
    (folder / "model.safetensors").write_bytes(bytes(flipped))
    with pytest.raises(ModelError):
        load_model(folder)
    # Truncated weights.
    (folder / "model.safetensors").write_bytes(weights[:100])
    with pytest.raises(ModelError):
        load_model(folder)
    (folder / "model.safetensors").write_bytes(weights)
    # Not JSON.
    (folder / "model.json").write_text("{not json")
    with pytest.raises(ModelError):
        load_model(folder)
    (folder / "model.json").write_text(original)
    # Wrong robot expected.
    with pytest.raises(ModelError):
        load_model(folder, robot_identity={**IIWA_IDENTITY, "limits_hash": "ffff"})
    load_model(folder, robot_identity=IIWA_IDENTITY)
    # Missing folder.
    with pytest.raises(ModelError):
        load_model(tmp_path / "nope")


def test_targets_shapes():
    ts, spec, _ = small_net(sincos=True)
    t = make_targets(ts, spec, rate_gain=1.0)
    assert isinstance(t, Targets)
    assert t.y[0].shape == (4, len(ts), 3)
    # Same-instant pairing: the synthetic rates satisfy Δy = J·Δθ exactly.
    arm = DHArm()
    _, J = arm.pose_and_jacobian(ts.theta)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", J[:, :3], ts.dtheta), ts.dposition)
    assert rpy_from_matrix(arm.fk(ts.theta)[1]).shape == (len(ts), 3)
