"""The Levenberg–Marquardt step rule (kinlearn.train.lm): the paper's loss as residuals, a
step rule of the one loop (checkpoints, divergence), members batched."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from dh_arm import dh_training_set

from kinlearn.errors import ConfigError, TrainingDiverged
from kinlearn.model.chain.objective import ChainObjective, chain_loss
from kinlearn.train.fitting import fit
from kinlearn.train.lm import StackedLevenbergMarquardt
from kinlearn.train.settings import preset, with_overrides

TS = dh_training_set(motions=6, samples=60, seed=4)
W = (0.1, 1.0, 1e-2)


def _chain(ts, *, seed=0, n_nets=1, limit=75.0):
    settings = with_overrides(preset("default"), {"rate_pitch_limit_deg": limit})
    obj = ChainObjective()
    spec = obj.make_spec(ts, settings)
    gens = [torch.Generator().manual_seed(seed + k) for k in range(n_nets)]
    nets = [obj.make_net(spec, generator=g) for g in gens]
    return obj, nets, obj.targets(ts, spec, settings), gens


def test_residuals_are_the_papers_loss():
    obj, (net,), data, _ = _chain(TS, limit=20.0)  # some rows drop their rotation rate
    assert 0 < float(data.rate_mask[:, 3:].mean()) < 1
    for rate in ("tangent", "none"):
        r = obj.residuals(net, data, weights=W, rate=rate)
        loss = chain_loss(net, data, weights=W, rate=rate)
        assert float((r.detach() ** 2).sum(-1).mean()) == pytest.approx(float(loss), rel=1e-5)


def _fit(**over):
    s = with_overrides(preset("default"), {"threads": 1, "eval_every": 1, "lm_rows": 40, **over})
    return fit(TS, settings=s, seed=0)


def test_lm_reaches_the_adam_result_or_better_in_the_one_loop():
    epochs = 10
    adam = _fit(optimizer="adam", epochs=epochs, ensemble_members=1)
    lm = _fit(optimizer="lm", epochs=epochs, lm_adam_epochs=2, ensemble_members=1)
    losses = [h["train_loss"] for h in lm.history]
    assert len(losses) == epochs  # one history entry per epoch (eval_every=1)
    polish = losses[2:]  # LM iterations: a step is taken only if it lowers the loss
    assert all(b <= a for a, b in zip(polish, polish[1:], strict=False))
    assert polish[-1] < 0.1 * polish[0]
    assert lm.history[-1]["train_loss"] < adam.history[-1]["train_loss"]
    # the loop's checkpoint: the kept model is the one of the best validation loss
    best = min(h["val_loss"] for h in lm.history)
    assert lm.meta["best_val_loss"] == pytest.approx(best)


def test_stacked_members_step_as_each_alone():
    parts = [TS.subset(np.flatnonzero(TS.motion != m)) for m in (0, 1)]  # members differ
    obj, nets, _, gens = _chain(TS, n_nets=2)
    datas = [obj.targets(p, nets[0].spec, preset("default")) for p in parts]
    alone = []
    for k in range(2):
        _, (net,), _, (g,) = _chain(TS, seed=k)
        one = StackedLevenbergMarquardt(
            obj, [net], weights=W, rate="tangent", hessian_rows=50, generators=[g]
        )
        for _ in range(2):
            one.step([datas[k]], [True])
        alone.append(torch.cat([p.detach().reshape(-1) for p in net.parameters()]))
    both = StackedLevenbergMarquardt(
        obj, nets, weights=W, rate="tangent", hessian_rows=50, generators=gens
    )
    first = None
    for _ in range(2):
        losses = both.step(datas, [True, True])
        first = first or losses
    for k in range(2):
        together = torch.cat([p.detach().reshape(-1) for p in nets[k].parameters()])
        torch.testing.assert_close(together, alone[k], rtol=1e-4, atol=1e-5)
    # a member that sits a step out keeps its parameters
    before = [p.detach().clone() for p in nets[1].parameters()]
    both.step(datas, [True, False])
    for p, q in zip(nets[1].parameters(), before, strict=True):
        assert torch.equal(p.detach(), q)
    assert all(math.isfinite(v) for v in first)


def test_an_ensemble_trains_with_batched_lm():
    r = _fit(optimizer="lm", epochs=6, lm_adam_epochs=1, ensemble_members=2)
    for member in (0, 1):
        h = [e["train_loss"] for e in r.history if e["member"] == member]
        assert len(h) == 6 and h[-1] < 0.5 * h[1]
        assert all(b <= a for a, b in zip(h[1:], h[2:], strict=False))


def test_lm_divergence_is_the_loops(monkeypatch):
    original = ChainObjective.residuals  # the LM phase's loss leaves the floats

    def residuals(self, *args, **kwargs):
        return original(self, *args, **kwargs) * math.nan

    monkeypatch.setattr(ChainObjective, "residuals", residuals)
    with pytest.raises(TrainingDiverged, match="training loss is nan at epoch 2"):
        _fit(optimizer="lm", lm_adam_epochs=1, epochs=3)


def test_lm_needs_a_least_squares_kind():
    s = with_overrides(
        preset("default"), {"optimizer": "lm", "architecture": "cells", "threads": 1}
    )
    with pytest.raises(ConfigError, match="optimizer: lm needs a least-squares"):
        fit(TS, settings=s, seed=0)


def test_lm_refuses_a_model_too_large_for_its_matrix():
    s = with_overrides(preset("default"), {"optimizer": "lm", "chain_rank": 16, "threads": 1})
    with pytest.raises(ConfigError, match="lm takes at most 4096 parameters"):
        fit(TS, settings=s, seed=0)


def test_auto_is_lm_for_a_small_chain_and_adam_otherwise():
    from kinlearn.train.fitting import resolve_optimizer

    auto = with_overrides(preset("default"), {"optimizer": "auto", "epochs": 1000})
    lm = resolve_optimizer(TS, auto)
    assert lm.optimizer == "lm" and lm.epochs == auto.lm_adam_epochs + auto.lm_iterations
    assert resolve_optimizer(TS, with_overrides(auto, {"epochs": 3})).epochs == 3  # a cap
    big = resolve_optimizer(TS, with_overrides(auto, {"chain_rank": 32}))  # > 4,096 parameters
    assert big.optimizer == "adam" and big.epochs == 1000
    cells = resolve_optimizer(TS, with_overrides(auto, {"architecture": "cells"}))
    assert cells.optimizer == "adam"
    # the rank-4 chain itself (form selection off: it may pick a form too big for LM)
    r = fit(TS, settings=with_overrides(auto, {"epochs": 4, "lm_adam_epochs": 1, "threads": 1,
                                              "ensemble_members": 1, "form_selection": "off"}),
            seed=0)  # fmt: skip
    assert r.settings.optimizer == "lm" and r.meta["settings"]["optimizer"] == "lm"
