"""Rotations and forward kinematics (the library's one implementation, traced by JAX and run in numpy)
against the plain references of tests/reference.py, known poses, and real clips."""

from __future__ import annotations

from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffrig.motion import fk, rotations
from diffrig.motion.bvh import Motion, read_bvh
from diffrig.motion.names import map_clip

import reference
from conftest import shared_file

ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


@lru_cache(maxsize=None)
def clip(name: str) -> Motion:
    return read_bvh(shared_file(f"bvh/{name}.bvh"))


def random_rotations(rng, shape) -> np.ndarray:
    q = rng.normal(size=shape + (4,))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.reshape([reference.quaternion_matrix(x) for x in q.reshape(-1, 4)], shape + (3, 3))


def random_tree(rng, n: int) -> tuple[int, ...]:
    return (-1,) + tuple(int(rng.integers(0, j)) for j in range(1, n))


def rest_by_ancestors(parents, offsets) -> np.ndarray:
    """Rest positions as the sum of the offsets along each joint's path to the root."""
    out = np.zeros((len(parents), 3))
    for j in range(len(parents)):
        k = j
        while k >= 0:
            out[j] += offsets[k]
            k = parents[k]
    return out


# One tree and batch shape for the random-pose tests, so that they share one compilation.
N_JOINTS, N_POSES = 16, 8
TREE = random_tree(np.random.default_rng(0), N_JOINTS)


def fk_random(rng, rot=None):
    offsets = rng.normal(size=(N_JOINTS, 3))
    rot = random_rotations(rng, (N_POSES, N_JOINTS)) if rot is None else rot
    root = rng.normal(size=(N_POSES, 3))
    x, g = fk.forward_kinematics(TREE, offsets, rot, root)
    return offsets, rot, root, np.asarray(x), np.asarray(g)


# ------------------------------------------------------------------------------------- rotations
def test_quaternion_matrix_conversions_match_the_reference():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    want = np.stack([reference.quaternion_matrix(x) for x in q])
    r = np.asarray(jax.jit(fk.quaternion_to_matrix)(jnp.asarray(q)))
    np.testing.assert_allclose(r, want, atol=1e-6)
    np.testing.assert_allclose(rotations.quaternion_to_matrix(q), want, atol=1e-12)
    # back to the quaternion, up to its sign (the library returns w >= 0)
    signed = q * np.where(q[:, 3:] < 0, -1.0, 1.0)
    np.testing.assert_allclose(rotations.matrix_to_quaternion(want), signed, atol=1e-9)
    back = np.asarray(jax.jit(fk.matrix_to_quaternion)(jnp.asarray(r)))
    np.testing.assert_allclose(back, signed, atol=1e-5)
    assert back.dtype == np.float32
    # composing quaternions is composing rotations
    a, b = jnp.asarray(q[:100]), jnp.asarray(q[100:])
    ab = jax.jit(lambda a, b: fk.quaternion_to_matrix(fk.quaternion_multiply(a, b)))(a, b)
    np.testing.assert_allclose(ab, want[:100] @ want[100:], atol=1e-5)


def test_euler_and_axis_angle_match_the_reference():
    rng = np.random.default_rng(2)
    ang = rng.uniform(-3, 3, (50, 3))
    want = np.stack([[reference.euler_matrix(a, o) for a in ang] for o in ORDERS])
    euler = jax.jit(lambda a: jnp.stack([fk.euler_to_matrix(a, o) for o in ORDERS]))
    np.testing.assert_allclose(euler(jnp.asarray(ang)), want, atol=1e-5)
    np.testing.assert_allclose(np.stack([rotations.euler_to_matrix(ang, o) for o in ORDERS]), want, atol=1e-12)
    for o in ORDERS:  # and back
        np.testing.assert_allclose(rotations.euler_to_matrix(rotations.matrix_to_euler(want[0], o), o),
                                   want[0], atol=1e-9)
    axes = rng.normal(size=(50, 3)) * rng.uniform(0.1, 3.0, (50, 1))  # not unit: normalised first
    want = np.stack([reference.axis_angle_matrix(a, t) for a, t in zip(axes, ang[:, 0])])
    np.testing.assert_allclose(jax.jit(fk.axis_angle_to_matrix)(jnp.asarray(axes), jnp.asarray(ang[:, 0])),
                               want, atol=1e-5)
    np.testing.assert_allclose(rotations.axis_angle(axes, ang[:, 0]), want, atol=1e-12)


def test_rotation_vectors_match_the_reference_and_are_smooth_at_zero():
    from diffrig.motion.ik import rotvec_matrix

    w = np.random.default_rng(3).normal(size=(40, 3))
    w[:5] *= 1e-6  # below the small-angle branch's threshold
    want = np.stack([reference.axis_angle_matrix(a, np.linalg.norm(a)) for a in w])
    np.testing.assert_allclose(rotations.rotvec_matrix(w), want, atol=1e-12)
    np.testing.assert_allclose(jax.jit(rotvec_matrix)(jnp.asarray(w)), want, atol=1e-5)
    # d/dw of R(w) at 0 is the cross-product matrix of the unit vectors: finite, not NaN
    d = np.asarray(jax.jacfwd(rotvec_matrix)(jnp.zeros(3)))
    np.testing.assert_allclose(d[..., 2][1, 0], 1.0, atol=1e-6)
    assert np.isfinite(d).all()


# ------------------------------------------------------------------------------------ kinematics
def test_forward_kinematics_matches_the_reference_on_random_poses():
    offsets, rot, root, x, g = fk_random(np.random.default_rng(4))
    want = [reference.forward_kinematics(TREE, offsets, rot[k], root[k]) for k in range(N_POSES)]
    xn, gn = np.stack([w[0] for w in want]), np.stack([w[1] for w in want])
    np.testing.assert_allclose(x, xn, atol=1e-4)  # JAX, float32
    np.testing.assert_allclose(g, gn, atol=1e-5)
    x64, g64 = rotations.forward_kinematics(TREE, offsets, rot, root)  # numpy, float64
    np.testing.assert_allclose(x64, xn, atol=1e-12)
    np.testing.assert_allclose(g64, gn, atol=1e-12)
    assert x.shape == (N_POSES, N_JOINTS, 3) and g.shape == (N_POSES, N_JOINTS, 3, 3)
    assert x.dtype == np.float32


def test_identity_rotations_give_rest_positions():
    rng = np.random.default_rng(5)
    offsets, _, root, x, g = fk_random(rng, np.broadcast_to(np.eye(3), (N_POSES, N_JOINTS, 3, 3)))
    for k in range(N_POSES):
        np.testing.assert_allclose(x[k], rest_by_ancestors(TREE, np.vstack([root[k], offsets[1:]])),
                                   atol=1e-5)
    np.testing.assert_allclose(g, np.broadcast_to(np.eye(3), g.shape), atol=0)


def test_bone_lengths_preserved_under_rotation():
    offsets, _, _, x, _ = fk_random(np.random.default_rng(6))
    lengths = np.asarray(fk.bone_lengths(TREE, x))
    np.testing.assert_allclose(lengths, np.broadcast_to(np.linalg.norm(offsets[1:], axis=1), lengths.shape),
                               rtol=1e-5, atol=1e-6)


def test_elbow_bent_90_degrees():
    # shoulder at the origin, upper arm 0.30 m and forearm 0.25 m along +X, hand 0.08 m
    parents = (-1, 0, 1, 2)
    offsets = np.array([[0.0, 0, 0], [0.30, 0, 0], [0.25, 0, 0], [0.08, 0, 0]])
    rot = np.broadcast_to(np.eye(3), (4, 3, 3)).copy()
    rot[1] = rotations.euler_to_matrix(np.array([np.pi / 2]), "Z")   # elbow: +90 degrees about +Z
    x, g = fk.forward_kinematics(parents, offsets, rot, jnp.zeros(3))
    # the forearm now points along +Y from the elbow
    np.testing.assert_allclose(x[2], [0.30, 0.25, 0.0], atol=1e-6)
    np.testing.assert_allclose(x[3], [0.30, 0.33, 0.0], atol=1e-6)
    # bending the shoulder by -90 degrees about Z as well swings the whole arm down
    rot[0] = rotations.euler_to_matrix(np.array([-np.pi / 2]), "Z")
    x, _ = fk.forward_kinematics(parents, offsets, rot, jnp.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(x[1], [1.0, 1.70, 3.0], atol=1e-6)
    np.testing.assert_allclose(x[2], [1.25, 1.70, 3.0], atol=1e-6)


def test_vmap_and_grad():
    rng = np.random.default_rng(7)
    offsets, rot, root, x, _ = fk_random(rng)
    mapped, _ = jax.vmap(lambda r, t: fk.forward_kinematics(TREE, offsets, r, t))(rot, root)
    np.testing.assert_allclose(mapped, x, atol=1e-5)
    # d(tip height)/d(offset_j) is row y of the global rotation of j's parent for j on the tip's path
    tip = N_JOINTS - 1
    grad = np.asarray(jax.grad(lambda o: fk.forward_kinematics(TREE, o, rot[0], root[0])[0][tip, 1])(
        jnp.asarray(offsets)))
    _, g = reference.forward_kinematics(TREE, offsets, rot[0])
    path, k = set(), tip
    while k >= 0:
        path.add(k)
        k = TREE[k]
    for j in range(1, N_JOINTS):
        np.testing.assert_allclose(grad[j], g[TREE[j], 1] if j in path else 0.0, atol=1e-5)
    np.testing.assert_allclose(grad[0], 0.0, atol=0)  # the root's offset is replaced by root_translation


# ---------------------------------------------------------------------------------- real clips
@lru_cache(maxsize=None)
def posed(name: str):
    """The clip and its JAX FK on at most ~300 evenly spaced frames."""
    m = clip(name)
    sel = slice(0, m.n_frames, max(1, m.n_frames // 300))
    x, g = fk.forward_kinematics(m.parents, m.translations[sel], m.rotations[sel])
    return m, sel, np.asarray(x), np.asarray(g)


@pytest.mark.parametrize("name", ["cmu_01_01", "fair_zombie", "rokoko_jesse_dance"])
def test_real_clip_matches_the_reference_and_keeps_bone_lengths(name):
    m, sel, x, g = posed(name)
    frames = np.arange(m.n_frames)[sel][::10]
    for k, f in enumerate(frames):
        xr, gr = reference.forward_kinematics(m.parents, m.translations[f], m.rotations[f])
        np.testing.assert_allclose(x[10 * k], xr, atol=1e-5)
        np.testing.assert_allclose(g[10 * k], gr, atol=1e-5)
    xn, _ = m.global_pose(sel)  # the numpy path the BVH reader uses
    np.testing.assert_allclose(xn[::10], x[::10], atol=1e-5)
    lengths = np.asarray(fk.bone_lengths(m.parents, x))
    rest = np.linalg.norm(m.offsets[1:], axis=1)
    moving = [j - 1 for j in range(1, m.n_joints) if any(c.endswith("position") for c in m.channels[j])]
    fixed = np.setdiff1d(np.arange(m.n_joints - 1), moving)
    assert lengths.std(axis=0)[fixed].max() < 1e-5
    np.testing.assert_allclose(lengths[:, fixed], np.broadcast_to(rest[fixed], lengths[:, fixed].shape),
                               atol=1e-5)


@pytest.mark.parametrize("name", ["cmu_131_01", "cmu_01_01"])
def test_walking_feet_touch_the_floor(name):
    """In a walk each foot is planted on the floor (y = 0) for part of the clip, and it is lifted at
    other times: measured on the mapped ankles and toes."""
    m, _, x, _ = posed(name)
    jm = map_clip(m)
    for side in ("left", "right"):
        foot = [m.index(jm[f"{side}_{p}"]) for p in ("ankle", "toe")]
        low = x[:, foot, 1].min(axis=1)
        assert np.mean(low < 0.10) > 0.2, f"{side} foot rarely near the floor"
        assert low.max() > low.min() + 0.05, f"{side} foot never lifts"
