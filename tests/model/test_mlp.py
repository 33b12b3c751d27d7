"""The MLP pose model (kinlearn.model.mlp): numpy = torch, its Jacobian and rate are the
derivative, the model folder round trip."""

from __future__ import annotations

import numpy as np
import torch
from pcc_robot import pcc_training_set

from kinlearn.model.folder import load_model, save_model
from kinlearn.model.mlp.evaluator import MLPPoseModel
from kinlearn.model.mlp.net import MLPNet
from kinlearn.model.mlp.spec import MLPSpec
from kinlearn.train.fitting import fit
from kinlearn.train.settings import TrainSettings


def _spec(act="silu"):
    return MLPSpec(
        n_inputs=3,
        revolute=(True, False, False),
        layers=(16, 8),
        activation=act,
        input_offset=(0.0, 0.1, -0.2),
        input_scale=(1.0, 0.5, 2.0),
        position_offset=(0.1, 0.2, 0.3),
        position_scale=(0.5, 0.4, 0.3),
    )


def test_numpy_and_torch_agree_and_the_rates_are_derivatives():
    for act in ("silu", "tanh", "softplus"):
        spec = _spec(act)
        net = MLPNet(spec, generator=torch.Generator().manual_seed(0)).double()
        th = torch.tensor(np.random.default_rng(1).uniform(-1, 1, (5, 3)))
        dth = torch.tensor(np.random.default_rng(2).normal(0, 1e-3, (5, 3)))
        y, dy = net.value_and_rate(th, dth)
        _, dy_jvp = net.value_and_rate(th, dth, mode="jvp")
        torch.testing.assert_close(dy, dy_jvp)
        w = {k: v.detach().numpy() for k, v in net.tensors().items()}
        m = MLPPoseModel(spec, w, robot_identity={}, training_range=(-np.ones(3), np.ones(3)))
        ynp, J = m.raw(th.numpy(), jacobian=True)
        s, o = np.asarray(spec.position_scale), np.asarray(spec.position_offset)
        np.testing.assert_allclose(ynp[:, :3], y[:, :3].detach().numpy() * s + o, atol=1e-12)
        np.testing.assert_allclose(ynp[:, 3:], y[:, 3:].detach().numpy(), atol=1e-12)
        np.testing.assert_allclose(
            np.einsum("nij,nj->ni", J[:, 3:], dth.numpy()), dy[:, 3:].detach().numpy(), atol=1e-12
        )
        h = 1e-6
        x = th.numpy()[0]
        fd = np.stack(
            [(m.pose(x + h * e) - m.pose(x - h * e)) / (2 * h) for e in np.eye(3)], axis=1
        )
        np.testing.assert_allclose(m.pose_and_jacobian(x)[1], fd, rtol=1e-5, atol=1e-7)


def test_an_mlp_fit_round_trips_through_the_model_folder(tmp_path):
    ts = pcc_training_set(motions=6, samples=40)
    settings = TrainSettings(architecture="mlp", mlp_layers=(16, 16), epochs=5, threads=1)
    r = fit(ts, settings=settings, seed=0)
    save_model(tmp_path / "m", r.model, meta=r.meta)
    back = load_model(tmp_path / "m")
    assert isinstance(back, MLPPoseModel)
    np.testing.assert_allclose(back.pose(ts.theta[:5]), r.model.pose(ts.theta[:5]), atol=1e-12)
