"""The feasible set of a robot's commands beyond its per-control box: a polytope.

Some robots cannot take every command inside their position limits. A tendon-driven
continuum section has three tendons for two bending directions: pulling all three at
once only loads the backbone (the servos fight), letting them all out makes them slack,
and the backbone's elastic range is a strain limit on its bend, not a box per tendon.
Such a set is described in the robot config (:class:`TendonSectionsConfig`) and becomes a
polytope ``{θ : A θ ≤ b}`` with one name per row (:class:`FeasibleSet`), inside the box
of the position limits. The HAL refuses a command outside it (``Robot.write``), the
excitation stays inside it and the IK searches inside it (with the model's training range).

**Tendon sections** (Webster & Jones 2010, constant curvature, nominal routing): section
``k`` bends by ``b_k = θ_k [cos φ_k, sin φ_k]`` (bend angle θ_k in the plane φ_k); tendon
``i`` of section ``k`` at angle ``β_{k,i}`` and radius ``r`` runs through sections ``1..k``,
so its displacement (pulled in, m) is ``u_{k,i} = r e(β_{k,i})·Σ_{j≤k} b_j + c_k/3`` with
``e(β) = [cos β, sin β]`` and ``c_k`` the section's common mode. For three tendons at 120°,
``Σ_i e e^T = 3/2 I`` and ``Σ_i e = 0``, hence ``c_k = Σ_i u_{k,i}`` and
``Σ_{j≤k} b_j = 2/(3r) Σ_i u_{k,i} e(β_{k,i})``: the bends are linear in ``u``. Rows:

- ``section k common mode``: ``c_min ≤ Σ_i u_{k,i} ≤ c_max`` (m). ``c = 0`` keeps every
  tendon at its pretension on an ideal arc; ``c > 0`` pulls all three tighter (more
  tension, more compression) up to ``c_max``; below ``c_min`` they go slack;
- ``section k strain``: the backbone's bending strain ``ε = κ d/2 = θ_k d / (2 L_k) ≤
  ε_max``, i.e. ``|b_k| ≤ θ_max = 2 ε_max L_k / d``, as a regular polygon of ``sides``
  sides inscribed in that circle (``e(ψ_m)·b_k ≤ θ_max cos(π/sides)``), so the polytope is
  inside the strain limit.

The strain limit is on the commanded (nominal constant-curvature) bend; the true strain
under gravity differs by the sag (``robots/softtendon/README.md`` reports it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class TendonSection(_Strict):
    """One section of a tendon-driven continuum robot (base to tip order)."""

    controls: list[str] = Field(min_length=3, max_length=3, description="its 3 tendons")
    length: float = Field(gt=0, description="m, of the backbone")
    tendon_angles_deg: list[float] = Field(
        min_length=3, max_length=3, description="deg, of each tendon about the backbone"
    )
    strain_limit: float = Field(gt=0, le=0.1, description="backbone bending strain, 1")
    common_mode: list[float] = Field(
        min_length=2, max_length=2, description="m, [min, max] of the 3 displacements' sum"
    )

    @model_validator(mode="after")
    def _checks(self) -> TendonSection:
        lo, hi = self.common_mode
        if not lo < hi:
            raise ValueError("common_mode must be [min, max] with min < max")
        a = np.radians(self.tendon_angles_deg)
        e = np.stack([np.cos(a), np.sin(a)], axis=1)
        if np.max(np.abs(e.T @ e - 1.5 * np.eye(2))) > 1e-6 or np.max(np.abs(e.sum(0))) > 1e-6:
            raise ValueError("tendon_angles_deg must be three angles 120 deg apart")
        return self


class TendonSectionsConfig(_Strict):
    """``feasible_set`` of a tendon-driven continuum robot (see the module docstring)."""

    kind: str = Field(pattern="^tendon_sections$")
    rod_diameter: float = Field(gt=0, le=0.02, description="m, the backbone rod")
    tendon_radius: float = Field(gt=0, le=0.1, description="m, routing radius")
    pretension: float = Field(ge=0, description="N, each tendon at zero displacement")
    pull_only: bool = Field(True, description="tendons only pull (slack below zero tension)")
    polygon_sides: int = Field(16, ge=6, le=64)
    sections: list[TendonSection] = Field(min_length=1, max_length=8)

    @model_validator(mode="after")
    def _pull(self) -> TendonSectionsConfig:
        if not self.pull_only:
            raise ValueError("pull_only: tendons can only pull (true)")
        return self

    def bend_limit(self, k: int) -> float:
        """rad, the largest bend of section ``k`` within its strain limit."""
        s = self.sections[k]
        return 2.0 * s.strain_limit * s.length / self.rod_diameter

    def bend_maps(self, controls: list[str]) -> list[np.ndarray]:
        """``M_k`` (2, n) per section with ``b_k = M_k u`` (nominal routing)."""
        n = len(controls)
        index = {c: i for i, c in enumerate(controls)}
        sums, out = [], []
        for s in self.sections:
            a = np.radians(s.tendon_angles_deg)
            S = np.zeros((2, n))
            for name, beta in zip(s.controls, a, strict=True):
                S[:, index[name]] = (2.0 / (3.0 * self.tendon_radius)) * np.array(
                    [math.cos(beta), math.sin(beta)]
                )
            out.append(S - (sums[-1] if sums else 0.0))
            sums.append(S)
        return out

    def feasible_set(self, controls: list[str]) -> FeasibleSet:
        n = len(controls)
        index = {c: i for i, c in enumerate(controls)}
        rows, bounds, names = [], [], []
        m = self.polygon_sides
        for k, (s, M) in enumerate(zip(self.sections, self.bend_maps(controls), strict=True)):
            one = np.zeros(n)
            for name in s.controls:
                one[index[name]] = 1.0
            lo, hi = s.common_mode
            rows += [one, -one]
            bounds += [hi, -lo]
            names += [f"section {k + 1} common mode (max)", f"section {k + 1} common mode (min)"]
            apothem = self.bend_limit(k) * math.cos(math.pi / m)
            for j in range(m):
                psi = 2.0 * math.pi * j / m
                rows.append(math.cos(psi) * M[0] + math.sin(psi) * M[1])
                bounds.append(apothem)
                names.append(f"section {k + 1} strain")
        return FeasibleSet(np.array(rows), np.array(bounds), tuple(names), config=self)


@dataclass(frozen=True)
class FeasibleSet:
    """``{θ : A θ ≤ b}``; ``names[i]`` says what row ``i`` limits (see the module docstring)."""

    A: np.ndarray
    b: np.ndarray
    names: tuple[str, ...]
    config: TendonSectionsConfig | None = None

    def __post_init__(self):
        for key in ("A", "b"):
            a = np.array(getattr(self, key), dtype=np.float64, copy=True)
            a.setflags(write=False)
            object.__setattr__(self, key, a)

    @property
    def dof(self) -> int:
        return int(self.A.shape[1])

    def excess(self, theta: np.ndarray) -> np.ndarray:
        """``A θ − b`` (``(..., m)``): positive where a row is broken."""
        return np.asarray(theta, dtype=np.float64) @ self.A.T - self.b

    def contains(self, theta: np.ndarray, *, tol: float = 1e-9) -> np.ndarray | bool:
        """Whether ``θ`` (``(n,)`` or ``(N, n)``) is inside (within ``tol``)."""
        ok = np.all(self.excess(theta) <= tol, axis=-1)
        return bool(ok) if np.ndim(ok) == 0 else ok

    def first_violation(self, theta: np.ndarray, *, tol: float = 1e-9) -> str | None:
        """What the worst broken row of one ``θ`` says, or ``None`` inside."""
        e = self.excess(theta)
        i = int(np.argmax(e))
        if e[i] <= tol:
            return None
        name = self.names[i]
        if self.config is not None and name.endswith("strain"):
            k = int(name.split()[1]) - 1
            over = (e[i] + self.b[i]) / self.b[i]
            return f"{name} {over * self.config.sections[k].strain_limit * 100:.3g} % > " + (
                f"{self.config.sections[k].strain_limit * 100:.3g} %"
            )
        return f"{name} exceeded by {e[i]:.3g}"

    def shrunk(self, fraction: float) -> FeasibleSet:
        """The set with every row's bound moved inwards by ``fraction`` of the row's slack at
        ``x0`` (the Chebyshev-like centre :meth:`centre`): still convex, inside this one."""
        x0 = self.centre()
        slack = self.b - self.A @ x0
        return FeasibleSet(self.A, self.b - fraction * slack, self.names, config=self.config)

    def centre(self) -> np.ndarray:
        """A point deep inside: zero bends, the middle of each common-mode band."""
        cfg = self.config
        x = np.zeros(self.dof)
        if cfg is None:
            return x
        for i, name in enumerate(self.names):
            if name.endswith("common mode (max)"):
                lo = -self.b[i + 1]
                mid = 0.5 * (self.b[i] + lo)
                x = x + self.A[i] * (mid / 3.0)  # the row is the section's ones
        return x

    def project(
        self,
        theta: np.ndarray,
        *,
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
    ) -> np.ndarray:
        """The nearest point of the set (∩ the box ``[lower, upper]``) to each row of ``θ``:
        ``argmin ½‖x − θ‖²`` s.t. ``A x ≤ b``, ``lower ≤ x ≤ upper`` (DAQP); a row already
        inside is returned as it is."""
        import daqp

        x = np.array(np.atleast_2d(theta), dtype=np.float64)
        n = self.dof
        lo = np.full(n, -1e30) if lower is None else np.asarray(lower, dtype=np.float64)
        hi = np.full(n, 1e30) if upper is None else np.asarray(upper, dtype=np.float64)
        H = np.eye(n)
        A = np.array(self.A)  # DAQP wants writable buffers
        bu = np.concatenate([hi, self.b])
        bl = np.concatenate([lo, np.full(self.b.size, -1e30)])
        sense = np.zeros(bu.size, dtype=np.int32)
        for k, y in enumerate(x):
            if np.all(y >= lo) and np.all(y <= hi) and np.all(A @ y <= self.b):
                continue
            # DAQP's default primal tolerance (1e-6) is a micrometre of tendon: tighter
            sol, _, flag, _ = daqp.solve(H, -y, A, bu, bl, sense, primal_tol=1e-13)
            if flag < 1:
                raise ValueError(f"feasible set: projection failed (DAQP exit flag {flag})")
            x[k] = np.clip(sol, lo, hi)
        return x[0] if np.ndim(theta) == 1 else x

    def draw(self, rng: np.random.Generator, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """A random point of the set ∩ ``[lower, upper]``, spread over it: uniform in the
        box, then along each slab (two rows with opposite normals, e.g. a common mode)
        uniform between its faces, then projected onto the set (:meth:`project`). Without
        the second step a thin slab would leave nearly every point on one of its faces."""
        lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        y = rng.uniform(lower, upper)
        A, b = self.A, self.b
        for i, j in self._slabs():
            a = A[i]
            lo, hi = -b[j], b[i]
            y = y + (rng.uniform(lo, hi) - a @ y) * a / (a @ a)
        return self.project(y, lower=lower, upper=upper)

    def _slabs(self) -> list[tuple[int, int]]:
        """Pairs of rows with opposite normals (found once)."""
        cached = self.__dict__.get("_slab_pairs")
        if cached is None:
            A = self.A / np.linalg.norm(self.A, axis=1, keepdims=True)
            close = np.abs(A @ A.T + 1.0) < 1e-12
            cached = [(int(i), int(j)) for i, j in zip(*np.nonzero(np.triu(close, 1)), strict=True)]
            object.__setattr__(self, "_slab_pairs", cached)
        return cached

    def to_dict(self) -> dict:
        """What the robot's identity hashes (rounded there)."""
        return {"A": self.A.tolist(), "b": self.b.tolist()}
