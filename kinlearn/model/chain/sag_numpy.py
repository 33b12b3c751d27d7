"""The chain model's gravity-sag correction in numpy (the evaluator's half; no torch).

An elastic arm at rest sits at link angles ``L = θ + K⁻¹ τ_g(L) ≈ θ + K⁻¹ τ_g(θ)``, and
gravity is conservative, ``τ_g = −∇V``, with ``V(θ) = Σ_k m_k g·z_k(θ)`` a sum over the
links of products of their joints' transforms. Horner's rule makes that sum one product of
per-joint matrices (``h ← c_k + T_k h``, a rank-5 chain), so the correction is learned as

    θ' = θ + s ⊙ ∇V(θ),   V(θ) = aᵀ N_1(θ_1) ⋯ N_n(θ_n) b,
    N_i(θ_i) = Σ_f φ_f(θ_i) E_{i,f},  φ = [1, cos, sin]

(``s`` absorbs ``−K⁻¹`` and ``V``'s scale), and the pose is the chain's at ``θ'``. With
prefix ``ℓ_i = aᵀ N_1 ⋯ N_{i−1}`` and suffix ``r_i = N_{i+1} ⋯ N_n b``:

    ∂V/∂θ_i = ℓ_i N'_i r_i,
    ∂²V/∂θ_i∂θ_j = ℓ_i N'_i N_{i+1} ⋯ N_{j−1} N'_j r_j  (i < j),   ∂²V/∂θ_i² = ℓ_i N''_i r_i

and the Jacobian of the corrected model is ``J_chain(θ') (I + diag(s) ∇²V(θ))``.
"""

from __future__ import annotations

import numpy as np


def _cores(theta: np.ndarray, E: np.ndarray, order: int) -> np.ndarray:
    """``N_i`` (order 0), ``N'_i`` (1) or ``N''_i`` (2): ``(n, B, r, r)``."""
    c, s = np.cos(theta), np.sin(theta)
    one, zero = np.ones_like(c), np.zeros_like(c)
    phi = {
        0: (one, c, s),
        1: (zero, -s, c),
        2: (zero, -c, -s),
    }[order]
    f = np.stack(phi, -1)  # (B, n, 3)
    return np.einsum("bnf,nfij->nbij", f, E)


def gradient(theta: np.ndarray, E: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``∇V`` ``(B, n)``."""
    N = _cores(theta, E, 0)
    dN = _cores(theta, E, 1)
    n = N.shape[0]
    B = theta.shape[0]
    left = np.empty((n, B, a.shape[0]))
    left[0] = a
    for i in range(1, n):
        left[i] = np.einsum("bi,bij->bj", left[i - 1], N[i - 1])
    right = np.empty((n, B, b.shape[0]))
    right[n - 1] = b
    for i in range(n - 2, -1, -1):
        right[i] = np.einsum("bij,bj->bi", N[i + 1], right[i + 1])
    return np.einsum("nbi,nbij,nbj->bn", left, dN, right)


def gradient_and_hessian(theta: np.ndarray, E: np.ndarray, a: np.ndarray, b: np.ndarray):
    """``∇V`` ``(B, n)`` and ``∇²V`` ``(B, n, n)``."""
    N = _cores(theta, E, 0)
    dN = _cores(theta, E, 1)
    ddN = _cores(theta, E, 2)
    n, B, r = N.shape[0], theta.shape[0], a.shape[0]
    left = np.empty((n, B, r))
    left[0] = a
    for i in range(1, n):
        left[i] = np.einsum("bi,bij->bj", left[i - 1], N[i - 1])
    right = np.empty((n, B, r))
    right[n - 1] = b
    for i in range(n - 2, -1, -1):
        right[i] = np.einsum("bij,bj->bi", N[i + 1], right[i + 1])
    g = np.einsum("nbi,nbij,nbj->bn", left, dN, right)
    H = np.empty((B, n, n))
    H[:, range(n), range(n)] = np.einsum("nbi,nbij,nbj->bn", left, ddN, right)
    for i in range(n):
        row = np.einsum("bi,bij->bj", left[i], dN[i])  # ℓ_i N'_i
        for j in range(i + 1, n):
            H[:, i, j] = H[:, j, i] = np.einsum("bj,bjk,bk->b", row, dN[j], right[j])
            row = np.einsum("bi,bij->bj", row, N[j])
    return g, H
