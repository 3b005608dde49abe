"""Forward kinematics and rotations in JAX (float32 unless float64 is enabled and given): the
`rotations` module's implementations traced with jax.numpy, jitted where they stand alone.

Conventions as in `rotations`: column vectors, G_j = G_parent @ R_j and x_j = x_parent + G_parent @ t_j,
quaternions (x, y, z, w), Euler angles in radians composed in the order written ("ZYX" = Rz @ Ry @ Rx).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import rotations
from .rotations import levels

__all__ = ["axis_angle_to_matrix", "bone_lengths", "euler_to_matrix", "forward_kinematics", "levels",
           "matrix_to_quaternion", "quaternion_multiply", "quaternion_to_matrix"]


def quaternion_to_matrix(q: jax.Array) -> jax.Array:
    """(..., 3, 3) rotation matrices from quaternions (..., 4) in (x, y, z, w) order (normalised first)."""
    return rotations.quaternion_to_matrix(q, xp=jnp)


def matrix_to_quaternion(r: jax.Array) -> jax.Array:
    """Unit quaternions (..., 4), (x, y, z, w) with w >= 0, from rotation matrices (..., 3, 3)."""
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
    """Rodrigues' formula: rotation by `angle` radians (...,) about `axis` (..., 3), normalised first."""
    return rotations.axis_angle(axis, angle, xp=jnp)


def euler_to_matrix(angles: jax.Array, order: str) -> jax.Array:
    """R = R_order[0](a0) @ R_order[1](a1) @ R_order[2](a2) for angles (..., len(order)) in radians."""
    return rotations.euler_to_matrix(angles, order, xp=jnp)


def forward_kinematics(parents, offsets: jax.Array, local_rotations: jax.Array,
                       root_translation: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """`rotations.forward_kinematics` in JAX: global joint positions (..., J, 3) and rotations
    (..., J, 3, 3); parents static. Jittable, differentiable, vmappable."""
    return _forward_kinematics(tuple(int(p) for p in parents), offsets, local_rotations, root_translation)


@partial(jax.jit, static_argnums=0)
def _forward_kinematics(parents, offsets, local_rotations, root_translation):
    return rotations.forward_kinematics(parents, offsets, local_rotations, root_translation, xp=jnp)


def bone_lengths(parents, positions: jax.Array) -> jax.Array:
    """(..., J-1) distance from each non-root joint to its parent (joints 1..J-1 in order)."""
    child = np.arange(1, len(parents))
    par = np.array(parents[1:])
    return jnp.linalg.norm(positions[..., child, :] - positions[..., par, :], axis=-1)
