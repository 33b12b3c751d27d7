"""``LearnedPoseModel``: the trained AugNet as a numpy :class:`~kinlearn.pose_model.PoseModel`.

Only the MLPs are kept for control (the paper). For each cell the value and its
analytic derivative (the paper's Appendix A) are evaluated in float64:

    z_l = W_l a_{l-1} + b_l,  a_l = σ(z_l),  y = W_{L+1} a_L + b_{L+1}
    ∂y/∂u = W_{L+1} diag σ'(z_L) W_L ⋯ diag σ'(z_1) W_1       (reverse order: rows = outputs)

then chained through the input encoding ``u(θ)`` (normalisation, and ``[sin θ, cos θ]``
for revolute controls when enabled). Normalisations are folded into the first and
last layers. Pose and Jacobian (eq. 6, 9):

    P = y_pos,   α = atan2(s_α, c_α),   J_α = (c_α J_{s_α} − s_α J_{c_α}) / (s_α² + c_α²)

and likewise for pitch β and yaw γ; rows ``[J_P; J_α; J_β; J_γ]`` (6 × n).
"""

from __future__ import annotations

import numpy as np

from kinlearn.augnet import CELL_NAMES, AugNetSpec
from kinlearn.errors import InputError


def _act(name: str):
    """``f(z) -> (σ(z), σ'(z))`` in numpy."""

    def sigmoid(z):
        s = 1.0 / (1.0 + np.exp(-z))
        return s, s * (1.0 - s)

    def tanh(z):
        t = np.tanh(z)
        return t, 1.0 - t * t

    def silu(z):
        s = 1.0 / (1.0 + np.exp(-z))
        return z * s, s * (1.0 + z * (1.0 - s))

    def softplus(z):
        return np.logaddexp(0.0, z), 1.0 / (1.0 + np.exp(-z))

    return {"sigmoid": sigmoid, "tanh": tanh, "silu": silu, "softplus": softplus}[name]


class _Group:
    """One stack of same-shape cells with folded normalisation, float64."""

    def __init__(self, names, layers, spec: AugNetSpec):
        self.names = tuple(names)
        self.k = len(names)
        Ws = [np.array(w, dtype=np.float64) for w, _ in layers]
        bs = [np.array(b, dtype=np.float64) for _, b in layers]
        # Fold θ̃ = (θ − μ)/s into the first layer for the columns fed θ̃.
        off = np.asarray(spec.input_offset)
        scale = np.asarray(spec.input_scale)
        rev = np.asarray(spec.revolute)
        lin = ~rev if spec.sincos_inputs else np.ones_like(rev)
        nr = int(rev.sum()) if spec.sincos_inputs else 0
        W1 = Ws[0].copy()
        cols = np.arange(2 * nr, W1.shape[2])  # columns holding θ̃ of the linear inputs
        W1[:, :, cols] = Ws[0][:, :, cols] / scale[lin]
        bs[0] = bs[0] - np.einsum("khc,c->kh", Ws[0][:, :, cols], off[lin] / scale[lin])
        Ws[0] = W1
        # Fold the position de-normalisation into the last layer of the position cell.
        if "position" in self.names:
            i = self.names.index("position")
            ps = np.asarray(spec.position_scale)
            po = np.asarray(spec.position_offset)
            Ws[-1][i, :3] *= ps[:, None]
            bs[-1][i, :3] = po + ps * bs[-1][i, :3]
        self.W1 = Ws[0].reshape(-1, Ws[0].shape[2])  # (k·h1, d): one matmul for all copies
        self.h1 = Ws[0].shape[1]
        self.b1 = bs[0][:, :, None]  # (k, h1, 1)
        self.W = Ws  # per layer (k, out, in)
        self.b = [b[:, :, None] for b in bs]
        self.act = _act(spec.activation)
        self.act_name = spec.activation

    def run(self, u: np.ndarray, *, jacobian: bool):
        """``u (d, N)`` → values ``(k, o, N)`` and ``∂y/∂u (k, N, o, d)``."""
        z = (self.W1 @ u).reshape(self.k, self.h1, -1) + self.b1
        derivs = []
        a, da = self.act(z)
        derivs.append(da)
        for W, b in zip(self.W[1:-1], self.b[1:-1], strict=True):
            a, da = self.act(W @ a + b)
            derivs.append(da)
        y = self.W[-1] @ a + self.b[-1]
        if not jacobian:
            return y, None
        # Reverse accumulation: rows are the (few) outputs.
        k, N, o = self.k, u.shape[1], self.W[-1].shape[1]
        G = self.W[-1][:, None, :, :] * np.swapaxes(derivs[-1], 1, 2)[:, :, None, :]
        for W, da in zip(self.W[-2:0:-1], derivs[-2::-1], strict=True):
            # One (N·o × h) GEMM per copy instead of N tiny ones.
            G = (G.reshape(k, N * o, -1) @ W).reshape(k, N, o, -1)
            G *= np.swapaxes(da, 1, 2)[:, :, None, :]
        return y, (G.reshape(k, N * o, -1) @ self.W[0]).reshape(k, N, o, -1)


def _act_into(name: str):
    """``f(z, a, da, tmp)``: activation and its derivative written into preallocated arrays."""

    def sigmoid(z, a, da, tmp):
        np.negative(z, out=tmp)
        np.exp(tmp, out=tmp)
        tmp += 1.0
        np.reciprocal(tmp, out=a)
        np.subtract(1.0, a, out=da)
        da *= a

    def tanh(z, a, da, tmp):
        np.tanh(z, out=a)
        np.multiply(a, a, out=da)
        np.subtract(1.0, da, out=da)

    def silu(z, a, da, tmp):
        np.negative(z, out=tmp)
        np.exp(tmp, out=tmp)
        tmp += 1.0
        np.reciprocal(tmp, out=tmp)  # σ(z)
        np.multiply(z, tmp, out=a)
        # σ' of silu = σ (1 + z (1 − σ)) = σ + a (1 − σ)
        np.subtract(1.0, tmp, out=da)
        da *= a
        da += tmp

    def softplus(z, a, da, tmp):
        np.logaddexp(0.0, z, out=a)
        np.negative(z, out=tmp)
        np.exp(tmp, out=tmp)
        tmp += 1.0
        np.reciprocal(tmp, out=da)

    return {"sigmoid": sigmoid, "tanh": tanh, "silu": silu, "softplus": softplus}[name]


class _FastGroup:
    """Single-sample path of one group: stacked matrices, biases appended, buffers reused."""

    def __init__(self, grp: _Group):
        k = grp.k
        self.k = k
        W, b = grp.W, grp.b
        d = W[0].shape[2]
        # Forward matrices with the bias as an extra column; inputs carry a trailing 1.
        self.W1 = np.ascontiguousarray(
            np.concatenate([grp.W1, b[0].reshape(-1, 1)], axis=1)
        )  # (k·h1, d+1)
        self.Wh = [
            np.ascontiguousarray(np.concatenate([w, bb], axis=2))
            for w, bb in zip(W[1:], b[1:], strict=True)
        ]
        # Backward matrices without biases.
        self.Wb = [np.ascontiguousarray(w) for w in W]
        self.sizes = [w.shape[1] for w in W[:-1]]
        self.out = W[-1].shape[1]
        self.u = np.ones(d + 1)
        self.z = [np.empty((k, h, 1)) for h in self.sizes]
        self.a = [np.ones((k, h + 1, 1)) for h in self.sizes]  # trailing 1 = bias input
        self.da = [np.empty((k, h, 1)) for h in self.sizes]
        self.tmp = [np.empty((k, h, 1)) for h in self.sizes]
        self.y = np.empty((k, self.out, 1))
        self.G = [np.empty((k, self.out, h)) for h in self.sizes]
        self.Gu = np.empty((k, self.out, d))
        self.act = _act_into(grp.act_name)
        self.d = d

    def run(self, u: np.ndarray):
        """``u (d,)`` → values ``(k, o, 1)`` and ``∂y/∂u (k, o, d)`` (buffers: copy to keep)."""
        self.u[: self.d] = u
        L = len(self.sizes)
        z0 = self.z[0]
        np.dot(self.W1, self.u, out=z0.reshape(-1))
        self.act(z0, self.a[0][:, :-1], self.da[0], self.tmp[0])
        for i in range(1, L):
            np.matmul(self.Wh[i - 1], self.a[i - 1], out=self.z[i])
            self.act(self.z[i], self.a[i][:, :-1], self.da[i], self.tmp[i])
        np.matmul(self.Wh[L - 1], self.a[L - 1], out=self.y)
        G = self.G[L - 1]
        np.multiply(self.Wb[L], self.da[L - 1].transpose(0, 2, 1), out=G)
        for i in range(L - 1, 0, -1):
            Gn = self.G[i - 1]
            np.matmul(G, self.Wb[i], out=Gn)
            Gn *= self.da[i - 1].transpose(0, 2, 1)
            G = Gn
        np.matmul(G, self.Wb[0], out=self.Gu)
        return self.y, self.Gu


class LearnedPoseModel:
    """Pose ``[x, y, z, roll, pitch, yaw]`` and its 6×n Jacobian from trained cells."""

    def __init__(
        self,
        spec: AugNetSpec,
        layers: dict[str, list[tuple[np.ndarray, np.ndarray]]],
        *,
        robot_identity: dict,
        training_range: tuple[np.ndarray, np.ndarray],
        meta: dict | None = None,
    ) -> None:
        """``layers``: per group key (``"+".join(cell names)``) the list of ``(W, b)``."""
        self.spec = spec
        self._identity = dict(robot_identity)
        lo, hi = (np.asarray(v, dtype=np.float64).copy() for v in training_range)
        lo.setflags(write=False)
        hi.setflags(write=False)
        self._range = (lo, hi)
        self.meta = dict(meta or {})
        self.layers = {k: [(np.asarray(w), np.asarray(b)) for w, b in v] for k, v in layers.items()}
        self._groups = []
        for names, _, _ in spec.groups():
            key = "+".join(names)
            if key not in layers:
                raise InputError(f"missing weights of cell group {key!r}")
            self._groups.append(_Group(names, layers[key], spec))
        # Where each cell's outputs live: (group index, copy index).
        self._where = {
            name: (g, grp.names.index(name))
            for g, grp in enumerate(self._groups)
            for name in grp.names
        }
        self._rev = np.asarray(spec.revolute)
        self._nr = int(self._rev.sum()) if spec.sincos_inputs else 0
        self._fast = [_FastGroup(g) for g in self._groups]
        self._Y = np.zeros((4, 3))
        self._G = np.zeros((4, 3, spec.n_inputs))
        self._all_rev = bool(np.all(self._rev))
        self._u = np.empty(spec.encoded_dim)
        self._one_group = len(self._groups) == 1
        self._rows = []
        for grp in self._groups:
            first = CELL_NAMES.index(grp.names[0])
            self._rows.append(slice(first, first + grp.k))  # groups are contiguous in CELL_NAMES
        self._rev_idx = np.flatnonzero(self._rev)
        self._lin_idx = np.flatnonzero(~self._rev)

    @property
    def robot_identity(self) -> dict:
        return dict(self._identity)

    @property
    def training_range(self) -> tuple[np.ndarray, np.ndarray]:
        return self._range

    @property
    def n_inputs(self) -> int:
        return self.spec.n_inputs

    # -- evaluation ---------------------------------------------------------------
    def _check(self, theta) -> tuple[np.ndarray, bool]:
        theta = np.asarray(theta, dtype=np.float64)
        single = theta.ndim == 1
        th = theta[None, :] if single else theta
        if th.ndim != 2 or th.shape[1] != self.spec.n_inputs:
            raise InputError(
                f"theta must have shape ({self.spec.n_inputs},) or (N, {self.spec.n_inputs}), "
                f"got {theta.shape}",
                field="theta",
            )
        return th, single

    def _encode(self, th: np.ndarray) -> np.ndarray:
        """``(N, n)`` → ``u (d, N)``: [sin θ_r; cos θ_r; θ_p] or θ (normalisation folded)."""
        if not self.spec.sincos_inputs:
            return th.T
        t = th.T
        r = t[self._rev]
        return np.concatenate([np.sin(r), np.cos(r), t[~self._rev]], axis=0)

    def _chain(self, G: np.ndarray, th: np.ndarray) -> np.ndarray:
        """``∂y/∂u (k, N, o, d)`` → ``∂y/∂θ (k, N, o, n)``."""
        if not self.spec.sincos_inputs:
            return G
        nr = self._nr
        J = np.empty((*G.shape[:3], self.spec.n_inputs))
        c = np.cos(th[:, self._rev])[None, :, None, :]
        s = np.sin(th[:, self._rev])[None, :, None, :]
        J[..., self._rev] = G[..., :nr] * c - G[..., nr : 2 * nr] * s
        J[..., ~self._rev] = G[..., 2 * nr :]
        return J

    def _evaluate(self, th: np.ndarray, *, jacobian: bool):
        u = self._encode(th)
        outs = []
        for grp in self._groups:
            y, G = grp.run(u, jacobian=jacobian)
            outs.append((y, self._chain(G, th) if jacobian else None))
        N = th.shape[0]
        pose = np.empty((N, 6))
        J = np.empty((N, 6, self.spec.n_inputs)) if jacobian else None
        g, i = self._where["position"]
        pose[:, :3] = outs[g][0][i, :3].T
        if jacobian:
            J[:, :3] = outs[g][1][i, :, :3]
        for row, name in enumerate(CELL_NAMES[1:], start=3):
            g, i = self._where[name]
            s, c = outs[g][0][i, 0], outs[g][0][i, 1]
            pose[:, row] = np.arctan2(s, c)
            if jacobian:
                Jg = outs[g][1][i]
                J[:, row] = (c[:, None] * Jg[:, 0] - s[:, None] * Jg[:, 1]) / (s * s + c * c)[
                    :, None
                ]
        return pose, J

    def pose(self, theta: np.ndarray) -> np.ndarray:
        th, single = self._check(theta)
        pose, _ = self._evaluate(th, jacobian=False)
        return pose[0] if single else pose

    def _single(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The control-loop path: one configuration, preallocated buffers."""
        n = self.spec.n_inputs
        u = self._u
        if self.spec.sincos_inputs:
            nr = self._nr
            if self._all_rev:
                s_th = np.sin(theta, out=u[:n])
                c_th = np.cos(theta, out=u[n:])
            else:
                r = theta[self._rev]
                s_th = np.sin(r, out=u[:nr])
                c_th = np.cos(r, out=u[nr : 2 * nr])
                u[2 * nr :] = theta[~self._rev]
        else:
            u[:] = theta
        if self._one_group and self.spec.sincos_inputs and self._all_rev:
            # The default layout: one stack of the four cells, all controls revolute.
            y, Gu = self._fast[0].run(u)
            Y = y[:, :, 0]
            G = Gu[:, :, :n] * c_th
            G -= Gu[:, :, n:] * s_th
        else:
            Y, G = self._Y, self._G
            for fast, rows in zip(self._fast, self._rows, strict=True):
                y, Gu = fast.run(u)
                o = min(fast.out, 3)
                if self.spec.sincos_inputs:
                    rev, lin = self._rev_idx, self._lin_idx
                    G[rows, :o, rev] = Gu[:, :o, :nr] * c_th - Gu[:, :o, nr : 2 * nr] * s_th
                    if lin.size:
                        G[rows, :o, lin] = Gu[:, :o, 2 * nr :]
                else:
                    G[rows, :o] = Gu[:, :o]
                Y[rows, :o] = y[:, :o, 0]
        pose = np.empty(6)
        J = np.empty((6, n))
        pose[:3] = Y[0]
        J[:3] = G[0]
        s, c = Y[1:, 0], Y[1:, 1]
        np.arctan2(s, c, out=pose[3:])
        J[3:] = (c[:, None] * G[1:, 0] - s[:, None] * G[1:, 1]) / (s * s + c * c)[:, None]
        return pose, J

    def pose_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(theta, np.ndarray) and theta.shape == (self.spec.n_inputs,):
            return self._single(theta.astype(np.float64, copy=False))
        th, single = self._check(theta)
        pose, J = self._evaluate(th, jacobian=True)
        return (pose[0], J[0]) if single else (pose, J)

    def sincos(self, theta: np.ndarray) -> np.ndarray:
        """Raw angle-cell outputs ``(N, 3, 2)`` [sin, cos] (to check the unit circle)."""
        th, _ = self._check(theta)
        u = self._encode(th)
        outs = [grp.run(u, jacobian=False)[0] for grp in self._groups]
        res = np.empty((th.shape[0], 3, 2))
        for j, name in enumerate(CELL_NAMES[1:]):
            g, i = self._where[name]
            res[:, j] = outs[g][i, :2].T
        return res
