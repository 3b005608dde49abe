"""Skinning quality against ground truth: weight error, influence precision/recall, and the
deformation error of linear-blend skinning under random plausible poses.

Poses: every joint J is rotated about its rest position by a random axis (uniform on the sphere) and
a random angle (uniform in [0, max_angle]), carried down its subtree; a vertex skinned with weights w
moves to Σ_j w_j G_j(v), G_j the global rigid transform of joint j (linear-blend skinning).
"""

from __future__ import annotations

import numpy as np

from ..motion.rotations import axis_angle, forward_kinematics

INFLUENCE = 0.01  # a weight above this counts as an influence


def pose_transforms(parents, positions, rotations, xp=np):
    """Global transforms (k, J, 3, 4) of joints each rotated about its rest position by (k, J, 3, 3):
    T_j(v) = G_j (v - p_j) + x_j with (x, G) the forward kinematics of the rest offsets.
    xp: the array module (jax.numpy for the skin fit's loss)."""
    p = np.asarray(positions, np.float64) if xp is np else positions
    par = np.array([q if q >= 0 else j for j, q in enumerate(parents)])
    offsets = p - xp.where((np.array(parents) >= 0)[:, None], p[par], 0.0)
    x, G = forward_kinematics(tuple(int(q) for q in parents), offsets, rotations, xp=xp)
    t = x - (G * p[..., None, :]).sum(-1)
    return xp.concatenate([G, t[..., None]], axis=-1)


def random_rotations(n_poses: int, n_joints: int, max_angle_deg: float = 40.0, seed: int = 0) -> np.ndarray:
    """(n_poses, n_joints, 3, 3): axes uniform on the sphere, angles uniform in [0, max_angle]."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n_poses, n_joints, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.radians(max_angle_deg) * rng.uniform(size=(n_poses, n_joints))
    return axis_angle(axes, angles)


def random_poses(parents, positions, n_poses: int = 20, max_angle_deg: float = 40.0,
                 seed: int = 0) -> np.ndarray:
    """(n_poses, J, 3, 4) global transforms of random plausible poses (fixed seed)."""
    return pose_transforms(parents, positions, random_rotations(n_poses, len(parents), max_angle_deg, seed))


def linear_blend(vertices, weights, transforms) -> np.ndarray:
    """(k, n, 3) skinned vertices for weights (n, J) and transforms (k, J, 3, 4)."""
    v = np.asarray(vertices, dtype=np.float64)
    T = np.asarray(transforms, dtype=np.float64)
    vh = np.concatenate([v, np.ones((len(v), 1))], axis=1)
    blended = np.einsum("nj,kjab->knab", np.asarray(weights, dtype=np.float64), T)
    return np.einsum("knab,nb->kna", blended, vh)


def deformation_error(vertices, weights, true_weights, transforms, height: float) -> dict:
    """Mean and max vertex distance between the two skinnings, in % of `height`."""
    a = linear_blend(vertices, weights, transforms)
    b = linear_blend(vertices, true_weights, transforms)
    d = np.linalg.norm(a - b, axis=-1) / height * 100.0
    return {"mean_pct": float(d.mean()), "max_pct": float(d.max())}


def weight_error(weights, true_weights) -> dict:
    """Mean per-vertex L1 weight distance, and influence (w > 0.01) precision / recall."""
    w = np.asarray(weights, dtype=np.float64)
    g = np.asarray(true_weights, dtype=np.float64)
    pw, pg = w > INFLUENCE, g > INFLUENCE
    tp = float((pw & pg).sum())
    return {"l1": float(np.abs(w - g).sum(axis=1).mean()),
            "precision": tp / max(float(pw.sum()), 1.0), "recall": tp / max(float(pg.sum()), 1.0)}
