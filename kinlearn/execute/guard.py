"""The guard before motion: does the model know the planned path?

One question, two kinds of evidence, one answer for the user:

- **predicted error** (a model with an uncertainty, an ensemble): along the whole planned
  command stream the model predicts the 95 % bound of its own tip error (mm) and rotation
  error (deg) (:class:`~kinlearn.model.ensemble.EnsemblePoseModel`). A configuration is
  flagged where a bound exceeds either limit: the absolute one, or ``relative ×`` the
  model's median bound on its calibration motions (path.yaml ``guard``; defaults 1 mm,
  0.5 deg, relative 5). The first says "the model may be this far off here", the second
  "far further off than on data like its training data" (out of distribution);
- **training range** (every model): a configuration is flagged where a joint leaves the
  range the model was trained on (the uncertainty itself is an extrapolation there).

Any flagged configuration refuses the plan before anything moves (exit 2, naming the
first path samples and their predicted error); ``--allow-extrapolation`` is the one way to
run anyway, ``--dry-run`` reports and moves nothing. Without an uncertainty only the range
is checked, as before.
"""

from __future__ import annotations

import numpy as np

from kinlearn.errors import ConfigError
from kinlearn.model.ensemble import K95, has_uncertainty

MAX_ROWS = 4000  # stream rows the uncertainty is evaluated on (evenly spread; all if fewer)


def _limits(model, spec_guard) -> dict:
    cal = getattr(model, "calibration", None) or {}
    med = cal.get("median_bound", {})
    rel = spec_guard.relative
    tip = spec_guard.position_mm
    ang = spec_guard.angle_deg
    # flagged above either limit: the absolute one (the task's tolerance of model error) or
    # the relative one (far beyond what the model shows on data like its training data)
    if rel is not None and "tip_mm" in med:
        tip = min(tip, rel * med["tip_mm"])
    if rel is not None and "angle_deg" in med:
        ang = min(ang, rel * med["angle_deg"])
    return {"tip_mm": float(tip), "angle_deg": float(ang)}


def assess(model, plan, spec_guard) -> dict:
    """Predict the model's error along ``plan`` and flag what the model does not know.

    Fills and returns the guard report (also ``plan.guard``): the limits, per path sample
    the predicted 95 % bounds (``tip_mm``, ``angle_deg``; NaN without an uncertainty) and
    whether it is flagged, and the first flagged samples."""
    P = plan.stream.position
    rows = np.unique(np.linspace(0, len(P) - 1, min(len(P), MAX_ROWS)).round().astype(int))
    theta = P[rows]
    n_samples = plan.desired.shape[0]
    sample_row = np.clip(np.round(plan.sample_rows).astype(int), 0, len(P) - 1)
    # each path sample takes the worst of the stream rows from the previous sample to it
    which = np.searchsorted(sample_row, rows, side="left").clip(0, n_samples - 1)
    out: dict = {"evaluated_rows": int(len(rows)), "uncertainty": has_uncertainty(model)}
    flag_rows = np.zeros(len(rows), dtype=bool)
    tip = np.full(n_samples, np.nan)
    ang = np.full(n_samples, np.nan)
    if out["uncertainty"]:
        limits = _limits(model, spec_guard)
        u = model.uncertainty(theta)
        tb, ab = u.tip_bound_mm, u.angle_bound_deg
        tip = np.full(n_samples, -np.inf)
        ang = np.full(n_samples, -np.inf)
        np.maximum.at(tip, which, tb)
        np.maximum.at(ang, which, ab)
        flag_rows |= (tb > limits["tip_mm"]) | (ab > limits["angle_deg"])
        out["limits_95"] = limits
        out["calibrated"] = bool(u.calibrated)
    rng = getattr(model, "training_range", None)
    outside = np.zeros(len(rows), dtype=bool)
    if rng is not None:
        lo, hi = (np.asarray(a, dtype=float) for a in rng)
        outside = np.any((theta < lo - 1e-9) | (theta > hi + 1e-9), axis=1)
        flag_rows |= outside
    flagged = np.zeros(n_samples, dtype=bool)
    np.logical_or.at(flagged, which, flag_rows)
    out_sample = np.zeros(n_samples, dtype=bool)
    np.logical_or.at(out_sample, which, outside)
    out["predicted_tip_mm_95"] = tip
    out["predicted_angle_deg_95"] = ang
    out["flagged"] = flagged
    out["outside_training_range"] = out_sample
    out["flagged_samples"] = int(flagged.sum())
    out["samples"] = int(n_samples)
    plan.guard = out
    return out


def describe(plan, *, first: int = 3) -> str | None:
    """One line on the flagged samples of ``plan.guard`` (None: nothing flagged)."""
    g = plan.guard
    if not g or not g["flagged_samples"]:
        return None
    idx = np.flatnonzero(g["flagged"])[:first]
    unit = "s" if plan.kind == "path" else ""
    parts = []
    for i in idx:
        where = f"sample {i}" + (f" (t = {plan.desired_times[i]:.2f} {unit})" if unit else "")
        why = []
        if np.isfinite(g["predicted_tip_mm_95"][i]):
            why.append(
                f"predicted error {g['predicted_tip_mm_95'][i]:.3g} mm, "
                f"{g['predicted_angle_deg_95'][i]:.3g} deg"
            )
        if g["outside_training_range"][i]:
            why.append("outside the training range")
        parts.append(f"{where}: {', '.join(why)}")
    limits = g.get("limits_95")
    lim = (
        f" (95 % bounds; limits {limits['tip_mm']:.3g} mm, {limits['angle_deg']:.3g} deg)"
        if limits
        else ""
    )
    return (
        f"the model does not know {g['flagged_samples']} of {g['samples']} samples of this "
        f"plan{lim}: " + "; ".join(parts)
    )


def refuse(plan, *, file) -> None:
    """:class:`~kinlearn.errors.ConfigError` (exit 2) if the guard flagged anything."""
    line = describe(plan)
    if line is None:
        return
    raise ConfigError(
        f"{line}; use --allow-extrapolation to run anyway",
        file=file,
        field="path" if plan.kind == "path" else "regulation",
    )


def summary(guard: dict) -> dict:
    """The guard report for metrics.json (per-sample arrays as lists)."""
    if not guard:
        return {}
    out = {}
    for k, v in guard.items():
        out[k] = v.tolist() if isinstance(v, np.ndarray) else v
    return out


def compare(plan, actual: np.ndarray) -> dict:
    """Predicted against measured model error at the path samples (metrics.json).

    Measured model error: the actual pose against the model's pose of the same command
    (``plan.predicted``), i.e. what the model got wrong, not what the IK left."""
    g = plan.guard
    if not g or not g.get("uncertainty"):
        return {}
    from kinlearn.geometry.metrics import geodesic_deg

    ok = np.all(np.isfinite(actual), axis=1)
    if not ok.any():
        return {}
    tip = np.linalg.norm(actual[ok, :3] - plan.predicted[ok, :3], axis=1) * 1e3
    ang = geodesic_deg(actual[ok, 3:], plan.predicted[ok, 3:])
    pt, pa = g["predicted_tip_mm_95"][ok], g["predicted_angle_deg_95"][ok]
    from scipy.stats import spearmanr

    out = {
        "samples": int(ok.sum()),
        "measured_tip_mm": tip.tolist(),
        "measured_angle_deg": ang.tolist(),
        "within_predicted_95": {
            "tip": float(np.mean(tip <= pt)),
            "angle": float(np.mean(ang <= pa)),
        },
        "median": {
            "predicted_tip_mm_95": float(np.median(pt)),
            "measured_tip_mm": float(np.median(tip)),
            "predicted_angle_deg_95": float(np.median(pa)),
            "measured_angle_deg": float(np.median(ang)),
        },
        "sigma_to_95": K95,
    }
    if ok.sum() > 2:
        out["rank_correlation"] = {
            "tip": float(spearmanr(pt, tip).statistic),
            "angle": float(spearmanr(pa, ang).statistic),
        }
    return out
