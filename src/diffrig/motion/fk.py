"""Forward kinematics and rotation helpers in JAX (float32 unless float64 is enabled and given).

Conventions: column vectors, a joint's global rotation is G_j = G_parent @ R_j and its position
x_j = x_parent + G_parent @ t_j, where R_j is its local rotation and t_j its local translation (the
rest offset, or the animated translation of a joint with position channels). Quaternions are
(x, y, z, w), as glTF stores them. Euler angles are in radians and compose in the order written:
"ZYX" means Rz @ Ry @ Rx (the BVH channel order).

The numpy references used by the tests and by the BVH reader live in `rotations.py` (which must not
import JAX) and are re-exported here with a `_np` suffix.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import rotations
from .rotations import euler_to_matrix as euler_to_matrix_np
from .rotations import forward_kinematics_np
from .rotations import matrix_to_quaternion as matrix_to_quaternion_np
from .rotations import quaternion_to_matrix as quaternion_to_matrix_np

__all__ = ["axis_angle_to_matrix", "bone_lengths", "euler_to_matrix", "euler_to_matrix_np",
           "forward_kinematics", "forward_kinematics_np", "levels", "matrix_to_quaternion",
           "matrix_to_quaternion_np", "quaternion_multiply", "quaternion_to_matrix",
           "quaternion_to_matrix_np"]


# ------------------------------------------------------------------------------------ rotations
def quaternion_to_matrix(q: jax.Array) -> jax.Array:
    """(..., 3, 3) rotation matrices from quaternions (..., 4) in (x, y, z, w) order (normalised first)."""
    return rotations.quaternion_to_matrix(q, xp=jnp)


def matrix_to_quaternion(r: jax.Array) -> jax.Array:
    """Unit quaternions (..., 4), (x, y, z, w) with w >= 0, from rotation matrices (..., 3, 3)
    (Shepperd 1978, `rotations.matrix_to_quaternion`)."""
    return rotations.matrix_to_quaternion(r, xp=jnp)


def quaternion_multiply(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a * b of (x, y, z, w) quaternions (the rotation b, then a)."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx,
                      aw * bz + ax * by - ay * bx + az * bw,
                      aw * bw - ax * bx - ay * by - az * bz], -1)


def axis_angle_to_matrix(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues' formula: rotation by `angle` radians (...,) about the unit `axis` (..., 3)."""
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1),
                   jnp.stack([-y, x, zero], -1)], -2)
    c, s = jnp.cos(angle)[..., None, None], jnp.sin(angle)[..., None, None]
    return jnp.eye(3, dtype=k.dtype) + s * k + (1 - c) * (k @ k)


def _axis_rotation(axis: int, angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    one, zero = jnp.ones_like(c), jnp.zeros_like(c)
    rows = {0: [[one, zero, zero], [zero, c, -s], [zero, s, c]],
            1: [[c, zero, s], [zero, one, zero], [-s, zero, c]],
            2: [[c, -s, zero], [s, c, zero], [zero, zero, one]]}[axis]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def euler_to_matrix(angles: jax.Array, order: str) -> jax.Array:
    """R = R_order[0](a0) @ R_order[1](a1) @ R_order[2](a2) for angles (..., len(order)) in radians."""
    angles = jnp.asarray(angles)
    r = None
    for n, axis in enumerate(order.upper()):
        m = _axis_rotation("XYZ".index(axis), angles[..., n])
        r = m if r is None else r @ m
    return r


# ------------------------------------------------------------------------------------ kinematics
def levels(parents) -> tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]:
    """The joints below the root grouped by depth: ((joints at depth 1, their parents), (depth 2...)).

    parents: -1 for the root (joint 0), parents before children.
    """
    depth = [0] * len(parents)
    for j, p in enumerate(parents):
        if p >= 0:
            if p >= j:
                raise ValueError("forward_kinematics: parents must come before their children")
            depth[j] = depth[p] + 1
    out = []
    for d in range(1, max(depth, default=0) + 1):
        idx = tuple(j for j in range(len(parents)) if depth[j] == d)
        out.append((idx, tuple(parents[j] for j in idx)))
    return tuple(out)


def forward_kinematics(parents, offsets: jax.Array, local_rotations: jax.Array,
                       root_translation: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Global joint positions (..., J, 3) and rotations (..., J, 3, 3) of a pose (or of a batch).

    parents: a sequence of ints, static (-1 for the root, joint 0; parents before children);
    offsets: (J, 3) or
    (..., J, 3) local translations (metres, in the parent's frame); local_rotations: (..., J, 3, 3);
    root_translation: (..., 3) position of the root, replacing offsets[..., 0, :] (None: keep it).
    Leading dimensions (frames) broadcast; the tree is walked one depth level at a time, so the
    traced program has as many steps as the tree is deep. Jittable, differentiable, vmappable.
    """
    return _forward_kinematics(tuple(int(p) for p in parents), offsets, local_rotations, root_translation)


@partial(jax.jit, static_argnums=0)
def _forward_kinematics(parents, offsets, local_rotations, root_translation):
    rot = jnp.asarray(local_rotations)
    batch = rot.shape[:-3]
    t = jnp.broadcast_to(jnp.asarray(offsets, rot.dtype), batch + (len(parents), 3))
    if root_translation is not None:
        t = t.at[..., 0, :].set(jnp.broadcast_to(jnp.asarray(root_translation, rot.dtype), batch + (3,)))
    g, x = rot, t
    for idx, par in levels(parents):
        i, p = np.array(idx), np.array(par)
        gp = g[..., p, :, :]
        # products as sums of elementwise products: batched matmuls here fail XLA's verifier under vmap
        x = x.at[..., i, :].set(x[..., p, :] + (gp * t[..., i, None, :]).sum(-1))
        g = g.at[..., i, :, :].set((gp[..., :, :, None] * rot[..., i, None, :, :]).sum(-2))
    return x, g


def bone_lengths(parents, positions: jax.Array) -> jax.Array:
    """(..., J-1) distance from each non-root joint to its parent (joints 1..J-1 in order)."""
    child = np.arange(1, len(parents))
    par = np.array(parents[1:])
    return jnp.linalg.norm(positions[..., child, :] - positions[..., par, :], axis=-1)
