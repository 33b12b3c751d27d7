"""The model report: how well a learned model matches a dataset (and, if given, ground truth).

Per sample ``i`` of the data, with the model's pose ``P̂, ψ̂`` and Jacobian ``Ĵ``:

- tip error ``‖P_i − P̂(θ_i)‖`` (mm: mean, median, p95, max);
- orientation: geodesic angle between ``R(ψ_i)`` and ``R(ψ̂(θ_i))`` (deg) and the
  paper's ``ε_RPY = ‖1 − cos(ψ_i − ψ̂(θ_i))‖``;
- rate error ``‖ΔP_i − Ĵ_P(θ_i)·Δθ_i‖`` (mm per sample step) and its size relative to ``‖ΔP_i‖``;
- with ``ground_truth``: the references ``P_i, ψ_i, ΔP_i`` come from the exact model at
  ``θ_i`` (``ΔP_i = J_P(θ_i)·Δθ_i``) and the relative Jacobian error
  ``‖Ĵ − J‖_F / ‖J‖_F`` is reported for the position rows, the RPY rows and all six.

Without ground truth the references are the dataset's measured values. Ground
truth reaches this module only as an argument (tests, CLI report).
"""

from __future__ import annotations

import numpy as np

from kinlearn.data.training_set import TrainingSet
from kinlearn.errors import InputError, ModelError
from kinlearn.geometry import metrics
from kinlearn.hal.description import check_identity
from kinlearn.model.pose_model import PoseModel
from kinlearn.model.trained import TrainedPoseModel


def _as_training_set(data) -> TrainingSet:
    if isinstance(data, TrainingSet):
        return data
    if hasattr(data, "training_set"):
        return data.training_set(smoothed=True)
    raise InputError(f"cannot evaluate on a {type(data).__name__}: need a TrainingSet or Dataset")


def evaluate(
    model: PoseModel,
    training_set_or_dataset,
    *,
    ground_truth: PoseModel | None = None,
    batch: int = 4096,
) -> dict:
    """The report as a JSON-ready dict (see the module docstring)."""
    ts = _as_training_set(training_set_or_dataset)
    try:
        check_identity(
            model.robot_identity, ts.robot_identity, what="the model", against="the dataset"
        )
        if ground_truth is not None:
            check_identity(
                model.robot_identity,
                ground_truth.robot_identity,
                what="the model",
                against="the ground truth",
            )
    except InputError as err:
        raise ModelError(err.message, field=err.field) from None
    N = len(ts)
    report: dict = {"n_samples": N, "reference": "ground_truth" if ground_truth else "measured"}
    if N == 0:
        return report
    poses, jacs, ref_pose, ref_jac = [], [], [], []
    for s in range(0, N, batch):
        th = ts.theta[s : s + batch]
        p, J = model.pose_and_jacobian(th)
        poses.append(p)
        jacs.append(J)
        if ground_truth is not None:
            gp, gJ = ground_truth.pose_and_jacobian(th)
            ref_pose.append(gp)
            ref_jac.append(gJ)
    pose = np.concatenate(poses)
    J = np.concatenate(jacs)
    if ground_truth is not None:
        gpose = np.concatenate(ref_pose)
        gJ = np.concatenate(ref_jac)
        P_ref, rpy_ref = gpose[:, :3], gpose[:, 3:]
        dP_ref = np.einsum("nij,nj->ni", gJ[:, :3], ts.dtheta)
    else:
        P_ref, rpy_ref, dP_ref = ts.position, ts.rpy, ts.dposition
    report["tip_error_mm"] = metrics.summary(metrics.eps_p(P_ref, pose[:, :3]), scale=1e3)
    report["orientation_deg"] = metrics.summary(metrics.geodesic_deg(rpy_ref, pose[:, 3:]))
    report["eps_rpy"] = metrics.summary(metrics.eps_rpy(rpy_ref, pose[:, 3:]))
    dP = np.einsum("nij,nj->ni", J[:, :3], ts.dtheta)
    rate_err = np.linalg.norm(dP - dP_ref, axis=1)
    report["rate_error_mm"] = metrics.summary(rate_err, scale=1e3)
    # Relative rate error over the whole set (per-sample ratios blow up where the tip rests).
    report["rate_rel_error"] = float(
        np.linalg.norm(dP - dP_ref) / max(np.linalg.norm(dP_ref), 1e-15)
    )
    if ground_truth is not None:
        report["jacobian_rel_error"] = metrics.summary(metrics.jacobian_rel_error(J, gJ))
        report["jacobian_position_rel_error"] = metrics.summary(
            metrics.jacobian_rel_error(J[:, :3], gJ[:, :3])
        )
        report["jacobian_rpy_rel_error"] = metrics.summary(
            metrics.jacobian_rel_error(J[:, 3:], gJ[:, 3:])
        )
    if isinstance(model, TrainedPoseModel):
        report.update(model.diagnostics(ts.theta))
    return report
