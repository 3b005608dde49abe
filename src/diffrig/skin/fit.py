"""Fitted skin weights: bone heat refined by a JAX objective over sampled poses of the skeleton.

Bone heat (heat.py) decides each vertex's weights from distances alone. Here the weights are fitted to
how the linear-blend-skinned mesh actually deforms: over K random plausible poses of the skeleton
(every joint rotated up to `max_angle` about its rest position), the skinned mesh should keep its
edge lengths (local rigidity, as in as-rigid-as-possible energies, Sorkine & Alexa 2007, applied to
skinning weights as in Jacobson et al. 2012, "Smooth shape-aware functions with controlled extrema"
and "Fast automatic skinning transformations"), the weights should be smooth over the surface
(Dirichlet energy), and they should stay close to the heat solution:

    loss(θ) = λ_stretch · mean_k,e (|x_ki − x_kj|² / |v_i − v_j|² − 1)²
            + λ_smooth  · Σ_e c_e |W_i − W_j|² / Σ_e c_e
            + λ_heat    · Σ_i m_i |W_i − H_i|² / Σ_i m_i

x_ki = Σ_c W_ic G_k,c(v_i) (linear-blend skinning), c_e the cotangent weights (clamped at 0), m_i the
lumped mass. Each vertex keeps 4 candidate joints (its largest heat weights, then its nearest bones'
owners) and its weights are the softmax of 4 logits θ_i: always on the simplex with ≤ 4 influences
(glTF's limit), no constraint needed. The loss is a pure `loss(theta, args)`, minimised with
optimistix's L-BFGS; joint positions enter through `args`, so `jax.grad` of the loss with respect to
the skeleton is available (`loss_grad_positions`). `weight_loss` is the same objective of the weights
themselves: `diffrig.diff.fit` minimises it on the simplex to convergence (projected Newton) and
differentiates the minimum (implicit adjoint); `FitOptions(solver="newton")` gives that minimum here.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .bones import point_segment_distance, skin_bones
from .heat import normalise, solid_faces
from .laplacian import cotangent_laplacian, mass_matrix
from .metrics import pose_transforms, random_rotations

INFLUENCES = 4
PRUNE = 1e-3  # fitted weights below this are dropped before normalising


@dataclass(frozen=True)
class FitOptions:
    """Weights of the terms and the pose sampling. Equal term weights: on mh_base (the dev mesh) no
    setting tried (stretch 0.01-1, smooth 0.1-1, heat 1-10) brought the deformation closer to the
    ground truth's than bone heat's; the fit lowers the stretch of the skinned mesh instead (see
    benchmarks/bench_skin.py)."""

    stretch: float = 1.0
    smooth: float = 1.0
    heat: float = 1.0
    poses: int = 12
    max_angle_deg: float = 40.0
    seed: int = 1  # the benchmark's poses use seed 0: fitting never sees them
    max_steps: int = 200
    solver: str = "lbfgs"  # or "newton": the minimum itself (`diffrig.diff.fit`), as differentiated there


def loss(theta, args):
    """The fitting objective (see the module docstring). theta: (n, 4) logits.

    args: dict with vertices (n, 3), candidates (n, 4) joint indices, positions (J, 3), rotations
    (k, J, 3, 3), edges (m, 2), edge_rest2 (m,), edge_weight (m,), mass (n,), heat (n, J), lambdas (3,),
    parents (static tuple, closed over by the caller via functools.partial)."""
    return weight_loss(jax.nn.softmax(theta, axis=-1), args)


def weight_loss(w, args):
    """`loss` of the candidates' weights w (n, 4) themselves (rows on the simplex), for solvers that
    keep the weights on the simplex (`diffrig.diff.fit`)."""
    v, cand = args["vertices"], args["candidates"]
    T = pose_transforms(args["parents"], args["positions"], args["rotations"], xp=jnp)  # (k, J, 3, 4)
    Tc = T[:, cand]  # (k, n, 4, 3, 4)
    moved = jnp.einsum("kncab,nb->knca", Tc[..., :3], v) + Tc[..., 3]
    x = jnp.einsum("nc,knca->kna", w, moved)
    i, j = args["edges"][:, 0], args["edges"][:, 1]
    e = x[:, i] - x[:, j]
    stretch = jnp.mean((jnp.sum(e * e, -1) / args["edge_rest2"] - 1.0) ** 2)
    n, J = args["heat"].shape
    W = jnp.zeros((n, J), w.dtype).at[jnp.arange(n)[:, None], cand].add(w)
    dW = W[i] - W[j]
    smooth = jnp.sum(args["edge_weight"] * jnp.sum(dW * dW, -1)) / jnp.sum(args["edge_weight"])
    dH = W - args["heat"]
    close = jnp.sum(args["mass"] * jnp.sum(dH * dH, -1)) / jnp.sum(args["mass"])
    lam = args["lambdas"]
    return lam[0] * stretch + lam[1] * smooth + lam[2] * close


def candidates(heat_w, vertices, bones_start, bones_end, bones_owner, k: int = INFLUENCES):
    """(n, k) candidate joints per vertex: its largest heat weights, then its nearest bones' owners."""
    n, J = heat_w.shape
    d, _ = point_segment_distance(vertices, bones_start, bones_end)
    # each joint's distance = its nearest bone's; joints with heat weight come first, by weight
    jd = np.full((n, J), np.inf)
    for s, o in enumerate(bones_owner):
        jd[:, o] = np.minimum(jd[:, o], d[:, s])
    key = np.where(heat_w > 0, -heat_w, jd + 1e6)  # heat weights (descending), then distance
    order = np.argsort(key, axis=1, kind="stable")[:, :k]
    valid = np.isfinite(np.take_along_axis(jd, order, 1)) | (np.take_along_axis(heat_w, order, 1) > 0)
    return np.where(valid, order, order[:, :1])  # fewer owners than k: repeat the first


def repeated(cand) -> np.ndarray:
    """(n, k) bool: the candidates that repeat an earlier one of their vertex (the padding of
    `candidates` where a vertex has fewer owners than k)."""
    dup = np.zeros(np.shape(cand), bool)
    for c in range(1, dup.shape[1]):
        dup[:, c] = (cand[:, c:c + 1] == cand[:, :c]).any(1)
    return dup


def fit_args(vertices, faces, parents, positions, heat_w, bones, opts: FitOptions, dtype=np.float32):
    """The arrays `loss` needs (float32, or `dtype`), the initial logits and the candidates."""
    v = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    faces = faces[solid_faces(v, faces)]  # zero-area faces' cotangents would swamp the edge weights
    L = cotangent_laplacian(v, faces).tocoo()
    off = L.row < L.col
    edges = np.stack([L.row[off], L.col[off]], 1)
    rest2 = ((v[edges[:, 0]] - v[edges[:, 1]]) ** 2).sum(1)
    keep = rest2 > 1e-14
    edges, rest2, ew = edges[keep], rest2[keep], np.maximum(L.data[off][keep], 0.0)
    cand = candidates(heat_w, v, bones.start, bones.end, bones.owner)
    rotations = random_rotations(opts.poses, len(parents), opts.max_angle_deg, opts.seed)
    h0 = np.take_along_axis(heat_w, cand, 1)
    theta0 = np.where(repeated(cand), -30.0, np.log(np.maximum(h0, 1e-3)))  # repeats: no weight of their own
    cast = lambda a: jnp.asarray(np.asarray(a, np.float64), dtype)
    args = {"vertices": cast(v), "candidates": jnp.asarray(cand, jnp.int32), "positions": cast(positions),
            "rotations": cast(rotations), "edges": jnp.asarray(edges, jnp.int32),
            "edge_rest2": cast(rest2), "edge_weight": cast(ew), "mass": cast(mass_matrix(v, faces).diagonal()),
            "heat": cast(heat_w), "lambdas": cast([opts.stretch, opts.smooth, opts.heat])}
    return cast(theta0), args, cand


def _split(args):
    """(static parents, array args) so that jit sees only arrays."""
    arrays = {k: a for k, a in args.items() if k != "parents"}
    return tuple(args["parents"]), arrays


_SOLVERS: dict = {}


def _solver(parents: tuple, max_steps: int):
    """A jitted L-BFGS solve of `loss` for one skeleton topology (cached)."""
    key = (parents, max_steps)
    if key not in _SOLVERS:
        def fn(theta, arrays):
            return loss(theta, {**arrays, "parents": parents})

        @eqx.filter_jit
        def solve(theta0, arrays):
            # the loss over its starting value: at the loss's own scale (~1e-3) the curvature pairs
            # fall under float32's eps, and optimistix then skips every L-BFGS update
            scale = jax.lax.stop_gradient(fn(theta0, arrays))
            solver = optx.LBFGS(rtol=1e-6, atol=1e-8)
            sol = optx.minimise(lambda th, a: fn(th, a) / scale, solver, theta0, arrays,
                                max_steps=max_steps, throw=False)
            return sol.value, sol.stats["num_steps"], fn(theta0, arrays), fn(sol.value, arrays)

        _SOLVERS[key] = solve
    return _SOLVERS[key]


def fit_weights(vertices, faces, parents, positions, heat_w, bones=None, options: FitOptions | None = None):
    """Fitted weights (n, J) float32 (≤ 4 influences, rows sum to 1) and diagnostics."""
    opts = options or FitOptions()
    if bones is None:
        bones = skin_bones(parents, positions, vertices, faces)
    if opts.solver == "newton":
        return _fit_newton(vertices, faces, parents, positions, heat_w, bones, opts)
    if opts.solver != "lbfgs":
        raise ValueError(f"unknown fit solver '{opts.solver}' (expected lbfgs or newton)")
    theta0, args, cand = fit_args(vertices, faces, parents, positions, np.asarray(heat_w), bones, opts)
    parents_t, arrays = _split({**args, "parents": tuple(int(p) for p in parents)})
    theta, steps, l0, l1 = _solver(parents_t, opts.max_steps)(theta0, arrays)
    w = np.asarray(jax.nn.softmax(theta, axis=-1), np.float64)
    W = candidate_weights(w, cand, np.shape(heat_w)[1])
    return normalise(W), {"loss_before": float(l0), "loss_after": float(l1), "steps": int(steps),
                          "poses": opts.poses}


def candidate_weights(w, cand, n_joints: int, xp=np):
    """(n, J) weights from the candidates' weights w (n, k) on the joints cand (n, k): those under
    PRUNE dropped, rows renormalised, each summed onto its joint; numpy or jax.numpy (xp), the same
    arithmetic (`fit_weights` returns it, `diffrig.diff.fit.weights` differentiates it)."""
    w = xp.where(w < PRUNE, 0.0, w)
    w = w / w.sum(axis=1, keepdims=True)
    return (w[..., None] * (cand[..., None] == xp.arange(n_joints))).sum(axis=1)


def _fit_newton(vertices, faces, parents, positions, heat_w, bones, opts: FitOptions):
    """`fit_weights` by `diffrig.diff.fit`'s projected Newton solve (the objective's minimum)."""
    from ..diff import fit as diff_fit  # here: diff.fit imports this module

    p = diff_fit.plan(vertices, faces, parents, positions, heat_w, bones, opts)

    @jax.jit
    def solve(p):
        fn = lambda w: weight_loss(w, {**p.arrays, "parents": p.static.parents})
        w, steps, ok = diff_fit.newton(p.start, p.arrays, p, max_steps=opts.max_steps)
        return diff_fit.weights(w, p), steps, ok, fn(p.start), fn(w)

    W, steps, ok, l0, l1 = solve(p)
    return normalise(np.asarray(W, np.float64)), {"loss_before": float(l0), "loss_after": float(l1),
                                                  "steps": int(steps), "converged": bool(ok),
                                                  "poses": opts.poses, "solver": "newton"}


def loss_grad_positions(theta, args):
    """d loss / d joint positions (J, 3) at logits theta: the fit is differentiable in the skeleton."""
    parents, arrays = _split(args)

    def f(pos):
        return loss(theta, {**arrays, "positions": pos, "parents": parents})

    return jax.grad(f)(arrays["positions"])
