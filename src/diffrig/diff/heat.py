"""(b) Bone-heat skin weights as a differentiable function of the joint positions.

    plan = heat.plan(vertices, faces, parents, joints, names, depth_at, tolerance)   # numpy, once
    W = heat.bone_heat(joints, plan)            # (n_vertices, n_joints), jax.grad w.r.t. joints

`skin.heat.bone_heat`'s system (−L + M H) w_j = M H p_j with the right-hand side and the diagonal
written in JAX from the joints: every bone segment starts and ends at joints (a leaf's extension
keeps its offset from the leaf), each vertex's distance to its candidate bones is a smooth function
of them, and H_ii = Σ_b c / d_ib² over the visible nearest bones. Which bones are each vertex's
candidates and which of them it sees is piecewise constant, decided in numpy at the plan's joints
(`plan`), like the cells of a trilinear field. The solve is `sparse.solver`'s: SuperLU in a
callback, its gradient from the same factor. Weights are clipped to [0, 1] and rows normalised.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..skin.bones import skin_bones
from ..skin.heat import heat_operators, nearest_bone_weights, visible_bones
from . import sparse
from .pytrees import register_static_tail


class HeatPlan(NamedTuple):
    """What bone heat holds fixed for one mesh and skeleton (numpy; a pytree). seg_a / seg_b: each
    segment's start and end joints (seg_b = -1: a leaf's extension, ending at seg_a + tip);
    order (n, k) / share (n, k): each vertex's candidate segments and whether it is heated by them;
    isolated (n,): vertices without area (their rows are their nearest bones' shares, `nearest`);
    floor: the smallest distance (1e-5 × the extent); system: the Laplacian (`sparse.System`)."""

    mass: np.ndarray
    vertices: np.ndarray
    seg_a: np.ndarray
    seg_b: np.ndarray
    tip: np.ndarray
    owner: np.ndarray
    order: np.ndarray
    share: np.ndarray
    isolated: np.ndarray
    nearest: np.ndarray
    floor: np.ndarray
    system: object
    n_joints: int


register_static_tail(HeatPlan, 2)


def plan(vertices, faces, parents, joints, names, depth_at, tolerance: float, *, heat: float = 3.0,
         candidates: int = 8, operators=None, dtype=np.float64) -> HeatPlan:
    """The discrete part of bone heat at `joints` (n_joints, 3; the mesh's frame), as
    `skin.heat.bone_heat` decides it (nearest and tied candidates, visibility, components that no
    bone sees heated by their nearest bones, isolated vertices)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    pos = np.asarray(joints, np.float64)
    n_joints = len(pos)
    ops = heat_operators(v, f) if operators is None else operators
    bones = skin_bones(parents, pos, v, f, names)
    seg_a = np.asarray(bones.owner, np.int64).copy()
    seg_b = np.full(len(seg_a), -1, np.int64)
    for s in np.flatnonzero(~bones.extension):
        hit = np.flatnonzero((pos == bones.end[s]).all(axis=1) & (np.asarray(parents) == seg_a[s]))
        seg_b[s] = hit[0]
    tip = np.where((seg_b < 0)[:, None], bones.end - pos[seg_a], 0.0)
    extent = float(np.ptp(v, axis=0).max())
    order, d_k, tied, share, _ = visible_bones(v, ops, bones, depth_at, tolerance, candidates)
    owner = bones.owner[order]
    nearest = nearest_bone_weights(tied, d_k, owner, heat, n_joints)
    fl = lambda a: np.asarray(a, dtype)
    return HeatPlan(fl(ops.mass), fl(v), seg_a, seg_b, fl(tip), np.asarray(bones.owner, np.int64), order,
                    fl(share), fl(ops.mass <= 0), fl(nearest), fl(1e-5 * extent),
                    sparse.System(ops.laplacian), n_joints)


def _segment_distance(p, a, b):
    """|p − closest point of segment a → b| for broadcast (..., 3) arrays."""
    ab = b - a
    ll = (ab * ab).sum(-1)
    long = ll > 1e-20  # a zero-length segment (a leaf without extension) is its point; both where
    # branches stay finite, so do their derivatives
    t = jnp.where(long, jnp.clip(((p - a) * ab).sum(-1) / jnp.where(long, ll, 1.0), 0.0, 1.0), 0.0)
    return jnp.sqrt(((p - a - t[..., None] * ab) ** 2).sum(-1) + 1e-30)


def system(joints, p: HeatPlan, heat=3.0, bone_scale=1.0):
    """(diagonal (n,), right-hand sides B (n, n_joints)) of the heat system at `joints`. heat: c, a
    scalar or one per joint (the heat its bones give); bone_scale: each segment scaled about its
    midpoint (1: joint to joint)."""
    start = joints[p.seg_a]
    end = jnp.where((p.seg_b < 0)[:, None], start + p.tip, joints[jnp.maximum(p.seg_b, 0)])
    mid, half = 0.5 * (start + end), 0.5 * bone_scale * (end - start)
    start, end = mid - half, mid + half
    heat = jnp.asarray(heat)
    if heat.ndim:
        heat = heat[p.owner[p.order]]
    d = _segment_distance(p.vertices[:, None, :], start[p.order], end[p.order])
    d = jnp.maximum(d, p.floor)
    h = p.share * heat / d ** 2  # (n, k)
    n = len(p.vertices)
    rhs = jnp.zeros((n, p.n_joints), h.dtype).at[jnp.arange(n)[:, None], p.owner[p.order]].add(h)
    iso = p.isolated > 0
    diagonal = jnp.where(iso, 1.0, p.mass * h.sum(axis=1))
    B = jnp.where(iso[:, None], p.nearest, p.mass[:, None] * rhs)
    return diagonal, B


def normalise(w):
    """`skin.heat.normalise` in JAX: clip to [0, 1], drop values ≤ 1e-8, rows to sum 1."""
    w = jnp.clip(w, 0.0, 1.0)
    w = jnp.where(w <= 1e-8, 0.0, w)
    s = w.sum(axis=1, keepdims=True)
    return w / jnp.where(s > 0, s, 1.0)


def bone_heat(joints, p: HeatPlan, heat=3.0, bone_scale=1.0):
    """(n_vertices, n_joints) bone-heat weights at `joints` (n_joints, 3), differentiable w.r.t. the
    joints, `heat` and `bone_scale` (`system`'s) through the sparse solve's adjoint."""
    diagonal, B = system(joints, p, heat, bone_scale)
    return normalise(sparse.solver(p.system)(diagonal, B))
