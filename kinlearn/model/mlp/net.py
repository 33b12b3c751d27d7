"""``MLPNet``: ``y(θ) = [P̃; R]`` by an MLP, and its rate ``J(θ)·Δθ`` by forward mode.

Per layer ``z = W h + b``, ``h' = σ(z)``; the tangent rides along: ``Δz = W Δh``,
``Δh' = σ'(z) ⊙ Δz`` (``mode="tangent"``; ``"jvp"``: ``torch.func.jvp``), never a
per-sample Jacobian.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from kinlearn.model.mlp.spec import OUTPUTS, MLPSpec


def activation(name: str, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``σ(z)`` and ``σ'(z)``."""
    if name == "tanh":
        t = torch.tanh(z)
        return t, 1 - t * t
    s = torch.sigmoid(z)
    if name == "softplus":
        return nn.functional.softplus(z), s
    return z * s, s * (1 + z * (1 - s))  # silu


class MLPNet(nn.Module):
    def __init__(self, spec: MLPSpec, *, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.spec = spec
        sizes = (spec.encoded_dim, *spec.layers, OUTPUTS)
        self.W = nn.ParameterList()
        self.b = nn.ParameterList()
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(a)
            w = (2 * torch.rand(b, a, generator=generator) - 1) * bound * math.sqrt(3)
            self.W.append(nn.Parameter(w))
            self.b.append(nn.Parameter(torch.zeros(b)))
        self.register_buffer("rev", torch.tensor(spec.revolute, dtype=torch.bool))
        self.register_buffer("offset", torch.tensor(spec.input_offset, dtype=torch.float32))
        self.register_buffer("scale", torch.tensor(spec.input_scale, dtype=torch.float32))

    def _encode(self, theta, dtheta=None):
        u = (theta - self.offset) / self.scale
        lin = u[:, ~self.rev]
        ang = theta[:, self.rev]
        x = torch.cat([lin, torch.sin(ang), torch.cos(ang)], dim=1)
        if dtheta is None:
            return x, None
        du = dtheta / self.scale
        da = dtheta[:, self.rev]
        dx = torch.cat([du[:, ~self.rev], torch.cos(ang) * da, -torch.sin(ang) * da], dim=1)
        return x, dx

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        h, _ = self._encode(theta)
        last = len(self.W) - 1
        for k, (W, b) in enumerate(zip(self.W, self.b, strict=True)):
            z = h @ W.T + b
            h = z if k == last else activation(self.spec.activation, z)[0]
        return h

    def value_and_rate(self, theta, dtheta, *, mode: str = "tangent"):
        if mode == "jvp":
            return torch.func.jvp(self.forward, (theta,), (dtheta,))
        if mode != "tangent":
            raise ValueError(f"unknown rate mode {mode!r}")
        h, dh = self._encode(theta, dtheta)
        last = len(self.W) - 1
        for k, (W, b) in enumerate(zip(self.W, self.b, strict=True)):
            z, dz = h @ W.T + b, dh @ W.T
            if k == last:
                h, dh = z, dz
            else:
                h, ds = activation(self.spec.activation, z)
                dh = ds * dz
        return h, dh

    def tensors(self) -> dict[str, torch.Tensor]:
        out = {}
        for k, (W, b) in enumerate(zip(self.W, self.b, strict=True)):
            out[f"mlp.W{k}"], out[f"mlp.b{k}"] = W, b
        return out
