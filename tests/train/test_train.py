"""Training: splits, presets and overrides, bad input, and a small real learning test."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from dh_arm import DHArm, dh_training_set

from kinlearn.errors import ConfigError, DatasetError, ModelError
from kinlearn.train.evaluate import evaluate
from kinlearn.train.fitting import fit
from kinlearn.train.settings import PRESETS, TrainSettings, preset, with_overrides
from kinlearn.train.split import split_indices

torch.set_num_threads(1)


def test_default_split_is_disjoint_whole_motions():
    ts = dh_training_set(motions=10, samples=20)
    parts = split_indices(ts, preset("default"), seed=3)
    motions = {k: set(ts.motion[v]) for k, v in parts.items()}
    # DESIGN.md "Held-out": train, val, calib and test are disjoint sets of whole motions
    assert set(parts) == {"train", "val", "calib", "test"}
    for a in parts:
        for b in parts:
            if a < b:
                assert motions[a].isdisjoint(motions[b]), (a, b)
    assert [len(motions[k]) for k in ("test", "val", "calib")] == [2, 1, 1]
    assert sum(len(v) for v in parts.values()) == len(ts)
    assert all(np.isin(ts.motion[v], list(motions[k])).all() for k, v in parts.items())
    again = split_indices(ts, preset("default"), seed=3)
    assert all(np.array_equal(parts[k], again[k]) for k in parts)
    # validation rows from the training motions remain available on request
    rows = split_indices(ts, with_overrides(preset("default"), {"val_split": "samples"}), seed=3)
    assert len(parts["val"]) and set(ts.motion[rows["val"]]) <= set(ts.motion[rows["train"]])
    assert set(rows["val"]).isdisjoint(rows["train"])
    # too few motions for four parts: no calibration motions (warned), then an error
    three = split_indices(dh_training_set(motions=3, samples=20), preset("default"), seed=0)
    assert len(three["calib"]) == 0 and all(len(three[k]) for k in ("train", "val", "test"))
    with pytest.raises(DatasetError, match="at least 3"):
        split_indices(dh_training_set(motions=2, samples=20), preset("default"), seed=0)


def test_paper_split_is_random_70_30():
    ts = dh_training_set(motions=4, samples=50)
    parts = split_indices(ts, preset("paper"), seed=0)
    assert len(parts["test"]) == 60 and len(parts["train"]) == 140 and len(parts["val"]) == 0
    assert len(parts["calib"]) == 0
    assert len(set(ts.motion[parts["test"]])) > 1  # samples, not motions


def test_presets_and_overrides():
    paper = preset("paper")
    assert paper.layers_for(7) == ((100, 50, 50), (100, 50))
    assert paper.layers_for(6) == ((100, 50), (100,))
    assert paper.activation == "sigmoid" and not paper.sincos_inputs and paper.lr == 1e-3
    assert paper.epochs == 2000
    assert paper.loss_weights("augnet") == (0.1, 1.0, 1e-2)
    assert paper.loss_weights("ffnet") == (1.0, 0.0, 1e-2)
    s = with_overrides(
        PRESETS["default"], {"lr": "1e-4", "position_layers": "8,4", "sincos_inputs": "off"}
    )
    assert s.lr == 1e-4 and s.position_layers == (8, 4) and s.sincos_inputs is False
    with pytest.raises(ConfigError, match="unknown setting"):
        with_overrides(s, {"learning_rate": "1"})
    with pytest.raises(ConfigError):
        with_overrides(s, {"epochs": "many"})
    with pytest.raises(ConfigError):
        with_overrides(s, {"activation": "relu6"})
    with pytest.raises(ConfigError):
        preset("fastest")
    with pytest.raises(ConfigError):
        s.loss_weights("augnet2")
    assert TrainSettings.from_dict(s.to_dict()) == s


def test_every_numeric_setting_is_finite_and_in_its_range():
    """Issue #15 item 9: NaN, ±inf and values outside each setting's range are refused by
    name (lr=nan crashed in Adam, chain_rank=100000 tried to allocate 840 GB, w3=-1 and
    lr_final above lr were accepted); each range's ends are accepted where included."""
    import math

    from kinlearn.train.settings import MAX_LAYER_WIDTH, MAX_LAYERS, RANGES, WHOLE_NUMBERS

    base = TrainSettings(lr=1.0)  # so that lr_final may reach its upper end
    for key, (low, high, low_in, high_in) in RANGES.items():
        step = 1 if key in WHOLE_NUMBERS else 1e-9
        bad = [math.nan, math.inf, -math.inf, low - step if low_in else low]
        bad.append(high + step if high_in else high)
        for value in bad:
            with pytest.raises(ConfigError, match=rf"settings: .*\b{key}: "):
                dataclasses.replace(base, **{key: value})
        for value, included in ((low, low_in), (high, high_in)):
            if included:
                assert getattr(dataclasses.replace(base, **{key: value}), key) == value
    with pytest.raises(ConfigError, match="epochs: 2.0 is not a whole number"):
        dataclasses.replace(base, epochs=2.0)
    with pytest.raises(ConfigError, match="lr: '1' is not a number"):
        dataclasses.replace(base, lr="1")
    with pytest.raises(ConfigError, match=r"lr_final: 0.5 is above lr \(0.1\)"):
        TrainSettings(lr=0.1, lr_final=0.5)
    for layers in ((), (MAX_LAYER_WIDTH + 1,), (4,) * (MAX_LAYERS + 1), (0,)):
        with pytest.raises(ConfigError, match="position_layers: .* needs 1..8 layers"):
            TrainSettings(position_layers=layers)
    TrainSettings(position_layers=(MAX_LAYER_WIDTH,) * MAX_LAYERS)
    with pytest.raises(ConfigError, match="w1 and w2 are both 0 for ffnet"):
        TrainSettings(w1=0.0).loss_weights("ffnet")
    assert TrainSettings(w2=0.0).loss_weights("augnet") == (0.1, 0.0, 1e-2)
    # the presets are inside every range
    for name in PRESETS:
        assert TrainSettings.from_dict(PRESETS[name].to_dict()) == PRESETS[name]


def _tiny():
    # The paper's cells with the default recipe (the chain has its own tests).
    return with_overrides(
        preset("default"),
        {
            "architecture": "cells",
            "ensemble_members": 1,
            "epochs": 2,
            "position_layers": (8,),
            "angle_layers": (8,),
            "batch_size": 64,
            "threads": 1,
        },
    )


def test_bad_training_sets_are_refused():
    ts = dh_training_set(motions=3, samples=20)
    empty = ts.subset(np.array([], dtype=int))
    with pytest.raises(DatasetError, match="empty"):
        fit(empty, settings=_tiny())
    theta = ts.theta.copy()
    theta[5, 2] = np.nan
    with pytest.raises(DatasetError, match="NaN"):
        fit(dataclasses.replace(ts, theta=theta), settings=_tiny())
    with pytest.raises(DatasetError, match="shape"):
        fit(dataclasses.replace(ts, dposition=ts.dposition[:, :2]), settings=_tiny())
    with pytest.raises(DatasetError, match="motion"):
        fit(dataclasses.replace(ts, motion=np.zeros(len(ts), dtype=int)), settings=_tiny())
    with pytest.raises(ConfigError):
        fit(ts, method="svm", settings=_tiny())


def test_fit_records_method_settings_and_identity_is_checked():
    ts = dh_training_set(motions=3, samples=30)
    r = fit(ts, method="ffnet", settings=_tiny(), seed=1)
    assert r.meta["loss_weights"] == {"w1": 1.0, "w2": 0.0, "w3": 1e-2}
    assert r.meta["rate_gain"] == 1.0 and "term_magnitudes" in r.meta
    assert r.model.robot_identity == ts.robot_identity
    lo, hi = r.model.training_range
    assert np.all(lo <= hi) and lo.shape == (7,)
    other = dataclasses.replace(ts, robot_identity={**ts.robot_identity, "name": "other"})
    with pytest.raises(ModelError):
        evaluate(r.model, other)


def test_small_cells_fit_learns_against_ground_truth():
    """A real learning run of the MLP cells (default recipe, ``architecture=cells``):
    16 motions × 50 samples, held-out motions, vs the exact arm.

    Bound: median held-out tip error < 40 mm and orientation < 15° (reached here: 21 mm,
    7.3°; an untrained model is ~700 mm / ~120°), and the position Jacobian within 25 %
    of the true one (reached: 14 %). Only 800 training samples and 150 short epochs.
    """
    ts = dh_training_set(motions=16, samples=50, seed=7)
    settings = with_overrides(
        preset("default"),
        {
            "architecture": "cells",
            "ensemble_members": 1,
            "epochs": 150,
            "position_layers": (32, 32),
            "angle_layers": (32, 32),
            "batch_size": 128,
            "eval_every": 5,
            "threads": 1,
        },
    )
    r = fit(ts, method="augnet", settings=settings, seed=0)
    rep = evaluate(r.model, ts.subset(r.split["test"]), ground_truth=DHArm())
    print(rep["tip_error_mm"], rep["orientation_deg"], rep["jacobian_position_rel_error"])
    assert rep["tip_error_mm"]["median"] < 40.0
    assert rep["orientation_deg"]["median"] < 15.0
    assert rep["jacobian_position_rel_error"]["median"] < 0.25
    assert r.history[-1]["train_loss"] < r.history[0]["train_loss"] / 10


def test_pitch_limit_drops_angle_rate_terms_near_gimbal_lock():
    """Rows with |pitch| beyond the limit lose the angle cells' rate term, nothing else.

    Garbage roll/yaw/pitch increments on those rows must then not change any loss,
    while without the limit they do; the position cell and the value terms are untouched.
    """
    from kinlearn.data.training_set import pitch_rate_mask
    from kinlearn.model.cells.net import AugNet
    from kinlearn.model.cells.objective import cell_losses, make_spec, make_targets

    ts = dh_training_set(motions=2, samples=40, seed=3)
    rpy = ts.rpy.copy()
    near = np.arange(len(ts)) % 5 == 0
    rpy[near, 1] = np.deg2rad(85.0) * np.sign(rpy[near, 1] + 1e-12)
    rpy[~near, 1] = np.clip(rpy[~near, 1], -1.2, 1.2)  # below 75 degrees
    clean = dataclasses.replace(ts, rpy=rpy)
    drpy = clean.drpy.copy()
    drpy[near] = 3.0  # radians per sample, as near gimbal lock
    dirty = dataclasses.replace(clean, drpy=drpy)
    assert np.array_equal(pitch_rate_mask(clean, 75.0), ~near)
    assert pitch_rate_mask(clean, None).all()

    settings = dataclasses.replace(_tiny(), position_layers=(8,), angle_layers=(8,))
    spec = make_spec(clean, settings)
    net = AugNet(spec, generator=torch.Generator().manual_seed(0)).double()
    weights = settings.loss_weights("augnet")

    def losses(data, limit):
        t = make_targets(data, spec, rate_gain=1.0, rate_pitch_limit_deg=limit, dtype=torch.float64)
        with torch.no_grad():
            return {k: float(v) for k, v in cell_losses(net, t, weights=weights).items()}

    masked_clean, masked_dirty = losses(clean, 75.0), losses(dirty, 75.0)
    plain_clean, plain_dirty = losses(clean, None), losses(dirty, None)
    for name in ("roll", "pitch", "yaw"):
        assert masked_dirty[name] == pytest.approx(masked_clean[name], rel=1e-12)
        assert plain_dirty[name] > 10 * plain_clean[name]
    assert masked_dirty["position"] == plain_dirty["position"]
    # The default preset sets it, the paper preset keeps every row; fit records it.
    assert preset("paper").rate_pitch_limit_deg is None
    assert 75.0 <= preset("default").rate_pitch_limit_deg <= 80.0
    r = fit(dirty, settings=dataclasses.replace(settings, split="random"), seed=0)
    assert r.meta["rate_pitch_limit_deg"] == 75.0
    assert r.meta["rate_rows_dropped"]["angle_cells"] > 0
    with pytest.raises(ConfigError):
        with_overrides(settings, {"rate_pitch_limit_deg": "120"})
    assert with_overrides(settings, {"rate_pitch_limit_deg": "none"}).rate_pitch_limit_deg is None


def _uneven_training_set():
    """8 motions of unequal length, so seeds' training sets differ in size."""
    ts = dh_training_set(motions=8, samples=40, seed=5)
    keep = np.ones(len(ts), dtype=bool)
    for m, cut in enumerate((0, 7, 15, 3, 22, 11, 0, 30)):
        keep[np.flatnonzero(ts.motion == m)[:cut]] = False
    return ts.subset(np.flatnonzero(keep))


@pytest.mark.parametrize("kind", ["default", "paper"])
def test_stacked_seeds_train_exactly_like_separate_fits(kind):
    """Two seeds trained as one stack = each seed trained alone (same split, init, batches,
    schedule, checkpoints), to float tolerance. The seeds' training sets differ in size and
    in steps per epoch, so the padding and the per-seed optimiser steps are exercised."""
    from kinlearn.train.fitting import fit_seeds

    ts = _uneven_training_set()
    over = {"epochs": 3, "batch_size": 32, "threads": 1, "eval_every": 1}
    if kind == "default":  # the default recipe on the cells (the chain does not stack)
        over.update(architecture="cells", position_layers=(8, 8), angle_layers=(8, 8))
        over.update(val_split="samples")  # validation rows: the seeds' training sets differ
        over.update(ensemble_members=1)  # seeds of single models (the stack)
    else:  # two cell groups (position differs from the angle cells), random split, no val
        over.update(position_layers=(8, 6), angle_layers=(5,))
    settings = with_overrides(preset(kind), over)
    seen = []
    stacked = fit_seeds(ts, settings=settings, seeds=[0, 1], progress=lambda *a: seen.append(a[:2]))
    alone = [fit(ts, settings=settings, seed=k) for k in (0, 1)]
    n_train = [len(r.split["train"]) for r in alone]
    if kind == "default":
        assert n_train[0] != n_train[1]
        assert len({-(-n // 32) for n in n_train}) == 2  # steps per epoch differ
    assert sorted(seen) == [(k, e) for k in (0, 1) for e in (1, 2, 3)]
    theta = ts.theta[::7]
    for s, a in zip(stacked, alone, strict=True):
        assert s.seed == a.seed
        for part in ("train", "val", "test"):
            assert np.array_equal(s.split[part], a.split[part])
        assert s.model.spec == a.model.spec
        assert s.model.layers.keys() == a.model.layers.keys()
        for key in a.model.layers:
            for (ws, bs), (wa, ba) in zip(s.model.layers[key], a.model.layers[key], strict=True):
                np.testing.assert_allclose(ws, wa, rtol=0, atol=1e-6)
                np.testing.assert_allclose(bs, ba, rtol=0, atol=1e-6)
        np.testing.assert_allclose(s.model.pose(theta), a.model.pose(theta), atol=1e-4)
        assert len(s.history) == len(a.history) == 3
        for hs, ha in zip(s.history, a.history, strict=True):
            assert hs["train_loss"] == pytest.approx(ha["train_loss"], rel=1e-4)
            if "val_cells" in ha:
                for name, v in ha["val_cells"].items():
                    assert hs["val_cells"][name] == pytest.approx(v, rel=1e-4)
        assert s.meta["best_val_loss"].keys() == a.meta["best_val_loss"].keys()
        assert s.meta["stacked"]["seeds"] == [0, 1]
    # the two seeds really are different models
    key = next(iter(stacked[0].model.layers))
    assert not np.allclose(stacked[0].model.layers[key][0][0], stacked[1].model.layers[key][0][0])


def test_stack_outputs_equal_its_members_in_both_forward_modes():
    """AugNetStack on per-member inputs = each member AugNet on its own (float64), for
    the values and the rate J·Δθ by the hand-written tangent and by torch.func.jvp; the
    members have their own normalisation (different rows) and two cell groups."""
    from kinlearn.model.cells.net import AugNet, AugNetStack
    from kinlearn.model.cells.objective import make_spec

    ts = dh_training_set(motions=3, samples=20, seed=2)
    settings = with_overrides(preset("paper"), {"position_layers": (6, 5), "angle_layers": (4,)})
    nets, thetas, dthetas = [], [], []
    for k, rows in enumerate((slice(0, 30), slice(20, 60))):
        part = ts.subset(np.arange(len(ts))[rows])
        spec = dataclasses.replace(make_spec(part, settings), sincos_inputs=True)
        nets.append(AugNet(spec, generator=torch.Generator().manual_seed(k)).double())
        thetas.append(torch.as_tensor(part.theta[:25]))
        dthetas.append(torch.as_tensor(part.dtheta[:25]))
    stack = AugNetStack(nets).double()
    theta, dtheta = torch.stack(thetas), torch.stack(dthetas)
    for mode in ("tangent", "jvp"):
        values, rates = stack.value_and_rate(theta, dtheta, mode=mode)
        for s, net in enumerate(nets):
            v1, r1 = net.value_and_rate(thetas[s], dthetas[s])
            for g, names in enumerate(net.group_names):
                k = len(names)
                rows = slice(s * k, (s + 1) * k)
                torch.testing.assert_close(values[g][rows], v1[g], rtol=1e-12, atol=1e-12)
                torch.testing.assert_close(rates[g][rows], r1[g], rtol=1e-12, atol=1e-12)
    for g, names in enumerate(nets[0].group_names):  # the two members differ
        assert not torch.allclose(stack(theta)[g][: len(names)], stack(theta)[g][len(names) :])
