"""The segments that skin weights are attached to, built from any joint tree.

A weight on joint J means "moves with J's transform", which is what rotates the bone(s) leaving J
(glTF's convention, and the RigNet rigs' in ../shared/data). So each joint owns one segment per
child: J → child (zero-length segments, e.g. CMU's Hips → LHipJoint, are points).

A leaf joint is the head of a bone whose tail the joint tree does not record (Blender's bones have
tails, glTF's and RigNet's joints do not), and artists weight it: a game character's whole foot, a
finger tip, a robot's lower leg, CesiumMan's head. So every leaf owns a segment from itself along its
parent bone's direction, as long as the parent bone at most, and ending where that ray leaves the
mesh (a point where the leaf lies outside). The exception is a tail, a leaf that only marks where
its parent bone ends and carries no weight of its own, named so by every convention that has them
(MakeHuman's and Blender's `*_end`, Mixamo's `HeadTop_End`, BVH's End Site, diffrig's `head_end`):
a leaf whose name ends in `end` after a separator or as a capitalised word owns nothing.

A joint well outside the mesh is a control, not a deforming joint (game rigs' root at the floor, IK
targets and pole vectors, Blender's MASTER bone): no segment starts or ends at it, so it takes no
weight and its shortcut bones (root → IK foot) do not pull the limbs they cross. Should every joint
be outside (a skeleton in another frame), all segments are kept; should there be no segment at all
(a single joint), every joint is a point.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..geometry import surface_queries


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
    if len(origins) == 0:
        return np.zeros(0)
    t = np.linspace(0.0, length, steps + 1)[1:]
    pts = origins[:, None, :] + t[None, :, None] * directions[:, None, :]
    out = ~surface_queries(v, f).inside(pts).reshape(len(origins), -1)
    first = np.where(out.any(axis=1), out.argmax(axis=1), len(t) - 1)
    return t[first]


TAIL = re.compile(r"([_.\-\s]end|End|END)$")  # the name of a leaf that marks a bone's end


def is_tail(name: str) -> bool:
    """Whether a leaf named so only marks its parent bone's end (see the module docstring)."""
    return bool(TAIL.search(str(name)))


def skin_bones(parents, positions, vertices, faces, names=None, *, leaf_length: float = 1.0,
               control_depth: float = 0.01) -> Bones:
    """Segments for skinning a joint tree posed at `positions` inside the mesh (same frame).

    names: the joints' names, which tell tails (no segment) from weighted leaves (without names no
    leaf is a tail); leaf_length: a leaf's segment is at most this many times its parent bone's
    length; control_depth: a joint outside the mesh by more than this fraction of its largest extent
    is a control (see the module docstring).
    """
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
    if names is not None:
        leaves = np.array([j for j in leaves if not is_tail(names[j])], np.int64)
    tips = pos[leaves].copy()
    if len(leaves):
        bone = pos[leaves] - pos[parents[leaves]]
        length = np.linalg.norm(bone, axis=1)
        inside = surface_queries(v, f).inside(np.ascontiguousarray(pos[leaves])) & (length > 0)
        if inside.any():
            u = bone[inside] / length[inside, None]
            t = _ray_exits(v, f, pos[leaves[inside]], u, float(np.ptp(v, axis=0).max()))
            tips[inside] += np.minimum(t, leaf_length * length[inside])[:, None] * u
    start.append(pos[leaves])
    end.append(tips)
    owner.append(leaves)
    if sum(len(o) for o in owner) == 0:  # nothing to bind to (one joint, only tails): every joint a point
        start, end, owner, leaves = [pos], [pos], [np.arange(len(pos))], np.zeros(0, np.int64)
        child = np.arange(len(pos))
    return Bones(np.concatenate(start), np.concatenate(end), np.concatenate(owner),
                 np.r_[np.zeros(len(child), bool), np.ones(len(leaves), bool)])


def controls(positions, vertices, faces, depth: float) -> np.ndarray:
    """(J,) bool: joints outside the mesh by more than `depth` × its largest extent."""
    q = np.ascontiguousarray(positions, dtype=np.float64)
    queries = surface_queries(vertices, faces)
    extent = float(np.ptp(vertices, axis=0).max())
    return ~queries.inside(q) & (np.sqrt(queries.squared_distance(q)[0]) > depth * extent)


def point_segment_distance(points, start, end):
    """Distances (n, s) from points (n, 3) to segments start → end (s, 3), and the parameters t
    (n, s) of the closest points start + t (end − start). Expanded into dot products (matrix
    products over points × segments, no (n, s, 3) temporaries). The squared distance is a
    difference of squares, so tiny distances lose relative precision; bone heat clamps distances
    at 1e-5 × the extent anyway."""
    p = np.asarray(points, dtype=np.float64)
    a = np.asarray(start, dtype=np.float64)
    ab = np.asarray(end, dtype=np.float64) - a
    ll = (ab * ab).sum(1)
    pab = p @ ab.T - (a * ab).sum(1)  # (p − a)·(b − a)
    t = np.clip(pab / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
    pa2 = (p * p).sum(1)[:, None] - 2.0 * (p @ a.T) + (a * a).sum(1)  # |p − a|²
    return np.sqrt(np.maximum(pa2 - 2.0 * t * pab + t * t * ll, 0.0)), t
