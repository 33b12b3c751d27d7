"""``CompliantNet``: a learned chain evaluated at link angles deflected by a learned compliance.

A serial arm with elastic joints under gravity settles where each joint's spring balances
the gravity torque: the link angles are ``θ + δ`` with (elastostatics, Klimchik et al.)

    K δ = −∇U(θ + δ)  ≈  −∇U(θ)    (δ of milliradians: the second-order term is dropped)

where ``U`` is the gravity potential of the links (and a payload), ``g · Σ_k m_k z_k(θ)``.
Each centre of mass is a chain product, and the weighted sum of chain products is itself
one chain product: ``Σ_k T_1⋯T_k w_k = T_1 (w_1 + T_2 (w_2 + ⋯))``, i.e. the product of the
5 × 5 blocks ``[[T_k, T_k w_k], [0, 1]]``, so ``U`` is a scalar trigonometric chain of
rank 5. The model learns both chains and the diagonal compliance, no robot constants:

    U(θ)   = aᵀ N_1(u_1) ⋯ N_n(u_n) v,    N_i(u) = Σ_f φ_f(u) E_{i,f}     (r_U × r_U)
    δ(θ)   = s_c · c ⊙ ∇U(θ)                                            (c learned, from 0)
    y(θ)   = Chain(θ + δ(θ))                      (:class:`~kinlearn.model.chain.net.ChainNet`)

(``s_c = 1e-2`` keeps Adam's steps on ``c`` small against deflections of milliradians; the
sign and scale of ``U`` are learned with it.) At ``c = 0`` the model is the chain itself.
With prefix rows ``l_i = aᵀ N_1 ⋯ N_{i−1}`` and suffix columns ``ρ_i = N_{i+1} ⋯ N_n v``,

    ∂U/∂θ_i = l_i N'_i ρ_i,
    Δ(∂U/∂θ_i) = Δl_i N'_i ρ_i + l_i N''_i ρ_i Δθ_i + l_i N'_i Δρ_i,
    Δl_{i+1} = Δl_i N_i + l_i N'_i Δθ_i,   Δρ_{i−1} = N'_i ρ_i Δθ_i + N_i Δρ_i

(``N' = Σ_f φ'_f E_f / s_i``, ``N'' = Σ_f φ''_f E_f / s_i²``), so the rate
``J(θ)Δθ = J_chain(θ + δ) (Δθ + Δδ)`` is forward mode again, a handful of batched
matrix–vector products more than the chain's.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from kinlearn.model.chain.net import ChainNet, near_identity_cores
from kinlearn.model.compliant.spec import CompliantSpec

COMPLIANCE_SCALE = 1e-2


class CompliantNet(nn.Module):
    """``y(θ) = Chain(θ + δ(θ))`` (normalised ``[P̃; R]``) and its rate ``J(θ)·Δθ``."""

    def __init__(
        self,
        spec: CompliantSpec,
        *,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        self.spec = spec
        self.chain = ChainNet(spec.chain_spec(), generator=generator, dtype=dtype)
        n, F, r = spec.n_inputs, spec.potential_features, spec.potential_rank

        def randn(*shape):
            return torch.randn(*shape, generator=generator, dtype=dtype)

        self.E = nn.Parameter(near_identity_cores(n, F, r, spec.potential_harmonics, randn))
        self.a = nn.Parameter(randn(r) / math.sqrt(r))
        self.v = nn.Parameter(randn(r) / math.sqrt(r))
        self.c = nn.Parameter(torch.zeros(n, dtype=dtype))
        # False: the plain chain (a training schedule's first part, while c = 0)
        self.deflecting = True
        self.register_buffer("offset", torch.tensor(spec.input_offset, dtype=dtype))
        self.register_buffer("scale", torch.tensor(spec.input_scale, dtype=dtype))
        self.register_buffer("k", torch.arange(1, spec.potential_harmonics + 1, dtype=dtype))

    def _potential_cores(self, theta: torch.Tensor):
        """``N, N', N''`` stacked ``(n, B, r, r)`` (θ-derivatives of the cores)."""
        u = (theta - self.offset) / self.scale
        ku = u[..., None] * self.k
        c, s = torch.cos(ku), torch.sin(ku)
        ones, zeros = torch.ones_like(u)[..., None], torch.zeros_like(u)[..., None]
        k1 = self.k * (1.0 / self.scale)[:, None]  # (n, H): ∂(k u)/∂θ
        phi = torch.cat([ones, c, s], -1)
        d1 = torch.cat([zeros, -s * k1, c * k1], -1)
        d2 = torch.cat([zeros, -c * k1**2, -s * k1**2], -1)
        n, F, r = self.E.shape[0], self.E.shape[1], self.E.shape[2]
        E = self.E.reshape(n, F, r * r)
        f = torch.stack([phi, d1, d2]).transpose(1, 2).reshape(3 * n, -1, F)
        M = torch.bmm(f, E.repeat(3, 1, 1)).reshape(3, n, -1, r, r)
        return M[0], M[1], M[2]

    def deflection(self, theta: torch.Tensor, dtheta: torch.Tensor | None = None):
        """``δ(θ) (B, n)`` and, with ``dtheta``, its increment ``Δδ = (∂δ/∂θ) Δθ``."""
        N, N1, N2 = self._potential_cores(theta)
        n, B = N.shape[0], theta.shape[0]
        Ns = N.unbind(0)  # unbound once (indexing in the loops writes full-size gradients)
        left = [self.a.expand(B, -1)[:, None, :]]  # rows (B, 1, r)
        for i in range(n - 1):
            left.append(left[i] @ Ns[i])
        right = [self.v.expand(B, -1)[:, :, None]]  # columns (B, r, 1), from the right
        for i in range(n - 1, 0, -1):
            right.append(Ns[i] @ right[-1])
        L = torch.stack(left)  # (n, B, 1, r)
        R = torch.stack(right[::-1])  # (n, B, r, 1)
        lN1 = L @ N1  # (n, B, 1, r)
        scale = COMPLIANCE_SCALE * self.c
        delta = (lN1 @ R).reshape(n, B).T * scale
        if dtheta is None:
            return delta, None
        dt = dtheta.T.reshape(n, B, 1, 1)
        N1R = N1 @ R  # (n, B, r, 1)
        lN1s, N1Rs = (lN1 * dt).unbind(0), (N1R * dt).unbind(0)
        dl = [torch.zeros_like(left[0])]
        for i in range(n - 1):
            dl.append(dl[i] @ Ns[i] + lN1s[i])
        dr = [torch.zeros_like(right[0])]
        for i in range(n - 1, 0, -1):
            dr.append(N1Rs[i] + Ns[i] @ dr[-1])
        dL, dR = torch.stack(dl), torch.stack(dr[::-1])
        dgrad = dL @ N1R + (L @ N2 @ R) * dt + lN1 @ dR
        return delta, dgrad.reshape(n, B).T * scale

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        if not self.deflecting:
            return self.chain(theta)
        delta, _ = self.deflection(theta)
        return self.chain(theta + delta)

    def value_and_rate(
        self, theta: torch.Tensor, dtheta: torch.Tensor, *, mode: str = "tangent"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``y(θ)`` and ``J(θ)·Δθ`` for a batch, by forward mode."""
        if mode == "jvp":
            return torch.func.jvp(self.forward, (theta,), (dtheta,))
        if mode != "tangent":
            raise ValueError(f"unknown rate mode {mode!r}")
        if not self.deflecting:
            return self.chain.value_and_rate(theta, dtheta, mode="tangent")
        delta, ddelta = self.deflection(theta, dtheta)
        return self.chain.value_and_rate(theta + delta, dtheta + ddelta, mode="tangent")

    def explicit_rate(self, theta: torch.Tensor, dtheta: torch.Tensor) -> torch.Tensor:
        """Reference only: each sample's 12 × n Jacobian, then ``J·Δθ``."""
        J = torch.func.vmap(torch.func.jacrev(lambda t: self.forward(t[None])[0]))(theta)
        return torch.einsum("boi,bi->bo", J, dtheta)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {
            **self.chain.tensors(),
            "potential.E": self.E,
            "potential.a": self.a,
            "potential.v": self.v,
            "potential.c": self.c,
        }
