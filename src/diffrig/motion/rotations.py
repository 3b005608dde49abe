"""Rotation maths and forward kinematics: axis, axis-angle and Euler-angle rotations, the minimal
rotation between two directions, matrix <-> quaternion conversions, slerp, forward kinematics.

The one implementation of each. Those that JAX traces too take the array module `xp` (numpy by
default, float64; `fk.py` calls them with jax.numpy under jit), so this module never imports JAX.
Conventions: column vectors, Euler angles in radians composed in the order written ("ZYX" means
Rz @ Ry @ Rx), quaternions (x, y, z, w) as glTF stores them; a joint's global rotation is
G_j = G_parent @ R_j and its position x_j = x_parent + G_parent @ t_j.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

AXES = "XYZ"


def _f64(a, xp):
    """a as float64 numpy, or as it is for another array module (JAX keeps its own dtype)."""
    return np.asarray(a, np.float64) if xp is np else xp.asarray(a)


def axis_rotation(axis: int, angle, xp=np):
    """(..., 3, 3) rotation matrices about coordinate axis 0/1/2 by `angle` radians (right-handed)."""
    angle = _f64(angle, xp)
    c, s = xp.cos(angle), xp.sin(angle)
    one, zero = xp.ones_like(c), xp.zeros_like(c)
    rows = {0: [[one, zero, zero], [zero, c, -s], [zero, s, c]],
            1: [[c, zero, s], [zero, one, zero], [-s, zero, c]],
            2: [[c, -s, zero], [s, c, zero], [zero, zero, one]]}[axis]
    return xp.stack([xp.stack(r, -1) for r in rows], -2)


def _skew(v, xp=np):
    """(..., 3, 3) cross-product matrices of vectors (..., 3)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = xp.zeros_like(x)
    return xp.stack([xp.stack([zero, -z, y], -1), xp.stack([z, zero, -x], -1),
                     xp.stack([-y, x, zero], -1)], -2)


def axis_angle(axis, angle, xp=np):
    """(..., 3, 3) rotations by angle (...,) about axes (..., 3), normalised first (Rodrigues)."""
    axis, angle = _f64(axis, xp), _f64(angle, xp)
    K = _skew(axis / xp.maximum(xp.linalg.norm(axis, axis=-1, keepdims=True), 1e-12), xp)
    s, c = xp.sin(angle)[..., None, None], xp.cos(angle)[..., None, None]
    return xp.eye(3, dtype=K.dtype) + s * K + (1.0 - c) * (K @ K)


def rotvec_matrix(w, xp=np):
    """(..., 3, 3) rotations of rotation vectors w (..., 3) (Rodrigues), smooth at 0: finite
    derivatives there when traced by JAX."""
    w = _f64(w, xp)
    th2 = (w * w).sum(-1)[..., None, None]
    small = th2 < 1e-8
    safe = xp.where(small, 1.0, th2)  # the branch not taken stays finite, and so do its derivatives
    th = xp.sqrt(safe)
    a = xp.where(small, 1.0 - th2 / 6.0, xp.sin(th) / th)
    b = xp.where(small, 0.5 - th2 / 24.0, (1.0 - xp.cos(th)) / safe)
    K = _skew(w, xp)
    return xp.eye(3, dtype=K.dtype) + a * K + b * (K @ K)


def rotation_between(a, b) -> np.ndarray:
    """(..., 3, 3) minimal rotations taking directions a (..., 3) to directions b; for opposite
    directions, the half turn about an axis perpendicular to a."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    c = np.einsum("...i,...i->...", a, b)
    K = _skew(np.cross(a, b))
    r = np.eye(3) + K + (K @ K) / np.maximum(1.0 + c, 1e-9)[..., None, None]
    opposite = c < -1 + 1e-9
    if np.any(opposite):
        other = np.where((np.abs(a[..., 0]) < 0.9)[..., None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        axis = np.cross(a, other)
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        half = 2 * axis[..., :, None] * axis[..., None, :] - np.eye(3)
        r = np.where(opposite[..., None, None], half, r)
    return r


def euler_to_matrix(angles, order: str, xp=np):
    """R = R_order[0](a0) @ R_order[1](a1) @ ... for angles (..., len(order)) in radians.

    `order` is a string of distinct axes, e.g. "ZYX" (the BVH channel order as listed).
    """
    angles = _f64(angles, xp)
    r = None
    for n, axis in enumerate(order.upper()):
        m = axis_rotation(AXES.index(axis), angles[..., n], xp)
        r = m if r is None else r @ m
    return r


def matrix_to_euler(r, order: str) -> np.ndarray:
    """Angles (..., 3) in radians with euler_to_matrix(angles, order) == r, for a Tait-Bryan order.

    With axes (i, j, k) = order and parity s (+1 for a cyclic order such as XYZ, -1 otherwise),
    R[i, k] = s sin(b), and the outer angles come from the i-th row and k-th column (Shoemake,
    "Euler Angle Conversion", Graphics Gems IV, 1994). At gimbal lock (cos b = 0) the last angle is 0.
    """
    i, j, k = (AXES.index(a) for a in order.upper())
    if len({i, j, k}) != 3:
        raise ValueError(f"rotation order must have three distinct axes, got '{order}'")
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    r = np.asarray(r, np.float64)
    sb = np.clip(s * r[..., i, k], -1.0, 1.0)
    b = np.arcsin(sb)
    a = np.arctan2(-s * r[..., j, k], r[..., k, k])
    c = np.arctan2(-s * r[..., i, j], r[..., i, i])
    lock = np.abs(sb) > 1.0 - 1e-12
    a = np.where(lock, np.arctan2(s * r[..., k, j], r[..., j, j]), a)
    c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], axis=-1)


def matrix_to_quaternion(r, xp=np):
    """Unit quaternions (..., 4) in (x, y, z, w) order (as glTF) with w >= 0, from rotation matrices.

    Shepperd's method ("Quaternion from rotation matrix", J. Guidance and Control, 1978): use the
    largest of w, x, y, z to divide, for stability (branch-free: all four are computed, one is
    kept). xp: the array module (numpy, or jax.numpy for `fk`'s traced version).
    """
    r = np.asarray(r, np.float64) if xp is np else r
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    cand = xp.stack([
        xp.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1],
                  1 + m00 + m11 + m22], -1),
        xp.stack([1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0],
                  r[..., 2, 1] - r[..., 1, 2]], -1),
        xp.stack([r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1],
                  r[..., 0, 2] - r[..., 2, 0]], -1),
        xp.stack([r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22,
                  r[..., 1, 0] - r[..., 0, 1]], -1),
    ], -2)  # (..., 4 candidates, 4); candidate n has its largest entry at w, x, y, z respectively
    pick = xp.argmax(xp.stack([m00 + m11 + m22, m00, m11, m22], -1), axis=-1)
    q = xp.take_along_axis(cand, pick[..., None, None], axis=-2)[..., 0, :]
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    return xp.where(q[..., 3:] < 0, -q, q)


def quaternion_to_matrix(q, xp=np):
    """(..., 3, 3) rotation matrices from quaternions (..., 4) in (x, y, z, w) order (normalised);
    xp: the array module, as in `matrix_to_quaternion`."""
    q = np.asarray(q, np.float64) if xp is np else q
    x, y, z, w = xp.moveaxis(q / xp.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        xp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        xp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def slerp(q0, q1, t) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (Shoemake, SIGGRAPH 1985), shortest arc.

    q0, q1: (..., 4); t: broadcastable to (...,), 0 gives q0 and 1 gives q1.
    """
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    t = np.asarray(t, np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-6
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def levels(parents) -> tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]:
    """The joints below the root grouped by depth: ((joints at depth 1, their parents), (depth 2...)).

    parents: -1 for the root (joint 0), parents before children.
    """
    return _levels(tuple(int(p) for p in parents))


@lru_cache(maxsize=64)
def _levels(parents: tuple) -> tuple:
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


def _product(a, b, xp):
    """Batched matrix products a @ b; traced, as sums of elementwise products (XLA's verifier
    rejects the batched matmuls under vmap), in numpy as matmuls (several times faster)."""
    return a @ b if xp is np else (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


def _with(a, index, value, trailing: int, xp):
    """a with a[..., index, (trailing axes)] = value: in place for numpy, a new array when traced."""
    key = (Ellipsis, index) + (slice(None),) * trailing
    if xp is np:
        a[key] = value
        return a
    return a.at[key].set(value)


def forward_kinematics(parents, offsets, rotations, root_translation=None, xp=np):
    """Global joint positions (..., J, 3) and rotations (..., J, 3, 3) of a pose or a batch of them.

    parents: (J,) ints, -1 for the root (joint 0), parents before children; offsets: (J, 3) or
    (..., J, 3) local translations; rotations: (..., J, 3, 3) local rotations; root_translation:
    (..., 3) that replaces offsets[..., 0, :] (the root's position), or None. The tree is walked one
    depth level at a time (as many steps as it is deep when traced).
    """
    rot = _f64(rotations, xp)
    batch, n = rot.shape[:-3], len(parents)
    t = xp.broadcast_to(xp.asarray(offsets, dtype=rot.dtype), batch + (n, 3))
    if root_translation is not None:
        root = xp.broadcast_to(xp.asarray(root_translation, dtype=rot.dtype), batch + (3,))
        t = xp.concatenate([root[..., None, :], t[..., 1:, :]], axis=-2)
    g = rot.copy() if xp is np else rot  # filled level by level (the root's is its own)
    x = np.array(t) if xp is np else t
    for idx, par in levels(parents):
        i, p = np.array(idx), np.array(par)
        gp = g[..., p, :, :]
        x = _with(x, i, x[..., p, :] + _product(gp, t[..., i, :, None], xp)[..., 0], 1, xp)
        g = _with(g, i, _product(gp, rot[..., i, :, :], xp), 2, xp)
    return x, g
