"""(d) Fitted skin weights (`skin.fit`'s objective) as a differentiable function of the joint
positions, the heat weights the fit stays close to and the terms' weights, through its minimum.

    p = fit.plan(vertices, faces, parents, joints, heat_w)    # numpy, once
    W = fit.fitted(joints, heat, p)                           # (n, J), jax.grad w.r.t. both

The weights minimise `skin.fit.weight_loss` (the `fitted` method's objective, candidates, poses and
start) over each vertex's simplex to convergence, by projected Newton steps (Bertsekas 1982,
"Projected Newton methods for optimization problems with simple constraints"): each vertex's
largest weight is one less the others, which are bounded below by 0. In the logits that the
`fitted` method's L-BFGS moves, a weight that should vanish has its minimum at −∞ and the Hessian
is singular along each vertex's common shift; on the simplex the minimum is attained, and the
implicit function theorem holds where the Hessian on the free weights is positive definite (a
strict minimum). A vertex's weights meet only its edge
neighbours' in the loss, so the Hessian is sparse: it is assembled from one Hessian-vector product
per colour and slot of a distance-2 colouring of the mesh graph (Curtis, Powell & Reid 1974;
Gebremedhin, Manne & Pothen 2005) and factorised by SuperLU in a callback.

The gradient is the implicit function theorem's at the minimum, ∇_F loss(w*, a) = 0 on the free
weights F (a: joints, heat, term weights; the weights at 0 stay there under a small change):
λ = H_FF⁻¹ w̄_F, then ā = −∂(∇_F loss · λ)/∂a (a custom VJP, one more factorisation).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from ..skin import fit as skin_fit
from ..skin.bones import skin_bones
from .pytrees import register_static_tail

DIFFERENTIABLE = ("positions", "heat", "lambdas")
_TOKENS = itertools.count()


class _Static:
    """What the solve holds outside the trace: the parents and the Hessian's pattern (scipy's
    indices); hashed by identity."""

    def __init__(self, parents, rows, cols, size, n_seeds):
        self.parents, self.rows, self.cols, self.size, self.n_seeds = parents, rows, cols, size, n_seeds
        self.diagonal = np.flatnonzero(rows == cols)
        self.key = next(_TOKENS)


class FitPlan(NamedTuple):
    """What the fit holds fixed for one mesh and skeleton (a pytree). arrays: `skin.fit.loss`'s args
    (positions, heat and lambdas are the defaults of `fitted`'s arguments); start (n, 4): the
    fitted method's starting weights; fixed (n, 4): repeated candidates (weight 0); colour (n,):
    each vertex's colour; seed_of / row (nnz,): each Hessian entry's Hessian-vector product and its
    row in that product (flat n·4 indices)."""

    arrays: dict
    start: object
    fixed: object
    colour: object
    seed_of: object
    row: object
    static: _Static


register_static_tail(FitPlan, 1)


def colouring(n: int, edges) -> np.ndarray:
    """(n,) colours such that vertices within two edges of each other differ (greedy, in order): one
    Hessian-vector product per colour then reads each vertex's block column unmixed."""
    e = np.asarray(edges, np.int64)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    A = (A + sp.identity(n)).tocsr()
    A2 = (A @ A).tocsr()
    colour = np.full(n, -1, np.int64)
    for i in range(n):
        near = colour[A2.indices[A2.indptr[i]:A2.indptr[i + 1]]]
        used = np.zeros(len(near) + 1, bool)
        used[near[(near >= 0) & (near <= len(near))]] = True
        colour[i] = int(np.argmin(used))
    return colour


def plan(vertices, faces, parents, joints, heat_w, bones=None, options=None, dtype=np.float32) -> FitPlan:
    """The discrete part of the fit at `joints` (the mesh's frame) and `heat_w` (n, J), as
    `skin.fit.fit_weights` decides it (candidates, poses, edges, start), and the Hessian's colouring."""
    opts = options or skin_fit.FitOptions()
    heat_w = np.asarray(heat_w, np.float64)
    if bones is None:
        bones = skin_bones(parents, joints, vertices, faces)
    theta0, arrays, cand = skin_fit.fit_args(vertices, faces, parents, joints, heat_w, bones, opts, dtype)
    n, k = cand.shape
    dup = skin_fit.repeated(cand)
    edges = np.asarray(arrays["edges"], np.int64)
    colour = colouring(n, edges)
    # block (i, j) of the Hessian for i == j and each edge both ways: entry (i·k + l, j·k + m) is row
    # i·k + l of the product with seed colour[j]·k + m
    A = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    A = (A + A.T + sp.identity(n)).tocoo()
    bi, bj = A.row.astype(np.int64), A.col.astype(np.int64)
    l, m = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    rows = (bi[:, None] * k + l.ravel()[None]).ravel()
    cols = (bj[:, None] * k + m.ravel()[None]).ravel()
    seed_of = (colour[bj][:, None] * k + m.ravel()[None]).ravel()
    static = _Static(tuple(int(p) for p in parents), rows, cols, n * k, int(colour.max() + 1) * k)
    w0 = np.where(dup, 0.0, np.exp(np.asarray(theta0, np.float64)))
    start = jnp.asarray(w0 / w0.sum(axis=1, keepdims=True), dtype)
    as_int = lambda a: jnp.asarray(a, jnp.int32)
    return FitPlan(arrays, start, jnp.asarray(dup), as_int(colour), as_int(seed_of), as_int(rows), static)


def on_simplex(z, pin):
    """Weights (n, 4) from z (n, 4): each vertex's pinned entry (pin, one-hot) is one less the others."""
    rest = jnp.where(pin, 0.0, z)
    return jnp.where(pin, 1.0 - rest.sum(axis=1, keepdims=True), rest)


def _objective(static):
    """loss(z, pin, arrays): `skin.fit.weight_loss` of the weights that z and the pinned entries give."""

    def fn(z, pin, arrays):
        return skin_fit.weight_loss(on_simplex(z, pin), {**arrays, "parents": static.parents})

    return fn


def pinned(w):
    """(n, 4) one-hot: each vertex's largest weight, the one its others determine."""
    return jax.nn.one_hot(jnp.argmax(w, axis=1), w.shape[1], dtype=bool)


def hessian_values(w, pin, arrays, p: FitPlan):
    """The Hessian of the loss in the unpinned weights at w on the plan's pattern (nnz,): one
    Hessian-vector product per colour and slot."""
    fn = _objective(p.static)
    _, hvp = jax.linearize(lambda z: jax.grad(fn)(z, pin, arrays), w)
    k = w.shape[1]
    slot = jnp.arange(k)[None, :]

    def product(s):
        seed = ((p.colour[:, None] == s // k) & (slot == s % k)).astype(w.dtype)
        return hvp(seed).ravel()

    products = jax.lax.map(product, jnp.arange(p.static.n_seeds), batch_size=8)
    return products[p.seed_of, p.row]


def _diagonal(values, p: FitPlan):
    """The Hessian's diagonal (n·4,) from its values on the pattern."""
    on = p.static.diagonal
    return jnp.zeros(p.static.size, values.dtype).at[p.static.rows[on]].set(values[on])


def _solve_numpy(static, values, free_mask, damping, rhs):
    """x with (H + μI) x = rhs on the free entries (x = 0 elsewhere): H from `values` on the pattern,
    SuperLU."""
    keep = np.asarray(free_mask, bool)
    vals = np.where(keep[static.rows] & keep[static.cols], np.asarray(values, np.float64), 0.0)
    diag = np.where(keep, float(damping), 1.0)
    H = sp.coo_matrix((vals, (static.rows, static.cols)), shape=(static.size, static.size)).tocsc()
    try:
        lu = splu((H + sp.diags(diag)).tocsc())
    except RuntimeError:  # exactly singular (a weight no term curves): the smallest shift that solves
        lu = splu((H + sp.diags(diag + 1e-12 * float(np.abs(H.diagonal()).max() or 1.0))).tocsc())
    x = lu.solve(np.where(keep, np.asarray(rhs, np.float64), 0.0))
    return np.where(keep, x, 0.0).astype(np.asarray(rhs).dtype)


def _solve(static, values, free_mask, damping, rhs):
    """`_solve_numpy` in a callback (sequential under vmap)."""
    return jax.pure_callback(lambda *a: _solve_numpy(static, *a), jax.ShapeDtypeStruct(rhs.shape, rhs.dtype),
                             values, free_mask, damping, rhs, vmap_method="sequential")


def _adjoint_numpy(static, values, free_mask, rhs):
    """λ = H⁻¹ z̄ on the free weights at the minimum: the implicit adjoint's linear solve (numpy)."""
    return _solve_numpy(static, values, free_mask, 0.0, rhs)


def _adjoint_solve(static, values, free_mask, rhs):
    """`_adjoint_numpy` in a callback, looked up when it runs (the check swaps in a wrong one)."""
    return jax.pure_callback(lambda *a: _adjoint_numpy(static, *a), jax.ShapeDtypeStruct(rhs.shape, rhs.dtype),
                             values, free_mask, rhs, vmap_method="sequential")


def residual(w, g, pin, fixed):
    """The first-order optimality residual (n, 4) on the simplex: w − max(w − g, 0) for the unpinned
    weights (g in the unpinned coordinates): g where a weight is inside, min(w, g) at its bound."""
    return jnp.where(pin | fixed, 0.0, w - jnp.maximum(w - g, 0.0))


def newton(w, arrays, p: FitPlan, *, max_steps: int = 50, rtol: float | None = None):
    """(w*, steps, converged): the weights (n, 4) minimising `skin.fit.weight_loss` on each vertex's
    simplex from w, by projected Newton steps (Bertsekas 1982): the weights within ε (the optimality
    residual, at most PRUNE) of 0 that the gradient pushes out take their diagonal Newton step, the
    others the Newton step on the free coordinates (damped, H + μI, where it does not descend); the
    step is projected onto w ≥ 0 and halved until the loss falls enough (Armijo). Converged: the
    optimality residual is under rtol × its value at the plan's start (the problem's own scale,
    wherever w starts); the solve also ends where no step lowers the loss (the float's floor)."""
    fn = _objective(p.static)
    if rtol is None:
        rtol = 1e-10 if w.dtype == jnp.float64 else 1e-3
    fixed = p.fixed

    def gradient(w, pin):
        f, g = jax.value_and_grad(fn)(w, pin, arrays)
        return f, jnp.where(pin | fixed, 0.0, g)

    def optimality(w, pin, g):
        return jnp.abs(residual(w, g, pin, fixed)).max()

    pin0 = pinned(p.start)
    tol = rtol * optimality(p.start, pin0, gradient(p.start, pin0)[1])

    def step(state):
        w, mu, i, _, _ = state
        pin = pinned(w)
        f, g = gradient(w, pin)
        r = optimality(w, pin, g)
        return jax.lax.cond(r <= tol, lambda: (w, mu, i, True, r), lambda: newton_step(w, mu, i, pin, f, g, r))

    def newton_step(w, mu, i, pin, f, g, r):
        eps = jnp.minimum(skin_fit.PRUNE, r)
        bound = ~pin & ~fixed & (w <= eps) & (g > 0)  # at (or within ε of) 0, pushed out
        free = ~pin & ~fixed & ~bound
        values = hessian_values(w, pin, arrays, p)
        diagonal = _diagonal(values, p).reshape(w.shape)
        scale = jnp.max(jnp.abs(diagonal))
        outward = -g / jnp.maximum(diagonal, 1e-12 * scale)  # a bound weight's diagonal Newton step
        fr = free.ravel()

        def attempt(q):
            mu, _, _, tries = q
            d = _solve(p.static, values, fr, mu, -jnp.where(fr, g.ravel(), 0.0)).reshape(w.shape)
            d = jnp.where(bound, outward, d)

            def shorter(a):
                alpha, _, _ = a
                z = jnp.where(pin | fixed, w, jnp.maximum(w + alpha * d, 0.0))
                z = on_simplex(z, pin)
                ok = (z >= 0).all()
                f_new = jnp.where(ok, fn(z, pin, arrays), jnp.inf)
                ok = ok & (f_new <= f + 1e-4 * jnp.sum(g * (z - w)))
                return alpha / 2, z, ok

            def shortening(a):
                return ~a[2] & (a[0] > 2.0 ** -10)

            _, z, ok = jax.lax.while_loop(shortening, shorter, (jnp.asarray(1.0, w.dtype), w, jnp.array(False)))
            raised = jnp.maximum(10 * mu, 1e-8 * scale)
            return jnp.where(ok, mu / 10, raised), z, ok, tries + 1

        def again(q):
            return ~q[2] & (q[3] < 8)

        mu, z, ok, _ = jax.lax.while_loop(again, attempt, (mu, w, jnp.array(False), 0))
        return jnp.where(ok, z, w), jnp.where(mu < 1e-8 * scale, 0.0, mu), i + 1, ~ok, r

    def going(state):
        return (state[2] < max_steps) & ~state[3]

    w, _, steps, _, r = jax.lax.while_loop(going, step, (w, jnp.zeros((), w.dtype), 0, False,
                                                          jnp.asarray(jnp.inf, w.dtype)))
    return w, steps, r <= tol


_FNS: dict = {}


def _minimiser(static, max_steps: int, rtol):
    """w*(differentiable arrays, the other arrays, plan, start) with the implicit adjoint (cached per
    plan and settings)."""
    key = (static.key, max_steps, rtol)
    if key in _FNS:
        return _FNS[key]
    fn = _objective(static)

    @jax.custom_vjp
    def solved(diff, rest, p, start):
        return newton(start, {**rest, **diff}, p, max_steps=max_steps, rtol=rtol)[0]

    def fwd(diff, rest, p, start):
        w = solved(diff, rest, p, start)
        return w, (w, diff, rest, p)

    def bwd(res, w_bar):
        w, diff, rest, p = res
        arrays = {**rest, **diff}
        pin = pinned(w)
        free = ~pin & ~p.fixed & (w > 0)
        _, to_w = jax.vjp(lambda z: on_simplex(z, pin), w)
        (z_bar,) = to_w(w_bar)
        values = hessian_values(w, pin, arrays, p)
        lam = _adjoint_solve(static, values, free.ravel(), jnp.where(free, z_bar, 0.0).ravel())
        _, vjp = jax.vjp(lambda d: jax.grad(fn)(w, pin, {**rest, **d}), diff)
        (d_bar,) = vjp(-lam.reshape(w.shape))
        zeros = jax.tree_util.tree_map(_zero_cotangent, (rest, p))
        return (d_bar, *zeros, jnp.zeros_like(w))

    solved.defvjp(fwd, bwd)
    _FNS[key] = solved
    return solved


def _zero_cotangent(a):
    """The zero cotangent of an input that the fit does not differentiate (float0 for integers)."""
    if jnp.issubdtype(a.dtype, jnp.inexact):
        return jnp.zeros_like(a)
    return np.zeros(a.shape, jax.dtypes.float0)


def weights(w, p: FitPlan):
    """(n, J) weights from the candidates' (n, 4): `skin.fit.candidate_weights` in JAX, the
    arithmetic of `skin.fit.fit_weights`'s output."""
    return skin_fit.candidate_weights(w, p.arrays["candidates"], p.arrays["heat"].shape[1], jnp)


def minimum(joints, heat, p: FitPlan, lambdas=None, *, start=None, max_steps: int = 50, rtol=None):
    """The candidates' minimising weights (n, 4) at `joints` (J, 3) and `heat` (n, J), differentiable
    w.r.t. both and `lambdas` (3,) through the implicit adjoint. start: where the solve begins (the
    plan's by default; not differentiated)."""
    diff = {"positions": joints, "heat": heat, "lambdas": p.arrays["lambdas"] if lambdas is None else lambdas}
    rest = {k: v for k, v in p.arrays.items() if k not in DIFFERENTIABLE}
    return _minimiser(p.static, max_steps, rtol)(diff, rest, p, p.start if start is None else start)


def fitted(joints, heat, p: FitPlan, lambdas=None, **solve):
    """(n, J) fitted weights at `joints` and `heat`, differentiable w.r.t. them and `lambdas`
    (`minimum`, then `weights`)."""
    return weights(minimum(joints, heat, p, lambdas, **solve), p)
