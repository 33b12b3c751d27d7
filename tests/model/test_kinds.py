"""The registry of model kinds: every kind saved, loaded and trained the same way, and a
new kind is one module plus one registry line (tests/toy_kind.py)."""

from __future__ import annotations

import numpy as np
import pytest
from dh_arm import dh_training_set

from kinlearn.errors import ConfigError, ModelError
from kinlearn.model import kinds
from kinlearn.model.folder import load_model, read_model_json, save_model
from kinlearn.train.fitting import fit
from kinlearn.train.settings import TrainSettings

TS = dh_training_set(motions=5, samples=40, seed=1)


def test_the_registry_names_its_kinds_without_importing_them():
    assert kinds.names() == ("cells", "chain", "compliant", "pcc", "mlp")
    for name in kinds.names():
        k = kinds.kind(name)
        assert k.name == name
    with pytest.raises(ConfigError, match="unknown model kind 'nope'"):
        kinds.kind("nope")
    with pytest.raises(ConfigError, match="architecture"):
        TrainSettings(architecture="nope")


def test_a_new_kind_is_one_module_and_one_registry_line(monkeypatch, tmp_path):
    monkeypatch.setitem(kinds.KINDS, "toy", "toy_kind:KIND")
    settings = TrainSettings(architecture="toy", epochs=3, batch_size=64, threads=1)
    result = fit(TS, settings=settings, seed=0)
    model = result.model
    assert type(model).__name__ == "ToyPoseModel" and result.meta["best_val_loss"] is not None
    save_model(tmp_path / "m", model, meta=result.meta)
    assert read_model_json(tmp_path / "m")["architecture"]["kind"] == "toy"
    back = load_model(tmp_path / "m")
    assert type(back) is type(model)
    np.testing.assert_array_equal(back.pose(TS.theta[:5]), model.pose(TS.theta[:5]))


def test_a_model_of_an_unknown_kind_is_refused_by_name(monkeypatch, tmp_path):
    monkeypatch.setitem(kinds.KINDS, "toy", "toy_kind:KIND")
    result = fit(TS, settings=TrainSettings(architecture="toy", epochs=1, threads=1), seed=0)
    save_model(tmp_path / "m", result.model, meta=result.meta)
    monkeypatch.delitem(kinds.KINDS, "toy")
    with pytest.raises(ModelError, match="unknown model kind 'toy'") as err:
        load_model(tmp_path / "m")
    assert "architecture.kind" in str(err.value)
