"""``LearnedPoseModel``: the trained AugNet as a numpy
:class:`~kinlearn.model.pose_model.PoseModel`.

Only the MLPs are kept for control (the paper). For each cell the value and its
analytic derivative (the paper's Appendix A) are evaluated in float64:

    z_l = W_l a_{l-1} + b_l,  a_l = σ(z_l),  y = W_{L+1} a_L + b_{L+1}
    ∂y/∂u = W_{L+1} diag σ'(z_L) W_L ⋯ diag σ'(z_1) W_1       (reverse order: rows = outputs)

then chained through the input encoding ``u(θ)`` (normalisation, and ``[sin θ, cos θ]``
for revolute controls when enabled). Normalisations are folded into the first and
last layers. Pose and Jacobian (eq. 6, 9):

    P = y_pos,   α = atan2(s_α, c_α),   J_α = (c_α J_{s_α} − s_α J_{c_α}) / (s_α² + c_α²)

and likewise for pitch β and yaw γ; rows ``[J_P; J_α; J_β; J_γ]`` (6 × n).

Two implementations: batched calls use the reverse product above (one GEMM per layer
for the whole batch, BLAS kept to one thread); a single configuration (the control
loop) uses forward mode, ``∂a_l/∂θ = diag σ'(z_l) W_l ∂a_{l−1}/∂θ`` carried as extra
rows next to the value, so each layer is one matmul (:class:`_ForwardPath`). Tests check
that the two agree to 1e-12 and agree with the torch network.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import logging
import os

import numpy as np

from kinlearn.errors import InputError
from kinlearn.model.cells.spec import CELL_NAMES, AugNetSpec, tensor_name
from kinlearn.model.trained import TrainedPoseModel

log = logging.getLogger(__name__)


def _find_openblas_local():
    """numpy's bundled OpenBLAS ``openblas_set_num_threads_local`` (per calling thread), or None.

    The same shared object numpy loaded (``dlopen`` of the same path returns its handle).
    """
    libdir = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
    for path in sorted(glob.glob(os.path.join(libdir, "*openblas*.so*"))):
        try:
            fn = ctypes.CDLL(path).openblas_set_num_threads_local
        except (OSError, AttributeError):
            continue
        fn.argtypes = [ctypes.c_int]
        fn.restype = ctypes.c_int
        return fn
    log.debug("no OpenBLAS thread-local setting found; batched calls use numpy's default")
    return None


_SET_BLAS_THREADS = _find_openblas_local()


@contextlib.contextmanager
def single_blas_thread():
    """Run numpy's BLAS single-threaded in this thread (no-op if that cannot be set).

    The batched evaluations here are many small GEMMs (64 × 64 per cell): OpenBLAS's
    threads gain little on them even on an idle 2-core machine and lose badly when the
    cores are shared (a 100-configuration pose + Jacobian call: 2.4 ms on one thread,
    89 ms with OpenBLAS's two threads, at load average 2 on this machine).
    """
    if _SET_BLAS_THREADS is None:
        yield
        return
    prev = _SET_BLAS_THREADS(1)
    try:
        yield
    finally:
        _SET_BLAS_THREADS(prev)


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


# Sign conventions of the single-sample path, per activation: (σ, ρ). Each layer stores its
# pre-activation times σ (so sigmoid-like activations get exp(−z) without a negation) and
# feeds the next layer its activation times ρ; the signs are folded into the weights.
_SIGNS = {"silu": (-1.0, -1.0), "sigmoid": (-1.0, 1.0), "tanh": (1.0, 1.0), "softplus": (1.0, 1.0)}


def _act_fwd(name: str):
    """``f(Z0, ZT, t1, t2)``, in place: from ``Z0 = σz`` and ``ZT = σ·∂z/∂θ`` make
    ``Z0 = ρ a`` and ``ZT = ρσ σ'(z) ∂z/∂θ`` (forward mode), with scratch arrays ``t1, t2``.

    In place (no separate output buffers): fewer cache lines, and no store/load aliasing
    between two same-sized buffers. Positional ``out`` arguments and 0-d constants: the
    arrays are tiny, so numpy's per-call overhead (keyword parsing, scalar conversion) is
    a large part of the cost.
    """
    exp, add, sub, mul, rec = np.exp, np.add, np.subtract, np.multiply, np.reciprocal
    one, zero = np.array(1.0), np.array(0.0)

    def silu(Z0, ZT, t1, t2):  # σ = ρ = −1
        exp(Z0, t1)
        add(t1, one, t1)
        rec(t1, t1)  # s = sigmoid(z)
        sub(one, t1, t2)  # 1 − s
        mul(Z0, t1, Z0)  # −a = −z s
        mul(t2, Z0, t2)
        sub(t1, t2, t2)  # σ' = s + a (1 − s)
        mul(ZT, t2, ZT)

    def sigmoid(Z0, ZT, t1, t2):  # σ = −1, ρ = 1
        exp(Z0, t1)
        add(t1, one, t1)
        rec(t1, Z0)  # s
        sub(Z0, one, t2)
        mul(t2, Z0, t2)  # −σ' = s (s − 1)
        mul(ZT, t2, ZT)

    def tanh(Z0, ZT, t1, t2):  # σ = ρ = 1
        np.tanh(Z0, Z0)
        mul(Z0, Z0, t2)
        sub(one, t2, t2)
        mul(ZT, t2, ZT)

    def softplus(Z0, ZT, t1, t2):  # σ = ρ = 1
        np.negative(Z0, t1)
        exp(t1, t1)
        add(t1, one, t1)
        rec(t1, t1)  # σ' = sigmoid(z)
        np.logaddexp(zero, Z0, Z0)
        mul(ZT, t1, ZT)

    return {"sigmoid": sigmoid, "tanh": tanh, "silu": silu, "softplus": softplus}[name]


class _ForwardPath:
    """Single-sample pose and Jacobian by forward mode: few numpy calls, preallocated buffers.

    Every buffer has ``R = n + 1`` rows: the value, then its derivative by each control, so
    the Jacobian comes out of the same matmul as the value, one per layer and stack (the
    copies of a stack are one batched matmul; a stack's first layer, one matmul). The input
    buffer ``X_in (R, ·)`` holds ``u(θ)`` and ``∂u/∂θ`` and a constant-1 column for the first
    biases. With every control revolute and sin/cos inputs, ``u`` is stored interleaved as
    ``[cos θ_j, sin θ_j]`` = ``exp(iθ_j)`` (one complex exp) and its derivative is
    ``i·exp(iθ_j)`` on a diagonal. Each cell writes 4 output columns: ``[P, 0]`` for the
    position cell, ``[c, s, s, c]`` for an angle cell; with ``z = c + i s``, ``atan2(s, c)`` is
    the angle and ``1/z = (c − i s)/r²`` gives eq. 9's coefficients of ``∂s`` and ``∂c``
    (written as one complex number under the ``[s, c]`` columns of ``M``), so the whole 6×n
    Jacobian is one matmul ``M Yᵀ``, ``M = [I 0; 0 rows (c/r², −s/r²)]``. About 40 numpy
    calls in all for three hidden layers; the results are new arrays, the buffers are not.
    Not thread-safe: one model, one control loop.
    """

    def __init__(self, groups, spec: AugNetSpec) -> None:
        n = spec.n_inputs
        R = n + 1
        d = spec.encoded_dim
        self.n = n
        rev = np.flatnonzero(np.asarray(spec.revolute)) if spec.sincos_inputs else np.zeros(0, int)
        lin = np.setdiff1d(np.arange(n), rev)
        nr = rev.size
        self.mode = "complex" if nr == n else ("mixed" if nr else "raw")
        if self.mode == "complex":
            # x_in column c holds the encoded input perm[c] (−1: the bias input, −2: padding)
            perm = np.empty(2 * n + 2, dtype=int)
            perm[0 : 2 * n : 2] = n + np.arange(n)  # cos θ_j
            perm[1 : 2 * n : 2] = np.arange(n)  # sin θ_j
            perm[2 * n :] = (-1, -2)
        else:
            perm = np.append(np.arange(d), -1)
        x_in = np.zeros((R, perm.size))
        x_in[0, perm == -1] = 1.0
        for m, j in enumerate(lin):  # ∂θ_j/∂θ_j = 1 (the normalisation is in the weights)
            x_in[1 + j, 2 * nr + m] = 1.0
        self.x_in = x_in
        flat = x_in.reshape(-1)
        if self.mode == "complex":
            xc = flat.view(np.complex128)
            w = perm.size // 2  # complex entries per row
            self.z_in = xc[:n]  # exp(iθ)
            self.dz_in = xc[w :: w + 1][:n]  # row 1 + j, entry j: i·exp(iθ_j)
            self.itheta = np.empty(n, dtype=np.complex128)
            self.i = np.array(1j)
        else:
            self.rev, self.lin = rev, lin
            self.sin_v = x_in[0, :nr]
            self.cos_v = x_in[0, nr : 2 * nr]
            self.lin_v = x_in[0, 2 * nr : 2 * nr + lin.size]
            self.didx = (
                (1 + rev) * perm.size + np.arange(nr),  # ∂ sin θ_i/∂θ_i = cos θ_i
                (1 + rev) * perm.size + nr + np.arange(nr),  # ∂ cos θ_i/∂θ_i = −sin θ_i
            )
            self.flat = flat
        self.Y = np.zeros((R, 16))
        sig, rho = _SIGNS[groups[0].act_name]
        self.act = _act_fwd(groups[0].act_name)
        self.stages = []  # per stack: (first layer, [hidden layers], output layer)
        for grp in groups:
            k = grp.k
            hs = [w.shape[1] for w in grp.W[:-1]]
            # Contiguous (R, k, h) buffers: the value row and the derivative rows are each one
            # block, so the activation's ufuncs run on contiguous arrays.
            Z = [np.empty((R, k, h)) for h in hs]
            X = Z  # the activation works in place
            # flat views: 1-D and 2-D operands keep numpy's iterator overhead low
            acts = [
                (z[0].reshape(-1), z[1:].reshape(n, -1), np.empty(k * h), np.empty(k * h))
                for z, h in zip(Z, hs, strict=True)
            ]
            W1b = np.concatenate([grp.W1, grp.b1.reshape(-1, 1), np.zeros((grp.W1.shape[0], 1))], 1)
            W1T = np.ascontiguousarray(sig * W1b[:, np.where(perm >= 0, perm, d + (perm == -2))].T)
            first = (W1T, Z[0].reshape(R, -1), acts[0])
            hidden = []
            for i in range(1, len(hs)):
                WT = np.ascontiguousarray(sig * rho * np.swapaxes(grp.W[i], 1, 2))  # (k, h', h)
                b = np.ascontiguousarray(sig * grp.b[i][:, :, 0])  # (k, h)
                hidden.append(
                    (X[i - 1].transpose(1, 0, 2), WT, Z[i].transpose(1, 0, 2), Z[i][0], b, acts[i])
                )
            WoT = np.zeros((k, hs[-1], 4))
            bo = np.zeros((k, 4))
            for c, name in enumerate(grp.names):
                sel = [0, 1, 2] if name == "position" else [1, 0, 0, 1]  # [P] or [c, s, s, c]
                WoT[c, :, : len(sel)] = rho * grp.W[-1][c][sel].T
                bo[c, : len(sel)] = grp.b[-1][c][sel, 0]
            first_col = 4 * CELL_NAMES.index(grp.names[0])
            yv = self.Y[:, first_col : first_col + 4 * k].reshape(R, k, 4)
            out = (X[-1].transpose(1, 0, 2), WoT, yv.transpose(1, 0, 2), yv[0], bo)
            self.stages.append((first, hidden, out))
        y0 = self.Y[0]
        self.pos_v = y0[:3]
        self.s_v, self.c_v = y0[5::4], y0[4::4]
        self.z_out = y0.view(np.complex128)[2::2]  # c + i s of the three angle cells
        M = np.zeros((6, 16))
        M[:3, :3] = np.eye(3)
        self.M = M
        # M[3+j, 6+4j] = c/r² (× ∂s), M[3+j, 7+4j] = −s/r² (× ∂c): complex entries 27 + 10 j.
        self.M_z = M.reshape(-1).view(np.complex128)[27::10]
        self.YT = self.Y[1:].T

    def run(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mul, add, matmul = np.multiply, np.add, np.matmul
        if self.mode == "complex":
            mul(theta, self.i, self.itheta)
            np.exp(self.itheta, self.z_in)
            mul(self.z_in, self.i, self.dz_in)
        elif self.mode == "mixed":
            r = theta[self.rev]
            np.sin(r, self.sin_v)
            np.cos(r, self.cos_v)
            self.lin_v[:] = theta[self.lin]
            self.flat[self.didx[0]] = self.cos_v
            self.flat[self.didx[1]] = -self.sin_v
        else:
            np.copyto(self.lin_v, theta)
        act = self.act
        x_in = self.x_in
        for (W1T, z1, a1), hidden, (xl, WoT, y, y0, bo) in self.stages:
            np.dot(x_in, W1T, z1)
            act(*a1)
            for x, WT, z, z0, b, a in hidden:
                matmul(x, WT, z)
                add(z0, b, z0)  # the bias enters the value row only
                act(*a)
            matmul(xl, WoT, y)
            add(y0, bo, y0)
        pose = np.empty(6)
        J = np.empty((6, self.n))
        pose[:3] = self.pos_v
        np.arctan2(self.s_v, self.c_v, pose[3:])
        np.reciprocal(self.z_out, self.M_z)
        matmul(self.M, self.YT, J)
        return pose, J


class LearnedPoseModel(TrainedPoseModel):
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
        super().__init__(
            spec, robot_identity=robot_identity, training_range=training_range, meta=meta
        )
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
        self._fast = _ForwardPath(self._groups, spec)

    # -- the model folder (kinlearn.model.folder) -------------------------------------
    @classmethod
    def from_weights(
        cls,
        spec: AugNetSpec,
        weights: dict[str, np.ndarray],
        *,
        robot_identity: dict,
        training_range: tuple[np.ndarray, np.ndarray],
        meta: dict | None = None,
    ) -> LearnedPoseModel:
        """From the model folder's tensors (:meth:`AugNetSpec.tensor_shapes` names them)."""
        layers = {}
        for names, hidden, _ in spec.groups():
            key = "+".join(names)
            layers[key] = [
                (weights[tensor_name(key, "W", i)], weights[tensor_name(key, "b", i)])
                for i in range(len(hidden) + 1)
            ]
        return cls(
            spec, layers, robot_identity=robot_identity, training_range=training_range, meta=meta
        )

    def weights(self) -> dict[str, np.ndarray]:
        """The model folder's tensors (inverse of :meth:`from_weights`)."""
        out = {}
        for key, layers in self.layers.items():
            for layer, (w, b) in enumerate(layers):
                out[tensor_name(key, "W", layer)] = w
                out[tensor_name(key, "b", layer)] = b
        return out

    def diagnostics(self, theta: np.ndarray) -> dict:
        """How far the angle cells' ``[sin, cos]`` leave the unit circle on ``theta``."""
        sc = self.sincos(theta)
        return {"unit_circle_max_dev": float(np.max(np.abs(np.sum(sc**2, axis=-1) - 1.0)))}

    # -- evaluation ---------------------------------------------------------------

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
        with single_blas_thread():
            return self._evaluate_batch(th, jacobian=jacobian)

    def _evaluate_batch(self, th: np.ndarray, *, jacobian: bool):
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
        """The control-loop path: one configuration, forward mode, preallocated buffers."""
        return self._fast.run(theta)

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
        with single_blas_thread():
            outs = [grp.run(u, jacobian=False)[0] for grp in self._groups]
        res = np.empty((th.shape[0], 3, 2))
        for j, name in enumerate(CELL_NAMES[1:]):
            g, i = self._where[name]
            res[:, j] = outs[g][i, :2].T
        return res
