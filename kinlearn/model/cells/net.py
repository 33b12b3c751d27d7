"""``AugNet``: the paper's four cells (position; roll, pitch, yaw as [sin, cos]) and rate term.

Each cell ``c`` is an MLP ``y_c(θ)``; the augmented output is its rate
``Δy_c = J_c(θ)·Δθ`` with ``J_c = ∂y_c/∂θ``. The rate is computed for the whole
batch by forward-mode differentiation (``torch.func.jvp``): one primal and one
tangent pass, no per-sample Jacobian. :meth:`AugNet.explicit_rate` forms each
sample's Jacobian and exists only as the reference tests and benchmarks compare to.

Normalisation keeps ``Δy = J·Δθ`` exact. Inside the network
``θ̃ = (θ − μ_θ)/s_θ`` (one scale per control; ``Δθ̃ = Δθ/s_θ`` follows by the
chain rule since the JVP runs through it) and the position cell predicts
``ỹ = (P − μ_P)/s_P`` (one scale per output; its rate target is ``ΔP/s_P``). The
angle cells predict ``[sin, cos]`` unscaled. With ``sincos_inputs`` every
revolute control enters as ``[sin θ, cos θ]`` (prismatic ones as ``θ̃``); the JVP
pushes ``Δθ`` through that encoding too.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from kinlearn.model.cells.cell import Cell
from kinlearn.model.cells.spec import ARCHITECTURE_FIELDS, AugNetSpec


class AugNet(nn.Module):
    """Four cells; :meth:`forward` gives values, :meth:`value_and_rate` values and J·Δθ."""

    def __init__(
        self,
        spec: AugNetSpec,
        *,
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.spec = spec
        self.dtype = dtype
        self.cell_groups = nn.ModuleList()
        self.group_names: list[tuple[str, ...]] = []
        for names, hidden, out_dim in spec.groups():
            self.cell_groups.append(
                Cell(
                    spec.encoded_dim,
                    hidden,
                    out_dim,
                    activation=spec.activation,
                    copies=len(names),
                    dtype=dtype,
                    generator=generator,
                )
            )
            self.group_names.append(names)
        rev = torch.tensor(spec.revolute, dtype=torch.bool)
        self.register_buffer("_rev", rev, persistent=False)
        self.register_buffer(
            "_offset", torch.tensor(spec.input_offset, dtype=dtype), persistent=False
        )
        self.register_buffer(
            "_scale", torch.tensor(spec.input_scale, dtype=dtype), persistent=False
        )

    def encode(self, theta: torch.Tensor) -> torch.Tensor:
        tn = (theta - self._offset) / self._scale
        if not self.spec.sincos_inputs:
            return tn
        tr = theta[:, self._rev]
        return torch.cat([torch.sin(tr), torch.cos(tr), tn[:, ~self._rev]], dim=1)

    def forward(self, theta: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``θ (B, n)`` (physical units) → per group ``(copies, B, out)`` normalised outputs."""
        x = self.encode(theta)
        return tuple(cell(x) for cell in self.cell_groups)

    def encode_tangent(self, theta: torch.Tensor, dtheta: torch.Tensor):
        """Encoding and its tangent: ``Δθ̃ = Δθ/s``, ``Δ[sin θ, cos θ] = [cos θ, −sin θ]·Δθ``."""
        x = self.encode(theta)
        dn = dtheta / self._scale
        if not self.spec.sincos_inputs:
            return x, dn
        tr, dr = theta[:, self._rev], dtheta[:, self._rev]
        dx = torch.cat([torch.cos(tr) * dr, -torch.sin(tr) * dr, dn[:, ~self._rev]], dim=1)
        return x, dx

    def value_and_rate(
        self, theta: torch.Tensor, dtheta: torch.Tensor, *, mode: str = "tangent"
    ) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
        """Values and ``J(θ)·Δθ`` per group, by forward-mode differentiation over the batch.

        ``mode="jvp"``: ``torch.func.jvp`` of :meth:`forward`; ``mode="tangent"``: the same
        forward mode written out per layer (:meth:`Cell.forward_tangent`), which shares
        one matmul between primal and tangent and is faster. Both equal the explicit
        Jacobian product (tests).
        """
        if mode == "jvp":
            return torch.func.jvp(self.forward, (theta,), (dtheta,))
        if mode != "tangent":
            raise ValueError(f"unknown mode {mode!r}")
        x, dx = self.encode_tangent(theta, dtheta)
        outs = [cell.forward_tangent(x, dx) for cell in self.cell_groups]
        return tuple(o[0] for o in outs), tuple(o[1] for o in outs)

    def explicit_rate(self, theta: torch.Tensor, dtheta: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Reference only: each sample's Jacobian formed by reverse mode, then ``J·Δθ``.

        Keeps the graph (``create_graph``) so parameter gradients flow like the JVP's.
        """
        rates = [[] for _ in self.cell_groups]
        for k in range(theta.shape[0]):
            jac = torch.autograd.functional.jacobian(
                self.forward, theta[k : k + 1], create_graph=True, vectorize=True
            )
            for g, jg in enumerate(jac):  # (copies, 1, out, 1, n)
                rates[g].append(torch.einsum("kon,n->ko", jg[:, 0, :, 0, :], dtheta[k]))
        return tuple(torch.stack(r, dim=1) for r in rates)


class AugNetStack(nn.Module):
    """``S`` AugNets of one architecture (e.g. one per seed) trained as one stack.

    Each member keeps its own normalisation (its own training rows) and its own
    weights: cell group ``g`` (``k_g`` cells per member) becomes one :class:`Cell` of
    ``S·k_g`` copies, member-major (copy ``s·k_g + i`` is cell ``i`` of member ``s``).
    Inputs are per member, ``θ (S, B, n)``; outputs per group ``(S·k_g, B, out)``.
    No parameter row is shared between members, so a sum of the members' own losses
    gives each member exactly the gradient of its own loss.
    """

    def __init__(self, nets: Sequence[AugNet]) -> None:
        super().__init__()
        if not nets:
            raise ValueError("an AugNetStack needs at least one network")
        first = nets[0].spec
        for net in nets[1:]:
            for key in ARCHITECTURE_FIELDS:
                if getattr(net.spec, key) != getattr(first, key):
                    raise ValueError(f"stacked networks differ in {key}")
        self.specs = [net.spec for net in nets]
        self.n_stack = len(nets)
        self.group_names = list(nets[0].group_names)
        self.sincos_inputs = first.sincos_inputs
        self.cell_groups = nn.ModuleList()
        for g, names in enumerate(self.group_names):
            cell0 = nets[0].cell_groups[g]
            cell = Cell(
                cell0.in_dim,
                cell0.hidden,
                cell0.out_dim,
                activation=cell0.activation,
                copies=len(nets) * len(names),
                dtype=cell0.weights[0].dtype,
            )
            with torch.no_grad():
                for i in range(cell.n_layers):
                    cell.weights[i].copy_(torch.cat([n.cell_groups[g].weights[i] for n in nets]))
                    cell.biases[i].copy_(torch.cat([n.cell_groups[g].biases[i] for n in nets]))
            self.cell_groups.append(cell)
        dtype = nets[0].cell_groups[0].weights[0].dtype

        def per_member(key):
            values = [getattr(spec, key) for spec in self.specs]
            return torch.tensor(values, dtype=dtype)[:, None, :]  # (S, 1, n)

        rev = torch.tensor(first.revolute, dtype=torch.bool)
        self.register_buffer("_rev", rev, persistent=False)
        self.register_buffer("_offset", per_member("input_offset"), persistent=False)
        self.register_buffer("_scale", per_member("input_scale"), persistent=False)

    def copies(self, g: int) -> int:
        """Cells per member in group ``g``."""
        return len(self.group_names[g])

    def member_layers(self, s: int) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
        """Member ``s``'s layers as :class:`LearnedPoseModel` takes them: per group
        ``"+"``-joined names → ``[(W (k, out, in), b (k, out))]``."""
        out = {}
        for names, cell in zip(self.group_names, self.cell_groups, strict=True):
            k = len(names)
            out["+".join(names)] = [
                (w[s * k : (s + 1) * k].numpy().copy(), b[s * k : (s + 1) * k].numpy().copy())
                for w, b in cell.arrays()
            ]
        return out

    def encode(self, theta: torch.Tensor) -> torch.Tensor:
        """``θ (S, B, n)`` → network inputs ``(S, B, d)``, each member with its normalisation."""
        tn = (theta - self._offset) / self._scale
        if not self.sincos_inputs:
            return tn
        tr = theta[..., self._rev]
        return torch.cat([torch.sin(tr), torch.cos(tr), tn[..., ~self._rev]], dim=-1)

    def encode_tangent(self, theta: torch.Tensor, dtheta: torch.Tensor):
        """As :meth:`AugNet.encode_tangent`, per member."""
        x = self.encode(theta)
        dn = dtheta / self._scale
        if not self.sincos_inputs:
            return x, dn
        tr, dr = theta[..., self._rev], dtheta[..., self._rev]
        dx = torch.cat([torch.cos(tr) * dr, -torch.sin(tr) * dr, dn[..., ~self._rev]], dim=-1)
        return x, dx

    def _per_copy(self, x: torch.Tensor, g: int) -> torch.Tensor:
        k = self.copies(g)
        return x if k == 1 else x.repeat_interleave(k, dim=0)

    def forward(self, theta: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``θ (S, B, n)`` → per group ``(S·k, B, out)`` normalised outputs."""
        x = self.encode(theta)
        return tuple(cell(self._per_copy(x, g)) for g, cell in enumerate(self.cell_groups))

    def value_and_rate(self, theta: torch.Tensor, dtheta: torch.Tensor, *, mode: str = "tangent"):
        """Values and ``J(θ)·Δθ`` per group (see :meth:`AugNet.value_and_rate`)."""
        if mode == "jvp":
            return torch.func.jvp(self.forward, (theta,), (dtheta,))
        if mode != "tangent":
            raise ValueError(f"unknown mode {mode!r}")
        x, dx = self.encode_tangent(theta, dtheta)
        outs = [
            cell.forward_tangent(self._per_copy(x, g), self._per_copy(dx, g))
            for g, cell in enumerate(self.cell_groups)
        ]
        return tuple(o[0] for o in outs), tuple(o[1] for o in outs)
