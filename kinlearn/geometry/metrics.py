"""Task and model metrics: the paper's ε_P and ε_RPY, geodesic angle, Jacobian error.

- ``eps_p = ‖P_desired − P_actual‖`` per sample (m; reports convert to mm).
- ``eps_rpy = ‖[1 1 1]ᵀ − cos(ψ_desired − ψ_actual)‖`` per sample (unitless,
  ≈ δ²/2 for a small error δ on one angle: 0.02 ≈ 11°, 4e-5 ≈ 0.5°).
- the geodesic angle between desired and actual rotations (rad; reports in deg).
- the relative Jacobian error ``‖Ĵ − J‖_F / ‖J‖_F`` per sample.
"""

from __future__ import annotations

import numpy as np

from kinlearn.geometry.rotations import geodesic_angle, matrix_from_rpy


def eps_p(p_desired: np.ndarray, p_actual: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.asarray(p_desired) - np.asarray(p_actual), axis=-1)


def eps_rpy(rpy_desired: np.ndarray, rpy_actual: np.ndarray) -> np.ndarray:
    diff = np.asarray(rpy_desired) - np.asarray(rpy_actual)
    return np.linalg.norm(1.0 - np.cos(diff), axis=-1)


def geodesic_deg(rpy_desired: np.ndarray, rpy_actual: np.ndarray) -> np.ndarray:
    return np.degrees(geodesic_angle(matrix_from_rpy(rpy_desired), matrix_from_rpy(rpy_actual)))


def jacobian_rel_error(J_est: np.ndarray, J_true: np.ndarray) -> np.ndarray:
    num = np.linalg.norm(np.asarray(J_est) - np.asarray(J_true), axis=(-2, -1))
    den = np.linalg.norm(np.asarray(J_true), axis=(-2, -1))
    return num / np.maximum(den, 1e-12)


def summary(values: np.ndarray, *, scale: float = 1.0) -> dict:
    """mean, median, p95 and max of ``values * scale`` as plain floats."""
    v = np.asarray(values, dtype=np.float64) * scale
    v = v[np.isfinite(v)]
    if v.size == 0:
        return dict.fromkeys(("mean", "median", "p95", "max"), float("nan"))
    return {
        "mean": float(np.mean(v)),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "max": float(np.max(v)),
    }
