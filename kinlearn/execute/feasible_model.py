"""The model as the IK sees it on a robot with a feasible set: through the projection onto it.

A robot's commands may have to lie in a polytope beyond the box of its limits
(:mod:`kinlearn.hal.feasible_set`: a tendon robot's common-mode bands and strain limits).
Every IK scheme here searches a box (the model's training range ∩ the limits). Rather
than teach each one general constraints, the IK runs on

    f̃(θ) = f(Π(θ)),    Π(θ) = argmin_x ‖x − θ‖²  s.t.  A x ≤ b',  lo ≤ x ≤ hi,

the model seen through the Euclidean projection onto the feasible set (shrunk by a
margin, ``b'``) ∩ the IK's box, and the executor commands ``Π(θ)``. Inside, ``Π`` is the
identity and nothing changes; outside, moving θ across a face does not move the pose, so
the IK's steps there are the projected ones. Its Jacobian is ``J(Π(θ)) · D`` with ``D``
the projector onto the null space of the faces active at ``Π(θ)`` (``I`` inside), so the
IK's damped steps see no pull out of the set. Every planned command is then inside the
feasible set and the box, and the model is only asked about commands there.
"""

from __future__ import annotations

import numpy as np

from kinlearn.hal.feasible_set import FeasibleSet


class FeasibleModel:
    """``model`` through the projection onto ``feasible`` (shrunk by ``margin``) ∩ the box."""

    def __init__(self, model, feasible: FeasibleSet, lower, upper, *, margin: float = 0.05):
        self.model = model
        self.region = feasible.shrunk(margin)
        self.lower = np.asarray(lower, dtype=np.float64)
        self.upper = np.asarray(upper, dtype=np.float64)

    @property
    def robot_identity(self) -> dict:
        return self.model.robot_identity

    def __getattr__(self, name):  # training_range and the like come from the model
        return getattr(self.model, name)

    def project(self, theta: np.ndarray) -> np.ndarray:
        """``Π(θ)`` for ``(n,)`` or ``(N, n)``."""
        return self.region.project(theta, lower=self.lower, upper=self.upper)

    def _derivative(self, theta: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``D (N, n, n)``: ``I`` where ``θ`` is inside, else the null-space projector of the
        faces (rows and box sides) active at ``x = Π(θ)``."""
        N, n = x.shape
        D = np.broadcast_to(np.eye(n), (N, n, n)).copy()
        moved = np.any(np.abs(theta - x) > 1e-12, axis=1)
        A, b = self.region.A, self.region.b
        tol = 1e-9
        for k in np.flatnonzero(moved):
            rows = [A[i] for i in np.flatnonzero(A @ x[k] >= b - tol)]
            rows += [np.eye(n)[j] for j in np.flatnonzero(x[k] <= self.lower + tol)]
            rows += [np.eye(n)[j] for j in np.flatnonzero(x[k] >= self.upper - tol)]
            if rows:
                C = np.array(rows)
                D[k] = np.eye(n) - np.linalg.pinv(C) @ C
        return D

    def pose(self, theta: np.ndarray) -> np.ndarray:
        return self.model.pose(self.project(theta))

    def pose_and_jacobian(self, theta: np.ndarray):
        theta = np.asarray(theta, dtype=np.float64)
        th = np.atleast_2d(theta)
        x = self.project(th)
        P, J = self.model.pose_and_jacobian(x)
        J = J @ self._derivative(th, x)
        return (P[0], J[0]) if theta.ndim == 1 else (P, J)

    def frame_and_jacobian(self, theta: np.ndarray):
        theta = np.asarray(theta, dtype=np.float64)
        th = np.atleast_2d(theta)
        x = self.project(th)
        direct = getattr(self.model, "frame_and_jacobian", None)
        if direct is None:
            from kinlearn.execute.ik_qp import frame_and_jacobian

            p, R, Jp, Jw, _ = frame_and_jacobian(self.model, x)
        else:
            p, R, Jp, Jw = direct(x)
        D = self._derivative(th, x)
        Jp, Jw = Jp @ D, Jw @ D
        if theta.ndim == 1:
            return p[0], R[0], Jp[0], Jw[0]
        return p, R, Jp, Jw
