"""The single-sample fast path of LearnedPoseModel equals the batched path and the torch net.

The fast path (forward mode, kinlearn.model.cells.evaluator._ForwardPath) and the batched path
(reverse mode, _Group.run) are separate implementations. Random models cover every
activation, raw and [sin, cos] inputs, one stack of four equal cells and two stacks with
different shapes and depths, and prismatic controls among the revolute ones.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kinlearn.model.cells.evaluator import LearnedPoseModel, single_blas_thread
from kinlearn.model.cells.net import AugNet, AugNetSpec

torch.set_num_threads(1)

ACTIVATIONS = ("silu", "sigmoid", "tanh", "softplus")
REVOLUTE = {
    "all": (True,) * 7,
    "mixed": (True, False, True, True, False, True, True),  # prismatic not at the end
    "tail": (True,) * 5 + (False,) * 2,
}


def make_model(*, activation, sincos, layers, angle_layers, revolute, seed=0):
    n = len(revolute)
    rng = np.random.default_rng(seed)
    spec = AugNetSpec(
        n_inputs=n,
        revolute=revolute,
        position_layers=layers,
        angle_layers=angle_layers,
        activation=activation,
        sincos_inputs=sincos,
        input_offset=tuple(rng.uniform(-0.3, 0.3, n)),
        input_scale=tuple(rng.uniform(0.5, 2.0, n)),
        position_offset=tuple(rng.uniform(-0.5, 0.5, 3)),
        position_scale=tuple(rng.uniform(0.2, 0.6, 3)),
    )
    net = AugNet(spec, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    layers_np = {
        "+".join(names): [(w.numpy(), b.numpy()) for w, b in cell.arrays()]
        for names, cell in zip(net.group_names, net.cell_groups, strict=True)
    }
    identity = {"name": "test", "controls": [f"q{i}" for i in range(n)], "limits_hash": "0"}
    model = LearnedPoseModel(
        spec, layers_np, robot_identity=identity, training_range=(-np.ones(n), np.ones(n))
    )
    return model, net


def torch_pose_and_jacobian(net, spec, theta):
    """Pose (eq. 6, angles by atan2) from the torch net and its Jacobian by autograd."""
    ps = torch.as_tensor(spec.position_scale, dtype=torch.float64)
    po = torch.as_tensor(spec.position_offset, dtype=torch.float64)

    def f(th):
        outs = net(th[None])
        parts = {}
        for g, names in enumerate(net.group_names):
            for i, name in enumerate(names):
                parts[name] = outs[g][i][0]
        p = parts["position"][:3] * ps + po
        ang = [torch.atan2(parts[a][0], parts[a][1]) for a in ("roll", "pitch", "yaw")]
        return torch.cat([p, torch.stack(ang)])

    th = torch.as_tensor(theta, dtype=torch.float64)
    pose = f(th).detach().numpy()
    J = torch.autograd.functional.jacobian(f, th).numpy()
    return pose, J


CASES = [
    # (layers, angle_layers): one stack of four cells, or two stacks of different shapes
    ((16, 12), (16, 12)),
    ((9,), (13, 6, 5)),
    ((12, 10, 8), (7, 11)),
]


@pytest.mark.parametrize("activation", ACTIVATIONS)
@pytest.mark.parametrize("sincos", [True, False])
@pytest.mark.parametrize("shapes", CASES, ids=["one-stack", "deeper-angles", "deeper-position"])
@pytest.mark.parametrize("revolute", list(REVOLUTE), ids=list(REVOLUTE))
def test_fast_single_equals_batched(activation, sincos, shapes, revolute):
    layers, angle_layers = shapes
    model, _ = make_model(
        activation=activation,
        sincos=sincos,
        layers=layers,
        angle_layers=angle_layers,
        revolute=REVOLUTE[revolute],
    )
    n = model.n_inputs
    th = np.random.default_rng(1).uniform(-3.0, 3.0, (12, n))
    P, J = model.pose_and_jacobian(th)  # batched (reverse-mode) path
    for k in range(th.shape[0]):
        p1, j1 = model.pose_and_jacobian(th[k])  # single-sample fast path
        assert p1.shape == (6,) and j1.shape == (6, n)
        np.testing.assert_allclose(p1, P[k], rtol=1e-12, atol=1e-12 * np.abs(P[k]).max())
        np.testing.assert_allclose(j1, J[k], rtol=1e-12, atol=1e-12 * np.abs(J[k]).max())


@pytest.mark.parametrize("activation", ACTIVATIONS)
@pytest.mark.parametrize("sincos,revolute", [(True, "all"), (True, "mixed"), (False, "all")])
def test_fast_single_equals_torch_autograd(activation, sincos, revolute):
    model, net = make_model(
        activation=activation,
        sincos=sincos,
        layers=(10, 8),
        angle_layers=(9, 7, 5),
        revolute=REVOLUTE[revolute],
        seed=3,
    )
    for theta in np.random.default_rng(4).uniform(-3.0, 3.0, (4, model.n_inputs)):
        p_ref, J_ref = torch_pose_and_jacobian(net, model.spec, theta)
        p, J = model.pose_and_jacobian(theta)
        np.testing.assert_allclose(p, p_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(J, J_ref, rtol=1e-10, atol=1e-11 * np.abs(J_ref).max())


def test_fast_results_are_fresh_arrays_and_inputs_untouched():
    model, _ = make_model(
        activation="silu", sincos=True, layers=(8, 8), angle_layers=(8, 8), revolute=(True,) * 7
    )
    a = np.linspace(-1, 1, 7)
    b = a[::-1].copy()
    a_copy = a.copy()
    pa, Ja = model.pose_and_jacobian(a)
    keep_p, keep_J = pa.copy(), Ja.copy()
    pb, Jb = model.pose_and_jacobian(b)
    np.testing.assert_array_equal(pa, keep_p)  # the second call did not overwrite the first
    np.testing.assert_array_equal(Ja, keep_J)
    np.testing.assert_array_equal(a, a_copy)
    assert not np.shares_memory(pa, pb) and not np.shares_memory(Ja, Jb)
    # a float32 or list input is accepted and gives the same numbers as float64
    p32, _ = model.pose_and_jacobian(a.astype(np.float32))
    np.testing.assert_allclose(p32, model.pose_and_jacobian(a.astype(np.float32).astype(float))[0])
    pl, Jl = model.pose_and_jacobian(list(a))
    np.testing.assert_allclose(pl, pa, rtol=0, atol=1e-15)
    np.testing.assert_allclose(Jl, Ja, rtol=0, atol=1e-15)


def test_single_blas_thread_gives_the_same_numbers():
    model, _ = make_model(
        activation="tanh", sincos=True, layers=(64, 64), angle_layers=(64, 64), revolute=(True,) * 7
    )
    th = np.random.default_rng(5).uniform(-2, 2, (300, 7))
    P, J = model.pose_and_jacobian(th)  # uses single_blas_thread inside
    with single_blas_thread():  # nesting is harmless
        P2, J2 = model.pose_and_jacobian(th)
    np.testing.assert_array_equal(P, P2)
    np.testing.assert_array_equal(J, J2)
