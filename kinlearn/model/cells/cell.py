"""``Cell``: one MLP of the AugNet, held as ``copies`` independent networks of one shape.

A cell maps the (encoded, normalised) controls ``x`` to its outputs:

    h_0 = x,   h_l = σ(W_l h_{l-1} + b_l)   (l = 1..L),   y = W_{L+1} h_L + b_{L+1}

Cells of the same shape (e.g. the roll, pitch and yaw cells) are stored as one
stack of ``copies`` weight tensors ``W_l ∈ R^{copies × out × in}`` so that they
train in one batched matmul. The copies share no parameter and each keeps its own
loss, so Adam updates them exactly as if they were trained one by one.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from kinlearn.model.cells.spec import ACTIVATIONS


def activation_and_slope(name: str):
    """``f(z) -> (σ(z), σ'(z))`` in torch, for the hand-written tangent pass."""

    def sigmoid(z):
        s = torch.sigmoid(z)
        return s, s * (1.0 - s)

    def tanh(z):
        t = torch.tanh(z)
        return t, 1.0 - t * t

    def silu(z):
        s = torch.sigmoid(z)
        a = z * s
        return a, s + a * (1.0 - s)

    def softplus(z):
        return torch.nn.functional.softplus(z), torch.sigmoid(z)

    return {"sigmoid": sigmoid, "tanh": tanh, "silu": silu, "softplus": softplus}[name]


def activation_fn(name: str):
    """The torch activation called ``name`` (smooth ones only: the rate term needs σ')."""
    table = {
        "sigmoid": torch.sigmoid,
        "tanh": torch.tanh,
        "silu": torch.nn.functional.silu,
        "softplus": torch.nn.functional.softplus,
    }
    if name not in table:
        raise ValueError(f"unknown activation {name!r} (known: {', '.join(ACTIVATIONS)})")
    return table[name]


class Cell(nn.Module):
    """``copies`` MLPs ``in_dim → hidden… → out_dim`` with activation ``activation``."""

    def __init__(
        self,
        in_dim: int,
        hidden: tuple[int, ...],
        out_dim: int,
        *,
        activation: str = "silu",
        copies: int = 1,
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.in_dim = int(in_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.out_dim = int(out_dim)
        self.copies = int(copies)
        self.activation = activation
        self._act = activation_fn(activation)
        sizes = (self.in_dim, *self.hidden, self.out_dim)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            # torch.nn.Linear's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
            bound = 1.0 / math.sqrt(fan_in)
            w = torch.empty(self.copies, fan_out, fan_in, dtype=dtype)
            b = torch.empty(self.copies, fan_out, dtype=dtype)
            w.uniform_(-bound, bound, generator=generator)
            b.uniform_(-bound, bound, generator=generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    @property
    def n_layers(self) -> int:
        return len(self.weights)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, in)`` shared by all copies, or ``(copies, B, in)`` one per copy →
        ``(copies, B, out)``."""
        return cell_forward(x, list(self.weights), list(self.biases), self._act)

    def forward_tangent(
        self, x: torch.Tensor, dx: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward-mode differentiation by hand: ``(y, J·dx)``, each ``(copies, B, out)``.

        See :func:`cell_forward_tangent`.
        """
        return cell_forward_tangent(
            x, dx, list(self.weights), list(self.biases), activation_and_slope(self.activation)
        )

    def arrays(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``[(W_l, b_l)]`` per layer, detached."""
        return [(w.detach(), b.detach()) for w, b in zip(self.weights, self.biases, strict=True)]


def cell_forward(x: torch.Tensor, weights, biases, act) -> torch.Tensor:
    """The MLP stack on ``x``: ``(B, in)`` shared by all copies or ``(copies, B, in)``.

    ``weights[l] (copies, out, in)``, ``biases[l] (copies, out)``; returns
    ``(copies, B, out)``. Functional so that stacked trainings can pass views of
    one flat parameter (:class:`kinlearn.model.cells.net.AugNetStack`).
    """
    if x.dim() == 2:
        h = torch.einsum("bi,koi->kbo", x, weights[0]) + biases[0][:, None, :]
    else:
        h = torch.baddbmm(biases[0][:, None, :], x, weights[0].transpose(1, 2))
    for w, b in zip(weights[1:], biases[1:], strict=True):
        h = torch.baddbmm(b[:, None, :], act(h), w.transpose(1, 2))
    return h


def cell_forward_tangent(
    x: torch.Tensor, dx: torch.Tensor, weights, biases, slope
) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward-mode differentiation by hand: ``(y, J·dx)``, each ``(copies, B, out)``.

    Propagates the tangent with the primal, ``dz_l = W_l da_{l−1}``,
    ``da_l = σ'(z_l) ⊙ dz_l``. With ``x, dx (B, in)`` shared by all copies, primal and
    tangent share one batched matmul per layer; with ``(copies, B, in)`` (stacks) they
    take one each. ``slope`` from :func:`activation_and_slope`.
    """
    if x.dim() == 3:
        # Per-copy inputs (stacks of many copies): primal and tangent in separate
        # matmuls; concatenating them doubles the working set of every op beyond the
        # CPU cache and its slices' backward zero-fills it (measured: tools/bench_fit.py).
        z = torch.baddbmm(biases[0][:, None, :], x, weights[0].transpose(1, 2))
        dz = torch.bmm(dx, weights[0].transpose(1, 2))
        for w, b in zip(weights[1:], biases[1:], strict=True):
            a, s = slope(z)
            wt = w.transpose(1, 2)
            z, dz = torch.baddbmm(b[:, None, :], a, wt), torch.bmm(s * dz, wt)
        return z, dz
    B = x.shape[0]
    z = torch.einsum("bi,koi->kbo", torch.cat([x, dx], dim=0), weights[0])
    z, dz = z[:, :B] + biases[0][:, None, :], z[:, B:]
    for w, b in zip(weights[1:], biases[1:], strict=True):
        a, s = slope(z)
        h = torch.bmm(torch.cat([a, s * dz], dim=1), w.transpose(1, 2))
        z, dz = h[:, :B] + b[:, None, :], h[:, B:]
    return z, dz
