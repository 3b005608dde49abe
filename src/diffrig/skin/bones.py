"""The segments that skin weights are attached to, built from any joint tree.

A weight on joint J means "moves with J's transform", which is what rotates the bone(s) leaving J
(glTF's convention, and the RigNet rigs' in ../shared/data). So each joint owns one segment per
child: J → child (zero-length segments, e.g. CMU's Hips → LHipJoint, are points). A leaf joint that
lies well inside the mesh (CesiumMan's last neck joint is the whole head, its hands and feet too) gets
a segment of its own, from the leaf along its parent's direction to where that ray leaves the mesh,
when that is more than a quarter of the parent bone; a leaf on (or just under) the surface (MakeHuman's `*_end` tails, diffrig's own end joints) is a tail and owns nothing.

A joint well outside the mesh is a control, not a deforming joint (game rigs' root at the floor, IK
targets and pole vectors, Blender's MASTER bone): no segment starts or ends at it, so it takes no
weight and its shortcut bones (root → IK foot) do not pull the limbs they cross. Should every joint
be outside (a skeleton in another frame), all segments are kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Bones:
    """Segments start → end, each owned by one joint. extension: the segment continues a leaf."""

    start: np.ndarray  # (s, 3)
    end: np.ndarray  # (s, 3)
    owner: np.ndarray  # (s,) joint index
    extension: np.ndarray  # (s,) bool

    def __len__(self) -> int:
        return len(self.owner)


def _ray_exits(v, f, origins, directions, length: float, steps: int = 512) -> np.ndarray:
    """Distance along each ray (origin, unit direction) at which it first leaves the inside
    (generalised winding number < 1/2), up to `length`; one winding-number call for all rays."""
    from ..mesh import surface_queries

    if len(origins) == 0:
        return np.zeros(0)
    t = np.linspace(0.0, length, steps + 1)[1:]
    pts = origins[:, None, :] + t[None, :, None] * directions[:, None, :]
    out = ~surface_queries(v, f).inside(pts).reshape(len(origins), -1)
    first = np.where(out.any(axis=1), out.argmax(axis=1), len(t) - 1)
    return t[first]


def skin_bones(parents, positions, vertices, faces, *, leaf_depth: float = 0.25,
               tail_depth: float = 0.008, control_depth: float = 0.01) -> Bones:
    """Segments for skinning a joint tree posed at `positions` inside the mesh (same frame).

    leaf_depth: a leaf inside the mesh owns an extension segment when the ray from it along its
    parent bone's direction stays inside for more than this fraction of the parent bone's length;
    tail_depth: a leaf closer to the surface than this fraction of the mesh's largest extent is a
    tail (MakeHuman's ends lie ≤ 0.61 % deep, mh_base's thumb tips the deepest; CesiumMan's weighted
    leaves ≥ 1.08 %); control_depth: a joint outside the mesh by more than this fraction of its
    largest extent is a control (see the module docstring).
    """
    from ..mesh import surface_queries

    parents = np.asarray(parents, dtype=np.int64)
    pos = np.asarray(positions, dtype=np.float64)
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    control = controls(pos, v, f, control_depth)
    child = np.flatnonzero(parents >= 0)
    deforming = ~control[child] & ~control[parents[np.maximum(child, 0)]]
    if deforming.any():
        child = child[deforming]
    start, end, owner = [pos[parents[child]]], [pos[child]], [parents[child]]
    leaves = np.setdiff1d(np.arange(len(pos)), parents[child])
    leaves = leaves[(parents[leaves] >= 0) & ~control[leaves]]
    keep = np.zeros(0, np.int64)
    tips = np.zeros((0, 3))
    if len(leaves):
        bone = pos[leaves] - pos[parents[leaves]]
        length = np.linalg.norm(bone, axis=1)
        q = np.ascontiguousarray(pos[leaves])
        queries = surface_queries(v, f)
        inside = queries.inside(q)
        depth = np.sqrt(queries.squared_distance(q)[0])
        extent = float(np.ptp(v, axis=0).max())
        ok = inside & (length > 0) & (depth > tail_depth * extent)
        u = bone[ok] / length[ok, None]
        t = _ray_exits(v, f, pos[leaves[ok]], u, extent)
        far = t > leaf_depth * length[ok]
        keep = leaves[ok][far]
        tips = pos[keep] + t[far, None] * u[far]
    start.append(pos[keep])
    end.append(tips)
    owner.append(keep)
    return Bones(np.concatenate(start), np.concatenate(end), np.concatenate(owner),
                 np.r_[np.zeros(len(child), bool), np.ones(len(keep), bool)])


def controls(positions, vertices, faces, depth: float) -> np.ndarray:
    """(J,) bool: joints outside the mesh by more than `depth` × its largest extent."""
    from ..mesh import surface_queries

    q = np.ascontiguousarray(positions, dtype=np.float64)
    queries = surface_queries(vertices, faces)
    extent = float(np.ptp(vertices, axis=0).max())
    return ~queries.inside(q) & (np.sqrt(queries.squared_distance(q)[0]) > depth * extent)


def point_segment_distance(points, start, end):
    """Distances (n, s) from points (n, 3) to segments start → end (s, 3), and the parameters t
    (n, s) of the closest points start + t (end − start). Expanded into dot products (matrix
    products over points × segments, no (n, s, 3) temporaries): 6× faster on a 13k-vertex mesh.
    The squared distance is a difference of squares, so a distance is exact to ~1e-8 absolute in
    the normalised frame (bone heat clamps distances at 1e-5 × the extent anyway)."""
    p = np.asarray(points, dtype=np.float64)
    a = np.asarray(start, dtype=np.float64)
    ab = np.asarray(end, dtype=np.float64) - a
    ll = (ab * ab).sum(1)
    pab = p @ ab.T - (a * ab).sum(1)  # (p − a)·(b − a)
    t = np.clip(pab / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
    pa2 = (p * p).sum(1)[:, None] - 2.0 * (p @ a.T) + (a * a).sum(1)  # |p − a|²
    return np.sqrt(np.maximum(pa2 - 2.0 * t * pab + t * t * ll, 0.0)), t
