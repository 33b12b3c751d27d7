"""``EnsemblePoseModel``: several trained members of one kind as one
:class:`~kinlearn.model.pose_model.PoseModel`, with a calibrated per-sample uncertainty.

The members share one spec (architecture and normalisation) and differ in their training
rows (bootstraps of whole training motions) and their initialisation. The point
prediction (``point``) is either

- ``"anchor"``: member 0, trained on all the training motions; its pose and Jacobian are
  the model's, exactly. The other members (bootstraps) only give the spread, measured
  around the anchor. A bootstrap member sees ~63 % of the motions and generalises worse
  than one model on all of them, so their mean is a worse point prediction (README);
- ``"mean"`` (ensembles saved without ``point``): the members' mean, the mean tip position
  and the chordal mean of their rotations (the mean matrix projected onto SO(3) by SVD),
  read as ZYX angles; the Jacobian is the members' mean Jacobian (exact for the position
  rows; for the angle rows it differs from the derivative of the mean pose by terms of the
  order of the members' spread squared).

Uncertainty. With ``M`` members at ``θ``, the raw spreads per axis

    s_P = √( Σ_m ‖P_m − P̄‖² / (3 (M − 1)) ),    s_R = √( Σ_m ω_m² / (3 (M − 1)) )

(``ω_m`` the geodesic angle between member ``m``'s rotation and the mean; with
``point="anchor"``, ``P̄`` and the mean rotation are the anchor's and the sums run over
the ``M − 1`` bootstrap members) estimate the
model's own (epistemic) disagreement. The error of the mean is modelled as an isotropic
3-D Gaussian per axis ``σ``, with

    σ² = (a · s)² + b²

(``a`` scales the spread, ``b`` is the floor the members cannot see: measurement noise and
what every member gets wrong alike), ``(a, b)`` fitted per output by maximum likelihood on
the calibration motions (:mod:`kinlearn.train.calibrate`). Under that model the error
*norm* ``‖e‖`` (tip, m) and the rotation error angle (rad) follow a Maxwell (chi, 3
degrees of freedom) distribution of scale ``σ``: ``P(‖e‖ ≤ kσ)`` is 68.27 % at
``k = 1.878`` and 95 % at ``k = 2.795`` (:data:`K68`, :data:`K95`). ``σ`` is what
:meth:`EnsemblePoseModel.uncertainty` returns; the 95 % bound is ``K95 · σ``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi

from kinlearn.geometry.rotations import geodesic_angle, matrix_from_rpy, rpy_from_matrix
from kinlearn.model.trained import TrainedPoseModel

#: the error-norm distribution the calibration assumes (recorded in model.json)
DISTRIBUTION = "maxwell: |e| of an isotropic 3-D Gaussian, chi with 3 degrees of freedom"
K68 = float(chi(3).ppf(0.682689492))  # 1.8785
K95 = float(chi(3).ppf(0.95))  # 2.7955
K50 = float(chi(3).ppf(0.5))  # 1.5382, the median of |e| / σ
POINTS = ("anchor", "mean")  # the point prediction: member 0, or the members' mean
OUTPUTS = ("tip", "angle")  # σ of the tip position (m) and of the rotation angle (rad)


def member_prefix(k: int) -> str:
    """The tensor-name prefix of member ``k`` in the model folder."""
    return f"member{k}."


@dataclass(frozen=True)
class Uncertainty:
    """Per-sample calibrated σ (the Maxwell scale, see the module docstring)."""

    tip: np.ndarray  # m
    angle: np.ndarray  # rad
    calibrated: bool

    @property
    def tip_bound_mm(self) -> np.ndarray:
        """The predicted 95 % bound of the tip error, mm."""
        return K95 * self.tip * 1e3

    @property
    def angle_bound_deg(self) -> np.ndarray:
        """The predicted 95 % bound of the rotation error, degrees."""
        return K95 * np.degrees(self.angle)


def calibrated_sigma(spread: np.ndarray, params: dict | None) -> np.ndarray:
    """``σ = √((a s)² + b²)`` with ``params = {"scale": a, "floor": b}`` (None: a = 1, b = 0)."""
    a = 1.0 if params is None else float(params["scale"])
    b = 0.0 if params is None else float(params["floor"])
    return np.sqrt((a * spread) ** 2 + b * b)


class EnsemblePoseModel(TrainedPoseModel):
    """The pose of ``members`` (the anchor's or their mean, ``point``) and its calibrated
    uncertainty (module docstring)."""

    def __init__(
        self,
        members: list[TrainedPoseModel],
        *,
        robot_identity: dict,
        training_range: tuple[np.ndarray, np.ndarray],
        calibration: dict | None = None,
        meta: dict | None = None,
        point: str = "mean",
    ) -> None:
        if len(members) < 2:
            raise ValueError("an ensemble needs at least 2 members")
        if point not in POINTS:
            raise ValueError(f"point {point!r} not in {POINTS}")
        self.point = point
        super().__init__(
            members[0].spec,
            robot_identity=robot_identity,
            training_range=training_range,
            meta=meta,
        )
        self.members = list(members)
        self.calibration = None if calibration is None else dict(calibration)

    @property
    def size(self) -> int:
        return len(self.members)

    # -- the model folder ---------------------------------------------------------------
    def weights(self) -> dict[str, np.ndarray]:
        out = {}
        for k, m in enumerate(self.members):
            out.update({member_prefix(k) + name: a for name, a in m.weights().items()})
        return out

    def diagnostics(self, theta: np.ndarray) -> dict:
        return self.members[0].diagnostics(theta)

    # -- the pose -----------------------------------------------------------------------
    def member_poses(self, theta: np.ndarray) -> np.ndarray:
        """``(M, N, 6)`` every member's pose of the batch ``theta (N, n)``."""
        th, _ = self._check(theta)
        return np.stack([m.pose(th) for m in self.members])

    @staticmethod
    def _mean(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(M, N, 6)`` → mean pose ``(N, 6)`` and the mean rotations ``(N, 3, 3)``."""
        R = matrix_from_rpy(poses[..., 3:])  # (M, N, 3, 3)
        U, _, Vt = np.linalg.svd(R.mean(axis=0))
        D = np.ones(U.shape[:-1])
        D[..., -1] = np.sign(np.linalg.det(U @ Vt))
        Rm = (U * D[..., None, :]) @ Vt
        mean = np.empty(poses.shape[1:])
        mean[:, :3] = poses[..., :3].mean(axis=0)
        mean[:, 3:] = rpy_from_matrix(Rm)
        return mean, Rm

    def _centre(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(M, N, 6)`` → the point pose ``(N, 6)``, its rotations ``(N, 3, 3)`` and the
        poses the spread is taken over (the bootstraps for the anchor, all for the mean)."""
        if self.point == "anchor":
            return poses[0], matrix_from_rpy(poses[0, :, 3:]), poses[1:]
        mean, Rm = self._mean(poses)
        return mean, Rm, poses

    def pose(self, theta: np.ndarray) -> np.ndarray:
        if self.point == "anchor":
            return self.members[0].pose(theta)
        th, single = self._check(theta)
        mean, _ = self._mean(self.member_poses(th))
        return mean[0] if single else mean

    def pose_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.point == "anchor":
            return self.members[0].pose_and_jacobian(theta)
        th, single = self._check(theta)
        if single:
            parts = [m.pose_and_jacobian(th[0]) for m in self.members]
            poses = np.stack([p for p, _ in parts])[:, None]
            J = np.mean([j for _, j in parts], axis=0)[None]
        else:
            parts = [m.pose_and_jacobian(th) for m in self.members]
            poses = np.stack([p for p, _ in parts])
            J = np.mean([j for _, j in parts], axis=0)
        mean, _ = self._mean(poses)
        return (mean[0], J[0]) if single else (mean, J)

    # -- the uncertainty ----------------------------------------------------------------
    def spread(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw per-axis spreads ``(s_P (N,) m, s_R (N,) rad)`` of the members."""
        th, _ = self._check(theta)
        centre, Rc, others = self._centre(self.member_poses(th))
        dof = 3 * (len(self.members) - 1)  # M - 1 deviations from the mean, or bootstraps
        dp = np.sum((others[..., :3] - centre[:, :3]) ** 2, axis=(0, 2))
        w = geodesic_angle(matrix_from_rpy(others[..., 3:]), Rc[None])
        dr = np.sum(w**2, axis=0)
        return np.sqrt(dp / dof), np.sqrt(dr / dof)

    def uncertainty(self, theta: np.ndarray, *, batch: int = 8192) -> Uncertainty:
        """Calibrated σ of the tip position (m) and rotation (rad) per configuration."""
        th, single = self._check(theta)
        tips, angles = [], []
        for s in range(0, len(th), batch):
            sp, sr = self.spread(th[s : s + batch])
            tips.append(sp)
            angles.append(sr)
        sp, sr = np.concatenate(tips), np.concatenate(angles)
        cal = self.calibration or {}
        u = Uncertainty(
            tip=calibrated_sigma(sp, cal.get("tip")),
            angle=calibrated_sigma(sr, cal.get("angle")),
            calibrated=bool(cal.get("tip")),
        )
        if single:
            return Uncertainty(u.tip[0:1], u.angle[0:1], u.calibrated)
        return u


def has_uncertainty(model) -> bool:
    """Whether ``model`` predicts its own error (an ensemble)."""
    return callable(getattr(model, "uncertainty", None))
