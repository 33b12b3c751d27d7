"""``ChainNet``: the whole tip pose as a learned product of per-control matrices.

A serial chain's forward kinematics is a product of one transform per joint,
``T(θ) = T_0 · Rot(θ_1) · T_1 ⋯ Rot(θ_n) · T_n``, and every entry of a revolute
joint's ``Rot(θ)`` is ``a + b cos θ + c sin θ``. ``ChainNet`` learns that form with
no robot constants, only the structure (a tensor train with trigonometric cores):

    M_k(θ) = Σ_f φ_f(u_{c(k)}) G_{k,f}              (r × r, learned G; core k, control c(k))
    φ(u)   = [1, cos u, sin u, …, cos H u, sin H u]
    H(θ)   = M_1(θ) M_2(θ) ⋯ M_K(θ) V               (r × q, learned V)
    y(θ)     = W vec H(θ) + b = [P̃ (3); R (9, row-major)]

with ``u_i = θ_i`` for revolute controls and ``u_i = (θ_i − μ_i)/s_i`` otherwise (the
training range mapped onto [−π/2, π/2]). With ``r = 4, q = 4, H = 1`` (``V = I``) this
contains every revolute serial chain exactly: ``H`` is then the tip's homogeneous
transform (tests/model/test_chain_net.py builds the iiwa14 so); a larger rank is easier to
optimise.

A control may drive more than one core (``slots``: the control of each core, in product
order; by default each control once, in order). A constant-curvature segment is
``Rz(ψ) A(ρ) Rz(−ψ)``: with the slots ``ψ, ρ, ψ`` it is a product of three one-control
matrices of rank 4, while with ``ρ, ψ`` alone the bending plane has to be carried through
the rank (on the soft robot rank 16 fitted its own training rows to 0.8 mm and 2.3°). The
rate needs no change: a repeated control's tangent enters each of its cores, and forward
mode sums them. ``P̃ = (P − μ_P)/s_P`` as in
:mod:`kinlearn.model.cells.net`, so ``Δy = J Δθ`` still holds on normalised quantities; the
rotation entries are used as they are. The pose is read from ``y``: ``P`` and the ZYX
angles of ``R`` (:mod:`kinlearn.model.chain.evaluator`).

The rate ``J(θ)·Δθ`` for a batch is forward mode, one tangent carried with the value:

    Δ(M_i h) = ΔM_i h + M_i Δh,   ΔM_i = Σ_f φ'_f(u_i) Δu_i G_{i,f}

(:meth:`ChainNet.value_and_rate`, ``mode="tangent"``; ``"jvp"`` is the same by
``torch.func.jvp``), never a per-sample Jacobian; :meth:`ChainNet.explicit_rate` forms
those and is only the reference for tests and benchmarks.

Why one product for all four outputs and not four independent cells as in the paper:
the position and the rotation come from the same joint transforms, and learning them
together pins those down. On the iiwa14 (30 motions, 13,159 rows, whole motions of
another seed held out, 6,000 steps), four separate product cells (a norm head for roll and
yaw, a hemisphere head for pitch) reached 3.2 mm / 1.5° and one shared product
0.8 mm / 0.2° (a scratch experiment, not shipped; ``tools/fit_scaling.py --set
architecture=chain`` measures the shipped model the same way).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from kinlearn.model.chain.spec import OUTPUTS, ChainSpec


def near_identity_cores(n: int, F: int, r: int, harmonics: int, randn) -> torch.Tensor:
    """``n`` trigonometric cores of ``F`` features, ``r × r``: the constant feature near the
    identity (so the n-fold product stays O(1) at the start, with no blow-up or vanishing with
    depth), the harmonics small and random. ``randn(*shape)``: the caller's seeded draw."""
    G = 0.3 * randn(n, F, r, r) / math.sqrt(r * harmonics)
    G[:, 0] = torch.eye(r, dtype=G.dtype) + 0.05 * randn(n, r, r)
    return G


class ChainNet(nn.Module):
    """``y(θ)`` (normalised ``[P̃; R]``) and its rate ``J(θ)·Δθ``."""

    def __init__(
        self,
        spec: ChainSpec,
        *,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        self.spec = spec
        n, F, r, q = spec.n_cores, spec.n_features, spec.rank, spec.columns

        def randn(*shape):
            return torch.randn(*shape, generator=generator, dtype=dtype)

        self.G = nn.Parameter(near_identity_cores(n, F, r, spec.harmonics, randn))
        self.V = nn.Parameter(randn(r, q) / math.sqrt(r))
        bound = 1.0 / math.sqrt(r * q)

        def uniform(*shape):
            return bound * (2 * torch.rand(*shape, generator=generator, dtype=dtype) - 1)

        self.W = nn.Parameter(uniform(OUTPUTS, r * q))
        self.b = nn.Parameter(uniform(OUTPUTS))
        # Per core (a control's normalisation repeated on each of its cores).
        c = list(spec.core_controls)
        self.register_buffer("slots", torch.tensor(c, dtype=torch.long))
        self._reorder = bool(spec.slots) and c != list(range(spec.n_inputs))
        self.register_buffer("offset", torch.tensor(spec.input_offset, dtype=dtype)[c])
        self.register_buffer("scale", torch.tensor(spec.input_scale, dtype=dtype)[c])
        self.register_buffer("k", torch.arange(1, spec.harmonics + 1, dtype=dtype))

    def _features(self, theta: torch.Tensor, dtheta: torch.Tensor | None = None):
        """``φ(u) (B, K, F)`` per core and, with ``dtheta``, its increment ``φ'(u) Δu``."""
        if self._reorder:
            theta = theta[..., self.slots]
            dtheta = None if dtheta is None else dtheta[..., self.slots]
        u = (theta - self.offset) / self.scale
        ku = u[..., None] * self.k
        c, s = torch.cos(ku), torch.sin(ku)
        phi = torch.cat([torch.ones_like(u)[..., None], c, s], -1)
        if dtheta is None:
            return phi, None
        kdu = (dtheta / self.scale)[..., None] * self.k
        dphi = torch.cat([torch.zeros_like(u)[..., None], -s * kdu, c * kdu], -1)
        return phi, dphi

    def _cores(self, phi: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(B, K, F)`` → ``K`` cores ``M_k (B, r, r)``.

        Unbound once: indexing ``M[i]`` in the loop would make autograd write a full-size
        zero gradient per control (measured: 3x slower steps).
        """
        n, F, r = self.G.shape[0], self.G.shape[1], self.G.shape[2]
        M = torch.bmm(phi.transpose(0, 1), self.G.reshape(n, F, r * r))
        return M.reshape(n, -1, r, r).unbind(0)

    def _readout(self, h: torch.Tensor) -> torch.Tensor:
        return h.flatten(1) @ self.W.T

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        phi, _ = self._features(theta)
        M = self._cores(phi)
        h = self.V.expand(theta.shape[0], -1, -1)
        for i in range(len(M) - 1, -1, -1):
            h = M[i] @ h
        return self._readout(h) + self.b

    def value_and_rate(
        self, theta: torch.Tensor, dtheta: torch.Tensor, *, mode: str = "tangent"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``y(θ)`` and ``J(θ)·Δθ`` for a batch, by forward mode."""
        if mode == "jvp":
            return torch.func.jvp(self.forward, (theta,), (dtheta,))
        if mode != "tangent":
            raise ValueError(f"unknown rate mode {mode!r}")
        phi, dphi = self._features(theta, dtheta)
        M, dM = self._cores(phi), self._cores(dphi)
        h = self.V.expand(theta.shape[0], -1, -1)
        dh = torch.zeros_like(h)
        for i in range(len(M) - 1, -1, -1):
            dh = dM[i] @ h + M[i] @ dh
            h = M[i] @ h
        return self._readout(h) + self.b, self._readout(dh)

    def explicit_rate(self, theta: torch.Tensor, dtheta: torch.Tensor) -> torch.Tensor:
        """Reference only: each sample's 12 × n Jacobian, then ``J·Δθ``."""
        J = torch.func.vmap(torch.func.jacrev(lambda t: self.forward(t[None])[0]))(theta)
        return torch.einsum("boi,bi->bo", J, dtheta)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {"chain.G": self.G, "chain.V": self.V, "chain.W": self.W, "chain.b": self.b}
