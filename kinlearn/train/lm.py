"""Levenberg–Marquardt: the step rule for a small smooth least-squares objective.

The AugNet loss of a kind that gives its residuals (``objective.residuals``: per row a
vector ``r_i`` with ``L = mean_i ‖r_i‖²``; the chain's are √w1 (y − ŷ), √w2 (Δy − JΔθ)
and √w3 (RRᵀ − I), so ``L`` is the paper's loss, weights unchanged) is minimised by
damped Gauss–Newton steps on the flat parameter vector ``p`` (hundreds of entries):

    g = ∇L(p)                  (all rows, one backward pass)
    H = (2/n) Σ_{i∈S} J_iᵀ J_i  (J_i = ∂r_i/∂p on a random subset S of n rows)
    (H + λ (diag H + ε)) δ = −g,   p ← p + δ  if L(p + δ) < L(p)

λ follows Nielsen's rule on the gain ratio ρ = (L(p) − L(p + δ)) / (−gᵀδ − ½ δᵀHδ)
(actual over the quadratic model's decrease): accepted (ρ > 0), λ ← λ·max(1/3,
1 − (2ρ − 1)³) and ν ← 2; refused, λ ← λ·ν and ν ← 2ν (a few tries per iteration; none
accepted: ``p`` stays). The Gauss–Newton matrix needs far fewer rows than
the gradient: neighbouring rows of a motion (100 ms apart) are nearly repeats, and an
inexact ``H`` changes only the step, never the fixed point (``g`` is exact). ``J_i`` is
``torch.func``: ``vmap`` over rows of ``jacrev`` (one reverse pass per residual entry,
tens of them, not one forward tangent per parameter). The normal equations are solved
in float64 (Cholesky; the chain's parameters have gauge freedoms, ``M_k → A M_k A⁻¹``,
which make ``H`` singular and the damping necessary).

Several members of the same architecture (an ensemble) step together
(:class:`StackedLevenbergMarquardt`): their parameters stacked on a leading axis, one
``vmap`` more, one batched solve; each keeps its own λ and accepts or refuses its own step.
That saves calls, not arithmetic: the Jacobians and ``JᵀJ`` are per member, so five members
cost five times one (tools/bench_fit.py and notes: no faster than one after another).
"""

from __future__ import annotations

import math

import torch
from torch.func import functional_call, jacrev, vmap

from kinlearn.errors import ConfigError

#: damping: start, tries per iteration, floor of diag H
LAMBDA0, TRIES, DIAG_FLOOR = 1e-3, 6, 1e-9
#: the most parameters LM takes: its P × P matrix per member (float64) and O(P³) solve.
#: The iiwa14's chain (rank 4) has 556; the soft robot's (rank 16, 2 harmonics) 12,400.
MAX_PARAMETERS = 4096


class _Residuals(torch.nn.Module):
    """``objective.residuals(net, batch)`` as a module, so ``functional_call`` can swap the
    net's parameters (and ``vmap`` map over rows and members)."""

    def __init__(self, objective, net, *, weights, rate) -> None:
        super().__init__()
        self.objective, self.net, self.weights, self.rate = objective, net, weights, rate

    def forward(self, batch):
        return self.objective.residuals(self.net, batch, weights=self.weights, rate=self.rate)


class StackedLevenbergMarquardt:
    """LM (module docstring) for ``S`` nets of one architecture, stepped together."""

    def __init__(self, objective, nets, *, weights, rate, hessian_rows: int, generators) -> None:
        self.nets = list(nets)
        self.fn = _Residuals(objective, self.nets[0], weights=weights, rate=rate)
        self.names = [f"net.{k}" for k, _ in self.nets[0].named_parameters()]
        self.params = [list(net.parameters()) for net in self.nets]
        self.shapes = [p.shape for p in self.params[0]]
        self.sizes = [p.numel() for p in self.params[0]]
        if sum(self.sizes) > MAX_PARAMETERS:
            raise ConfigError(
                f"optimizer: lm takes at most {MAX_PARAMETERS} parameters (a P x P matrix "
                f"per member); this model has {sum(self.sizes)}: use adam",
                field="settings",
            )
        self.hessian_rows = hessian_rows
        self.generators = list(generators)
        self.lam = [LAMBDA0] * len(self.nets)
        self.nu = [2.0] * len(self.nets)
        self.objective, self.weights, self.rate = objective, weights, rate
        self.batch_type = None  # the objective's batch class (rebuilt from tensors per row)

    # -- flat parameters ------------------------------------------------------------
    def _flat(self, s: int) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self.params[s]])

    def _dict(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        pieces = torch.split(flat, self.sizes, dim=-1)
        lead = flat.shape[:-1]
        return {
            n: x.reshape(*lead, *sh)
            for n, x, sh in zip(self.names, pieces, self.shapes, strict=True)
        }

    @torch.no_grad()
    def _set(self, s: int, flat: torch.Tensor) -> None:
        for p, x in zip(self.params[s], torch.split(flat, self.sizes), strict=True):
            p.copy_(x.reshape(p.shape))

    # -- pieces -----------------------------------------------------------------------
    def _loss_grad(self, flat: torch.Tensor, data) -> tuple[float, torch.Tensor]:
        """``L`` (float64, the same sum as :meth:`_loss_at`) and ``∇L`` at ``flat``."""
        flat = flat.detach().requires_grad_(True)
        r = functional_call(self.fn, self._dict(flat), (data,))
        (g,) = torch.autograd.grad((r**2).sum(-1).mean(), flat)
        return float((r.detach().double() ** 2).sum(-1).mean()), g.double()

    @torch.no_grad()
    def _loss_at(self, flats: torch.Tensor, datas) -> list[float]:
        out = []
        for s, data in enumerate(datas):
            r = functional_call(self.fn, self._dict(flats[s]), (data,))
            out.append(float((r.double() ** 2).sum(-1).mean()))
        return out

    def _subsets(self, datas, generators) -> list[tuple[torch.Tensor, ...]]:
        """Per member: ``n`` of its rows drawn at random (its generator), as tensors."""
        n = min(self.hessian_rows, *(len(d) for d in datas))
        return [
            d.rows(torch.randperm(len(d), generator=g)[:n]).tensors()
            for d, g in zip(datas, generators, strict=True)
        ]

    def _gauss_newton(self, flats: torch.Tensor, subsets) -> torch.Tensor:
        """``(S, P, P)``: (2/n) Σ J_iᵀ J_i per member on its rows ``subsets[s]``."""
        make = self.batch_type
        k = len(subsets[0])

        def row_residual(flat, *row):
            one = make(*(t[None] for t in row))
            return functional_call(self.fn, self._dict(flat), (one,))[0]

        def member(flat, *rows):
            return vmap(jacrev(row_residual), in_dims=(None,) + (0,) * k)(flat, *rows)

        stacked = [torch.stack([sub[i] for sub in subsets]) for i in range(k)]
        J = vmap(member, in_dims=(0,) + (0,) * k)(flats, *stacked)  # (S, n, R, P)
        n = J.shape[1]
        J = J.reshape(J.shape[0], -1, J.shape[-1])
        return ((2.0 / n) * J.transpose(1, 2) @ J).double()  # float32 product: 2x faster

    # -- one iteration ------------------------------------------------------------------
    def step(self, datas, active) -> list[float]:
        """One LM iteration per active member on all rows of its ``datas[s]``; returns each
        member's loss before the step (the loop's training loss)."""
        S = len(self.nets)
        on = [s for s in range(S) if active[s]]
        losses = [0.0] * S
        if not on:
            return losses
        self.batch_type = type(datas[0])
        flats = torch.stack([self._flat(s) for s in on])
        grads = torch.zeros(len(on), flats.shape[1], dtype=torch.float64)
        for i, s in enumerate(on):
            losses[s], grads[i] = self._loss_grad(flats[i], datas[s])
        # positions into ``on``; a non-finite loss is left for the loop to report
        todo = [
            i for i, s in enumerate(on) if math.isfinite(losses[s]) and grads[i].isfinite().all()
        ]
        if not todo:
            return losses
        subsets = self._subsets([datas[s] for s in on], [self.generators[s] for s in on])
        H = self._gauss_newton(flats, subsets)
        D = torch.diagonal(H, dim1=1, dim2=2) + DIAG_FLOOR
        base = flats.double()
        for _ in range(TRIES):
            if not todo:
                break
            lam = torch.tensor([self.lam[on[i]] for i in todo], dtype=torch.float64)
            A = H[todo] + torch.diag_embed(lam[:, None] * D[todo])
            delta = _solve(A, -grads[todo])
            # the quadratic model's decrease, ½(−gᵀδ + λ δᵀDδ) (as (H + λD)δ = −g)
            pred = 0.5 * (-(grads[todo] * delta).sum(-1) + lam * (D[todo] * delta * delta).sum(-1))
            trial = base[todo] + delta
            new = self._loss_at(trial.to(flats.dtype), [datas[on[i]] for i in todo])
            still = []
            for i, loss, x, p in zip(todo, new, trial, pred.tolist(), strict=True):
                s = on[i]
                if loss < losses[s] and torch.isfinite(x).all():
                    self._set(s, x.to(flats.dtype))
                    rho = (losses[s] - loss) / p if p > 0 else 1.0
                    self.lam[s] = max(self.lam[s] * max(1 / 3, 1 - (2 * rho - 1) ** 3), 1e-12)
                    self.nu[s] = 2.0
                else:
                    self.lam[s] = min(self.lam[s] * self.nu[s], 1e12)
                    self.nu[s] *= 2.0
                    still.append(i)
            todo = still
        return losses


def _solve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``A x = b`` per member (A symmetric positive definite; falls back to lstsq; NaN
    where ``A`` is not finite, a step the caller refuses)."""
    finite = A.isfinite().flatten(1).all(-1)
    A = torch.where(finite[:, None, None], A, torch.eye(A.shape[-1], dtype=A.dtype))
    L, info = torch.linalg.cholesky_ex(A)
    x = torch.cholesky_solve(b[..., None], L)[..., 0]
    bad = info != 0
    if bad.any():
        x[bad] = torch.linalg.lstsq(A[bad], b[bad][..., None]).solution[..., 0]
    x[~finite] = math.nan
    return x
