"""(a) of the differentiable layer: `diffrig.diff.joints` gives the joints `diffrig.rig` returns, and
its gradient through the refinement's solve and the calibration agrees with float64 finite
differences (and the check rejects the gradient without the calibration's derivative)."""

from __future__ import annotations

import numpy as np
import pytest

from diffrig import refine
from diffrig.diff import calibration, check, joints

GOAL = 1e-3


@pytest.fixture(scope="module")
def problem(small_mesh_path):
    return joints.problem(small_mesh_path)


def test_layer_gives_the_joints_rig_returns(small_rig, problem):
    import jax

    params, data = joints.fields(problem)
    cal = joints.calibration(params, data, problem)
    assert any(m.scale > 0 for m in cal.moves)  # the calibration moves joints on this mesh
    x = np.asarray(jax.jit(joints.joints)(params, data, cal))
    np.testing.assert_allclose(x, small_rig.normalised, atol=2e-6)
    # and without the calibration they differ: the comparison can fail
    assert np.abs(np.asarray(joints.refined(params, data)) - small_rig.normalised).max() > 1e-3


def test_layer_follows_rig_on_a_leaning_mesh(small_mesh_path):
    """On the small character rolled 8° about its forward axis, which rig levels first, the layer's
    problem is levelled too and gives the joints rig returns."""
    import jax

    import diffrig
    from diffrig.mesh import mesh_from_arrays, read_arrays
    from diffrig.motion.rotations import axis_rotation

    v, f = read_arrays(str(small_mesh_path))
    centre = v.mean(axis=0)
    leaning = (v - centre) @ axis_rotation(2, np.radians(8.0)).T + centre
    r = diffrig.rig(mesh_from_arrays(leaning, f, path="leaning.obj"), skin=None)
    assert any("levelled" in x for x in r.diagnostics["mesh"]["repairs"])
    p = joints.problem(mesh_from_arrays(leaning, f, path="leaning.obj"))
    params, data = joints.fields(p)
    x = np.asarray(jax.jit(joints.joints)(params, data, joints.calibration(params, data, p)))
    np.testing.assert_allclose(x, r.normalised, atol=2e-6)


def test_numpy_and_jax_calibrations_agree(problem):
    """The same plan applied in numpy (rig) and in JAX (the layer), from the same refined joints."""
    import jax.numpy as jnp

    params, data = joints.fields(problem)
    x = np.asarray(joints.refined(params, data), np.float64)
    cal = calibration.plan(x, problem.skeleton, problem.vertices, problem.faces, problem.disc.grid.depth_at)
    np.testing.assert_allclose(np.asarray(joints.calibrated(jnp.asarray(x, jnp.float32), cal)),
                               refine.calibrate(x, problem.skeleton, problem.vertices, problem.faces,
                                                problem.disc.grid.depth_at), atol=2e-6)


def test_gradient_through_solve_and_calibration(problem):
    good = check.joints_check(problem)
    print(f"\n(a) g·u {good['grad']}, finite differences {good['fd']}, max relative error {good['error']:.2e}")
    assert np.abs(good["fd"]).max() > 1e-2  # the joints do depend on the template
    assert good["error"] < GOAL
    bad = check.joints_check(problem, wrong=True)  # refine.solve's gradient alone
    assert bad["error"] > 10 * GOAL


def test_plan_applied_is_what_refine_calibrate_returns(problem):
    """`refine.calibrate` (rig's numpy path, positions found while planning) equals `apply` of the
    plan, and moves joints (the comparison is not of unmoved positions)."""
    import jax.numpy as jnp

    params, data = joints.fields(problem)
    x = np.asarray(joints.refined(params, data), np.float64)
    args = (problem.skeleton, problem.vertices, problem.faces, problem.disc.grid.depth_at)
    cal, planned = calibration.planned(x, *args)
    np.testing.assert_array_equal(calibration.apply(x, cal), planned)
    np.testing.assert_array_equal(refine.calibrate(x, *args), planned)
    assert np.abs(planned - x).max() > 1e-3
    # the section's smooth centroid is mesh.enclosing_section's
    from diffrig.mesh import enclosing_section

    for m in cal.moves:
        if m.kind == "limb":
            normal = x[m.b] - x[m.a]
            c, r = calibration.section(m.ends, x[m.joint], normal)
            sec = enclosing_section(problem.vertices, problem.faces, x[m.joint], normal)
            np.testing.assert_allclose(c, sec.centroid, atol=1e-9)
            assert abs(r - sec.radius) < 1e-9


def _templates(params, n: int = 3, scale: float = 0.01):
    """n template parameter sets: the template's positions moved at random by about `scale`."""
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    t = np.asarray(params.template)
    moved = np.stack([t + scale * rng.standard_normal(t.shape) for _ in range(n)])
    return jnp.asarray(moved, params.template.dtype)


def test_vmap_and_jit(problem):
    """`joints.joints` under jax.jit(jax.vmap(...)) over a batch of template parameter sets gives each
    set's joints as calling it one at a time does: to 1e-8 in float64 where the solve converges
    tightly (the smooth regime of the gradient check), and to 2e-3 in float32 with rig's
    tolerances, where rounding alone (batched or fused operations) moves the Levenberg–Marquardt
    path by up to ~1e-3. The sets' joints differ by well over either tolerance."""
    import jax
    import jax.numpy as jnp

    with check.float64():
        params, data = joints.fields(problem, np.float64)
        params = params._replace(**{k: jnp.float64(v) for k, v in check.SMOOTH_WEIGHTS.items()})
        cal = joints.calibration(params, data, problem, **check.TIGHT)
        ts = _templates(params)
        f = lambda t: joints.joints(params._replace(template=t), data, cal, **check.TIGHT)
        batched = np.asarray(jax.jit(jax.vmap(f))(ts))
        one = np.stack([np.asarray(f(t)) for t in ts])
    assert batched.dtype == np.float64
    np.testing.assert_allclose(batched, one, atol=1e-8)
    assert min(np.abs(one[i] - one[j]).max() for i in range(3) for j in range(i)) > 1e-3

    params, data = joints.fields(problem)
    cal = joints.calibration(params, data, problem)
    ts = _templates(params)
    f = lambda t: joints.joints(params._replace(template=t), data, cal)
    batched = np.asarray(jax.jit(jax.vmap(f))(ts))
    one = np.stack([np.asarray(jax.jit(f)(t)) for t in ts])
    assert batched.dtype == np.float32 and np.isfinite(batched).all()
    np.testing.assert_allclose(batched, one, atol=2e-3)
    assert min(np.abs(one[i] - one[j]).max() for i in range(3) for j in range(i)) > 1e-2
