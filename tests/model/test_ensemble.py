"""The ensemble evaluator, its model folder, and the uncertainty calibration's maths."""

from __future__ import annotations

import json

import numpy as np
import pytest
from dh_arm import DHArm, dh_chain_model, fd_pose_jacobian

from kinlearn.model import folder as model_folder
from kinlearn.model.chain.evaluator import ChainPoseModel
from kinlearn.model.ensemble import K68, K95, EnsemblePoseModel
from kinlearn.model.folder import load_model, save_model
from kinlearn.train.calibrate import fit_scale_floor


def perturbed(base: ChainPoseModel, scale: float, seed: int) -> ChainPoseModel:
    rng = np.random.default_rng(seed)
    t = base.weights()
    t = {k: v + scale * rng.standard_normal(v.shape) * (k == "chain.G") for k, v in t.items()}
    return ChainPoseModel(
        base.spec, t, robot_identity=base.robot_identity, training_range=base.training_range
    )


def ensemble(scale=1e-4, members=4, calibration=None, point="mean") -> EnsemblePoseModel:
    base = dh_chain_model()
    return EnsemblePoseModel(
        [perturbed(base, scale, k) for k in range(members)],
        robot_identity=base.robot_identity,
        training_range=base.training_range,
        calibration=calibration,
        point=point,
    )


def test_mean_pose_spread_and_jacobian():
    rng = np.random.default_rng(0)
    th = rng.uniform(-1.5, 1.5, (50, 7))
    exact = ensemble(scale=0.0)
    np.testing.assert_allclose(exact.pose(th), DHArm().pose(th), atol=1e-9)
    sp, sr = exact.spread(th)
    assert np.max(sp) < 1e-12 and np.max(sr) < 1e-7
    ens = ensemble(scale=1e-3)
    poses = ens.member_poses(th)
    np.testing.assert_allclose(ens.pose(th)[:, :3], poses[..., :3].mean(0), atol=1e-12)
    sp, sr = ens.spread(th)
    assert np.all(sp > 1e-6) and np.all(sr > 1e-6)
    # the spread grows with the members' disagreement
    sp2, _ = ensemble(scale=1e-2).spread(th)
    assert np.median(sp2 / sp) > 5
    # the mean Jacobian is the derivative of the mean pose (to the spread's order)
    p, J = ens.pose_and_jacobian(th[0])
    np.testing.assert_allclose(J, fd_pose_jacobian(ens, th[0]), atol=1e-5)
    P, JJ = ens.pose_and_jacobian(th[:3])
    np.testing.assert_allclose(JJ[0], J, atol=1e-12)
    np.testing.assert_allclose(P[0], p, atol=1e-12)


def test_uncertainty_uses_the_calibration():
    cal = {"tip": {"scale": 2.0, "floor": 1e-4}, "angle": {"scale": 3.0, "floor": 0.0}}
    raw = ensemble(scale=1e-3)
    ens = ensemble(scale=1e-3, calibration=cal)
    th = np.random.default_rng(1).uniform(-1, 1, (20, 7))
    sp, sr = raw.spread(th)
    u = ens.uncertainty(th)
    assert u.calibrated and not raw.uncertainty(th).calibrated
    np.testing.assert_allclose(u.tip, np.sqrt((2 * sp) ** 2 + 1e-8))
    np.testing.assert_allclose(u.angle, 3 * sr)
    np.testing.assert_allclose(u.tip_bound_mm, K95 * u.tip * 1e3)


def test_ensemble_folder_round_trip_and_format_1_still_loads(tmp_path, monkeypatch):
    cal = {"tip": {"scale": 2.0, "floor": 1e-5}, "angle": {"scale": 1.5, "floor": 1e-5}}
    ens = ensemble(scale=1e-3, members=3, calibration=cal)
    save_model(tmp_path / "ens", ens, meta={"dataset_checksum": "x"})
    doc = json.loads((tmp_path / "ens" / "model.json").read_text())
    assert doc["format_version"] == 3 and doc["ensemble"]["members"] == 3
    assert "member2.chain.G" in doc["tensors"]
    back = load_model(tmp_path / "ens")
    assert isinstance(back, EnsemblePoseModel) and back.size == 3
    th = np.random.default_rng(2).uniform(-1, 1, (10, 7))
    np.testing.assert_allclose(back.pose(th), ens.pose(th), atol=1e-6)
    np.testing.assert_allclose(back.uncertainty(th).tip, ens.uncertainty(th).tip, rtol=1e-4)
    # a folder written by format 1 (one model, no ensemble) still loads
    monkeypatch.setattr(model_folder, "FORMAT_VERSION", 1)
    save_model(tmp_path / "v1", dh_chain_model(), meta={"dataset_checksum": "x"})
    monkeypatch.undo()
    assert json.loads((tmp_path / "v1" / "model.json").read_text())["format_version"] == 1
    single = load_model(tmp_path / "v1")
    assert isinstance(single, ChainPoseModel)


@pytest.mark.parametrize(("a", "b"), [(2.0, 0.3), (0.5, 0.0), (1.0, 2.0)])
def test_scale_and_floor_are_recovered_and_intervals_cover(a, b):
    rng = np.random.default_rng(7)
    s = rng.lognormal(0.0, 1.0, 20000)
    sigma = np.sqrt((a * s) ** 2 + b * b)
    e = np.linalg.norm(rng.standard_normal((s.size, 3)), axis=1) * sigma  # Maxwell(σ)
    fit = fit_scale_floor(s, e)
    assert fit["scale"] == pytest.approx(a, rel=0.05)
    assert fit["floor"] == pytest.approx(b, abs=0.05 * max(b, 0.2))
    fitted = np.sqrt((fit["scale"] * s) ** 2 + fit["floor"] ** 2)
    assert np.mean(e <= K68 * fitted) == pytest.approx(0.6827, abs=0.02)
    assert np.mean(e <= K95 * fitted) == pytest.approx(0.95, abs=0.01)


def test_anchor_point_is_member_0_and_the_spread_is_around_it():
    th = np.random.default_rng(3).uniform(-1.5, 1.5, (40, 7))
    ens = ensemble(scale=1e-3, members=4, point="anchor")
    anchor = ens.members[0]
    np.testing.assert_array_equal(ens.pose(th), anchor.pose(th))
    for q in (th[0], th[:3]):  # pose and Jacobian: the anchor's, exactly
        for got, want in zip(ens.pose_and_jacobian(q), anchor.pose_and_jacobian(q), strict=True):
            np.testing.assert_array_equal(got, want)
    poses = ens.member_poses(th)
    sp, sr = ens.spread(th)
    dev = np.sum((poses[1:, :, :3] - poses[0, :, :3]) ** 2, axis=(0, 2))
    np.testing.assert_allclose(sp, np.sqrt(dev / 9), rtol=1e-12)  # 3 bootstraps x 3 axes
    assert np.all(sr > 0)
    with pytest.raises(ValueError, match="point"):
        ensemble(point="median")


def _strip_point(folder):
    """Rewrite ``folder`` as an ensemble saved before ``ensemble.point`` existed."""
    from safetensors.numpy import load_file, save

    from kinlearn.fileio import json_text, sha256_bytes

    doc = json.loads((folder / "model.json").read_text())
    del doc["ensemble"]["point"]
    del doc["weights_sha256"]
    w = save(
        load_file(str(folder / "model.safetensors")),
        metadata={model_folder._META_HASH_KEY: model_folder._canonical_hash(doc)},
    )
    doc["weights_sha256"] = sha256_bytes(w)
    (folder / "model.safetensors").write_bytes(w)
    (folder / "model.json").write_text(json_text(doc, indent=1))


def test_point_is_saved_and_an_ensemble_without_it_is_the_mean(tmp_path):
    th = np.random.default_rng(4).uniform(-1, 1, (10, 7))
    ens = ensemble(scale=1e-3, members=3, point="anchor")
    save_model(tmp_path / "a", ens, meta={"dataset_checksum": "x"})
    assert json.loads((tmp_path / "a" / "model.json").read_text())["ensemble"]["point"] == "anchor"
    back = load_model(tmp_path / "a")
    assert back.point == "anchor"
    np.testing.assert_allclose(back.pose(th), ens.members[0].pose(th), atol=1e-6)
    _strip_point(tmp_path / "a")
    old = load_model(tmp_path / "a")
    assert old.point == "mean"
    np.testing.assert_allclose(old.pose(th)[:, :3], old.member_poses(th)[..., :3].mean(0))
