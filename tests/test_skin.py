"""Skin stage: Laplacian, bone heat, fitted weights, metrics — on synthetic bars and real rigs."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_file

import diffrig
from diffrig.mesh import mesh_from_arrays
from diffrig.motion.rotations import axis_angle
from diffrig.skeleton import Skeleton, read_rignet, rignet_weights
from diffrig.skin import metrics as MT
from diffrig.skin import skin
from diffrig.skin.laplacian import cotangent_laplacian, mass_matrix


def tube(length=2.0, radius=0.2, rings=41, segments=16, x0=0.0, y0=0.0):
    """A closed tube along +X (rings of vertices, fan caps): a bar to bend."""
    xs = np.linspace(0.0, length, rings)
    a = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.zeros_like(a), radius * np.cos(a), radius * np.sin(a)], 1)
    v = np.concatenate([ring + [x0 + x, y0, 0] for x in xs] + [[[x0, y0, 0], [x0 + length, y0, 0]]])
    f = []
    for r in range(rings - 1):
        for s in range(segments):
            a0, a1 = r * segments + s, r * segments + (s + 1) % segments
            b0, b1 = a0 + segments, a1 + segments
            f += [[a0, b1, b0], [a0, a1, b1]]  # outward
    c0, c1 = len(v) - 2, len(v) - 1
    last = (rings - 1) * segments
    for s in range(segments):
        f.append([c0, (s + 1) % segments, s])
        f.append([c1, last + s, last + (s + 1) % segments])
    return v, np.array(f)


def bar_skeleton(x0=0.0, y0=0.0, length=2.0, tip="tip_end"):
    """root → mid → tip; the tip is a tail (no weight of its own) unless named otherwise."""
    pos = np.array([[x0 + 0.05, y0, 0], [x0 + length / 2, y0, 0], [x0 + length - 0.05, y0, 0]])
    return Skeleton(("root", "mid", tip), (-1, 0, 1), pos)


@pytest.fixture(scope="module")
def bar():
    v, f = tube()
    return mesh_from_arrays(v, f, path="<bar>", repair=False), bar_skeleton()


# ----------------------------------------------------------------------------------------- Laplacian
def test_laplacian_properties(small_mesh_path):
    import igl

    m = diffrig.load_mesh(small_mesh_path)
    L = cotangent_laplacian(m.vertices, m.faces)
    assert abs(L - L.T).max() < 1e-10
    assert np.abs(np.asarray(L.sum(axis=1))).max() < 1e-9
    # -L is positive semi-definite: x^T (-L) x = ½ Σ w_ij (x_i - x_j)^2 ≥ 0 for random x, and the
    # smallest eigenvalue of the dense matrix is ~0
    evals = np.linalg.eigvalsh(-L.toarray())
    assert evals.min() > -1e-8 * evals.max()
    ref = igl.cotmatrix(m.vertices, m.faces)
    assert abs(L - ref).max() < 1e-6 * abs(ref).max()
    M = mass_matrix(m.vertices, m.faces)
    import trimesh

    assert M.diagonal().sum() == pytest.approx(trimesh.Trimesh(m.vertices, m.faces, process=False).area, rel=1e-9)


# ----------------------------------------------------------------------------------------- bone heat
def test_leaf_that_is_not_a_tail_owns_the_end_of_its_limb():
    """A leaf joint heads a bone the joint tree does not record (a foot, a finger tip): it takes the
    part of the mesh beyond it, along its parent bone, where a tail (`*_end`) takes nothing."""
    v, f = tube()
    mesh = mesh_from_arrays(v, f, path="<bar>", repair=False)
    sk = bar_skeleton(tip="tip")
    sk = Skeleton(sk.names, sk.parents, sk.positions * [[0.8, 1, 1]])  # tip at x = 1.56, inside
    W = skin(mesh, sk, "heat").for_input(mesh)
    xin = mesh.to_input(mesh.vertices)[mesh.input_to_vertex][:, 0]
    assert W[xin > 1.8, 2].min() > 0.9 and W[xin < 1.2, 2].max() < 0.1
    tail = skin(mesh, Skeleton(("root", "mid", "tip_end"), sk.parents, sk.positions), "heat").for_input(mesh)
    assert tail[:, 2].max() == 0 and tail[xin > 1.8, 1].min() > 0.9


def test_tail_names():
    from diffrig.skin.bones import is_tail

    assert [is_tail(n) for n in ("Head_end", "HeadTop_End", "LeftToe.end", "toe_end", "END")] == [True] * 5
    assert [is_tail(n) for n in ("Bend", "legend", "Foot.L", "Head.tip", "head_leaf")] == [False] * 5


def test_bar_of_two_bones_bends_correctly(bar):
    mesh, sk = bar
    w = skin(mesh, sk, "heat")
    W = w.for_input(mesh)
    xin = mesh.to_input(mesh.vertices)[mesh.input_to_vertex][:, 0]
    assert np.allclose(W.sum(1), 1, atol=1e-5) and W.min() >= 0
    assert np.all(W[:, 2] == 0), "the tip is a tail (named *_end): it owns no bone"
    assert w.diagnostics["fallback_components"] == [] and w.diagnostics["vertices_without_visible_bone"] < 40
    near_root, near_tip, middle = xin < 0.6, xin > 1.4, np.abs(xin - 1.0) < 0.03
    assert W[near_root, 0].min() > 0.9 and W[near_tip, 1].min() > 0.9
    assert 0.25 < W[middle, 0].mean() < 0.75  # the bend blends across the joint
    # weight on the first bone falls monotonically along the bar (ring means)
    rings = np.round(xin / 0.05).astype(int)
    means = [W[rings == r, 0].mean() for r in np.unique(rings)]
    assert np.all(np.diff(means) <= 1e-3)
    # bend the middle joint 90° about Z: the far half follows rigidly, the near half stays
    R = np.stack([np.eye(3), np.eye(3), np.eye(3)])[None].copy()
    R[0, 1] = axis_angle(np.array([0, 0, 1.0]), np.pi / 2)
    T = MT.pose_transforms(sk.parents, sk.positions, R)
    vin = mesh.to_input(mesh.vertices)[mesh.input_to_vertex]
    posed = MT.linear_blend(vin, W, T)[0]
    assert np.abs(posed[xin < 0.5] - vin[xin < 0.5]).max() < 0.01  # heat leaks only a little
    far = xin > 1.6
    d_rest = np.linalg.norm(vin[far] - sk.positions[1], axis=1)
    d_posed = np.linalg.norm(posed[far] - sk.positions[1], axis=1)
    assert np.abs(d_rest - d_posed).max() < 1e-2
    assert posed[far, 1].min() > 0.5  # the far half now points up (+Y)


def test_nearest_joint_is_rigid_and_tears(bar):
    mesh, sk = bar
    w = skin(mesh, sk, "nearest").matrix
    assert set(np.unique(w)) <= {0.0, 1.0} and np.all(w.sum(1) == 1)
    heat = skin(mesh, sk, "heat").matrix
    L = cotangent_laplacian(mesh.vertices, mesh.faces)
    dirichlet = lambda W: float(np.einsum("nj,nj->", W, -(L @ W)))
    assert dirichlet(heat) < dirichlet(w)  # heat is smoother than the rigid binding


def test_several_components_and_holes_do_not_fail():
    """Two bars (one per bone chain) plus a floating ball no bone can see, and a bar with holes."""
    import trimesh

    v1, f1 = tube()
    v2, f2 = tube(x0=0.0, y0=1.0)
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    v3, f3 = np.asarray(ball.vertices) + [1.0, -1.2, 0.0], np.asarray(ball.faces)
    f1 = f1[np.r_[0:100, 104:len(f1)]]  # a small hole
    v = np.concatenate([v1, v2, v3])
    f = np.concatenate([f1, f2 + len(v1), f3 + len(v1) + len(v2)])
    mesh = mesh_from_arrays(v, f, path="<parts>", repair=False)
    pos = np.array([[0.05, 0.0, 0], [1.0, 0, 0], [1.95, 0, 0], [0.05, 1.0, 0], [1.95, 1.0, 0]])
    sk = Skeleton(("a", "b", "c_end", "d", "e_end"), (-1, 0, 1, 0, 3), pos)  # leaves are tails
    w = skin(mesh, sk, "heat")
    assert w.diagnostics["components"] == 3
    assert len(w.diagnostics["fallback_components"]) == 1  # the ball
    W = w.for_input(mesh)
    assert np.allclose(W.sum(1), 1, atol=1e-5)
    upper = np.arange(len(v1), len(v1) + len(v2))
    upper = upper[v[upper, 0] > 0.5]  # past the root's bone a → d, which joins the bars' left ends
    assert W[upper, 3].min() > 0.95 and W[upper, 3].mean() > 0.99  # its own bone, not the first bar's
    idx, val = w.top(4)
    assert idx.shape[1] == 4 and np.allclose(val.sum(1), 1, atol=1e-6)
    # the skeleton-free operators made ahead (as `rig` does while the refinement solves) give the
    # same weights; another mesh's operators do not
    from diffrig.skin.heat import heat_operators

    ahead = skin(mesh, sk, "heat", operators=heat_operators(mesh.vertices, mesh.faces))
    np.testing.assert_array_equal(ahead.matrix, w.matrix)
    assert ahead.diagnostics == w.diagnostics
    other = mesh.vertices * np.array([1.0, 1.0, 3.0])  # same connectivity, other cotangents
    assert not np.array_equal(skin(mesh, sk, "heat", operators=heat_operators(other, mesh.faces)).matrix,
                              w.matrix)


# ----------------------------------------------------------------------------------------- fitted
def two_rigid_parts(leak: float):
    """The bar cut at its middle joint into two closed tubes, one around each bone of `bar_skeleton`.
    Returns vertices, faces, skeleton, the rigid binding (each tube wholly on its own bone) and a
    smeared start that gives the other bone a share growing to `leak` at the gap."""
    va, fa = tube(length=0.9, rings=10, segments=8)
    vb, fb = tube(length=0.9, rings=10, segments=8, x0=1.1)
    v, f = np.concatenate([va, vb]), np.concatenate([fa, fb + len(va)])
    bone = (np.arange(len(v)) >= len(va)).astype(int)  # root's bone, then mid's
    rigid = np.eye(3)[bone]
    to_gap = np.where(bone == 0, 0.9 - v[:, 0], v[:, 0] - 1.1) / 0.9  # 0 at the gap, 1 at the far end
    share = leak * (1.0 - to_gap)[:, None]
    start = (1.0 - share) * rigid + share * np.eye(3)[1 - bone]
    return v, f, bar_skeleton(), rigid, start


FIT_LEAK = 0.3  # the start's largest share on the wrong bone
# The rigid binding is an exact zero of the loss, so only the solver's tolerance is left between the
# fit and it (shares under fit.PRUNE are dropped); 0.01 on the wrong bone is far below the start's.
FIT_WEIGHT_TOLERANCE = 0.01


def test_fitted_weights_recover_a_rigid_binding():
    """What the fit is for: weights under which the skinned mesh keeps its edge lengths in any pose.
    For two separate tubes, one around each bone, the binding that moves each tube rigidly with its
    own bone stretches no edge and is constant over each tube, so it zeroes the stretch and
    smoothness terms (the heat term is off here). From a start that smears weight onto the other
    bone towards the gap the fit must find it, and the fitted skin must follow the rigid one on poses
    the fit never sampled."""
    from diffrig.skin.fit import FitOptions, fit_weights

    v, f, sk, rigid, start = two_rigid_parts(FIT_LEAK)
    W, diag = fit_weights(v, f, sk.parents, sk.positions, start, options=FitOptions(heat=0.0))
    T = MT.random_poses(sk.parents, sk.positions, 8, 40.0, seed=0)  # the fit samples its own (seed 1)
    rigid_posed = MT.linear_blend(v, rigid, T)
    off = lambda w: float(np.linalg.norm(MT.linear_blend(v, w, T) - rigid_posed, axis=-1).max())
    err_start, err_fit = np.abs(start - rigid).max(), np.abs(W - rigid).max()
    print(f"\nwrong-bone share {err_start:.3f} -> {err_fit:.2e}; unseen poses: farthest vertex from "
          f"the rigid skin {off(start):.4f} -> {off(W):.2e}; loss {diag['loss_before']:.3g} -> "
          f"{diag['loss_after']:.3g} in {diag['steps']} steps")
    assert np.allclose(W.sum(1), 1, atol=1e-5) and W.min() >= 0
    assert err_fit < FIT_WEIGHT_TOLERANCE, f"a vertex keeps {err_fit:.3f} on the wrong bone"
    assert off(W) < 0.1 * off(start)


def test_fit_loss_gradient_wrt_joint_positions_matches_finite_differences(bar):
    import jax
    import jax.numpy as jnp

    from diffrig.skin import fit as F
    from diffrig.skin.bones import skin_bones

    mesh, sk = bar
    p = mesh.from_input(sk.positions)
    heat = skin(mesh, sk, "heat").matrix
    bones = skin_bones(sk.parents, p, mesh.vertices, mesh.faces)
    theta0, args, _ = F.fit_args(mesh.vertices, mesh.faces, sk.parents, p, heat, bones, F.FitOptions(poses=3))
    with jax.enable_x64(True):
        args64 = {k: (jnp.asarray(a, jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a)
                  for k, a in args.items()}
        args64["parents"] = tuple(sk.parents)
        theta = jnp.asarray(theta0, jnp.float64) + 0.3 * jnp.asarray(
            np.random.default_rng(0).normal(size=theta0.shape))
        g = np.asarray(F.loss_grad_positions(theta, args64))
        eps = 1e-6
        fd = np.zeros_like(g)
        for j in range(g.shape[0]):
            for k in range(3):
                plus = {**args64, "positions": args64["positions"].at[j, k].add(eps)}
                minus = {**args64, "positions": args64["positions"].at[j, k].add(-eps)}
                fd[j, k] = (F.loss(theta, plus) - F.loss(theta, minus)) / (2 * eps)
    assert np.abs(g).max() > 1e-6
    assert np.abs(g - fd).max() <= 1e-5 * np.abs(fd).max() + 1e-9


def test_pose_transforms_rotate_each_joint_about_its_rest_position(bar):
    """Against the joint-by-joint reference FK: T_j(v) = G_j (v - p_j) + x_j, in numpy and in JAX."""
    import jax.numpy as jnp

    import reference

    _, sk = bar
    rng = np.random.default_rng(3)
    R = axis_angle(rng.normal(size=(2, len(sk), 3)), rng.uniform(0, 1, size=(2, len(sk))))
    offsets = sk.positions - np.where((np.array(sk.parents) >= 0)[:, None], sk.positions[list(
        np.maximum(sk.parents, 0))], 0.0)
    v = rng.normal(size=(5, 3))
    a = MT.pose_transforms(sk.parents, sk.positions, R)
    b = np.asarray(MT.pose_transforms(tuple(sk.parents), jnp.asarray(sk.positions, jnp.float32),
                                      jnp.asarray(R, jnp.float32), xp=jnp))
    for k in range(2):
        x, G = reference.forward_kinematics(sk.parents, offsets, R[k])
        for j in range(len(sk)):
            want = (v - sk.positions[j]) @ G[j].T + x[j]
            np.testing.assert_allclose(v @ a[k, j, :, :3].T + a[k, j, :, 3], want, atol=1e-12)
            np.testing.assert_allclose(v @ b[k, j, :, :3].T + b[k, j, :, 3], want, atol=1e-5)


def test_metrics_are_zero_for_equal_weights_and_rest_pose(bar):
    mesh, sk = bar
    W = skin(mesh, sk, "heat").matrix.astype(np.float64)
    T = MT.random_poses(sk.parents, sk.positions, 3)
    assert MT.deformation_error(mesh.vertices, W, W, T, 1.0)["mean_pct"] == 0.0
    ident = MT.pose_transforms(sk.parents, sk.positions, np.broadcast_to(np.eye(3), (1, 3, 3, 3)))
    assert np.abs(MT.linear_blend(mesh.vertices, W, ident)[0] - mesh.vertices).max() < 1e-6
    e = MT.weight_error(W, W)
    assert e["l1"] == 0.0 and e["precision"] == 1.0 and e["recall"] == 1.0


# ----------------------------------------------------------------------------------------- real rigs
def _ground_truth(mesh_rel, rig_rel):
    m = diffrig.load_mesh(shared_file(mesh_rel))
    sk, sk_skin = read_rignet(shared_file(rig_rel))
    G = rignet_weights(sk_skin, sk, len(m.input_to_vertex))
    vin = m.to_input(m.vertices)[m.input_to_vertex]
    return m, sk, G, vin, float(np.ptp(vin[:, 1]))


def test_cesium_leaf_joints_get_their_own_region():
    m, sk, G, vin, height = _ground_truth("meshes/cesium/CesiumMan.obj", "meshes/cesium/CesiumMan_rig.txt")
    w = skin(m, sk, "heat")
    leaves = [sk.names[j] for j, ch in enumerate(sk.children) if not ch]
    assert sorted(w.diagnostics["leaf_extensions"]) == sorted(leaves)
    head = sk.index("Skeleton_neck_joint_2")
    W = w.for_input(m)
    top = vin[:, 1] > np.percentile(vin[:, 1], 97)  # the top of the head
    assert W[top, head].mean() > 0.9 and G[top, head].mean() > 0.9


def test_heat_beats_nearest_and_matches_pinocchio_on_a_ground_truth_rig():
    name = "mh_female_child"
    m, sk, G, vin, height = _ground_truth(f"meshes/makehuman/{name}/{name}.obj",
                                          f"meshes/makehuman/{name}/{name}_cmu_mb_rig.txt")
    assert skin(m, sk, "heat").diagnostics["leaf_extensions"] == []  # MakeHuman's *_end are tails
    T = MT.random_poses(sk.parents, sk.positions, 8, 40.0, seed=0)
    heat = skin(m, sk, "heat").for_input(m)
    near = skin(m, sk, "nearest").for_input(m)
    pin_file = np.load(shared_file(f"../baselines/pinocchio/gt_skeleton_heat/{name}_pinocchio_heat.npz"))
    pin = np.zeros_like(G)
    names = list(pin_file["joint_names"])
    np.add.at(pin, (pin_file["vertex"], [sk.index(names[j]) for j in pin_file["joint"]]), pin_file["weight"])
    e_heat = MT.deformation_error(vin, heat, G, T, height)
    e_near = MT.deformation_error(vin, near, G, T, height)
    e_pin = MT.deformation_error(vin, pin, G, T, height)
    assert e_heat["mean_pct"] < e_near["mean_pct"] and e_heat["max_pct"] < e_near["max_pct"]
    assert e_heat["mean_pct"] <= 1.05 * e_pin["mean_pct"]
    wh, wn = MT.weight_error(heat, G), MT.weight_error(near, G)
    assert wh["l1"] < wn["l1"] and wh["recall"] > wn["recall"]


def test_four_influence_truncation_is_continuous():
    from diffrig.skin import Weights

    e = 1e-3
    a = np.array([[0.3, 0.3, 0.2, 0.1 + e, 0.1 - e]])
    b = np.array([[0.3, 0.3, 0.2, 0.1 - e, 0.1 + e]])  # the 4th and 5th joints swap places

    def dense(m):
        idx, val = Weights(m.astype(np.float32), tuple("abcde"), "test").top(4)
        out = np.zeros(m.shape)
        np.add.at(out, (np.arange(len(m))[:, None], idx), val)  # unused slots are (joint 0, weight 0)
        return out

    da, db = dense(a), dense(b)
    assert ((da > 0).sum() <= 4) and np.allclose(da.sum(), 1) and np.allclose(db.sum(), 1)
    assert np.abs(da - db).max() < 10 * e  # a plain cut would jump by ~0.1 here
    np.testing.assert_allclose(dense(np.array([[0.4, 0.3, 0.15, 0.1, 0.05]])),
                               [[0.35 / 0.75, 0.25 / 0.75, 0.1 / 0.75, 0.05 / 0.75, 0.0]], atol=1e-6)
    np.testing.assert_allclose(dense(np.array([[0.5, 0.5, 0, 0, 0]])), [[0.5, 0.5, 0, 0, 0]], atol=1e-7)
    tie = dense(np.full((1, 5), 0.2))  # every kept weight would vanish: the plain top 4
    assert (tie > 0).sum() == 4 and np.allclose(tie.sum(), 1)


def test_heat_factorisation_solves_like_superlu_defaults(small_mesh_path):
    """`heat.factorise` (symmetric ordering, diagonal pivots) solves a real heat system as SuperLU's
    defaults do, and still exchanges rows where a diagonal pivot is zero."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    from diffrig.skin.heat import factorise

    m = diffrig.load_mesh(small_mesh_path)
    v, f = m.vertices, m.faces
    rng = np.random.default_rng(3)
    heated = rng.uniform(0, 100, len(v)) * (rng.uniform(size=len(v)) < 0.5)
    A = (-cotangent_laplacian(v, f) + sp.diags(mass_matrix(v, f).diagonal() * heated)).tocsc()
    b = rng.uniform(size=(len(v), 4))
    x = factorise(A).solve(b)
    np.testing.assert_allclose(x, splu(A).solve(b), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(A @ x, b, atol=1e-9)
    swap = sp.csc_matrix(np.array([[0.0, 1.0], [1.0, 0.0]]))  # needs a row exchange
    np.testing.assert_allclose(factorise(swap).solve(np.array([2.0, 3.0])), [3.0, 2.0])


def test_point_segment_distance_matches_projecting_each_point():
    """Distances and closest-point parameters against a plain per-point projection, for points near
    and far, segments of any direction and a zero-length one."""
    from diffrig.skin.bones import point_segment_distance

    rng = np.random.default_rng(5)
    a = rng.uniform(-0.4, 0.4, (9, 3))
    b = a + rng.normal(0.0, 0.1, (9, 3))
    b[4] = a[4]  # a point-like segment
    p = np.concatenate([rng.uniform(-0.5, 0.5, (200, 3)), a[:3] + 1e-4, 0.5 * (a[5:8] + b[5:8])])
    d, t = point_segment_distance(p, a, b)
    for i, x in enumerate(p):
        for s in range(len(a)):
            ab = b[s] - a[s]
            ts = 0.0 if not ab.any() else float(np.clip(np.dot(x - a[s], ab) / np.dot(ab, ab), 0.0, 1.0))
            assert t[i, s] == pytest.approx(ts, abs=1e-12)
            assert d[i, s] == pytest.approx(np.linalg.norm(x - (a[s] + ts * ab)), abs=3e-8)
