"""Finite-difference checks of the layer's gradients (float64), for the tests and
examples/grad_check.py: L(θ) = ⟨f(θ), c⟩ for a fixed random c, jax.grad of L against central
differences along random unit directions u. Each check can be run with a deliberately wrong
gradient (`wrong=True`) to show that the comparison catches it; `fit_check` gives its wrong
gradient's error beside the right one's, from the same compiled program and differences.
"""

from __future__ import annotations

from contextlib import contextmanager

import jax
import jax.numpy as jnp
import numpy as np

from . import fit as F
from . import heat as H
from . import joints as J
from . import retarget as R
from . import sparse

DIRECTIONS = 3
# The refinement's smooth regime: its medial term reads a trilinear field whose kinks the refined
# joints sit on (no derivative there); a stiffer anchor conditions the joints without a section term.
SMOOTH_WEIGHTS = dict(w_medial=0.0, w_anchor=10.0)
TIGHT = dict(max_steps=400, rtol=1e-11, atol=1e-13)


@contextmanager
def float64():
    """JAX in float64 for the block, process-wide (callbacks run on other threads, which the
    thread-local `jax.enable_x64` does not reach), restored after."""
    before = bool(jax.config.jax_enable_x64)
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", before)


def relative_error(directional, fd) -> float:
    """max over directions of |g·u − FD| / max(|g·u|, |FD|)."""
    g, d = np.asarray(directional, np.float64), np.asarray(fd, np.float64)
    return float((np.abs(g - d) / np.maximum(np.maximum(np.abs(g), np.abs(d)), 1e-300)).max())


def directions(shape, seed: int = 0, n: int = DIRECTIONS) -> list:
    """n random unit directions of `shape` (the same for the same seed)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        u = rng.standard_normal(shape)
        out.append(u / np.linalg.norm(u))
    return out


def directional(loss, theta, grad, eps: float, seed: int = 0, n: int = DIRECTIONS):
    """(g·u, central differences) along n random unit directions of theta's shape."""
    gs, fds = [], []
    for u in directions(np.shape(theta), seed, n):
        gs.append(float(np.sum(np.asarray(grad) * u)))
        fds.append((float(loss(theta + eps * u)) - float(loss(theta - eps * u))) / (2 * eps))
    return np.array(gs), np.array(fds)


def joints_check(problem, *, wrong: bool = False, eps: float = 1e-5) -> dict:
    """(a): the joints `rig()` returns w.r.t. the template positions, through the refinement's
    implicit adjoint and the calibration. wrong: the calibration's own derivative left out (the
    gradient of `refine.solve` alone, the issue's bug)."""
    with float64():
        params, data = J.fields(problem, np.float64)
        params = params._replace(**{k: jnp.float64(v) for k, v in SMOOTH_WEIGHTS.items()})
        cal = J.calibration(params, data, problem, **TIGHT)
        c = jnp.asarray(np.random.default_rng(1).standard_normal(data.anchor.shape))

        def loss(t, bad=False):
            x = J.refined(params._replace(template=t), data, **TIGHT)
            y = J.calibrated(x, cal)
            if bad:
                y = x + jax.lax.stop_gradient(y - x)
            return jnp.sum(y * c)

        grad = jax.grad(lambda t: loss(t, wrong))(params.template)
        g, fd = directional(loss, params.template, grad, eps)
    return dict(error=relative_error(g, fd), grad=g, fd=fd)


def heat_check(vertices, faces, skeleton, joints, depth_at, tolerance, *, wrong: bool = False,
               eps: float = 1e-6) -> dict:
    """(b): bone-heat weights w.r.t. the joint positions, through the sparse solve's adjoint.
    wrong: the adjoint solve replaced by the identity (λ = ḡ)."""
    with float64():
        p = H.plan(vertices, faces, skeleton.parents, joints, skeleton.names, depth_at, tolerance)
        x = jnp.asarray(joints, jnp.float64)
        c = jnp.asarray(np.random.default_rng(2).standard_normal((len(vertices), len(joints))))
        loss = lambda j: jnp.sum(H.bone_heat(j, p) * c)
        adjoint = sparse._adjoint
        if wrong:
            sparse._adjoint = lambda system, token, diagonal, G, dtype: np.asarray(G, dtype)
        try:
            grad = jax.grad(loss)(x)
        finally:
            sparse._adjoint = adjoint
        g, fd = directional(loss, x, grad, eps)
    return dict(error=relative_error(g, fd), grad=g, fd=fd)


def retarget_check(target, motion, *, frames=slice(0, 90), wrong: bool = False, eps: float = 1e-5) -> dict:
    """(c): foot sliding of the retargeted clip w.r.t. the character's leg length s (the legs scaled
    about the hips), through the IK's implicit adjoint. wrong: the IK's solution held constant."""
    with float64():
        clip = R.prepare(target, motion, frames)
        base = jnp.asarray(target.positions, jnp.float64)

        def loss(s, bad=False):
            j = R.scale_legs(base, clip, s)
            rot, root = R.retarget(j, clip, rtol=1e-10, atol=1e-12, max_steps=200)
            if bad:
                rot = jax.lax.stop_gradient(rot)
            return R.foot_sliding(j, rot, root, clip)

        f = jax.jit(loss)
        grad = jax.jit(jax.grad(lambda s: loss(s, wrong)))(1.0)
        g = np.array([float(grad)])
        fd = np.array([(float(f(1.0 + eps)) - float(f(1.0 - eps))) / (2 * eps)])
        value = float(f(1.0))
    return dict(error=relative_error(g, fd), grad=g, fd=fd, loss=value)


def fit_check(vertices, faces, skeleton, joints, heat_w, *, wrt=("positions",), n: int = DIRECTIONS,
              eps: float = 1e-5, options=None) -> dict:
    """(d): the fitted skin weights (`fit.fitted`) w.r.t. the joint positions ('positions'), the heat
    weights ('heat') and the terms' weights ('lambdas') named in `wrt`, through the fit's minimum
    by its implicit adjoint; per argument, n directions. The finite differences re-solve from the
    minimum at `joints` (the same minimum in a few Newton steps; the start is not differentiated).
    Also the deliberately wrong gradient of the same program: the adjoint's solve with the Hessian
    replaced by the identity (λ = z̄), against the same differences ('wrong_error')."""
    with float64():
        p = F.plan(vertices, faces, skeleton.parents, joints, heat_w, options=options, dtype=np.float64)
        at = {"positions": jnp.asarray(joints, jnp.float64), "heat": p.arrays["heat"],
              "lambdas": p.arrays["lambdas"]}
        c = jnp.asarray(np.random.default_rng(4).standard_normal(at["heat"].shape))

        def loss(a, start):
            w = F.minimum(a["positions"], a["heat"], p, a["lambdas"], start=start)
            return jnp.sum(F.weights(w, p) * c), w

        value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
        (_, w), grad = value_and_grad(at, p.start)
        adjoint = F._adjoint_numpy
        F._adjoint_numpy = lambda static, values, free, rhs: np.where(free, rhs, 0).astype(rhs.dtype)
        try:
            _, bad = value_and_grad(at, p.start)
        finally:
            F._adjoint_numpy = adjoint
        out = {"errors": {}, "wrong_errors": {}, "grad": {}, "fd": {}}
        for i, name in enumerate(wrt):
            f = lambda x: value_and_grad({**at, name: x}, w)[0][0]
            g, fd = directional(f, at[name], grad[name], eps, seed=i, n=n)
            g_bad = [float(np.sum(np.asarray(bad[name]) * u)) for u in directions(np.shape(at[name]), i, n)]
            out["errors"][name] = relative_error(g, fd)
            out["wrong_errors"][name] = relative_error(g_bad, fd)
            out["grad"][name], out["fd"][name] = g, fd
    return {**out, "error": max(out["errors"].values()), "wrong_error": min(out["wrong_errors"].values())}
