"""ChainNet / ChainPoseModel / chain fit: rate gradients, forward mode vs explicit, pose
Jacobian, save/load, a real learning run, model hints and the new settings (issue 4).

The analytic arm (``DHArm``) and its data come from ``test_model``.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from dh_arm import (
    IIWA_IDENTITY,
    DHArm,
    dh_chain_model,
    dh_training_set,
    fd_pose_jacobian,
)

from kinlearn.data.training_set import pitch_rate_mask
from kinlearn.errors import ConfigError, InputError, ModelError
from kinlearn.geometry.rotations import matrix_from_rpy, rpy_from_matrix
from kinlearn.hal.config import validate_model
from kinlearn.hal.registry import load_robot_config
from kinlearn.model.chain.evaluator import ChainPoseModel
from kinlearn.model.chain.net import ChainNet, ChainSpec
from kinlearn.model.chain.objective import (
    ChainTargets,
    chain_loss,
    make_chain_spec,
    rotation_targets,
)
from kinlearn.model.folder import load_model, save_model
from kinlearn.train.evaluate import evaluate
from kinlearn.train.fitting import fit, model_hints
from kinlearn.train.settings import TrainSettings, preset, with_overrides

torch.set_num_threads(1)

N_IN = 7
# Two controls that are not revolute (their range is mapped onto [-pi/2, pi/2]).
MIXED = (True, False, True, True, False, True, True)
# Cores -> controls with repeats and a swap (every control at least once).
SLOTS = (1, 0, 1, 2, 4, 3, 4, 5, 6, 5)
CASES = [(1, (True,) * N_IN, ()), (2, MIXED, ()), (2, MIXED, SLOTS)]
CASE_IDS = ["revolute", "mixed", "mixed, repeated slots"]


# -- helpers -----------------------------------------------------------------------------
def _targets(*, harmonics=2, rank=5, columns=3, pitch_limit=None, seed=0, order=None):
    """A small float64 net and its targets on a synthetic arm with two non-revolute controls."""
    ts = dh_training_set(motions=2, samples=30, seed=seed)
    ts = dataclasses.replace(ts, revolute=MIXED)
    settings = TrainSettings(
        architecture="chain",
        chain_rank=rank,
        chain_columns=columns,
        chain_harmonics=harmonics,
        chain_order=None if order is None else tuple(ts.control_names[i] for i in order),
    )
    spec = make_chain_spec(ts, settings)
    net = ChainNet(spec, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    data = ChainTargets.of(
        ts, spec, rate_gain=1.0, rate_pitch_limit_deg=pitch_limit, dtype=torch.float64
    )
    return ts, spec, net, data


def _batch(data, rows=None):
    return data.rows(slice(None) if rows is None else slice(0, rows))


def _spec(*, harmonics=2, rank=5, columns=3, revolute=MIXED, slots=()):
    off = tuple(0.0 if r else 0.3 * (i - 2) for i, r in enumerate(revolute))
    scale = tuple(1.0 if r else 0.4 + 0.1 * i for i, r in enumerate(revolute))
    return ChainSpec(
        n_inputs=len(revolute),
        revolute=revolute,
        rank=rank,
        columns=columns,
        harmonics=harmonics,
        input_offset=off,
        input_scale=scale,
        position_offset=(0.1, -0.2, 0.9),
        position_scale=(0.4, 0.5, 0.3),
        slots=slots,
    )


def _numpy_model(net: ChainNet) -> ChainPoseModel:
    tensors = {k: v.detach().numpy().copy() for k, v in net.tensors().items()}
    n = net.spec.n_inputs
    return ChainPoseModel(
        net.spec,
        tensors,
        robot_identity=IIWA_IDENTITY,
        training_range=(np.full(n, -2.0), np.full(n, 2.0)),
        meta={"method": "augnet"},
    )


def _random_model(*, seed=0, **kw) -> tuple[ChainPoseModel, ChainNet]:
    spec = _spec(**kw)
    net = ChainNet(spec, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    return _numpy_model(net), net


def _with_rotated_readout(model: ChainPoseModel, *, A=None, B=None) -> ChainPoseModel:
    """The same chain with its raw rotation output replaced by ``A R B`` (exactly)."""
    A = np.eye(3) if A is None else A
    B = np.eye(3) if B is None else B
    t = {k: v.copy() for k, v in model.tensors.items()}
    W3 = t["chain.W"][3:].reshape(3, 3, -1)
    t["chain.W"][3:] = np.einsum("ij,jkm,kl->ilm", A, W3, B).reshape(9, -1)
    t["chain.b"][3:] = (A @ t["chain.b"][3:].reshape(3, 3) @ B).reshape(9)
    return ChainPoseModel(
        model.spec, t, robot_identity=IIWA_IDENTITY, training_range=model.training_range
    )


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# -- the rate term trains the weights ------------------------------------------------------
@pytest.mark.parametrize("mode", ["tangent", "jvp"])
def test_rate_term_gradient_nonzero_and_matches_finite_differences(mode):
    _, _, net, data = _targets()
    batch = _batch(data)
    w = (0.0, 1.0, 0.0)  # the rate term alone

    def loss():
        return chain_loss(net, batch, weights=w, rate=mode)

    params = {"G": net.G, "V": net.V, "W": net.W, "b": net.b}
    grads = dict(zip(params, torch.autograd.grad(loss(), list(params.values())), strict=True))
    for name in ("G", "V", "W"):
        assert torch.count_nonzero(grads[name]) > 0, f"{name} got no gradient from the rate term"
    # Every harmonic's core gets one (including the constant term, through the product).
    assert all(torch.count_nonzero(grads["G"][:, f]) > 0 for f in range(net.G.shape[1]))
    # J·Δθ does not depend on the output bias.
    assert torch.count_nonzero(grads["b"]) == 0
    rng = np.random.default_rng(1)
    h = 1e-6
    with torch.no_grad():
        for name in ("G", "V", "W"):
            p, g = params[name], grads[name]
            for _ in range(4):
                idx = tuple(int(rng.integers(s)) for s in p.shape)
                old = p[idx].item()
                p[idx] = old + h
                up = float(loss())
                p[idx] = old - h
                down = float(loss())
                p[idx] = old
                fd = (up - down) / (2 * h)
                assert abs(fd - g[idx].item()) <= 1e-6 * max(1.0, abs(fd)), (name, idx, fd, g[idx])


@pytest.mark.parametrize("order", [None, SLOTS], ids=["in order", "repeated slots"])
def test_rate_mode_equals_explicit_and_same_gradients(order):
    _, spec, net, data = _targets(order=order)
    assert spec.core_controls == (tuple(range(N_IN)) if order is None else SLOTS)
    batch = _batch(data, rows=12)
    theta, dtheta = batch.theta, batch.dtheta
    y_t, r_t = net.value_and_rate(theta, dtheta, mode="tangent")
    y_j, r_j = net.value_and_rate(theta, dtheta, mode="jvp")
    r_e = net.explicit_rate(theta, dtheta)
    y_f = net(theta)
    assert r_e.norm() > 0
    for r in (r_t, r_j):
        assert (r - r_e).norm() <= 1e-8 * r_e.norm()
    for v in (y_t, y_j):
        assert (v - y_f).norm() <= 1e-12 * y_f.norm()
    params = list(net.parameters())
    w = (0.1, 1.0, 1e-2)
    g = {
        mode: torch.autograd.grad(chain_loss(net, batch, weights=w, rate=mode), params)
        for mode in ("tangent", "jvp", "explicit")
    }
    for mode in ("tangent", "jvp"):
        for a, b in zip(g[mode], g["explicit"], strict=True):
            assert (a - b).norm() <= 1e-8 * max(b.norm(), 1e-30)
    # ...and the rate term changes them (it is not dropped along the way).
    g_none = torch.autograd.grad(chain_loss(net, batch, weights=w, rate="none"), params)
    assert max((a - b).norm() for a, b in zip(g["tangent"], g_none, strict=True)) > 1e-3
    with pytest.raises(ValueError):
        net.value_and_rate(theta, dtheta, mode="reverse")


def test_chain_targets_rotation_rates_and_pitch_mask():
    ts, spec, _, data = _targets(pitch_limit=30.0)
    R, dR = rotation_targets(ts.rpy, ts.drpy)
    np.testing.assert_allclose(R.reshape(-1, 3, 3), matrix_from_rpy(ts.rpy), atol=1e-15)
    # ΔR against the arm itself along the same-instant Δθ.
    arm, e = DHArm(), 1e-5
    dR_true = (arm.fk(ts.theta + e * ts.dtheta)[1] - arm.fk(ts.theta - e * ts.dtheta)[1]) / (2 * e)
    np.testing.assert_allclose(dR.reshape(-1, 3, 3), dR_true, atol=1e-8)
    np.testing.assert_allclose(data.y[:, 3:].numpy(), R)
    P = data.y[:, :3].numpy() * np.asarray(spec.position_scale) + np.asarray(spec.position_offset)
    np.testing.assert_allclose(P, ts.position, atol=1e-12)
    # Rows beyond the pitch limit lose the rotation rate only.
    keep = pitch_rate_mask(ts, 30.0)
    assert 0 < np.sum(~keep) < len(ts)
    mask = data.rate_mask.numpy()
    assert np.all(mask[:, :3] == 1.0)
    assert np.array_equal(mask[:, 3:], np.repeat(keep[:, None], 9, 1).astype(float))


# -- the numpy model -----------------------------------------------------------------------
@pytest.mark.parametrize("harmonics,revolute,slots", CASES, ids=CASE_IDS)
def test_numpy_model_matches_torch(harmonics, revolute, slots):
    model, net = _random_model(harmonics=harmonics, revolute=revolute, slots=slots)
    theta = np.random.default_rng(2).uniform(-2.5, 2.5, (9, N_IN))
    th = torch.as_tensor(theta)
    y = net(th).detach().numpy()
    spec = net.spec
    P = y[:, :3] * np.asarray(spec.position_scale) + np.asarray(spec.position_offset)
    scale = max(1.0, np.abs(y).max())
    np.testing.assert_allclose(model.pose(theta)[:, :3], P, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(
        model.rotation(theta), y[:, 3:].reshape(-1, 3, 3), rtol=0, atol=1e-12 * scale
    )
    # The raw Jacobian ∂y/∂θ against torch's, de-normalised the same way.
    _, dy = model.raw(theta, jacobian=True)
    Jt = torch.func.vmap(torch.func.jacrev(lambda t: net(t[None])[0]))(th).detach().numpy()
    Jt[:, :3] *= np.asarray(spec.position_scale)[:, None]
    np.testing.assert_allclose(dy, Jt, rtol=0, atol=1e-12 * max(1.0, np.abs(Jt).max()))


@pytest.mark.parametrize("harmonics,revolute,slots", CASES, ids=CASE_IDS)
def test_pose_jacobian_matches_finite_differences(harmonics, revolute, slots):
    model, _ = _random_model(harmonics=harmonics, revolute=revolute, slots=slots, seed=3)
    rng = np.random.default_rng(3)
    thetas = rng.uniform(-2.5, 2.5, (4, N_IN))
    # Controls at ±π (a full turn of a revolute joint, a large value for the others).
    thetas[2] = np.pi - 1e-3 * rng.uniform(size=N_IN)
    thetas[3] = -np.pi + 1e-3 * rng.uniform(size=N_IN)
    P, JJ = model.pose_and_jacobian(thetas)  # batched (prefix/suffix) path
    for k, theta in enumerate(thetas):
        pose, J = model.pose_and_jacobian(theta)  # single (forward-mode) path
        np.testing.assert_allclose(pose, model.pose(theta), rtol=0, atol=1e-12)
        Jfd = fd_pose_jacobian(model, theta)
        np.testing.assert_allclose(J, Jfd, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(JJ[k], Jfd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("which", ["roll", "yaw"])
def test_pose_jacobian_near_pi_output(which):
    """Roll or yaw of the model at π − 1e-4: atan2 wraps, the Jacobian must not."""
    base, _ = _random_model(seed=4)
    theta = np.random.default_rng(4).uniform(-1, 1, N_IN)
    roll, _, yaw = base.pose(theta)[3:]
    # Rz(ρ) R shifts atan2(R21, R11) by ρ, R Rx(ρ) shifts atan2(R32, R33) by ρ, exactly.
    if which == "yaw":
        model, k = _with_rotated_readout(base, A=_rz(np.pi - 1e-4 - yaw)), 5
    else:
        model, k = _with_rotated_readout(base, B=_rx(np.pi - 1e-4 - roll)), 3
    pose, J = model.pose_and_jacobian(theta)
    assert abs(pose[k] - (np.pi - 1e-4)) < 1e-9
    np.testing.assert_allclose(J, fd_pose_jacobian(model, theta, h=1e-5), rtol=1e-5, atol=1e-6)
    step = J[k] / np.linalg.norm(J[k]) ** 2 * 2e-4  # moves the angle by +2e-4: across π
    p2, J2 = model.pose_and_jacobian(theta + step)
    assert p2[k] < 0  # wrapped
    np.testing.assert_allclose(J2, J, rtol=1e-2, atol=1e-3)
    # The batched path wraps the same way.
    P, JJ = model.pose_and_jacobian(np.stack([theta, theta + step]))
    np.testing.assert_allclose(P, [pose, p2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(JJ, [J, J2], rtol=0, atol=1e-10)


@pytest.mark.parametrize("harmonics,revolute,slots", CASES, ids=CASE_IDS)
def test_single_sample_path_equals_batched(harmonics, revolute, slots):
    model, _ = _random_model(harmonics=harmonics, revolute=revolute, slots=slots, seed=5)
    th = np.random.default_rng(5).uniform(-3, 3, (6, N_IN))
    P, JJ = model.pose_and_jacobian(th)
    for k in range(len(th)):
        p1, j1 = model.pose_and_jacobian(th[k])  # forward-mode single path
        scale = max(1.0, np.abs(JJ[k]).max())
        np.testing.assert_allclose(p1, P[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(j1, JJ[k], rtol=0, atol=1e-12 * scale)
        p2, j2 = model.pose_and_jacobian(list(th[k]))  # not an array: batched path, one row
        assert p2.shape == (6,) and j2.shape == (6, N_IN)
        np.testing.assert_allclose(p2, p1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(j2, j1, rtol=0, atol=1e-12 * scale)
    with pytest.raises(InputError):
        model.pose(np.zeros(N_IN - 1))
    with pytest.raises(InputError):
        model.pose_and_jacobian(np.zeros((3, N_IN + 1)))


def test_exact_dh_chain_gives_the_arm_pose_rpy_and_jacobian():
    """A chain with the arm's own DH cores is the arm: its raw R is a proper rotation, so
    the model's ZYX angles must equal rpy_from_matrix, and its Jacobian the arm's."""
    model, arm = dh_chain_model(), DHArm()
    rng = np.random.default_rng(6)
    theta = rng.uniform(-3, 3, (20, N_IN))
    P_true, R_true = arm.fk(theta)
    R = model.rotation(theta)
    np.testing.assert_allclose(R, R_true, rtol=0, atol=1e-13)
    pose, J = model.pose_and_jacobian(theta)
    np.testing.assert_allclose(pose[:, :3], P_true, rtol=0, atol=1e-13)
    np.testing.assert_allclose(pose[:, 3:], rpy_from_matrix(R), rtol=0, atol=1e-12)
    gpose, gJ = arm.pose_and_jacobian(theta)
    np.testing.assert_allclose(pose, gpose, rtol=0, atol=1e-12)
    np.testing.assert_allclose(J, gJ, rtol=0, atol=1e-10)
    for k in range(3):
        p1, j1 = model.pose_and_jacobian(theta[k])
        np.testing.assert_allclose(p1, gpose[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(j1, gJ[k], rtol=0, atol=1e-10)
    # The torch net with the same tensors gives the same normalised outputs.
    net = ChainNet(model.spec, dtype=torch.float64)
    with torch.no_grad():
        for name, p in net.tensors().items():
            p.copy_(torch.as_tensor(model.tensors[name]))
        y = net(torch.as_tensor(theta)).numpy()
    s, mu = np.asarray(model.spec.position_scale), np.asarray(model.spec.position_offset)
    np.testing.assert_allclose(y[:, :3] * s + mu, P_true, rtol=0, atol=1e-13)
    np.testing.assert_allclose(y[:, 3:].reshape(-1, 3, 3), R_true, rtol=0, atol=1e-13)


def test_repeated_slots_make_a_constant_curvature_rotation_exact():
    """The soft robot's rotation, ``Π_k Rz(ψ_k) Ry(ρ_k) Rz(−ψ_k)``, is a chain of rank 3
    with first harmonics once ψ drives two cores (``ψ, ρ, ψ``): the model's ZYX angles equal
    the simulator's."""
    from kinlearn.hal.registry import open_robot

    with open_robot("soft3cc") as h:
        gt = h.robot.ground_truth()
    # Rot(a) = G0 + cos a G1 + sin a G2 about z (sign −1: Rz(−a)) and about y.
    rz = [np.diag([0.0, 0.0, 1.0]), np.diag([1.0, 1.0, 0.0])]
    Sz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    ry = [np.diag([0.0, 1.0, 0.0]), np.diag([1.0, 0.0, 1.0])]
    Sy = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    slots, cores = [], []
    for seg in range(3):  # controls rho_k = 2k, psi_k = 2k + 1
        rho, psi = 2 * seg, 2 * seg + 1
        slots += [psi, rho, psi]
        cores += [np.stack([*rz, Sz]), np.stack([*ry, Sy]), np.stack([*rz, -Sz])]
    spec = ChainSpec(n_inputs=6, revolute=(True,) * 6, rank=3, columns=3, slots=tuple(slots))
    W = np.zeros((12, 9))
    W[3:] = np.eye(9)  # y[3:] = vec(H) = R (row-major), no position
    tensors = {"chain.G": np.stack(cores), "chain.V": np.eye(3), "chain.W": W,
               "chain.b": np.zeros(12)}  # fmt: skip
    model = ChainPoseModel(
        spec, tensors, robot_identity=gt.robot_identity,
        training_range=(np.full(6, -1.6), np.full(6, 1.6)),
    )  # fmt: skip
    theta = np.random.default_rng(9).uniform(-1.5, 1.5, (25, 6))
    R_true = matrix_from_rpy(gt.pose(theta)[:, 3:])
    np.testing.assert_allclose(model.rotation(theta), R_true, rtol=0, atol=1e-12)
    pose, J = model.pose_and_jacobian(theta)
    _, J_true = gt.pose_and_jacobian(theta)
    np.testing.assert_allclose(J[:, 3:], J_true[:, 3:], rtol=0, atol=1e-9)
    p1, j1 = model.pose_and_jacobian(theta[0])  # the single-sample path sums the slots too
    np.testing.assert_allclose(j1[3:], J_true[0, 3:], rtol=0, atol=1e-9)


# -- save / load -----------------------------------------------------------------------------
def _meta():
    return {"method": "augnet", "seed": 0, "dataset_checksum": "sha256:test", "metrics": {}}


@pytest.mark.parametrize("slots", [(), SLOTS], ids=["in order", "repeated slots"])
def test_save_load_bit_identical(tmp_path, slots):
    model, _ = _random_model(seed=7, slots=slots)
    save_model(tmp_path / "m", model, meta=_meta())
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    assert doc["architecture"]["kind"] == "chain"
    assert doc["architecture"]["rank"] == 5 and doc["architecture"]["harmonics"] == 2
    assert doc["architecture"]["slots"] == list(slots)
    assert doc["normalization"]["input_scale"] == list(model.spec.input_scale)
    loaded = load_model(tmp_path / "m")
    assert isinstance(loaded, ChainPoseModel) and loaded.spec == model.spec
    theta = np.random.default_rng(8).uniform(-2, 2, (20, N_IN))
    p0, J0 = model.pose_and_jacobian(theta)
    p1, J1 = loaded.pose_and_jacobian(theta)
    assert np.array_equal(p0, p1) and np.array_equal(J0, J1)
    a, b = model.pose_and_jacobian(theta[0]), loaded.pose_and_jacobian(theta[0])
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert loaded.robot_identity == model.robot_identity
    assert all(
        np.array_equal(x, y)
        for x, y in zip(loaded.training_range, model.training_range, strict=True)
    )


def test_tampering_refused(tmp_path):
    model, _ = _random_model(seed=9)
    folder = tmp_path / "m"
    save_model(folder, model, meta=_meta())
    original = (folder / "model.json").read_text()
    weights = (folder / "model.safetensors").read_bytes()
    load_model(folder)

    def edited(change):
        doc = json.loads(original)
        change(doc)
        (folder / "model.json").write_text(json.dumps(doc))
        with pytest.raises(ModelError):
            load_model(folder)

    edited(lambda d: d["architecture"].update(rank=6))
    edited(lambda d: d["architecture"].update(harmonics=1))
    edited(lambda d: d["normalization"]["input_scale"].__setitem__(1, 0.9))
    edited(lambda d: d["normalization"]["position_offset"].__setitem__(2, 1.0))
    edited(lambda d: d["robot_identity"].update(name="other"))
    edited(lambda d: d["architecture"].update(kind="cells"))
    (folder / "model.json").write_text(original)
    load_model(folder)  # restored: fine

    for pos in (-3, len(weights) // 2):  # a weight byte, a byte further up
        flipped = bytearray(weights)
        flipped[pos] ^= 0x01
        (folder / "model.safetensors").write_bytes(bytes(flipped))
        with pytest.raises(ModelError):
            load_model(folder)
    (folder / "model.safetensors").write_bytes(weights[:100])
    with pytest.raises(ModelError):
        load_model(folder)
    (folder / "model.safetensors").write_bytes(weights)
    load_model(folder)
    with pytest.raises(ModelError):
        load_model(folder, robot_identity={**IIWA_IDENTITY, "limits_hash": "ffff"})
    load_model(folder, robot_identity=IIWA_IDENTITY)


@pytest.mark.parametrize("change", ["wider V", "extra tensor", "missing tensor", "nan"])
def test_weights_that_do_not_fit_the_spec_are_refused(tmp_path, change):
    """A self-consistent folder (hashes right) whose tensors do not fit its architecture."""
    model, _ = _random_model(seed=10)
    t = model.tensors
    if change == "wider V":  # V and W for 4 columns under a 3-column spec
        t["chain.V"] = np.concatenate([t["chain.V"], t["chain.V"][:, :1]], 1)
        t["chain.W"] = np.concatenate([t["chain.W"], t["chain.W"][:, :5]], 1)
    elif change == "extra tensor":
        t["chain.extra"] = np.zeros(3)
    elif change == "missing tensor":
        del t["chain.b"]
    else:
        t["chain.V"][0, 0] = np.nan
    save_model(tmp_path / "m", model, meta=_meta())
    with pytest.raises(ModelError, match="non-finite" if change == "nan" else "do not fit"):
        load_model(tmp_path / "m")


# -- a real learning run ---------------------------------------------------------------------
def test_small_default_fit_learns_against_ground_truth(tmp_path):
    """The default preset (the chain, rank 4) on 16 motions × 50 samples, held-out whole
    motions, against the exact arm. 570 training rows, 2,000 short epochs (about 25 s on 1
    thread): rank 4 learns slowly from so little data (600 epochs: 13-20 mm, 6-8°, where
    rank 16 had 6-9 mm), although on the iiwa14's 13,290 samples it reaches 0.03 mm where
    rank 16 stays at 0.3 mm (kinlearn.train.settings).

    Measured here (fit seeds 0, 1): median tip error 9.3, 10.8 mm, orientation 4.6°, 4.8°,
    position Jacobian 7.2 %, 9.7 % off; after 1 epoch: 202 mm, 47°, 98 %. Bounds (those of
    the rank-16 preset before, about 2x margin): 30 mm, 10°, 25 %.
    """
    assert preset("default").architecture == "chain"
    ts = dh_training_set(motions=16, samples=50, seed=7)
    settings = with_overrides(
        preset("default"),
        {"epochs": 2000, "batch_size": 128, "eval_every": 10, "threads": 1, "ensemble_members": 1,
         "form_selection": "off"},  # the preset's own form (the selection has its own tests)
    )  # fmt: skip
    r = fit(ts, method="augnet", settings=settings, seed=0)
    assert isinstance(r.model, ChainPoseModel) and r.model.spec.rank == 4
    test = ts.subset(r.split["test"])
    assert set(test.motion).isdisjoint(ts.subset(r.split["train"]).motion)
    rep = evaluate(r.model, test, ground_truth=DHArm())
    print(rep["tip_error_mm"], rep["orientation_deg"], rep["jacobian_position_rel_error"])
    assert rep["tip_error_mm"]["median"] < 30.0
    assert rep["orientation_deg"]["median"] < 10.0
    assert rep["jacobian_position_rel_error"]["median"] < 0.25
    assert r.history[-1]["train_loss"] < r.history[0]["train_loss"] / 10
    assert r.meta["loss_weights"] == {"w1": 0.1, "w2": 1.0, "w3": 1e-2}
    # The fitted model round-trips through save/load.
    save_model(tmp_path / "fit", r.model, meta=r.meta)
    loaded = load_model(tmp_path / "fit", robot_identity=ts.robot_identity)
    p0, J0 = r.model.pose_and_jacobian(test.theta)
    p1, J1 = loaded.pose_and_jacobian(test.theta)
    assert np.array_equal(p0, p1) and np.array_equal(J0, J1)
    assert loaded.meta["settings"]["architecture"] == "chain"


# -- model hints and settings ----------------------------------------------------------------
def test_model_hints():
    assert model_hints({"robot_config": {"model_hints": {"chain_harmonics": 2}}}) == {
        "chain_harmonics": 2
    }
    assert model_hints({}) == {}
    assert model_hints({"robot_config": {}}) == {}
    with pytest.raises(ConfigError):
        model_hints({"robot_config": {"model_hints": {"chain_harmonic": 2}}})
    with pytest.raises(ConfigError):
        model_hints({"robot_config": {"model_hints": {"chain_harmonics": 0}}})
    order = {"robot_config": {"model_hints": {"chain_order": ["b", "a", "b"]}}}
    assert model_hints(order) == {"chain_order": ("b", "a", "b")}


def test_chain_order_is_checked():
    """An order that misses or invents a control is refused where it is written: the robot
    config (file and field), the training settings (``settings.chain_order``)."""
    from kinlearn.hal.config import RobotConfig

    cfg = load_robot_config("soft3cc").to_dict()
    assert cfg["model_hints"]["chain_order"][:3] == ["psi1", "rho1", "psi1"]
    for bad in (["psi1", "rho1"], [*cfg["controls"], "rho9"]):
        data = {**cfg, "model_hints": {"chain_order": bad}}
        with pytest.raises(ConfigError, match="robot.yaml.*chain_order"):
            validate_model(RobotConfig, data, file="robot.yaml")
    ts = dh_training_set(motions=1, samples=10, seed=0)
    names = ts.control_names
    spec = make_chain_spec(ts, TrainSettings(chain_order=(names[1], *names)))
    assert spec.core_controls == (1, *range(N_IN)) and spec.n_cores == N_IN + 1
    with pytest.raises(ConfigError, match="settings.chain_order"):
        make_chain_spec(ts, TrainSettings(chain_order=names[:-1]))
    s = with_overrides(preset("default"), {"chain_order": ",".join(names[::-1])})
    assert s.chain_order == names[::-1]
    assert TrainSettings.from_dict(s.to_dict()) == s
    with pytest.raises(ValueError, match="every control"):
        _spec(slots=(0, 1, 2))


def test_settings_architecture_and_chain_shape_are_checked():
    with pytest.raises(ConfigError):
        TrainSettings(architecture="bogus")
    with pytest.raises(ConfigError):
        with_overrides(preset("default"), {"architecture": "bogus"})
    for key in ("chain_rank", "chain_columns", "chain_harmonics"):
        with pytest.raises(ConfigError):
            TrainSettings(**{key: 0})
    with pytest.raises(ConfigError):
        TrainSettings(warmup=1.0)
    s = with_overrides(preset("default"), {"architecture": "cells", "chain_harmonics": "2"})
    assert s.architecture == "cells" and s.chain_harmonics == 2
    assert TrainSettings.from_dict(preset("default").to_dict()) == preset("default")


def test_lr_schedule_warmup_then_cosine():
    s = TrainSettings(lr=1e-2, lr_final=1e-4, warmup=0.1, schedule="cosine")
    total = 200
    lr = s.lr_schedule(total)
    ramp = 20
    for step in (0, 4, 9, 19):  # linear ramp up to lr
        assert lr(step) == pytest.approx(1e-2 * (step + 1) / ramp, rel=1e-12)
    for step in (20, 50, 100, 150, 199):  # then the cosine of the whole schedule
        want = 1e-4 + 0.5 * (1e-2 - 1e-4) * (1 + math.cos(math.pi * step / total))
        assert lr(step) == pytest.approx(want, rel=1e-12)
    after = [lr(k) for k in range(ramp, total)]
    assert all(a >= b for a, b in zip(after, after[1:], strict=False))
    assert lr(100) == pytest.approx(0.5 * (1e-2 + 1e-4))
    # Without warm-up: plain cosine from lr; constant: the ramp, then lr.
    plain = TrainSettings(lr=1e-2, lr_final=0.0).lr_schedule(total)
    assert plain(0) == pytest.approx(1e-2)
    const = TrainSettings(lr=1e-2, warmup=0.1, schedule="constant").lr_schedule(total)
    assert const(9) == pytest.approx(5e-3) and const(20) == const(199) == 1e-2
    assert preset("default").warmup == 0.05
