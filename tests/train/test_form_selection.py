"""Choosing the model's form from the data (kinlearn.train.form_selection): the record,
the adaptive stop at the noise floor, and the right pick on a tiny case."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from dh_arm import dh_training_set, exact_training_set

from kinlearn.data.training_set import TrainingSet
from kinlearn.geometry.rotations import rpy_from_matrix
from kinlearn.model.folder import load_model, read_model_json, save_model
from kinlearn.train.fitting import fit
from kinlearn.train.form_selection import CANDIDATES, Form, choose_form, twice_order
from kinlearn.train.settings import TrainSettings, preset, with_overrides


def _double_angle_set(motions: int = 8, samples: int = 60) -> TrainingSet:
    """One control θ, tip on a circle at twice its angle: ``R = Rz(2θ)``, ``P = R·(0.1, 0, 0)``
    (a first-harmonic core cannot hold it, a second-harmonic one is exact)."""
    rng = np.random.default_rng(3)
    t = np.linspace(0, 2 * np.pi, samples)
    th, dth = [], []
    for _ in range(motions):
        a, f, ph = rng.uniform(0.6, 1.2), rng.uniform(0.5, 1.5), rng.uniform(0, 6)
        th.append(a * np.sin(f * t + ph))
        dth.append(a * f * np.cos(f * t + ph) * (t[1] - t[0]))
    theta, dtheta = np.concatenate(th)[:, None], np.concatenate(dth)[:, None]
    c, s = np.cos(2 * theta[:, 0]), np.sin(2 * theta[:, 0])
    R = np.zeros((len(c), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1
    P = 0.1 * np.stack([c, s, np.zeros_like(c)], axis=1)
    dP = 0.2 * np.stack([-s, c, np.zeros_like(c)], axis=1) * dtheta
    drpy = np.zeros_like(P)
    drpy[:, 2] = 2 * dtheta[:, 0]
    ident = {"name": "double-angle", "controls": ["a"], "limits_hash": "test"}
    return TrainingSet(
        theta=theta,
        dtheta=dtheta,
        position=P,
        dposition=dP,
        rpy=rpy_from_matrix(R),
        drpy=drpy,
        motion=np.repeat(np.arange(motions), samples),
        sample_period=0.1,
        robot_identity=ident,
        control_names=("a",),
        revolute=(True,),
    )


SMALL = {"threads": 1, "epochs": 1000, "eval_every": 20, "form_screen_steps": 150}


def test_the_selection_picks_the_form_that_holds_the_data_and_records_why(tmp_path):
    ts = _double_angle_set()
    settings = with_overrides(preset("default"), SMALL)
    forms = (
        Form("first harmonic", {"architecture": "chain", "chain_rank": 4, "chain_harmonics": 1}),
        Form("second harmonic", {"architecture": "chain", "chain_rank": 4, "chain_harmonics": 2}),
    )
    chosen, record, result = choose_form(
        ts,
        method="augnet",
        settings=settings,
        seed=0,
        candidates=forms,
        train=lambda ts, *, full, **kw: fit(ts, **kw),
    )
    assert chosen.chain_harmonics == 2 and chosen.form_selection == "off"
    assert record["selected"] and record["winner"] == "second harmonic"
    runs = [(c["form"], c["run"].split()[0]) for c in record["candidates"]]
    assert runs == [("first harmonic", "full"), ("second harmonic", "short"),
                    ("second harmonic", "full")]  # fmt: skip
    first, _, last = record["candidates"]
    assert last["score"] < 0.5 * first["score"] and record["seconds"] > 0
    assert result.model.spec.harmonics == 2
    # through fit() with the default preset's list (short runs here): in model.json (format 3)
    quick = with_overrides(settings, {"epochs": 40, "form_screen_steps": 20})
    full = fit(ts, settings=quick, seed=0)
    tried = [c["form"] for c in full.meta["form_selection"]["candidates"]]
    assert tried[: len(CANDIDATES)] == [f.name for f in CANDIDATES]
    assert full.meta["fit_seconds_total"] > full.train_seconds
    save_model(tmp_path / "m", full.model, meta=full.meta)
    doc = read_model_json(tmp_path / "m")
    assert doc["format_version"] == 3
    assert doc["form_selection"]["winner"] == full.meta["form_selection"]["winner"]
    assert [c["form"] for c in doc["form_selection"]["candidates"]][0] == CANDIDATES[0].name
    load_model(tmp_path / "m")


def test_an_arm_at_the_noise_floor_stops_at_its_first_candidate():
    ts = dh_training_set(motions=8, samples=40, seed=2)
    noise = {"smoother": {"calibration": {"position_sigma": [10.0] * 3, "rpy_sigma": [10.0] * 3}}}
    ts = replace(ts, meta=noise)  # a floor every model is within: nothing left to choose
    settings = with_overrides(preset("default"), {**SMALL, "epochs": 5})
    result = fit(ts, settings=settings, seed=0)
    record = result.meta["form_selection"]
    assert record["winner"] == CANDIDATES[0].name
    assert len(record["candidates"]) == 1 and "noise floor" in record["why"]
    assert result.model.spec.rank == 4 and result.model.spec.harmonics == 1


def test_selection_is_off_when_the_settings_say_so_and_twice_order():
    ts = dh_training_set(motions=6, samples=30, seed=2)
    result = fit(ts, settings=TrainSettings(architecture="chain", epochs=2, threads=1), seed=0)
    assert "form_selection" not in result.meta
    assert twice_order(("a", "b", "c")) == ("a", "b", "a", "c", "b", "c")
    # the constant-curvature form ψ1 ρ1 ψ1 ψ2 ρ2 ψ2 is a subsequence (other cores: identity)
    seq = iter(twice_order(("r1", "p1", "r2", "p2")))
    assert all(c in seq for c in ("p1", "r1", "p1", "p2", "r2", "p2"))


def _cc_segment_set(motions: int = 8, samples: int = 60) -> TrainingSet:
    """soft3cc's segment (its closed form, hints not given): controls ρ (bend), ψ (plane)."""
    from kinlearn.robots.constant_curvature import ConstantCurvature

    ident = {"name": "cc-segment", "controls": ["rho1", "psi1"], "limits_hash": "test"}
    truth = ConstantCurvature([0.03], robot_identity=ident)
    rng = np.random.default_rng(5)
    t = np.linspace(0, 2 * np.pi, samples)
    th, dth = [], []
    for _ in range(motions):
        a = rng.uniform(0.8, 1.2, 2) * [1.2, 1.5]
        f, ph = rng.uniform(0.5, 1.5, 2), rng.uniform(0, 6, 2)
        th.append(a * np.sin(f * t[:, None] + ph))
        dth.append(a * f * np.cos(f * t[:, None] + ph) * (t[1] - t[0]))
    theta, dtheta = np.concatenate(th), np.concatenate(dth)
    motion = np.repeat(np.arange(motions), samples)
    return exact_training_set(truth, theta, dtheta, motion, identity=ident, revolute=(True, True))


def test_a_constant_curvature_segment_gets_psi_rho_psi_from_the_generic_list():
    """soft3cc's segment ``Rz(ψ) A(ρ) Rz(−ψ)`` with no hints: the doubled order (which holds
    ``ψ ρ ψ``) with second harmonics beats the arm's form."""
    ts = _cc_segment_set()
    settings = with_overrides(preset("default"), {**SMALL, "epochs": 600, "form_screen_steps": 90})
    chosen, record, _ = choose_form(
        ts,
        method="augnet",
        settings=settings,
        seed=0,
        candidates=(CANDIDATES[0], CANDIDATES[2]),
        train=lambda ts, *, full, **kw: fit(ts, **kw),
    )
    assert record["winner"] == CANDIDATES[2].name, record
    assert chosen.chain_harmonics == 2 and chosen.chain_order == ("rho1", "psi1", "rho1", "psi1")
