"""(b) of the differentiable layer: bone heat in JAX reproduces `skin.heat.bone_heat`, and its
gradient w.r.t. the joints through the sparse solve's adjoint agrees with float64 finite
differences (and the check rejects an adjoint that skips the solve)."""

from __future__ import annotations

import numpy as np
import pytest

from diffrig.diff import check, heat
from diffrig.skin import bone_heat, skin_bones, visibility_field

GOAL = 1e-3


@pytest.fixture(scope="module")
def setup(small_rig):
    v, f = small_rig.mesh.vertices, small_rig.mesh.faces
    depth_at, tol = visibility_field(v, f)
    return v, f, small_rig.skeleton, np.asarray(small_rig.normalised, np.float64), depth_at, tol


def test_jax_bone_heat_is_skin_heat(setup):
    import jax.numpy as jnp

    v, f, sk, x, depth_at, tol = setup
    w0, _ = bone_heat(v, f, skin_bones(sk.parents, x, v, f, sk.names), len(sk), depth_at, tol)
    p = heat.plan(v, f, sk.parents, x, sk.names, depth_at, tol, dtype=np.float32)
    w = np.asarray(heat.bone_heat(jnp.asarray(x, jnp.float32), p))
    np.testing.assert_allclose(w, w0, atol=1e-5)
    assert (w0 > 0.5).sum(axis=0).min() >= 0 and (w0.max(axis=0) > 0.5).sum() > 5  # real weights


def test_gradient_through_the_sparse_solve(setup):
    good = check.heat_check(*setup)
    print(f"\n(b) g·u {good['grad']}, finite differences {good['fd']}, max relative error {good['error']:.2e}")
    assert np.abs(good["fd"]).max() > 1e-2
    assert good["error"] < GOAL
    assert check.heat_check(*setup, wrong=True)["error"] > 10 * GOAL


def test_vmap_and_jit(setup):
    import jax
    import jax.numpy as jnp

    v, f, sk, x, depth_at, tol = setup
    p = heat.plan(v, f, sk.parents, x, sk.names, depth_at, tol, dtype=np.float32)
    xs = jnp.asarray(np.stack([x, x + 0.002]), jnp.float32)
    batched = np.asarray(jax.jit(jax.vmap(lambda j: heat.bone_heat(j, p)))(xs))
    for i in range(2):
        np.testing.assert_allclose(batched[i], np.asarray(heat.bone_heat(xs[i], p)), atol=1e-6)
    assert np.abs(batched[0] - batched[1]).max() > 1e-4
