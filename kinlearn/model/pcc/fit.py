"""The PCC baseline's free constants by least squares (scipy; no torch, no training loop).

Free: per section the tendon radius ``r_k``, the arc length ``L_k``, the angle ``σ_k`` of
its first tendon and the bend offset ``c_k`` (the identifiable part of its tendons' zero
offsets, :mod:`kinlearn.model.pcc.arcs`); the tracker's base frame (rotation vector,
position) and the tracked body's pose in the tip frame (rotation vector, offset): 27
constants for 3 sections. The residual per row is ``[(P̂ − P)/ℓ, (R̂ − R)/√2]`` (``ℓ`` the
spread of the measured tip positions; ``‖R̂ − R‖_F/√2`` is the rotation angle for small
errors), minimised by ``scipy.optimize.least_squares`` (trust region, finite-difference
Jacobian) from several starts: both counting directions of the tendons × two angles of
the first tendon, each start's shape guessed (radius from the displacements' spread for a
bend of about 0.4 rad, straight at the mean displacement) and its registration and scale
(hence the lengths) by a closed-form similarity alignment (Umeyama) of the guessed tips to
the measured ones. The best start after a short run is refined on more rows. The
counting direction cannot be found by a continuous fit (a mirror), hence the starts.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
from scipy.optimize import least_squares

from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import ConfigError
from kinlearn.geometry.rotations import matrix_from_rpy
from kinlearn.geometry.so3 import log as so3_log
from kinlearn.model.pcc import arcs
from kinlearn.model.pcc.spec import PCCSpec

log = logging.getLogger(__name__)

TENDONS = 3  # per section (the robots this baseline is for: 3 at 120°)
SCREEN_ROWS = 1500
REFINE_ROWS = 6000
SCREEN_NFEV = 40  # residual evaluations of a start's short run
TOLERANCES = {"ftol": 1e-10, "xtol": 1e-10, "gtol": 1e-10}
THETA_GUESS = 0.4  # rad, the bend the displacements' spread is taken to mean at the start


def _unpack(x: np.ndarray, S: int) -> dict[str, np.ndarray]:
    i = np.cumsum([0, S, S, S, 2 * S, 6, 6])
    return {
        "radius": x[i[0] : i[1]],
        "length": x[i[1] : i[2]],
        "angle": x[i[2] : i[3]],
        "bend_offset": x[i[3] : i[4]].reshape(S, 2),
        "base": x[i[4] : i[5]],
        "marker": x[i[5] : i[6]],
    }


def _pack(p: dict[str, np.ndarray]) -> np.ndarray:
    keys = ("radius", "length", "angle", "bend_offset", "base", "marker")
    return np.concatenate([np.ravel(p[k]) for k in keys])


def predict(p: dict, q: np.ndarray, spec: PCCSpec) -> tuple[np.ndarray, np.ndarray]:
    """Tracker ``(R (N, 3, 3), P (N, 3))`` of the constants ``p`` at displacements ``q``."""
    u = arcs.bend_vectors(
        q,
        tendons=spec.tendons,
        direction=spec.direction,
        radius=p["radius"],
        angle=p["angle"],
        bend_offset=p["bend_offset"],
    )
    R, P = arcs.tip_transform(u, p["length"])
    return arcs.tracked_pose(R, P, base=p["base"], marker=p["marker"])


def _umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """``dst ≈ s R src + t`` in the least-squares sense: ``(s, R, t)``."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, D, Vt = np.linalg.svd(b.T @ a / len(src))
    E = np.eye(3)
    E[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ E @ Vt
    var = np.mean(np.sum(a * a, axis=1))
    s = float(np.trace(np.diag(D) @ E) / max(var, 1e-18))
    return s, R, md - s * R @ ms


def _start(q, P, Rm, spec: PCCSpec, angle0: float) -> dict[str, np.ndarray]:
    """A start: shape guessed, registration and lengths by a similarity alignment."""
    S, t = spec.sections, spec.tendons
    qs = (q - q.mean(0)).reshape(len(q), S, t)
    rms = np.sqrt(np.mean(qs**2, axis=(0, 2)))
    radius = np.maximum(rms, 1e-9) * math.sqrt(2.0) / THETA_GUESS
    p = {
        "radius": radius,
        "length": np.full(S, 1.0 / S),
        "angle": np.full(S, angle0),
        "bend_offset": np.zeros((S, 2)),
        "base": np.zeros(6),
        "marker": np.zeros(6),
    }
    E = arcs.tendon_directions(S, t, spec.direction, p["angle"])
    p["bend_offset"] = (
        2.0 / (t * radius)[:, None] * np.einsum("st,stc->sc", q.mean(0).reshape(S, t), E)
    )
    R0, P0 = predict(p, q, spec)
    s, Rb, pb = _umeyama(P0, P)
    p["length"] = p["length"] * max(s, 1e-6)
    p["base"] = np.concatenate([so3_log(Rb), pb])
    # the marker rotation: the mean of R_b^T R_meas R_tip^T … as R_tip^T R_b^T R (chordal)
    M = np.einsum("nji,jk,nkl->il", R0, Rb.T, Rm) / len(q)
    U, _, Vt = np.linalg.svd(M)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    p["marker"][:3] = so3_log(U @ D @ Vt)
    return p


def _bounds(x0: np.ndarray, S: int) -> tuple[np.ndarray, np.ndarray]:
    """Radius and length positive, the rest free."""
    lo = np.full_like(x0, -np.inf)
    lo[:S], lo[S : 2 * S] = 1e-6, 1e-4
    return lo, np.full_like(x0, np.inf)


def _rows(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    return np.sort(rng.choice(n, size=k, replace=False)) if n > k else np.arange(n)


def fit_pcc(ts: TrainingSet, *, seed: int = 0, max_nfev: int = 300):
    """The fitted spec, tensors and a record of the fit (starts, costs, constants)."""
    n = ts.theta.shape[1]
    if n % TENDONS:
        raise ConfigError(
            f"the PCC baseline needs {TENDONS} tendon displacements per section; the robot "
            f"has {n} controls",
            field="settings.architecture",
        )
    S = n // TENDONS
    rng = np.random.default_rng(seed)
    Rm_all = matrix_from_rpy(ts.rpy)
    scale = float(np.linalg.norm(np.std(ts.position, axis=0))) or 1.0

    def residuals(x, spec, q, P, Rm, angle0):
        x = x.copy()
        x[2 * S] = angle0  # σ_1 is a gauge: a turn of the whole robot about its base z axis
        p = _unpack(x, S)
        R_hat, P_hat = predict(p, q, spec)
        return np.concatenate(
            [((P_hat - P) / scale).ravel(), ((R_hat - Rm) / math.sqrt(2)).ravel()]
        )

    t0 = time.perf_counter()
    screen = _rows(len(ts), SCREEN_ROWS, rng)
    q, P, Rm = ts.theta[screen], ts.position[screen], Rm_all[screen]
    starts = []
    for direction in (1, -1):
        spec = PCCSpec(n_inputs=n, sections=S, tendons=TENDONS, direction=direction)
        for angle0 in (0.0, math.pi):
            x0 = _pack(_start(q, P, Rm, spec, angle0))
            r = least_squares(
                residuals,
                x0,
                args=(spec, q, P, Rm, x0[2 * S]),
                bounds=_bounds(x0, S),
                max_nfev=SCREEN_NFEV,
                **TOLERANCES,
            )
            starts.append(
                {"direction": direction, "angle0": angle0, "cost": float(r.cost), "x": r.x}
            )
    starts.sort(key=lambda s: s["cost"])
    best = starts[0]
    spec = PCCSpec(n_inputs=n, sections=S, tendons=TENDONS, direction=best["direction"])
    refine = _rows(len(ts), REFINE_ROWS, rng)
    q, P, Rm = ts.theta[refine], ts.position[refine], Rm_all[refine]
    r = least_squares(
        residuals,
        best["x"],
        args=(spec, q, P, Rm, best["angle0"]),
        bounds=_bounds(best["x"], S),
        max_nfev=max_nfev,
        x_scale="jac",
        **TOLERANCES,
    )
    seconds = time.perf_counter() - t0
    x = r.x.copy()
    x[2 * S] = best["angle0"]
    p = _unpack(x, S)
    tensors = {f"pcc.{k}": np.asarray(v, dtype=np.float64) for k, v in p.items()}
    z = arcs.zero_offsets(
        radius=p["radius"],
        angle=p["angle"],
        bend_offset=p["bend_offset"],
        tendons=TENDONS,
        direction=spec.direction,
    )
    record = {
        "method": "least_squares (scipy.optimize.least_squares, trf)",
        "rows": {"screen": int(len(screen)), "refine": int(len(refine))},
        "starts": [{k: s[k] for k in ("direction", "angle0", "cost")} for s in starts],
        "cost": float(r.cost),
        "nfev": int(r.nfev),
        "status": r.message,
        "seconds": seconds,
        "constants": {
            "tendon_radius_mm": (1e3 * p["radius"]).tolist(),
            "section_length_mm": (1e3 * p["length"]).tolist(),
            "first_tendon_angle_deg": np.degrees(p["angle"]).tolist(),
            "tendon_zero_offsets": z.tolist(),
            "tendon_direction": spec.direction,
            "base_rotvec": p["base"][:3].tolist(),
            "base_position_m": p["base"][3:].tolist(),
            "marker_rotvec": p["marker"][:3].tolist(),
            "marker_offset_m": p["marker"][3:].tolist(),
        },
    }
    return spec, tensors, record


class PCCObjective:
    """The PCC kind's fit: direct least squares instead of the training loop
    (``direct = True``; :mod:`kinlearn.train.fitting` calls :meth:`fit`)."""

    direct = True
    stacks = False

    def fit(self, ts: TrainingSet, *, settings, seed: int):
        return fit_pcc(ts, seed=seed)
