"""Plain numpy references for the rotation and kinematics tests, written differently from the
library on purpose: rotations by quaternion sandwich products, forward kinematics joint by joint."""

from __future__ import annotations

import numpy as np


def hamilton(a, b) -> np.ndarray:
    """Quaternion product a * b, (x, y, z, w)."""
    av, aw, bv, bw = a[:3], a[3], b[:3], b[3]
    return np.concatenate([aw * bv + bw * av + np.cross(av, bv), [aw * bw - av @ bv]])


def quaternion_matrix(q) -> np.ndarray:
    """3×3 matrix of the unit quaternion q (x, y, z, w): its columns are q e_i q*."""
    q = np.asarray(q, float) / np.linalg.norm(q)
    conj = np.concatenate([-q[:3], q[3:]])
    return np.stack([hamilton(hamilton(q, np.r_[e, 0.0]), conj)[:3] for e in np.eye(3)], axis=1)


def axis_angle_matrix(axis, angle) -> np.ndarray:
    """3×3 rotation by `angle` radians about `axis` (any length), through its quaternion."""
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    return quaternion_matrix(np.r_[np.sin(angle / 2) * n, np.cos(angle / 2)])


def euler_matrix(angles, order: str) -> np.ndarray:
    """R = R_order[0](a0) @ R_order[1](a1) @ ... for one set of angles."""
    r = np.eye(3)
    for a, axis in zip(angles, order.upper()):
        r = r @ axis_angle_matrix(np.eye(3)["XYZ".index(axis)], a)
    return r


def forward_kinematics(parents, offsets, rotations, root=None):
    """Positions (J, 3) and global rotations (J, 3, 3) of one pose, joint by joint."""
    x, g = np.zeros((len(parents), 3)), np.zeros((len(parents), 3, 3))
    for j, p in enumerate(parents):
        t = np.asarray(offsets[j], float) if (p >= 0 or root is None) else np.asarray(root, float)
        if p < 0:
            x[j], g[j] = t, rotations[j]
        else:
            x[j], g[j] = x[p] + g[p] @ t, g[p] @ rotations[j]
    return x, g
