"""The compliant-chain kind (issue 16): spec round trip, the evaluator's Jacobian, torch and
numpy agreeing, the model folder, and a synthetic compliant arm it recovers better than the
chain."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from dh_arm import IIWA_IDENTITY, DHArm, dh_chain_model, dh_training_set, fd_pose_jacobian

from kinlearn.errors import ConfigError
from kinlearn.model import kinds
from kinlearn.model.chain.objective import ChainTargets, chain_loss
from kinlearn.model.compliant.evaluator import CompliantPoseModel
from kinlearn.model.compliant.net import CompliantNet
from kinlearn.model.compliant.objective import make_compliant_spec
from kinlearn.model.compliant.spec import CompliantSpec
from kinlearn.model.folder import load_model, save_model
from kinlearn.train.fitting import fit, torch_threads
from kinlearn.train.settings import TrainSettings

N_IN = 7
RANGE = (np.full(N_IN, -3.0), np.full(N_IN, 3.0))


def _net(seed: int, *, dtype=torch.float64, revolute=(True,) * N_IN, harmonics=1):
    spec = CompliantSpec(
        n_inputs=N_IN,
        revolute=revolute,
        rank=5,
        potential_rank=4,
        potential_harmonics=harmonics,
        input_offset=(0.1,) * N_IN,
        input_scale=(1.0,) * 3 + (0.7,) * 4,
        position_offset=(0.1, -0.2, 0.5),
        position_scale=(0.3, 0.2, 0.4),
    )
    g = torch.Generator().manual_seed(seed)
    net = CompliantNet(spec, generator=g, dtype=dtype)
    with torch.no_grad():
        net.c.copy_(torch.randn(N_IN, generator=g, dtype=dtype))  # a deflection of ~1e-2
    return net


def _model(net: CompliantNet) -> CompliantPoseModel:
    weights = {k: v.detach().numpy().copy() for k, v in net.tensors().items()}
    return CompliantPoseModel(net.spec, weights, robot_identity=IIWA_IDENTITY, training_range=RANGE)


def test_spec_round_trip_and_checks():
    spec = _net(0).spec
    back = CompliantSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert back == spec and back.chain_spec().rank == 5
    shapes = spec.tensor_shapes()
    assert shapes["potential.E"] == [N_IN, 3, 4, 4] and shapes["potential.c"] == [N_IN]
    with pytest.raises(ValueError, match="kind"):
        replace(spec, kind="chain")
    with pytest.raises(ValueError, match=">= 1"):
        replace(spec, potential_rank=0)
    assert "compliant" in kinds.names()
    with pytest.raises(ConfigError, match="chain_order"):
        make_compliant_spec(
            dh_training_set(motions=2, samples=10),
            TrainSettings(
                architecture="compliant", chain_order=tuple(f"a{i + 1}" for i in range(7))
            ),
        )


@pytest.mark.parametrize("harmonics", [1, 2])
def test_evaluator_jacobian_matches_finite_differences(harmonics):
    model = _model(_net(1, harmonics=harmonics, revolute=(True,) * 5 + (False,) * 2))
    theta = np.random.default_rng(2).uniform(-2, 2, (4, N_IN))
    delta, _ = model.deflection(theta, hessian=False)
    assert 1e-4 < np.max(np.abs(delta)) < 0.5  # the deflection is really there
    pose, J = model.pose_and_jacobian(theta)
    for k in range(len(theta)):
        np.testing.assert_allclose(J[k], fd_pose_jacobian(model, theta[k]), atol=2e-7)
        p1, J1 = model.pose_and_jacobian(theta[k])  # the single-configuration path
        np.testing.assert_allclose(p1, pose[k], atol=1e-12)
        np.testing.assert_allclose(J1, J[k], atol=1e-12)


def test_torch_rate_and_value_agree_with_the_numpy_evaluator():
    net = _net(3)
    model = _model(net)
    rng = np.random.default_rng(4)
    theta = rng.uniform(-2, 2, (6, N_IN))
    dtheta = rng.normal(0, 1e-2, (6, N_IN))
    th, dth = torch.as_tensor(theta), torch.as_tensor(dtheta)
    y, jv = net.value_and_rate(th, dth)
    np.testing.assert_allclose(jv.detach(), net.explicit_rate(th, dth).detach(), atol=1e-12)
    s, o = np.asarray(net.spec.position_scale), np.asarray(net.spec.position_offset)
    pose, J = model.pose_and_jacobian(theta)
    np.testing.assert_allclose(y[:, :3].detach().numpy() * s + o, pose[:, :3], atol=1e-12)
    np.testing.assert_allclose(
        jv[:, :3].detach().numpy() * s, np.einsum("nij,nj->ni", J[:, :3], dtheta), atol=1e-12
    )
    # the rate term trains every tensor (the compliance and the potential included)
    net.zero_grad()
    chain_loss(net, _targets(net, theta, dtheta, y, jv), weights=(0.1, 1.0, 0.01)).backward()
    assert all(float(p.grad.abs().sum()) > 0 for p in net.parameters())


def _targets(net, theta, dtheta, y, jv):
    y = y.detach() + 0.01
    return ChainTargets(
        torch.as_tensor(theta), torch.as_tensor(dtheta), y, jv.detach() * 1.1, torch.ones_like(y)
    )


def test_model_folder_round_trip(tmp_path):
    model = _model(_net(5))
    meta = {"method": "augnet", "seed": 0, "dataset_checksum": "sha256:test", "metrics": {}}
    save_model(tmp_path / "m", model, meta=meta)
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    assert doc["architecture"]["kind"] == "compliant"
    back = load_model(tmp_path / "m")
    assert isinstance(back, CompliantPoseModel) and back.spec == model.spec
    theta = np.random.default_rng(6).uniform(-2, 2, (5, N_IN))
    p0, J0 = model.pose_and_jacobian(theta)
    p1, J1 = back.pose_and_jacobian(theta)
    assert np.array_equal(p0, p1) and np.array_equal(J0, J1)


# -- a synthetic compliant arm: the DH iiwa14 whose link angles sag under gravity ---------
STEPS, LR, STEPS_RATIO = 300, 3e-3, 0.7
MASS = np.array([4.0, 4.0, 3.0, 3.0, 2.0, 2.0, 1.0])  # kg at each frame's origin
STIFFNESS = np.array([3e3, 2.5e3, 1.5e3, 1.5e3, 6e2, 6e2, 3e2])  # Nm/rad (soft: cm of sag)


def _potential(arm: DHArm, q: np.ndarray) -> np.ndarray:
    _, origins, _ = arm._frames(q)
    return 9.81 * sum(m * o[:, 2] for m, o in zip(MASS, origins[1:], strict=True))


def _link_angles(arm: DHArm, q: np.ndarray) -> np.ndarray:
    """``q − K⁻¹ ∇U(q)`` (∇U by central differences)."""
    h = 1e-6
    grad = np.stack(
        [(_potential(arm, q + h * e) - _potential(arm, q - h * e)) / (2 * h) for e in np.eye(7)],
        -1,
    )
    return q - grad / STIFFNESS


def _compliant_set(*, seed: int):
    arm = DHArm()
    ts = dh_training_set(motions=4, samples=60, seed=seed)

    def pose(q):
        return arm.pose(_link_angles(arm, q))

    h = 1e-4
    p, dp = pose(ts.theta), (pose(ts.theta + h * ts.dtheta) - pose(ts.theta - h * ts.dtheta))
    dp = dp / (2 * h)
    return replace(ts, position=p[:, :3], rpy=p[:, 3:], dposition=dp[:, :3], drpy=dp[:, 3:])


def test_it_recovers_a_synthetic_compliant_arm_better_than_the_chain():
    """Both start from the exact rigid chain (the compliant model at c = 0 is it) and take the
    same Adam steps on 240 rows (8 mm of sag); held out on other motions the chain absorbs
    most of the sag but not all (1.3 mm), the compliant model more (0.7 mm measured)."""
    train, test = _compliant_set(seed=1), _compliant_set(seed=2)
    rigid = dh_chain_model()
    spec = make_compliant_spec(train, TrainSettings(architecture="compliant", chain_rank=4))
    spec = replace(
        spec,
        position_offset=rigid.spec.position_offset,
        position_scale=rigid.spec.position_scale,
    )
    errors = {}
    with torch_threads(1):
        for name in ("chain", "compliant"):
            errors[name] = _train_from_rigid(name, spec, rigid, train, test)
    sag = float(np.median(np.linalg.norm(rigid.pose(test.theta)[:, :3] - test.position, axis=1)))
    assert sag > 5e-3  # the synthetic arm sags by millimetres
    assert errors["compliant"] < STEPS_RATIO * errors["chain"], (sag, errors)


def _train_from_rigid(name, spec, rigid, train, test) -> float:
    """Held-out median tip error after ``STEPS`` full-batch Adam steps from the rigid chain
    (``chain``: the chain's tensors only, ``c`` stays 0)."""
    torch.manual_seed(0)
    net = CompliantNet(spec, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for key, value in rigid.weights().items():
            getattr(net.chain, key.split(".")[1]).copy_(torch.as_tensor(value))
    net.deflecting = name == "compliant"  # the chain: c = 0, the plain chain's steps
    params = list(net.parameters()) if name == "compliant" else list(net.chain.parameters())
    opt = torch.optim.Adam(params, lr=LR)
    rows = ChainTargets.of(train, spec, rate_gain=1.0, rate_pitch_limit_deg=75.0)
    for _ in range(STEPS):
        loss = chain_loss(net, rows, weights=(0.1, 1.0, 0.01))
        opt.zero_grad()
        loss.backward()
        opt.step()
    pose = _model(net).pose(test.theta)
    return float(np.median(np.linalg.norm(pose[:, :3] - test.position, axis=1)))


@pytest.mark.parametrize("start", [0.0, 0.99])
def test_the_one_fit_trains_it_and_switches_the_deflection_on_at_compliance_start(start):
    """Through the generic fit (registry, one loop, model folder): before ``compliance_start``
    the member trains as the plain chain (``c`` stays 0)."""
    ts = dh_training_set(motions=5, samples=30, seed=3)
    settings = TrainSettings(
        architecture="compliant",
        chain_rank=4,
        epochs=2,
        batch_size=64,
        threads=1,
        compliance_start=start,
        split="motion",
        val_split="motion",
        test_fraction=0.2,
        val_fraction=0.2,
    )
    result = fit(ts, settings=settings, seed=0)
    c = result.model.weights()["potential.c"]
    assert isinstance(result.model, CompliantPoseModel)
    assert (np.max(np.abs(c)) > 0) == (start == 0.0)


def test_a_warm_start_from_a_chain_is_that_chain():
    """``warm_start`` (a trained chain's tensors) makes the new net that chain exactly (c = 0)."""
    from kinlearn.model.chain.net import ChainNet
    from kinlearn.model.compliant.objective import CompliantObjective

    ts = dh_training_set(motions=2, samples=20, seed=4)
    objective = CompliantObjective()
    spec = objective.make_spec(ts, TrainSettings(architecture="compliant", chain_rank=4))
    chain = ChainNet(spec.chain_spec(), generator=torch.Generator().manual_seed(1))
    objective.warm_start = {k: v.detach().numpy() for k, v in chain.tensors().items()}
    net = objective.make_net(spec, generator=torch.Generator().manual_seed(2))
    th = torch.as_tensor(ts.theta, dtype=torch.float32)
    assert torch.equal(net(th), chain(th))
    objective.warm_start = {**objective.warm_start, "chain.V": np.zeros((3, 3))}
    with pytest.raises(ValueError, match="chain.V"):
        objective.make_net(spec, generator=torch.Generator().manual_seed(2))
