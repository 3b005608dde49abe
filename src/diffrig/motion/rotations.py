"""Rotation maths and forward kinematics in numpy (no JAX): axis, axis-angle and Euler-angle rotations,
the minimal rotation between two directions, matrix <-> quaternion conversions, slerp, and
`forward_kinematics_np`.

The one numpy implementation of each, used by the BVH reader and writer, the up-axis detection, the
joint name maps, the retargeting and its IK, and the embedding's T-posed template; `fk.py` holds the JAX versions and re-exports
these with a `_np` suffix. Conventions: column vectors, Euler angles in radians composed in the order
written ("ZYX" means Rz @ Ry @ Rx), quaternions (x, y, z, w) as glTF stores them.
"""

from __future__ import annotations

import numpy as np

AXES = "XYZ"


def axis_rotation(axis: int, angle) -> np.ndarray:
    """(..., 3, 3) rotation matrices about coordinate axis 0/1/2 by `angle` radians (right-handed)."""
    angle = np.asarray(angle, np.float64)
    c, s = np.cos(angle), np.sin(angle)
    m = np.zeros(angle.shape + (3, 3))
    i, j = (axis + 1) % 3, (axis + 2) % 3
    m[..., axis, axis] = 1.0
    m[..., i, i] = c
    m[..., j, j] = c
    m[..., i, j] = -s
    m[..., j, i] = s
    return m


def _skew(v) -> np.ndarray:
    """(..., 3, 3) cross-product matrices of vectors (..., 3)."""
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    return K - np.swapaxes(K, -1, -2)


def axis_angle(axis, angle) -> np.ndarray:
    """(..., 3, 3) rotations by angle (...,) about unit axes (..., 3) (Rodrigues)."""
    K = _skew(np.asarray(axis, np.float64))
    angle = np.asarray(angle, np.float64)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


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


def euler_to_matrix(angles, order: str) -> np.ndarray:
    """R = R_order[0](a0) @ R_order[1](a1) @ ... for angles (..., len(order)) in radians.

    `order` is a string of distinct axes, e.g. "ZYX" (the BVH channel order as listed).
    """
    angles = np.asarray(angles, np.float64)
    r = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for n, axis in enumerate(order.upper()):
        r = r @ axis_rotation(AXES.index(axis), angles[..., n])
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


def forward_kinematics_np(parents, offsets, rotations, root_translation=None):
    """Numpy forward kinematics: global positions (..., J, 3) and rotations (..., J, 3, 3).

    parents: (J,) with -1 for the root and parents before children; offsets: (J, 3) or (..., J, 3)
    local translations; rotations: (..., J, 3, 3) local rotations; root_translation: (..., 3) that
    replaces offsets[0] (the root's position), or None. G_j = G_p R_j, x_j = x_p + G_p t_j.
    """
    rotations = np.asarray(rotations, np.float64)
    batch = rotations.shape[:-3]
    n = len(parents)
    t = np.broadcast_to(np.asarray(offsets, np.float64), batch + (n, 3)).copy()
    if root_translation is not None:
        t[..., 0, :] = root_translation
    g = np.empty(batch + (n, 3, 3))
    x = np.empty(batch + (n, 3))
    for j, p in enumerate(parents):
        if p < 0:
            g[..., j, :, :] = rotations[..., j, :, :]
            x[..., j, :] = t[..., j, :]
        else:
            g[..., j, :, :] = g[..., p, :, :] @ rotations[..., j, :, :]
            x[..., j, :] = x[..., p, :] + np.einsum("...ab,...b->...a", g[..., p, :, :], t[..., j, :])
    return x, g
