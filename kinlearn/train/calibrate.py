"""Calibrating an ensemble's uncertainty, and checking it (and the robot) on other data.

**Fit** (:func:`fit_calibration`, on the calibration motions only). Per output (tip
position, rotation) and sample ``i``: the members' raw spread ``s_i`` and the error
``e_i`` of the mean against the data (‖P_i − P̂_i‖, m; the geodesic angle, rad). With
``σ_i² = (a s_i)² + b²`` and ``e_i ~ Maxwell(σ_i)`` (:mod:`kinlearn.model.ensemble`),
``(a, b)`` minimise the negative log-likelihood

    Σ_i 3 log σ_i + e_i² / (2 σ_i²)

(scipy's L-BFGS-B on ``(log a, log b)`` from a few starts).

**Check** (:func:`uncertainty_report`, any data): the share of samples inside the
predicted 68 % and 95 % intervals (``e ≤ K68 σ``, ``e ≤ K95 σ``), a table of predicted
against observed error by bins of predicted σ, the rank (Spearman) correlation of
predicted and observed error, and the **drift statistic**

    D = median_i(e_i / σ_i) / K50,     K50 = 1.538 (the Maxwell median)

``D ≈ 1`` where the model's calibration holds; a changed robot (a new tool, a moved
tracker, a payload) makes every error larger than the model expects. The data are flagged
as drifted when ``D > DRIFT_THRESHOLD`` (2: the typical error twice the predicted one),
a median so that a few outliers (marker swaps) do not trip it.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize
from scipy.stats import spearmanr

from kinlearn.data.training_set import TrainingSet
from kinlearn.geometry import metrics
from kinlearn.geometry.rotations import geodesic_angle, matrix_from_rpy
from kinlearn.model.ensemble import (
    DISTRIBUTION,
    K50,
    K68,
    K95,
    OUTPUTS,
    EnsemblePoseModel,
    calibrated_sigma,
)

DRIFT_THRESHOLD = 2.0
UNITS = {"tip": ("mm", 1e3), "angle": ("deg", math.degrees(1.0))}


def errors(model, ts: TrainingSet, *, reference=None) -> dict[str, np.ndarray]:
    """Per-sample error of ``model``'s pose against the data, or against ``reference`` (a
    pose model such as the ground truth): tip (m) and rotation angle (rad)."""
    pose = model.pose(ts.theta)
    if reference is not None:
        ref = reference.pose(ts.theta)
        P, rpy = ref[:, :3], ref[:, 3:]
    else:
        P, rpy = ts.position, ts.rpy
    return {
        "tip": metrics.eps_p(P, pose[:, :3]),
        "angle": geodesic_angle(matrix_from_rpy(rpy), matrix_from_rpy(pose[:, 3:])),
    }


def _nll(params: np.ndarray, s: np.ndarray, e: np.ndarray) -> float:
    a, b = np.exp(params)
    var = (a * s) ** 2 + b * b
    return float(np.sum(1.5 * np.log(var) + e * e / (2 * var)))


def fit_scale_floor(s: np.ndarray, e: np.ndarray) -> dict:
    """Maximum-likelihood ``(a, b)`` of ``σ² = (a s)² + b²`` for Maxwell errors ``e``."""
    s = np.asarray(s, dtype=np.float64)
    e = np.asarray(e, dtype=np.float64)
    rms = math.sqrt(float(np.mean(e * e)) / 3) + 1e-300
    s_med = float(np.median(s)) + 1e-300
    best = None
    for fa, fb in ((1.0, 0.1), (1.0, 1.0), (0.1, 1.0), (10.0, 0.01)):
        x0 = np.log([fa * rms / s_med, fb * rms])
        r = minimize(_nll, x0, args=(s, e), method="L-BFGS-B")
        if best is None or r.fun < best.fun:
            best = r
    a, b = np.exp(best.x)
    return {"scale": float(a), "floor": float(b)}


def fit_calibration(model: EnsemblePoseModel, ts: TrainingSet) -> dict:
    """The calibration model.json records (``ensemble.calibration``), fitted on ``ts``."""
    if len(ts) == 0:
        raise ValueError("no calibration samples")
    s_tip, s_angle = model.spread(ts.theta)
    e = errors(model, ts)
    out: dict = {
        "distribution": DISTRIBUTION,
        "sigma": "sqrt((scale*spread)^2 + floor^2), per axis; 95 % bound = k95*sigma",
        "k68": K68,
        "k95": K95,
        "units": {"tip": "m", "angle": "rad"},
        "samples": len(ts),
        "motions": sorted(int(m) for m in np.unique(ts.motion)),
    }
    med = {}
    for name, s in (("tip", s_tip), ("angle", s_angle)):
        out[name] = fit_scale_floor(s, e[name])
        unit, k = UNITS[name]
        med[f"{name}_{unit}"] = float(np.median(K95 * calibrated_sigma(s, out[name])) * k)
    out["median_bound"] = med  # the 95 % bounds' median on these motions (mm, deg)
    return out


def _coverage(e: np.ndarray, sigma: np.ndarray) -> dict:
    return {"68": float(np.mean(e <= K68 * sigma)), "95": float(np.mean(e <= K95 * sigma))}


def uncertainty_report(
    model: EnsemblePoseModel, ts: TrainingSet, *, reference=None, bins: int = 5
) -> dict:
    """Calibration and drift of ``model`` on ``ts`` (module docstring); JSON-ready."""
    u = model.uncertainty(ts.theta)
    e = errors(model, ts, reference=reference)
    report: dict = {
        "samples": len(ts),
        "reference": "ground_truth" if reference is not None else "measured",
        "calibrated": u.calibrated,
        "distribution": DISTRIBUTION,
    }
    z_all = []
    for name, sigma in (("tip", u.tip), ("angle", u.angle)):
        unit, k = UNITS[name]
        err = e[name]
        z = err / np.maximum(sigma, 1e-300)
        z_all.append(z)
        edges = np.quantile(sigma, np.linspace(0, 1, bins + 1))
        which = np.clip(np.searchsorted(edges, sigma, side="right") - 1, 0, bins - 1)
        table = []
        for b in range(bins):
            sel = which == b
            if not sel.any():
                continue
            table.append(
                {
                    "samples": int(sel.sum()),
                    f"predicted_sigma_{unit}": float(np.median(sigma[sel]) * k),
                    f"predicted_p95_{unit}": float(np.median(K95 * sigma[sel]) * k),
                    f"observed_p95_{unit}": float(np.percentile(err[sel], 95) * k),
                    f"observed_median_{unit}": float(np.median(err[sel]) * k),
                    "coverage": _coverage(err[sel], sigma[sel]),
                }
            )
        rho = spearmanr(sigma, err).statistic if len(err) > 2 else float("nan")
        report[name] = {
            "unit": unit,
            "coverage": _coverage(err, sigma),
            "rank_correlation": float(rho),
            "drift_statistic": float(np.median(z) / K50),
            "predicted_p95": metrics.summary(K95 * sigma, scale=k),
            "observed": metrics.summary(err, scale=k),
            "table": table,
        }
    D = max(report[name]["drift_statistic"] for name in OUTPUTS)
    report["drift"] = {
        "statistic": D,
        "threshold": DRIFT_THRESHOLD,
        "drifted": bool(D > DRIFT_THRESHOLD),
        "definition": "max over tip and angle of median(error / sigma) / 1.538 (the Maxwell "
        "median); 1 where the calibration holds",
    }
    return report
