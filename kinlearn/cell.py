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

ACTIVATIONS = ("sigmoid", "tanh", "silu", "softplus")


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
        """``x (B, in)`` shared by all copies → ``(copies, B, out)``."""
        h = torch.einsum("bi,koi->kbo", x, self.weights[0]) + self.biases[0][:, None, :]
        for w, b in zip(self.weights[1:], self.biases[1:], strict=True):
            h = torch.baddbmm(b[:, None, :], self._act(h), w.transpose(1, 2))
        return h

    def forward_tangent(
        self, x: torch.Tensor, dx: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward-mode differentiation by hand: ``(y, J·dx)``, each ``(copies, B, out)``.

        Propagates the tangent with the primal, ``dz_l = W_l da_{l−1}``,
        ``da_l = σ'(z_l) ⊙ dz_l``; primal and tangent share one batched matmul per layer.
        """
        B = x.shape[0]
        z = torch.einsum("bi,koi->kbo", torch.cat([x, dx], dim=0), self.weights[0])
        z, dz = z[:, :B] + self.biases[0][:, None, :], z[:, B:]
        slope = activation_and_slope(self.activation)
        for w, b in zip(self.weights[1:], self.biases[1:], strict=True):
            a, s = slope(z)
            h = torch.bmm(torch.cat([a, s * dz], dim=1), w.transpose(1, 2))
            z, dz = h[:, :B] + b[:, None, :], h[:, B:]
        return z, dz

    def arrays(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``[(W_l, b_l)]`` per layer, detached."""
        return [(w.detach(), b.detach()) for w, b in zip(self.weights, self.biases, strict=True)]
