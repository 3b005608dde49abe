"""A sparse linear solve (−L + diag(d)) X = B in JAX whose gradient reuses the forward factorisation.

L is a fixed sparse matrix (scipy, held outside the trace); the diagonal d and the right-hand sides B
are JAX arrays. The solve runs in scipy (SuperLU, `skin.heat.factorise`) through `jax.pure_callback`;
its custom VJP solves Aᵀ λ = ḡ with the same factor (kept in a small table under a token the forward
pass returns), so the backward pass costs one triangular solve pair per column, no new factorisation:
with A X = B, B̄ = λ and d̄_i = −Σ_c λ_ic X_ic (the diagonal's entry in −λ Xᵀ).
"""

from __future__ import annotations

import itertools
from collections import OrderedDict

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from ..skin.heat import factorise

KEEP = 16  # factors kept for backward passes (a factor evicted before its backward is refactorised)
_FACTORS: OrderedDict = OrderedDict()
_TOKENS = itertools.count(1)
_SOLVES: dict = {}


class System:
    """A fixed sparse matrix L for `solver`; hashed by identity (it is static in traces)."""

    def __init__(self, laplacian):
        self.laplacian = sp.csc_matrix(laplacian)
        self.n = self.laplacian.shape[0]

    def matrix(self, diagonal):
        return (-self.laplacian + sp.diags(np.asarray(diagonal, np.float64))).tocsc()


def _factor(system: System, diagonal):
    A = system.matrix(diagonal)
    try:
        return factorise(A)
    except RuntimeError:  # exactly singular (a block no heat reaches): `skin.heat.solve`'s shift
        delta = 1e-9 * float(np.abs(A.diagonal()).max() or 1.0)
        return factorise((A + delta * sp.identity(A.shape[0], format="csc")).tocsc())


def _forward(system, diagonal, B, dtype):
    lu = _factor(system, diagonal)
    token = next(_TOKENS)
    _FACTORS[token] = lu
    while len(_FACTORS) > KEEP:
        _FACTORS.popitem(last=False)
    X = lu.solve(np.asarray(B, np.float64))
    return X.astype(dtype), np.int32(token % (2 ** 31 - 1))


def _adjoint(system, token, diagonal, G, dtype):
    lu = _FACTORS.get(int(token))
    if lu is None:
        lu = _factor(system, diagonal)
    return lu.solve(np.asarray(G, np.float64), trans="T").astype(dtype)


def solver(system: System):
    """solve(diagonal (n,), B (n, c)) → X (n, c) with (−L + diag(diagonal)) X = B, differentiable in
    both arguments (custom VJP through the forward factor); jit-able and vmappable (sequential)."""
    if system in _SOLVES:
        return _SOLVES[system]
    def call_forward(diagonal, B):
        shapes = (jax.ShapeDtypeStruct(B.shape, B.dtype), jax.ShapeDtypeStruct((), jnp.int32))
        return jax.pure_callback(lambda d, b: _forward(system, d, b, B.dtype), shapes, diagonal, B,
                                 vmap_method="sequential")

    def call_adjoint(token, diagonal, G):
        return jax.pure_callback(lambda t, d, g: _adjoint(system, t, d, g, G.dtype),
                                 jax.ShapeDtypeStruct(G.shape, G.dtype), token, diagonal, G,
                                 vmap_method="sequential")

    @jax.custom_vjp
    def solve(diagonal, B):
        return call_forward(diagonal, B)[0]

    def fwd(diagonal, B):
        X, token = call_forward(diagonal, B)
        return X, (token, diagonal, X)

    def bwd(res, G):
        token, diagonal, X = res
        lam = call_adjoint(token, diagonal, G)
        return -(lam * X).sum(axis=1), lam

    solve.defvjp(fwd, bwd)
    _SOLVES[system] = solve
    return solve
