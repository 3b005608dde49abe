"""Continuous refinement: the implicit-function-theorem gradient through `refine.solve` against finite
differences, and the solve's effect on the energy."""

from __future__ import annotations

import dataclasses
import numpy as np
import pytest

from diffrig import least_squares, refine, refine_solve

N_DIRECTIONS = 3
EPS = 3e-3  # template units are standing heights (~1): a 0.3 % perturbation
GRAD_TOLERANCE = 0.05  # relative error of the directional derivatives, as a vector (measured ~0.003)
# With the default weights the medial term's kinks make the solution map only piecewise smooth; the
# implicit gradient is then a one-sided linearisation (measured ~0.14 relative error).
DEFAULT_WEIGHTS_TOLERANCE = 0.3


def _relative_error(directional, fd) -> float:
    return float(np.linalg.norm(np.asarray(directional) - fd) / np.linalg.norm(fd))


class GradientCheck:
    """L(template) = Σ refined joint positions · c, for a fixed random c; its jax.grad (through the
    implicit adjoint of refine.solve) and central finite differences along random directions."""

    def __init__(self, problem, **weights):
        import jax
        import jax.numpy as jnp

        params, data = refine.build(problem.disc, problem.skeleton, problem.embedding.positions,
                                    problem.mesh.vertices, problem.mesh.faces)
        params = params._replace(**{k: jnp.asarray(v, jnp.float32) for k, v in weights.items()})
        y0 = jnp.asarray(problem.embedding.positions, jnp.float32)
        rng = np.random.default_rng(1234)
        n = len(problem.skeleton)
        c = jnp.asarray(rng.standard_normal((n, 3)), jnp.float32)

        def loss(template):
            # converge tightly: finite differences divide the solver's tolerance by EPS
            x, _, _ = refine.solve(params._replace(template=template), data, y0, max_steps=400,
                                   rtol=1e-7, atol=1e-8)
            return jnp.sum(x * c)

        self.grad = np.asarray(jax.grad(loss)(params.template), np.float64)
        self.directions = []
        self.fd = []
        for _ in range(N_DIRECTIONS):
            u = rng.standard_normal((n, 3))
            u /= np.linalg.norm(u)
            self.directions.append(u)
            du = jnp.asarray(EPS * u, jnp.float32)
            self.fd.append((float(loss(params.template + du)) - float(loss(params.template - du)))
                           / (2 * EPS))
        self.fd = np.array(self.fd)

    def directional(self, grad) -> np.ndarray:
        return np.array([float(np.sum(grad * u)) for u in self.directions])


@pytest.fixture(scope="module")
def smooth_check(small_problem):
    # The medial term (w_medial) reads a trilinearly interpolated voxel distance field: piecewise
    # linear, and the refined joints sit on its kinks, so its derivative is not defined there. The
    # remaining terms (proportions, symmetry, directions, anchor, centring, mirror) are smooth. A
    # stiffer anchor keeps the joints without a cross-section term well conditioned, so that central
    # differences of the re-solved joints are not dominated by the solver's tolerance.
    return GradientCheck(small_problem, w_medial=0.0, w_anchor=10.0)


def test_implicit_gradient_matches_finite_differences(smooth_check):
    chk = smooth_check
    assert np.isfinite(chk.grad).all()
    assert np.abs(chk.grad).max() > 0
    directional = chk.directional(chk.grad)
    err = _relative_error(directional, chk.fd)
    print(f"\ngradient check (w_medial=0): jax.grad·u = {np.round(directional, 5)}, "
          f"finite differences = {np.round(chk.fd, 5)}, relative error {err:.4f}")
    # the refined joints do depend on the template: the check is not comparing noise with noise
    assert np.linalg.norm(chk.fd) > 0.05
    assert err < GRAD_TOLERANCE


@pytest.fixture(scope="module")
def default_check(small_problem):
    return GradientCheck(small_problem)


def test_implicit_gradient_with_default_weights(default_check):
    chk = default_check
    directional = chk.directional(chk.grad)
    err = _relative_error(directional, chk.fd)
    print(f"\ngradient check (default weights): jax.grad·u = {np.round(directional, 5)}, "
          f"finite differences = {np.round(chk.fd, 5)}, relative error {err:.4f}")
    assert np.isfinite(chk.grad).all()
    assert np.linalg.norm(chk.fd) > 0.05
    assert err < DEFAULT_WEIGHTS_TOLERANCE


def test_gradient_check_can_fail(smooth_check):
    """The comparison above rejects wrong gradients: zero, negated, or only half of it."""
    chk = smooth_check
    half = chk.grad.copy()
    half[: len(half) // 2] = 0
    for wrong in (np.zeros_like(chk.grad), -chk.grad, 2 * chk.grad, half):
        assert _relative_error(chk.directional(wrong), chk.fd) > max(3 * GRAD_TOLERANCE,
                                                                     DEFAULT_WEIGHTS_TOLERANCE)


@pytest.fixture(scope="module")
def refined(small_problem):
    p = small_problem
    return refine.refine(p.disc, p.skeleton, p.embedding.positions, p.mesh.vertices, p.mesh.faces)


# Relative to the start's, the gradient left at the returned joints: the solve stops when a step
# changes the joints by less than rtol = 1e-4 of their size, which leaves a gradient of about that
# order; ten times it still tells a converged solve from one stopped early.
GRAD_AT_MINIMUM = 1e-3
DESCENT_STEPS = (1e-4, 1e-3, 1e-2)  # normalised units: mesh heights (~1)


def test_refined_joints_are_a_minimum_of_the_energy(refined, small_problem):
    """First-order optimality of what `refine` returns: the energy's gradient with respect to the free
    joints (jax.grad of `refine.energy`; leaves are held) has all but vanished there next to its size
    at the discrete embedding, and no step down that gradient lowers the energy. The reported
    energies are those of the start and of the returned joints."""
    import jax
    import jax.numpy as jnp

    p = small_problem
    params, data = refine.build(p.disc, p.skeleton, p.embedding.positions, p.mesh.vertices, p.mesh.faces)
    free = np.asarray(data.free_index)
    energy = jax.jit(lambda y: refine.energy(y, (params, data)))
    grad = jax.jit(jax.grad(lambda y: refine.energy(y, (params, data))))
    y0 = jnp.asarray(p.embedding.positions[free], jnp.float32)
    y1 = jnp.asarray(refined.positions[free], jnp.float32)
    e0, e1 = float(energy(y0)), float(energy(y1))
    g0, g1 = np.asarray(grad(y0)), np.asarray(grad(y1))
    ratio = float(np.linalg.norm(g1) / np.linalg.norm(g0))
    print(f"\nenergy {e0:.4f} -> {e1:.4f} in {refined.steps} steps; |grad| {np.linalg.norm(g0):.4g} -> "
          f"{np.linalg.norm(g1):.4g} (ratio {ratio:.2e})")
    assert refined.energy_before == pytest.approx(e0, rel=1e-5)
    assert refined.energy_after == pytest.approx(e1, rel=1e-5)
    assert np.isfinite(g0).all() and np.linalg.norm(g0) > 0
    assert ratio < GRAD_AT_MINIMUM, f"the gradient left at the returned joints is {ratio:.2e} of the start's"
    down = -g1 / np.linalg.norm(g1)
    for h in DESCENT_STEPS:
        assert float(energy(y1 + h * down)) >= e1, f"a step of {h} down the gradient lowers the energy"


def test_refinement_keeps_leaves_and_stays_inside(refined, small_problem):
    p = small_problem
    sk = p.skeleton
    kids = sk.children
    x = refined.positions
    assert x.shape == (len(sk), 3) and np.isfinite(x).all()
    h = p.disc.grid.spacing
    depth = p.disc.grid.depth_at(x)
    for j, n in enumerate(sk.names):
        if not kids[j]:  # leaves (surface tips) are held fixed
            np.testing.assert_allclose(x[j], p.embedding.positions[j], atol=1e-6, err_msg=n)
        else:
            assert depth[j] > -h, n
    # refinement adjusts the embedding; it does not throw it away
    assert np.abs(x - p.embedding.positions).max() < 0.1


def test_pipeline_refinement_diagnostics(small_rig):
    r = small_rig.diagnostics["refinement"]
    assert r["energy_after"] <= r["energy_before"]
    assert r["steps"] > 0


def test_calibration_depends_on_the_section_not_on_where_the_joint_was(small_problem, refined):
    """A limb joint goes to its cross-section's centroid plus the learned offset: sliding the refined
    knee or elbow across its section (not along the limb) does not change where it ends up, and a
    template without the default names is left alone."""
    p = small_problem
    sk = p.skeleton
    x = refined.positions
    base = refine.calibrate(x, sk, p.mesh.vertices, p.mesh.faces, p.disc.grid.depth_at)
    moved_any = False
    for joint, (a, b) in (("left_knee", ("left_hip", "left_ankle")),
                          ("right_elbow", ("right_shoulder", "right_wrist"))):
        j = sk.index(joint)
        chord = x[sk.index(b)] - x[sk.index(a)]
        chord /= np.linalg.norm(chord)
        across = np.cross(chord, [0.0, 0.0, 1.0])
        across /= np.linalg.norm(across)
        shifted = x.copy()
        shifted[j] += 0.25 * max(float(p.disc.grid.depth_at(x[j][None])[0]), 0.0) * across
        out = refine.calibrate(shifted, sk, p.mesh.vertices, p.mesh.faces, p.disc.grid.depth_at)
        np.testing.assert_allclose(out[j], base[j], atol=1e-6, err_msg=joint)
        moved_any |= bool(np.linalg.norm(base[j] - x[j]) > 1e-3)
    assert moved_any
    renamed = dataclasses.replace(sk, names=tuple(f"j{i}" for i in range(len(sk))))
    np.testing.assert_array_equal(
        refine.calibrate(x, renamed, p.mesh.vertices, p.mesh.faces, p.disc.grid.depth_at), x)


def test_ahead_of_time_solve_matches_the_jitted_one(small_problem, refined, tmp_path, monkeypatch):
    """With refine_aot.AOT_ENV set (the CLI), the solve is exported once to that folder, read back by
    later processes (simulated by clearing the in-memory table), and gives the jitted result."""
    p = small_problem
    from diffrig import refine_aot

    monkeypatch.setenv(refine_aot.AOT_ENV, str(tmp_path))
    monkeypatch.setattr(refine_aot, "_AOT", {})
    first = refine.refine(p.disc, p.skeleton, p.embedding.positions, p.mesh.vertices, p.mesh.faces)
    (artifact,) = tmp_path.glob("refine-*.jaxexport")
    monkeypatch.setattr(refine_aot, "_AOT", {})
    monkeypatch.setattr(refine_aot, "_export", lambda *a: pytest.fail("exported again instead of reading"))
    again = refine.refine(p.disc, p.skeleton, p.embedding.positions, p.mesh.vertices, p.mesh.faces)
    assert list(tmp_path.glob("refine-*.jaxexport")) == [artifact]
    for out in (first, again):
        np.testing.assert_allclose(out.positions, refined.positions, atol=1e-5)
        assert out.steps == refined.steps and out.energy_after == pytest.approx(refined.energy_after, rel=1e-5)
    # an unusable artifact falls back to the jitted solve
    monkeypatch.setattr(refine_aot, "_AOT", {})
    artifact.write_bytes(b"not an export")
    bad = refine.refine(p.disc, p.skeleton, p.embedding.positions, p.mesh.vertices, p.mesh.faces)
    np.testing.assert_allclose(bad.positions, refined.positions, atol=1e-6)


def test_calibration_leaves_knees_alone_in_a_skirt():
    """One loop around both legs (a skirt with no legs modelled inside) is not a limb section: the
    knees stay where the refinement put them. The same knees in two separate leg tubes are centred
    in them, unless a tube reaches across the body's midline. (Synthetic boxes around the default
    template's legs.)"""
    import trimesh

    from diffrig.discretize import depth_grid
    from diffrig.skeleton import humanoid

    sk = humanoid()
    x = np.array(sk.positions, np.float64)
    legs = [sk.index(n) for n in ("left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle")]
    lo, hi = x[legs].min(0), x[legs].max(0)
    knees = [sk.index("left_knee"), sk.index("right_knee")]
    x[knees, 2] += 0.02  # off the legs' centre line
    width = 0.6 * (x[knees[0], 0] - x[knees[1], 0])

    def calibrated(boxes):
        parts = [trimesh.creation.box(bounds=b) for b in boxes]
        mesh = trimesh.util.concatenate(parts)
        v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        grid, _, _ = depth_grid(v, f, 64)
        return refine.calibrate(x, sk, v, f, grid.depth_at)

    skirt = calibrated([[[lo[0] - 0.1, lo[1] - 0.05, lo[2] - 0.1], [hi[0] + 0.1, hi[1] + 0.05, hi[2] + 0.1]]])
    np.testing.assert_array_equal(skirt[knees], x[knees])
    tubes = [[[x[k, 0] - width / 2, lo[1] - 0.05, lo[2] - 0.06], [x[k, 0] + width / 2, hi[1] + 0.05, hi[2] + 0.06]]
             for k in knees]
    apart = calibrated(tubes)
    centre_z = 0.5 * (lo[2] + hi[2])
    for k, box in zip(knees, tubes):
        # centred across the tube (the learned offset moves it a fraction of the section's radius)
        assert abs(apart[k, 2] - centre_z) < abs(x[k, 2] - centre_z)
        assert box[0][0] < apart[k, 0] < box[1][0]
    # the left leg's tube widened across the midline (a leg merged with the body): its section's
    # centroid lies towards the midline, so that knee stays; the right one is still centred
    merged = [[[x[sk.index("hips"), 0] - 0.1, tubes[0][0][1], tubes[0][0][2]], tubes[0][1]], tubes[1]]
    one = calibrated(merged)
    np.testing.assert_array_equal(one[knees[0]], x[knees[0]])
    np.testing.assert_allclose(one[knees[1]], apart[knees[1]], atol=1e-9)


def test_calibration_puts_the_torso_on_the_midline(small_problem, refined):
    """Chest and head go onto the midline through the centred hips, the neck to the centre of its
    horizontal section, and the spine onto the hips-chest chord, wherever the refinement left them
    (here pushed sideways and forward)."""
    from diffrig.mesh import enclosing_section

    p = small_problem
    sk = p.skeleton
    I = sk.index
    x = refined.positions.copy()
    depth = float(p.disc.grid.depth_at(x[I("spine")][None])[0])
    x[I("spine")] += np.array([0.3, 0.0, 0.3]) * depth
    x[I("chest")] += np.array([0.2, 0.0, 0.0]) * depth
    out = refine.calibrate(x, sk, p.mesh.vertices, p.mesh.faces, p.disc.grid.depth_at)
    mid = out[I("hips"), 0]
    for name in ("spine", "chest", "head"):
        assert abs(out[I(name), 0] - mid) < 1e-9, name
    assert abs(x[I("spine"), 0] - mid) > 0.1 * depth  # it had to move
    sec = enclosing_section(p.mesh.vertices, p.mesh.faces, x[I("neck")], np.array([0.0, 1.0, 0.0]))
    assert sec is not None
    np.testing.assert_allclose(out[I("neck")], sec.centroid, atol=1e-9)
    a, b = out[I("hips")], out[I("chest")]
    u = (b - a) / np.linalg.norm(b - a)
    off = out[I("spine")] - a
    assert np.linalg.norm(off - np.dot(off, u) * u) < 1e-9  # on the chord


def test_written_out_section_jacobians_are_forward_modes(small_problem):
    """`_section_jacobians` (the centring term's Jacobians, written out) against jax.jacfwd of
    `_section_offset` at every joint of a real mesh, at the discrete embedding and away from it."""
    import jax
    import jax.numpy as jnp

    p = small_problem
    _, data = refine.build_arrays(p.disc, p.skeleton, p.embedding.positions, p.mesh.vertices, p.mesh.faces)
    parent = np.maximum(data.bones_parent_of, 0)
    rng = np.random.default_rng(4)
    for shift in (0.0, 0.01):
        x = jnp.asarray(p.embedding.positions + shift * rng.normal(size=p.embedding.positions.shape),
                        jnp.float32)
        args = (x[parent], x, x[data.first_child], jnp.asarray(data.surface),
                jnp.asarray(data.centre_radius))
        forward = jax.vmap(jax.jacfwd(refine_solve._section_offset, argnums=(0, 1, 2)))(*args)
        written = jax.vmap(refine_solve._section_jacobians)(*args)
        for a, b in zip(forward, written):
            a, b = np.asarray(a), np.asarray(b)
            assert np.abs(a).max() > 1.0  # a real dependence, not a zero block
            np.testing.assert_allclose(b, a, rtol=2e-3, atol=1e-3 * np.abs(a).max())


def test_levenberg_marquardt_matches_optimistix_own():
    """`least_squares.LevenbergMarquardt` (normal equations kept per accepted point) takes optimistix's own
    Levenberg–Marquardt path: the same minimum on a banana (Rosenbrock residuals, from a start on the
    far side of the valley, where the trust region rejects a trial), within float32 rounding of
    the same steps."""
    import jax
    import jax.numpy as jnp
    import lineax as lx
    import optimistix as optx

    def rosenbrock(y, args):
        return jnp.stack([10.0 * (y[1] - y[0] ** 2), 1.0 - y[0], 0.3 * (y[2] - y[0] * y[1])])

    y0 = jnp.array([-1.5, 2.0, 0.5], jnp.float32)
    own = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-7, linear_solver=lx.Normal(lx.Cholesky()))

    def solve(solver):
        sol = optx.least_squares(rosenbrock, solver, y0, max_steps=200, throw=False)
        return sol.value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful

    ref = jax.jit(lambda: solve(own))()
    ours = jax.jit(lambda: solve(least_squares.LevenbergMarquardt(1e-6, 1e-7)))()
    assert bool(ours[2])
    np.testing.assert_allclose(np.asarray(ours[0]), [1.0, 1.0, 1.0], atol=1e-4)
    np.testing.assert_allclose(np.asarray(ours[0]), np.asarray(ref[0]), atol=1e-5)
    assert abs(int(ours[1]) - int(ref[1])) <= 2 and int(ours[1]) > 5
