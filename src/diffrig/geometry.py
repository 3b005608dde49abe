"""Surface queries and plane sections of a triangle mesh, shared by the stages after loading.

`surface_queries` gives one mesh's cached inside / winding-number / distance queries (libigl's
trees, built once); `plane_sections` and `enclosing_section` cut the mesh with a plane, e.g. across
a limb at a joint.
"""

from __future__ import annotations

import atexit
import hashlib
from dataclasses import dataclass

import numpy as np

INSIDE_MARGIN = 0.3  # |w - 1/2| under which SurfaceQueries.inside re-evaluates a quick winding number


class SurfaceQueries:
    """Inside and distance queries against one triangle mesh, through libigl's fast-winding-number
    BVH (Barill et al. 2018) and AABB tree, each built once on first use and reused: a rig asks
    several such queries of the same mesh. libigl (which loads scipy) is imported by the queries:
    the solver process and `diffrig animate` import this module and need neither."""

    def __init__(self, vertices, faces):
        self.v = np.ascontiguousarray(vertices, dtype=np.float64)
        self.f = np.ascontiguousarray(faces, dtype=np.int64)
        self._bvh = None
        self._aabb = None

    def winding_number(self, points, accuracy: float = 2.0) -> np.ndarray:
        """Generalised winding number at each point (≈1 inside, ≈0 outside, also for open meshes);
        accuracy: Barill et al.'s β (libigl's default 2; smaller is faster and coarser)."""
        import igl

        if self._bvh is None:
            self._bvh = igl.FastWindingNumberBVH()
            self._bvh.init(self.v, self.f, 2)
        return self._bvh.winding_number(np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3),
                                        float(accuracy))

    def inside(self, points) -> np.ndarray:
        """Whether each point is inside: winding number > 1/2 at the default accuracy (β = 2).

        A quick pass at β = 1 (cheaper and coarser) settles every point it puts farther than
        INSIDE_MARGIN from 1/2, which is more than the two passes ever differ by; only the others are
        evaluated at β = 2."""
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        w = self.winding_number(p, 1.0)
        unsure = np.flatnonzero(np.abs(w - 0.5) < INSIDE_MARGIN)
        if len(unsure):
            w[unsure] = self.winding_number(p[unsure], 2.0)
        return w > 0.5

    def squared_distance(self, points):
        """(squared distances, closest faces, closest points) from each point to the surface."""
        import igl

        if self._aabb is None:
            self._aabb = igl.AABB()
            self._aabb.init(self.v, self.f)
        return self._aabb.squared_distance(self.v, self.f,
                                           np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3))


_QUERIES: dict = {}


def surface_queries(vertices, faces) -> SurfaceQueries:
    """The `SurfaceQueries` of this mesh, shared by every stage that asks (a few recent meshes kept).

    Read-only arrays that own their data (a `Mesh`'s) are known by their identity (the cache holds
    them, so the identity stays theirs); other arrays by a hash of their contents."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    frozen = lambda a: a.flags.owndata and not a.flags.writeable
    if frozen(v) and frozen(f):
        key = (id(v), id(f))
    else:
        key = hashlib.sha1(v.tobytes() + b"|" + f.tobytes()).hexdigest()
    q = _QUERIES.pop(key, None) or SurfaceQueries(v, f)
    _QUERIES[key] = q  # most recent last
    while len(_QUERIES) > 4:
        _QUERIES.pop(next(iter(_QUERIES)))
    return q


def clear_surface_queries() -> None:
    """Forget the cached search trees (benchmarks time each rig with its own, as a new mesh has)."""
    _QUERIES.clear()


# libigl's trees freed before the interpreter tears its extension down (else nanobind reports leaks)
atexit.register(clear_surface_queries)


@dataclass(frozen=True)
class Section:
    """One loop of a plane section of a mesh: its perimeter-weighted centroid, its mean distance from
    that centroid (radius), its perimeter, and how many times it winds around the query point."""

    centroid: np.ndarray
    radius: float
    perimeter: float
    winding: float


def plane_cut(vertices: np.ndarray, faces: np.ndarray, point, normal):
    """Where the plane through `point` with `normal` cuts the mesh, segment by segment: (the crossed
    edges (m, 2, 2) as vertex pairs, the segments (m, 2, 3), each segment's loop label (m,), a basis
    (3, 2) of the plane), or None where the plane misses the mesh.

    Each crossed triangle gives one segment, oriented by the triangle's normal (so that the loops of a
    closed, outward-facing surface all turn the same way); segments sharing a crossed edge belong to
    the same loop, and small holes are bridged (`_bridge_gaps`)."""
    import scipy.sparse as sp  # here, not at the top, as libigl (see SurfaceQueries)
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    s = (v - np.asarray(point, np.float64)) @ n
    side = s > 0
    sf = side[f]
    crossed = (sf[:, 0] != sf[:, 1]) | (sf[:, 0] != sf[:, 2])  # corners on both sides (cheaper
    # than any & ~all along the rows)
    fc = f[crossed]
    if not len(fc):
        return None
    edges = np.sort(np.stack([fc[:, [0, 1]], fc[:, [1, 2]], fc[:, [2, 0]]], 1), axis=-1)
    cuts = side[edges[..., 0]] != side[edges[..., 1]]  # exactly two per crossed triangle
    edges = edges[cuts].reshape(-1, 2, 2)
    a, b = edges[..., 0], edges[..., 1]
    t = s[a] / (s[a] - s[b])
    seg = v[a] + t[..., None] * (v[b] - v[a])  # (m, 2, 3)
    fn = np.cross(v[fc[:, 1]] - v[fc[:, 0]], v[fc[:, 2]] - v[fc[:, 0]])
    backwards = np.einsum("ij,ij->i", seg[:, 1] - seg[:, 0], np.cross(n, fn)) < 0
    seg[backwards] = seg[backwards][:, ::-1]
    _, ends = np.unique(a * np.int64(len(v)) + b, return_inverse=True)
    ends = ends.reshape(-1, 2)  # each segment's two crossed edges, numbered
    k = int(ends.max()) + 1
    edges, seg, ends = _bridge_gaps(edges, seg, ends, backwards, k)
    by_first = np.argsort(ends[:, 0], kind="stable")  # the graph in CSR form, built directly
    indptr = np.concatenate([[0], np.cumsum(np.bincount(ends[:, 0], minlength=k))])
    graph = sp.csr_matrix((np.ones(len(ends)), ends[by_first, 1], indptr), shape=(k, k))
    _, label = connected_components(graph, directed=False)
    u0 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u0 /= np.linalg.norm(u0)
    return edges, seg, label[ends[:, 0]], np.stack([u0, np.cross(n, u0)], 1)


GAP_SEGMENTS = 3.0  # a loop's ends this near (× the cut's median segment) are one hole apart


def _bridge_gaps(edges, seg, ends, backwards, k: int):
    """The cut's segments with a segment added across each small hole: where the plane passes a
    missing face, a loop stops at a boundary edge and goes on at another nearby. Each loop's end
    (a crossed edge that a segment enters and none leaves) is joined to a loop's start (one that a
    segment leaves and none enters) within GAP_SEGMENTS median segment lengths, nearest pairs
    first, so that a section of a holed surface still winds around its limb (k: how many crossed
    edges are numbered in `ends`)."""
    start = np.where(backwards, ends[:, 1], ends[:, 0])  # the crossed edge each segment leaves
    stop = np.where(backwards, ends[:, 0], ends[:, 1])
    heads = np.setdiff1d(stop, start)  # loops end here (an edge of a hole)
    tails = np.setdiff1d(start, stop)  # and start here
    if not len(heads) or not len(tails):
        return edges, seg, ends
    point = np.zeros((k, 3))
    point[stop] = seg[:, 1]
    point[start] = seg[:, 0]
    corners = np.zeros((k, 2), np.int64)
    corners[ends[:, 0]], corners[ends[:, 1]] = edges[:, 0], edges[:, 1]
    gap = np.linalg.norm(point[heads][:, None] - point[tails][None], axis=2)
    limit = GAP_SEGMENTS * np.median(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1))
    used_h, used_t, added = set(), set(), []
    for i, j in zip(*np.unravel_index(np.argsort(gap, axis=None), gap.shape)):
        if gap[i, j] > limit:
            break
        if i not in used_h and j not in used_t:
            used_h.add(i)
            used_t.add(j)
            added.append((heads[i], tails[j]))
    if not added:
        return edges, seg, ends
    h, t = np.array(added).T
    return (np.concatenate([edges, np.stack([corners[h], corners[t]], 1)]),
            np.concatenate([seg, np.stack([point[h], point[t]], 1)]),
            np.concatenate([ends, np.stack([h, t], 1)]))


def winding(seg: np.ndarray, point, basis: np.ndarray) -> float:
    """A loop's winding number about `point`: its segments' signed angles in the plane / 2π."""
    q0, q1 = (seg[:, 0] - point) @ basis, (seg[:, 1] - point) @ basis
    return float(np.arctan2(q0[:, 0] * q1[:, 1] - q0[:, 1] * q1[:, 0], (q0 * q1).sum(1)).sum() / (2 * np.pi))


LOOP_CLOSED = 0.1  # a loop winds around a point if its winding number is this near ±1, ±2, …


def winds_around(w: float) -> bool:
    """Whether a section loop of winding number w goes around its point: a closed loop's winding
    is a whole number; a loop left open (by a hole too wide to bridge, or an open surface) has a
    fraction of a turn, which says nothing about where the point is."""
    turns = round(abs(w))
    return turns >= 1 and abs(abs(w) - turns) < LOOP_CLOSED


def plane_sections(vertices: np.ndarray, faces: np.ndarray, point, normal) -> list[Section]:
    """The loops in which the plane through `point` with `normal` cuts the mesh (`plane_cut`), with
    their winding numbers about `point`: ±1 for a loop around the point, 0 for one beside it."""
    point = np.asarray(point, np.float64)
    cut = plane_cut(vertices, faces, point, normal)
    if cut is None:
        return []
    _, seg, label, basis = cut
    out = []
    for loop in np.unique(label):
        p = seg[label == loop]
        length = np.linalg.norm(p[:, 1] - p[:, 0], axis=1)
        if length.sum() <= 0.0:
            continue
        mid = 0.5 * (p[:, 0] + p[:, 1])
        c = (mid * length[:, None]).sum(0) / length.sum()
        r = float((np.linalg.norm(mid - c, axis=1) * length).sum() / length.sum())
        out.append(Section(c, r, float(length.sum()), winding(p, point, basis)))
    return out


def enclosing_section(vertices, faces, point, normal) -> Section | None:
    """The shortest loop of the plane section (`plane_sections`) that winds around `point`, e.g. the
    limb's outline around a joint; None if no loop does (a point outside, or an open surface)."""
    around = [sec for sec in plane_sections(vertices, faces, point, normal) if winds_around(sec.winding)]
    return min(around, key=lambda sec: sec.perimeter) if around else None
