"""Ground-truth kinematics of a MuJoCo arm: batched FK, site Jacobian, collisions.

For evaluation and tests only (reached through ``MujocoArm.ground_truth()``).
The model's ``qpos`` must be exactly the arm's hinge angles, in control order.

- ``fk``: ``mj_kinematics`` per configuration, then the ``tip`` site's
  ``site_xpos`` / ``site_xmat`` (base = world frame).
- ``geometric_jacobian``: ``mj_kinematics`` + ``mj_comPos`` (which fills the
  ``cdof`` that ``mj_jacSite`` uses), then ``mj_jacSite``: ``ṗ = J_p q̇`` and
  ``ω = J_ω q̇`` in the world frame.
- ``in_collision``: ``mj_kinematics`` + ``mj_collision``; a configuration is in
  collision when any contact (link–link or link–floor, see the MJCF's
  ``contype``/``conaffinity`` and ``exclude`` pairs) is closer than ``clearance``.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from kinlearn.errors import ConfigError
from kinlearn.hal.ground_truth import GroundTruth


def load_mjcf(path: str | Path, *, field: str | None = None, file: str | Path | None = None):
    """``MjModel`` from an MJCF file; a missing or broken file is a ``ConfigError``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"MJCF file not found: {path}", file=file, field=field)
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as err:  # MuJoCo reports XML and compile errors as ValueError
        first = str(err).strip().splitlines()[0] if str(err).strip() else "invalid MJCF"
        raise ConfigError(f"invalid MJCF {path}: {first}", file=file, field=field) from None


def apply_tool_offset(model: mujoco.MjModel, site_id: int, offset) -> None:
    """Move a site by ``offset`` (m) given in the site's own frame (a tool on the flange)."""
    offset = np.asarray(offset, dtype=np.float64)
    if not np.any(offset):
        return
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, model.site_quat[site_id])
    model.site_pos[site_id] += R.reshape(3, 3) @ offset


class MujocoKinematics(GroundTruth):
    """Exact kinematics of the MJCF arm at its ``tip`` site (plus tool offset)."""

    def __init__(
        self,
        model: mujoco.MjModel | str | Path,
        *,
        robot_identity: dict,
        tip_site: str = "tip",
        tool_offset=(0.0, 0.0, 0.0),
    ) -> None:
        super().__init__(robot_identity)
        if not isinstance(model, mujoco.MjModel):
            model = load_mjcf(model)
        else:  # a private copy: we change site_pos and geom_margin
            model = _copy_model(model)
        self.model = model
        self.data = mujoco.MjData(model)
        try:
            self.site_id = int(model.site(tip_site).id)
        except KeyError:
            raise ConfigError(f"MJCF has no site {tip_site!r}", field="tip_site") from None
        apply_tool_offset(model, self.site_id, tool_offset)
        self.dof = int(model.nq)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def _batch(self, theta: np.ndarray) -> np.ndarray:
        theta = np.asarray(theta, dtype=np.float64)
        theta = np.atleast_2d(theta)
        if theta.shape[-1] != self.dof:
            raise ValueError(f"expected (N, {self.dof}) configurations, got {theta.shape}")
        return theta

    def fk(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta = self._batch(theta)
        m, d, s = self.model, self.data, self.site_id
        P = np.empty((theta.shape[0], 3))
        R = np.empty((theta.shape[0], 3, 3))
        for k, q in enumerate(theta):
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            P[k] = d.site_xpos[s]
            R[k] = d.site_xmat[s].reshape(3, 3)
        return P, R

    def tip_positions(self, theta: np.ndarray) -> np.ndarray:
        """``(N, n)`` → tip positions ``(N, 3)`` (m)."""
        return self.fk(theta)[0]

    def geometric_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta = self._batch(theta)
        m, d, s = self.model, self.data, self.site_id
        Jp = np.empty((theta.shape[0], 3, self.dof))
        Jw = np.empty((theta.shape[0], 3, self.dof))
        for k, q in enumerate(theta):
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, s)
            Jp[k] = self._jacp
            Jw[k] = self._jacr
        return Jp, Jw

    def frame_and_jacobian(self, theta: np.ndarray):
        """``fk`` and ``geometric_jacobian`` from one kinematics pass per configuration."""
        theta = np.asarray(theta, dtype=np.float64)
        th = self._batch(theta)
        m, d, s = self.model, self.data, self.site_id
        N = th.shape[0]
        P, R = np.empty((N, 3)), np.empty((N, 3, 3))
        Jp, Jw = np.empty((N, 3, self.dof)), np.empty((N, 3, self.dof))
        for k, q in enumerate(th):
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, s)
            P[k] = d.site_xpos[s]
            R[k] = d.site_xmat[s].reshape(3, 3)
            Jp[k] = self._jacp
            Jw[k] = self._jacr
        if theta.ndim == 1:
            return P[0], R[0], Jp[0], Jw[0]
        return P, R, Jp, Jw

    def in_collision(self, theta: np.ndarray, *, clearance: float = 0.0) -> np.ndarray:
        """``(N, n)`` → ``(N,)`` bool: any self- or floor contact closer than ``clearance`` (m)."""
        theta = self._batch(theta)
        m, d = self.model, self.data
        saved = m.geom_margin.copy()
        m.geom_margin[:] = max(float(clearance), 0.0)
        try:
            out = np.zeros(theta.shape[0], dtype=bool)
            for k, q in enumerate(theta):
                d.qpos[:] = q
                mujoco.mj_kinematics(m, d)
                mujoco.mj_collision(m, d)
                if d.ncon:
                    out[k] = bool(np.any(d.contact.dist[: d.ncon] < clearance))
            return out
        finally:
            m.geom_margin[:] = saved

    def contacts(self, theta: np.ndarray) -> list[tuple[str, str, float]]:
        """Contacts at one configuration as ``(geom1, geom2, distance)``, for diagnostics."""
        q = self._batch(theta)[0]
        m, d = self.model, self.data
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        return [
            (m.geom(c.geom1).name, m.geom(c.geom2).name, float(c.dist)) for c in d.contact[: d.ncon]
        ]


def _copy_model(model: mujoco.MjModel) -> mujoco.MjModel:
    import copy

    return copy.deepcopy(model)


def collision_checker(config) -> MujocoKinematics | None:
    """The robot config's ``collision_model`` (an MJCF) as a checker, or None if it names none.

    For keeping excitation motions clear of self- and floor contacts: use
    ``checker.in_collision(theta)``. The MJCF's ``qpos`` must be the config's controls.
    """
    if not config.collision_model:
        return None
    path = config.resolve(config.collision_model)
    model = load_mjcf(path, file=config.source, field="collision_model")
    if model.nq != len(config.controls):
        raise ConfigError(
            f"collision model has {model.nq} coordinates, the config {len(config.controls)}"
            " controls",
            file=config.source,
            field="collision_model",
        )
    return MujocoKinematics(model, robot_identity=config.robot_description().identity())
