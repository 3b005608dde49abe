"""(d) of the differentiable layer: `diffrig.diff.fit` finds the minimum of the `fitted` skin
method's objective on the simplex (its optimality conditions hold, no longer L-BFGS run gets
lower), and its gradient through that minimum by the implicit adjoint agrees with float64 finite
differences w.r.t. the joints, the heat weights and the terms' weights (and the check rejects the
adjoint with its Hessian left out)."""

from __future__ import annotations

import numpy as np
import pytest

from diffrig.diff import check, fit
from diffrig.skin import fit as skin_fit

GOAL = 1e-3


@pytest.fixture(scope="module")
def setup(small_rig):
    """The small character's mesh, skeleton, joints and learned weights (the fitted method's start)."""
    return (small_rig.mesh.vertices, small_rig.mesh.faces, small_rig.skeleton,
            np.asarray(small_rig.normalised, np.float64), np.asarray(small_rig.weights.matrix, np.float64))


def optimality_violation(w, g, fixed) -> float:
    """The simplex's KKT conditions for min f(w), Σw = 1, w ≥ 0, from the plain gradient g (n, 4):
    per vertex, g equal on the weights above 0 and no lower on those at 0; the largest violation."""
    support = (w > 0) & ~fixed
    hi = np.where(support, g, -np.inf).max(axis=1)
    lo = np.where(support, g, np.inf).min(axis=1)
    off = np.where(~support & ~fixed, g, np.inf).min(axis=1)
    return float(np.maximum(hi - lo, np.maximum(hi - off, 0.0)).max())


def test_minimum_meets_the_optimality_conditions(setup):
    import jax

    v, f, sk, x, start = setup
    p = fit.plan(v, f, sk.parents, x, start)
    w = jax.jit(lambda j, h, p: fit.minimum(j, h, p))(p.arrays["positions"], p.arrays["heat"], p)
    args = {**p.arrays, "parents": tuple(sk.parents)}
    grad = jax.jit(jax.grad(lambda w, a: skin_fit.weight_loss(w, {**a, "parents": tuple(sk.parents)})))
    w_np, fixed = np.asarray(w, np.float64), np.asarray(p.fixed)
    at_start = optimality_violation(np.asarray(p.start), np.asarray(grad(p.start, p.arrays)), fixed)
    at_min = optimality_violation(w_np, np.asarray(grad(w, p.arrays)), fixed)
    print(f"\noptimality violation: start {at_start:.2e}, minimum {at_min:.2e}; "
          f"{(w_np[~fixed] == 0).mean():.1%} of the candidates at 0")
    assert at_min <= 1e-3 * at_start
    assert (w_np[~fixed] == 0).any()  # some weights are at their bound: the constrained case is tested
    assert np.allclose(w_np.sum(axis=1), 1.0, atol=1e-5) and w_np.min() >= 0.0
    # no other solver gets lower: L-BFGS on the logits, ten times the fitted method's steps
    loss = float(skin_fit.weight_loss(w, args))
    _, lbfgs = skin_fit.fit_weights(v, f, sk.parents, x, start, options=skin_fit.FitOptions(max_steps=2000))
    print(f"loss: start {lbfgs['loss_before']:.6f}, L-BFGS ({lbfgs['steps']} steps) {lbfgs['loss_after']:.6f}, "
          f"minimum {loss:.6f}")
    assert loss <= lbfgs["loss_after"] + 1e-6
    assert loss < lbfgs["loss_before"] - 1e-2


def test_fitted_method_by_newton(setup):
    """`FitOptions(solver="newton")`: the fitted skin method's weights at the minimum, valid weights
    below the loss of the default L-BFGS steps."""
    v, f, sk, x, start = setup
    W, diag = skin_fit.fit_weights(v, f, sk.parents, x, start, options=skin_fit.FitOptions(solver="newton"))
    _, lbfgs = skin_fit.fit_weights(v, f, sk.parents, x, start)
    assert diag["converged"] and diag["steps"] < 50
    assert diag["loss_after"] < lbfgs["loss_after"]
    assert np.allclose(W.sum(axis=1), 1.0, atol=1e-5) and W.min() >= 0.0 and ((W > 0).sum(axis=1) <= 4).all()
    with pytest.raises(ValueError, match="unknown fit solver"):
        skin_fit.fit_weights(v, f, sk.parents, x, start, options=skin_fit.FitOptions(solver="adam"))


def test_gradient_through_the_fit(setup):
    out = check.fit_check(*setup, wrt=("positions", "heat", "lambdas"), n=2)
    for name in out["errors"]:
        print(f"\n(d) {name}: g·u {out['grad'][name]}, finite differences {out['fd'][name]}, max relative "
              f"error {out['errors'][name]:.2e}, without the Hessian {out['wrong_errors'][name]:.2e}")
    assert np.abs(out["fd"]["positions"]).max() > 1e-2  # the weights do depend on the joints
    assert out["error"] < GOAL
    assert out["wrong_error"] > 10 * GOAL


def test_vmap_and_jit(setup):
    """`fit.fitted` under jax.jit(jax.vmap(...)) over a batch of joint sets gives each set's weights
    as one call at a time does, to the float32 solve's resolution (its optimality residual at 1e-3
    of the start's leaves the weights to ~1e-4, and a weight within ~1e-3 of its simplex's face may
    be dropped by one active set and kept by the other); the sets' weights differ by far more."""
    import jax
    import jax.numpy as jnp

    v, f, sk, x, start = setup
    p = fit.plan(v, f, sk.parents, x, start)
    joints = jnp.stack([p.arrays["positions"], p.arrays["positions"] + 0.005])
    one_set = lambda j, p: fit.fitted(j, p.arrays["heat"], p)
    batched = np.asarray(jax.jit(jax.vmap(one_set, in_axes=(0, None)))(joints, p))
    single = jax.jit(one_set)
    one = np.stack([np.asarray(single(j, p)) for j in joints])
    np.testing.assert_allclose(batched, one, atol=2e-3)
    assert np.abs(one[0] - one[1]).max() > 1e-2


def test_candidate_weights_prune_renormalise_and_sum_onto_joints():
    """Two vertices' four candidates each, one joint repeated and one weight under PRUNE: the same
    (n, J) rows, each summing to 1, from numpy and from JAX."""
    import jax.numpy as jnp

    w = np.array([[0.5, 0.4995, 0.0005, 0.0], [0.25, 0.25, 0.25, 0.25]])
    cand = np.array([[2, 0, 1, 3], [1, 1, 0, 3]])
    expected = np.array([[0.4995, 0.0, 0.5, 0.0], [0.25, 0.5, 0.0, 0.25]]) / np.array([[0.9995], [1.0]])
    np.testing.assert_allclose(skin_fit.candidate_weights(w, cand, 4), expected, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(skin_fit.candidate_weights(jnp.asarray(w, jnp.float32),
                                                                     jnp.asarray(cand), 4, jnp)),
                               expected, rtol=1e-6)
