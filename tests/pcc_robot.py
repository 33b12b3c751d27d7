"""A synthetic 3-section PCC tendon robot for the PCC and form-selection tests: its true
constants, exact poses and same-instant rates of random smooth tendon motions.

On the test path: ``from pcc_robot import pcc_training_set``.
"""

from __future__ import annotations

import numpy as np
from dh_arm import exact_training_set

from kinlearn.data.training_set import TrainingSet
from kinlearn.model.pcc.evaluator import PCCPoseModel
from kinlearn.model.pcc.spec import PCCSpec

IDENTITY = {
    "name": "pcc-test",
    "controls": [f"t{k + 1}{i + 1}" for k in range(3) for i in range(3)],
    "limits_hash": "test0000",
}
TRUE = {
    "pcc.radius": np.array([0.008, 0.007, 0.006]),
    "pcc.length": np.array([0.09, 0.08, 0.07]),
    "pcc.angle": np.radians([10.0, 70.0, 130.0]),
    "pcc.bend_offset": np.array([[0.05, -0.02], [0.0, 0.03], [-0.04, 0.01]]),
    "pcc.base": np.array([0.2, -0.1, 0.3, 0.5, -0.2, 0.1]),
    "pcc.marker": np.array([0.0, 0.0, 0.4, 0.003, -0.002, 0.01]),
}


def true_pcc_model(*, direction: int = 1) -> PCCPoseModel:
    spec = PCCSpec(n_inputs=9, sections=3, tendons=3, direction=direction)
    lo, hi = np.full(9, -0.01), np.full(9, 0.01)
    return PCCPoseModel(spec, TRUE, robot_identity=IDENTITY, training_range=(lo, hi))


def pcc_training_set(
    *, motions: int = 8, samples: int = 120, seed: int = 0, direction: int = 1, amplitude=0.006
) -> TrainingSet:
    """Random smooth displacement motions (sums of cosines, m) and the exact PCC poses."""
    rng = np.random.default_rng(seed)
    model = true_pcc_model(direction=direction)
    t = np.arange(samples) * 0.1
    freqs = 2 * np.pi * np.arange(1, 5) / (samples * 0.1)
    thetas, rates = [], []
    for _ in range(motions):
        amp = rng.uniform(-1, 1, (4, 9)) / np.arange(1, 5)[:, None]
        ph = rng.uniform(0, 2 * np.pi, (4, 9))
        arg = freqs[None, :, None] * t[:, None, None] + ph[None]
        raw = np.sum(amp[None] * np.cos(arg), axis=1)
        draw = np.sum(-amp[None] * freqs[None, :, None] * np.sin(arg), axis=1)
        k = amplitude / np.max(np.abs(raw))
        thetas.append(k * raw)
        rates.append(k * draw * 0.1)
    theta, dtheta = np.concatenate(thetas), np.concatenate(rates)
    motion = np.repeat(np.arange(motions), samples)
    return exact_training_set(
        model, theta, dtheta, motion, identity=IDENTITY, revolute=(False,) * 9
    )
