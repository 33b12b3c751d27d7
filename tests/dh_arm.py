"""The small analytic iiwa14 (standard DH, FACTS.md) the learning tests use as their
simulated robot and ground truth, its random smooth motions with exact rates, and the
same arm written exactly as a chain model.

On the test path (``pythonpath = ["tests"]`` in pyproject): ``from dh_arm import DHArm``.
"""

from __future__ import annotations

import math

import numpy as np

from kinlearn.data.training_set import TrainingSet
from kinlearn.hal.ground_truth import GroundTruth
from kinlearn.model.chain.evaluator import ChainPoseModel
from kinlearn.model.chain.spec import ChainSpec

IIWA_D = np.array([0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.126])
IIWA_ALPHA = np.array([-np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, 0.0])
IIWA_LIMIT = np.radians([170, 120, 170, 120, 170, 120, 175])
IIWA_VEL = np.radians([85, 85, 100, 75, 130, 135, 135])
IIWA_IDENTITY = {
    "name": "iiwa14-dh-test",
    "controls": [f"a{i + 1}" for i in range(7)],
    "limits_hash": "test0000",
}


class DHArm(GroundTruth):
    """Standard DH (a = 0): T_i = Rz(θ_i) Tz(d_i) Rx(α_i)."""

    def __init__(self):
        super().__init__(IIWA_IDENTITY)

    def _frames(self, theta):
        N = theta.shape[0]
        T = np.broadcast_to(np.eye(4), (N, 4, 4)).copy()
        origins, axes = [T[:, :3, 3].copy()], [T[:, :3, 2].copy()]
        for i in range(7):
            ct, st = np.cos(theta[:, i]), np.sin(theta[:, i])
            ca, sa = np.cos(IIWA_ALPHA[i]), np.sin(IIWA_ALPHA[i])
            A = np.zeros((N, 4, 4))
            A[:, 0, 0], A[:, 0, 1], A[:, 0, 2] = ct, -st * ca, st * sa
            A[:, 1, 0], A[:, 1, 1], A[:, 1, 2] = st, ct * ca, -ct * sa
            A[:, 2, 1], A[:, 2, 2], A[:, 2, 3] = sa, ca, IIWA_D[i]
            A[:, 3, 3] = 1.0
            T = T @ A
            origins.append(T[:, :3, 3].copy())
            axes.append(T[:, :3, 2].copy())
        return T, origins, axes

    def fk(self, theta):
        T, _, _ = self._frames(np.atleast_2d(theta))
        return T[:, :3, 3], T[:, :3, :3]

    def geometric_jacobian(self, theta):
        T, origins, axes = self._frames(np.atleast_2d(theta))
        p = T[:, :3, 3]
        Jp = np.stack([np.cross(axes[i], p - origins[i]) for i in range(7)], axis=-1)
        Jw = np.stack([axes[i] for i in range(7)], axis=-1)
        return Jp, Jw


def exact_training_set(
    truth, theta, dtheta, motion, *, identity: dict, revolute, period: float = 0.1
) -> TrainingSet:
    """A training set of ``truth``'s exact poses at ``theta`` and same-instant rates
    ``Δy = J(θ)·Δθ`` (``dtheta``: per sample), rows labelled by ``motion``."""
    pose, J = truth.pose_and_jacobian(theta)
    dpose = np.einsum("nij,nj->ni", J, dtheta)
    return TrainingSet(
        theta=theta,
        dtheta=dtheta,
        position=pose[:, :3],
        dposition=dpose[:, :3],
        rpy=pose[:, 3:],
        drpy=dpose[:, 3:],
        motion=motion,
        sample_period=period,
        robot_identity=identity,
        control_names=tuple(identity["controls"]),
        revolute=tuple(revolute),
        checksum="sha256:test",
    )


def dh_training_set(
    *, motions: int = 6, samples: int = 200, period: float = 0.1, seed: int = 0, span=0.8
) -> TrainingSet:
    """Random smooth motions (sums of cosines) with exact same-instant rates Δy = J·Δθ."""
    rng = np.random.default_rng(seed)
    arm = DHArm()
    t = np.arange(samples) * period
    thetas, rates, mids = [], [], []
    duration = samples * period
    for m in range(motions):
        th = np.zeros((samples, 7))
        dth = np.zeros((samples, 7))
        for j in range(7):
            freqs = 2 * np.pi * np.arange(1, 6) / duration
            amp = rng.uniform(-1, 1, 5) / np.arange(1, 6)
            ph = rng.uniform(0, 2 * np.pi, 5)
            raw = np.cos(np.outer(t, freqs) + ph) @ amp
            draw = -(np.sin(np.outer(t, freqs) + ph) * freqs) @ amp
            k = span * IIWA_LIMIT[j] / max(np.max(np.abs(raw)), 1e-9)
            k = min(k, 0.9 * IIWA_VEL[j] / max(np.max(np.abs(draw)), 1e-9))
            th[:, j] = k * raw
            dth[:, j] = k * draw
        thetas.append(th)
        rates.append(dth)
        mids.append(np.full(samples, m))
    theta = np.concatenate(thetas)
    dtheta = np.concatenate(rates) * period
    return exact_training_set(
        arm, theta, dtheta, np.concatenate(mids), identity=IIWA_IDENTITY,
        revolute=(True,) * 7, period=period,
    )  # fmt: skip


def fd_pose_jacobian(model, theta, h=1e-6):
    """Central differences of ``model.pose`` at ``theta`` (angle rows wrapped across ±π)."""
    J = np.zeros((6, theta.size))
    for j in range(theta.size):
        e = np.zeros_like(theta)
        e[j] = h
        d = model.pose(theta + e) - model.pose(theta - e)
        d[3:] = np.arctan2(np.sin(d[3:]), np.cos(d[3:]))  # wrap across ±π
        J[:, j] = d / (2 * h)
    return J


def dh_chain_model(*, robot_identity: dict = IIWA_IDENTITY) -> ChainPoseModel:
    """The analytic iiwa14 written exactly as a chain (rank 4, 4 columns, first harmonics).

    Each joint's DH transform is ``Rz(θ) Tz(d) Rx(α) = A0 + cos θ A1 + sin θ A2``;
    ``V = I`` makes ``H = T(θ)`` and ``W`` reads ``P = T[:3, 3]``, ``R = T[:3, :3]``
    (with a non-trivial position normalisation folded in). ``robot_identity``: e.g. the
    shipped iiwa14's, whose kinematics these are (tests/cli/test_no_torch.py).
    """
    G = np.zeros((7, 3, 4, 4))
    for i in range(7):
        ca, sa, d = math.cos(IIWA_ALPHA[i]), math.sin(IIWA_ALPHA[i]), IIWA_D[i]
        G[i, 0, 2, 1], G[i, 0, 2, 2], G[i, 0, 2, 3], G[i, 0, 3, 3] = sa, ca, d, 1.0
        G[i, 1, 0, 0], G[i, 1, 1, 1], G[i, 1, 1, 2] = 1.0, ca, -sa  # cos θ
        G[i, 2, 0, 1], G[i, 2, 0, 2], G[i, 2, 1, 0] = -ca, sa, 1.0  # sin θ
    mu, s = np.array([0.05, -0.1, 0.8]), np.array([0.3, 0.4, 0.25])
    W = np.zeros((12, 16))
    b = np.zeros(12)
    for k in range(3):  # P̃ = (T[k, 3] - μ_k) / s_k
        W[k, 4 * k + 3] = 1.0 / s[k]
        b[k] = -mu[k] / s[k]
    for a in range(3):
        for c in range(3):
            W[3 + 3 * a + c, 4 * a + c] = 1.0
    spec = ChainSpec(
        n_inputs=7,
        revolute=(True,) * 7,
        rank=4,
        columns=4,
        harmonics=1,
        position_offset=tuple(mu),
        position_scale=tuple(s),
    )
    tensors = {"chain.G": G, "chain.V": np.eye(4), "chain.W": W, "chain.b": b}
    return ChainPoseModel(
        spec,
        tensors,
        robot_identity=robot_identity,
        training_range=(np.full(7, -3.0), np.full(7, 3.0)),
    )
