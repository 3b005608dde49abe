"""Discretization stage: depth field, medial samples, packed spheres and the sphere graph.

Pinocchio (Baran & Popović 2007, §3.1) builds an adaptive octree of the exact signed distance with a
ray-parity inside test, the bulk of its run time, which fails on open or multi-part meshes. Here:

- inside/outside from the *generalised winding number* (Jacobson et al. 2013, "Robust inside-outside
  segmentation using generalized winding numbers"; fast approximation of Barill et al. 2018), evaluated
  on a regular grid with libigl: robust to holes, seams and several components;
- exact unsigned distance (closest point on the triangles, libigl AABB tree) only at inside grid
  points and a narrow band around them; far outside a Euclidean distance transform suffices;
- medial samples: inside grid points whose closest-point directions disagree with a neighbour's by
  more than 90° (Pinocchio's code criterion, dot ≤ 0), i.e. a discrete shrinking-ball test;
- spheres packed greedily largest first, a graph between overlapping / (relaxed) Gabriel-adjacent
  spheres whose joining segment stays inside, and all-pairs shortest paths (Dijkstra).

`depth` is positive inside and negative outside, in normalised units (largest extent 0.9).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import SurfaceQueries, surface_queries
from .mesh import edge_topology, sorted_rows, unique_rows
from .threads import worker


@dataclass(frozen=True)
class Grid:
    """Regular grid sampling of the depth field: depth[i, j, k] at origin + h * (i, j, k)."""

    origin: np.ndarray
    spacing: float
    depth: np.ndarray  # (nx, ny, nz) float32, > 0 inside

    def depth_at(self, points) -> np.ndarray:
        """Trilinearly interpolated depth at points (..., 3); clamped to the grid."""
        from scipy.ndimage import map_coordinates

        p = np.asarray(points, float)
        coords = ((p.reshape(-1, 3) - self.origin) / self.spacing).T
        out = map_coordinates(self.depth, coords, order=1, mode="nearest")
        return out.reshape(p.shape[:-1])


@dataclass(frozen=True)
class Pieces:
    """All packed spheres (largest first) and the sphere graph before parts are bridged."""

    centers: np.ndarray
    radii: np.ndarray
    edges: np.ndarray


@dataclass(frozen=True)
class Discretization:
    """The discrete view of a mesh's interior (all in the normalised frame).

    grid: depth field; medial: (k, 3) medial samples with medial_depth (k,);
    centers (s, 3) / radii (s,): packed spheres, largest first; edges (e, 2): sphere graph;
    dist (s, s): graph shortest-path lengths; pred (s, s): predecessors for path recovery;
    extremity (s,): spheres allowed to hold leaf joints; lowest: lowest sphere height (y).
    `discretize` hands over the grid with its far field still being finished in the worker thread
    (a future of the whole Grid): the first read of `grid` waits for it, by then long done;
    `spacing` (the grid's h) is known without waiting.
    """

    _grid: object  # Grid, or a Future of it
    spacing: float
    medial: np.ndarray
    medial_depth: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    edges: np.ndarray
    dist: np.ndarray
    pred: np.ndarray
    extremity: np.ndarray
    root_sphere: int
    inside: np.ndarray | None = None  # (nx, ny, nz) bool: the grid points inside the mesh
    pieces: "Pieces | None" = None  # every packed sphere and the graph before bridging
    bridge_gap: float = 0.0  # pieces this close to the torso's were joined to it

    @property
    def grid(self) -> Grid:
        if not isinstance(self._grid, Grid):
            object.__setattr__(self, "_grid", self._grid.result())
        return self._grid

    def path(self, i: int, j: int) -> list[int]:
        """Sphere indices along the shortest graph path from i to j (inclusive)."""
        out = [j]
        while out[-1] != i:
            p = self.pred[i, out[-1]]
            if p < 0:
                return []
            out.append(int(p))
        return out[::-1]


def depth_grid(vertices: np.ndarray, faces: np.ndarray, resolution: int = 128, margin: int = 3):
    """Depth field on a regular grid spanning the mesh box; also closest-point directions inside.

    Returns (grid, inside mask, unit directions from the closest surface point, (nx, ny, nz, 3)
    float32 per grid point (zero where not computed))."""
    _, inside, dirs, full = depth_band(vertices, faces, resolution, margin)
    return full.result(), inside, dirs


FAR_PLACEHOLDER = -np.sqrt(3.0)  # × h: the far field's value next to an inside grid point


def depth_band(vertices: np.ndarray, faces: np.ndarray, resolution: int = 128, margin: int = 3):
    """`depth_grid` in two parts: (a grid exact in the band, inside mask, directions, a Future of
    the whole grid).

    The depth is the exact signed distance (libigl's AABB tree) at the inside grid points and a
    band of two 6-steps around them; beyond the band, minus the distance to the nearest inside grid
    point (a Euclidean distance transform; a taxicab one would read thin parts without inside
    voxels, such as fingers, as farther outside, which bone heat's visibility feels). The transform runs in the worker thread once the band is
    measured (scipy releases the GIL for much of it; during libigl's two-threaded queries it only
    slowed them), while the caller goes on; the first grid holds −√3 h beyond the band instead.
    That is the transform's exact value at every point outside the band that shares a grid cell
    with an inside point (its nearest inside point is the cell's diagonal), so trilinear reads of
    the first grid are exact wherever a cell has an inside corner; in the other cells every corner
    reads ≤ 0 in both grids."""
    lo, hi = vertices.min(0), vertices.max(0)
    h = float((hi - lo).max()) / resolution
    shape = tuple(int(n) for n in np.ceil((hi - lo) / h).astype(int) + 1 + 2 * margin)
    origin = lo - margin * h
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    inside = inside_mask(v, f, origin, h, shape)
    exact = np.flatnonzero(dilate(inside, 2))
    pts = grid_points(exact, origin, h, shape)
    sv, sf = (v, f) if edge_topology(f, len(v))[2] < 2 else outer_shell(v, f, h)
    shell = surface_queries(v, f) if sf is f else SurfaceQueries(sv, sf)  # a shell is used once
    d2, _, closest = shell.squared_distance(pts)
    dist = np.sqrt(np.maximum(d2, 0))
    depth = np.full(inside.size, np.float32(FAR_PLACEHOLDER * h))
    sign = np.where(inside.ravel()[exact], 1.0, -1.0)
    depth[exact] = (sign * dist).astype(np.float32)
    dirs = np.zeros((depth.size, 3), np.float32)
    dv = pts - closest
    dirs[exact] = dv / np.maximum(np.linalg.norm(dv, axis=1, keepdims=True), 1e-12)
    near_grid = Grid(origin, h, depth.reshape(shape))
    full = worker().submit(_with_far_field, near_grid, inside, exact)
    return near_grid, inside, dirs.reshape(*shape, 3), full


def _with_far_field(near_grid: Grid, inside: np.ndarray, exact: np.ndarray) -> Grid:
    """The grid with minus the distance to the nearest inside point beyond the band (in a copy)."""
    import scipy.ndimage as ndi

    depth = (-(ndi.distance_transform_edt(~inside) * near_grid.spacing)).astype(np.float32).ravel()
    depth[exact] = near_grid.depth.ravel()[exact]
    return Grid(near_grid.origin, near_grid.spacing, depth.reshape(inside.shape))


def dilate(mask: np.ndarray, iterations: int = 1) -> np.ndarray:
    """Binary dilation by the 6-neighbourhood (scipy.ndimage.binary_dilation's default structure,
    the same result), as shifted ORs, which are faster on the rig's grid."""
    out = mask
    for _ in range(iterations):
        prev, out = out, out.copy()
        for axis in range(3):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis], hi[axis] = slice(0, -1), slice(1, None)
            out[tuple(hi)] |= prev[tuple(lo)]
            out[tuple(lo)] |= prev[tuple(hi)]
    return out


def grid_points(flat: np.ndarray, origin, h: float, shape) -> np.ndarray:
    """Positions (n, 3) of the grid points with these flat (C-order) indices."""
    return origin + h * np.stack(np.unravel_index(flat, shape), axis=-1)


SHELL_EDGE = 0.35  # × h: crossing faces are split until their edges are this short
SHELL_SPACING = 8.0  # × h: test points on a face at most this far apart, so that a part as wide as
# a thin limb (a neck through a box torso's one big face) is seen


def shell_samples(s: int) -> np.ndarray:
    """Barycentric test points of a face: the centroids of its s² sub-triangles when each edge is
    cut in s (for s = 2, the four halves' centroids, so a face and its midpoint subdivision are
    tested alike)."""
    i, j = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
    up, down = i + j <= s - 1, i + j <= s - 2
    a = np.concatenate([i[up] + 1 / 3, i[down] + 2 / 3]) / s
    b = np.concatenate([j[up] + 1 / 3, j[down] + 2 / 3]) / s
    return np.stack([1 - a - b, a, b], axis=1)


def _outer_points(queries, points, normals, h: float) -> np.ndarray:
    """Whether each surface point has the outside on one side: not inside both a third of the grid
    spacing along its normal and against it (libigl's quick winding number, β = 1)."""
    step = (h / 3.0) * normals
    return ~((queries.winding_number(points + step, 1.0) > 0.5)
             & (queries.winding_number(points - step, 1.0) > 0.5))


def _unit_normals(tri: np.ndarray) -> np.ndarray:
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def _outer_share(queries, tri: np.ndarray, longest: np.ndarray, h: float) -> np.ndarray:
    """Share of each face's test points (`shell_samples`, at most SHELL_SPACING × h apart) that have
    the outside on one side (`_outer_points`)."""
    cuts = np.maximum(2, np.ceil(longest / (SHELL_SPACING * h))).astype(int)
    share = np.zeros(len(tri))
    normals = _unit_normals(tri)
    for s in np.unique(cuts):
        rows = np.flatnonzero(cuts == s)
        w = shell_samples(int(s))
        pts = np.einsum("sk,mkd->msd", w, tri[rows]).reshape(-1, 3)
        outer = _outer_points(queries, pts, np.repeat(normals[rows], len(w), axis=0), h)
        share[rows] = outer.reshape(len(rows), len(w)).mean(1)
    return share


def outer_shell(v: np.ndarray, f: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The boundary of a multi-part mesh's solid: its faces (or pieces of them) with the outside on
    one side, as (vertices, faces).

    A part pushed into another (a leg inside its trouser, eyes in the head, a hand in a glove, a
    neck through a box torso) has faces with the inside on both sides; distances measured to them
    would cut the solid into pieces that the sphere graph cannot join. Each face is tested at points
    at most SHELL_SPACING × h apart (`_outer_share`); a face whose points disagree crosses another
    part and is split in four until its edges are shorter than SHELL_EDGE × h, so the shell is much
    the same for any tessellation of the surface."""
    queries = surface_queries(v, f)
    tri = v[f]
    kept = []
    for level in range(8):
        longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(1)
        share = _outer_share(queries, tri, longest, h)
        small = (longest <= SHELL_EDGE * h) | (level == 7)
        kept.append(tri[(share == 1) | (small & (share >= 0.5))])
        tri = tri[(share > 0) & (share < 1) & ~small]
        if not len(tri):
            break
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        quarters = ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))
        tri = np.concatenate([np.stack(q, 1) for q in quarters])
    shell = np.concatenate(kept)
    if len(shell) < 4:
        return v, f
    return shell.reshape(-1, 3), np.arange(3 * len(shell)).reshape(-1, 3)


def surface_voxels(v: np.ndarray, f: np.ndarray, origin, h: float, shape) -> np.ndarray:
    """Grid cells touched by the surface: each triangle sampled on a barycentric lattice finer than h
    (s + 1 points along an edge, s = ⌈2 × its longest edge / h⌉), each sample's nearest grid point
    marked. Worked in grid units, one coordinate at a time, triangles grouped by s."""
    occ = np.zeros(int(np.prod(shape)), bool)
    tri = ((v - origin) / h)[f]  # (m, 3 corners, 3) in grid units
    edges = tri - np.roll(tri, 1, axis=1)
    longest = np.sqrt(np.einsum("mkd,mkd->mk", edges, edges).max(axis=1))
    levels = np.maximum(1, np.ceil(2.0 * longest).astype(int))
    order = np.argsort(levels, kind="stable")
    bounds = np.searchsorted(levels[order], np.arange(levels.max() + 2))
    strides = (shape[1] * shape[2], shape[2], 1)
    for s in range(1, int(levels.max()) + 1):
        t = tri[order[bounds[s]:bounds[s + 1]]]
        if not len(t):
            continue
        i, j = np.meshgrid(np.arange(s + 1), np.arange(s + 1), indexing="ij")
        keep = i + j <= s
        a, b = i[keep] / s, j[keep] / s
        o, u, w = t[:, 0], t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        flat = 0
        for d in range(3):  # o + a u + b w, rounded to the grid (and kept on it), per coordinate
            x = np.clip(o[:, d, None] + u[:, d, None] * a + w[:, d, None] * b, 0, shape[d] - 1)
            flat = flat + strides[d] * np.rint(x).astype(np.int64)
        occ[flat] = True
    return occ.reshape(shape)


PROBES = 4096  # grid points tested against their region's label (see inside_mask)


def inside_mask(v, f, origin, h, shape) -> np.ndarray:
    """Grid points with generalised winding number > 1/2.

    The winding number is only evaluated at the surface cells (`surface_voxels`); every connected
    region (6-neighbours) of the other grid points lies wholly inside or outside, so one evaluation
    per region labels it, instead of one per grid point. Why no region crosses the
    surface: where the segment between two 6-neighbours p, q crosses it at x, a lattice sample lies
    within ½ h / √3 ≈ 0.29 h of x (the lattice's triangles have edges ≤ h / 2), and that sample is
    nearer to p or q than to any other grid point (at worst, x at the midpoint of pq: ≤ 0.79 h
    against ≥ √1.25 h − 0.29 h ≈ 0.83 h), so it marks p or q; no dilation of the surface cells is
    needed."""
    import scipy.ndimage as ndi

    winding = lambda flat: surface_queries(v, f).inside(grid_points(flat, origin, h, shape))
    near = surface_voxels(v, f, origin, h, shape)
    inside = np.zeros(shape, bool)
    flat_near = np.flatnonzero(near)
    inside.ravel()[flat_near] = winding(flat_near)
    regions, n = ndi.label(~near)
    if n:
        region_in = np.concatenate([[False], winding(first_points(regions, n))])
        inside |= region_in[regions]
        # A hole in the surface joins inside and outside into one region: probes that disagree
        # with their region's label find such regions, which are then labelled point by point.
        flat = regions.ravel()
        points = np.flatnonzero(flat)
        probes = np.random.default_rng(0).choice(points, min(len(points), PROBES), replace=False)
        leaky = np.unique(flat[probes][winding(probes) != region_in[flat[probes]]])
        for label in leaky:
            own = np.flatnonzero(flat == label)
            inside.ravel()[own] = winding(own)
    return inside


def first_points(labels: np.ndarray, n: int) -> np.ndarray:
    """Flat index of the first grid point (C order) of each label 1 … n of a label image.

    scipy's `ndimage.label` numbers regions in the order of their first points, so the running
    maximum of the labels steps up exactly there (one pass); images numbered otherwise are searched
    label by label within each one's bounding box."""
    import scipy.ndimage as ndi

    flat = labels.ravel()
    firsts = np.flatnonzero(np.diff(np.maximum.accumulate(flat), prepend=0) > 0)
    if len(firsts) == n and (flat[firsts] == np.arange(1, n + 1)).all():
        return firsts
    out = []
    for label, sl in enumerate(ndi.find_objects(labels, n), start=1):
        local = np.unravel_index(np.argmax(labels[sl] == label), labels[sl].shape)
        out.append(np.ravel_multi_index(tuple(s.start + i for s, i in zip(sl, local)), labels.shape))
    return np.array(out, np.int64)


def medial_samples(grid: Grid, inside: np.ndarray, dirs: np.ndarray, min_depth: float | None = None):
    """Inside grid points whose closest-point direction disagrees (dot ≤ 0) with a 6-neighbour's."""
    h = grid.spacing
    min_depth = 1.0 * h if min_depth is None else min_depth
    d = grid.depth
    flat_dirs = dirs.reshape(-1, 3)
    medial = np.zeros(inside.size, bool)
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        # neighbours (i, i+1) along the axis, both inside, whose directions disagree
        both = np.zeros(inside.shape, bool)
        both[tuple(lo)] = inside[tuple(lo)] & inside[tuple(hi)]
        i = np.flatnonzero(both)
        j = i + int(np.prod(inside.shape[axis + 1:]))  # the next point along the axis (C order)
        split = (flat_dirs[i] * flat_dirs[j]).sum(-1) <= 0.0
        medial[i[split]] = True
        medial[j[split]] = True
    medial = medial.reshape(inside.shape) & inside & (d > min_depth)
    idx = np.argwhere(medial)
    pts = grid.origin + h * idx
    return pts, d[medial].astype(np.float64)


def pack_spheres(points: np.ndarray, radii: np.ndarray, max_spheres: int = 1000):
    """Greedy packing: largest first, a sample becomes a sphere if no accepted sphere contains it."""
    from scipy.spatial import cKDTree

    order = np.argsort(-radii, kind="stable")
    pts, rad = points[order], radii[order]
    tree = cKDTree(pts)
    covered = np.zeros(len(pts), bool)
    keep = []
    for i in range(len(pts)):
        if covered[i]:
            continue
        keep.append(i)
        covered[tree.query_ball_point(pts[i], rad[i])] = True
        if len(keep) >= max_spheres:
            break
    keep = np.array(keep, int)
    return pts[keep], rad[keep]


def sphere_graph(centers: np.ndarray, radii: np.ndarray, grid: Grid, n_samples: int = 21):
    """Edges between spheres that overlap or are (relaxed) Gabriel neighbours, if the segment
    stays inside.

    A segment is inside if every sample along it is deeper than half the smaller radius (Pinocchio's
    test for Gabriel edges; applied here to overlapping spheres too, so that touching legs or an arm
    resting on the hip are not joined through the air between them).
    """
    from scipy.spatial import Delaunay, cKDTree

    n = len(centers)
    tree = cKDTree(centers)
    close = tree.query_pairs(2 * radii.max(), output_type="ndarray").reshape(-1, 2)
    gap = np.linalg.norm(centers[close[:, 0]] - centers[close[:, 1]], axis=1)
    found = [close[gap < radii[close[:, 0]] + radii[close[:, 1]]]]
    if n >= 5:
        try:
            tri = Delaunay(centers)
            s = tri.simplices
            e = sorted_rows(np.concatenate([s[:, [a, b]] for a in range(4) for b in range(a + 1, 4)]))
            e = e[unique_rows(e)[0]]
            mid = 0.5 * (centers[e[:, 0]] + centers[e[:, 1]])
            half = 0.5 * np.linalg.norm(centers[e[:, 0]] - centers[e[:, 1]], axis=1)
            nearest, _ = tree.query(mid, k=3)
            # relaxed Gabriel: at most two other centres strictly inside the diametral ball (the
            # pair's own centres lie on its sphere, so the third nearest to the midpoint is then on
            # or outside it). The strict test (none inside) thins the graph where spheres crowd,
            # in the torso and at the hips, and places the landmarks worse.
            found.append(e[nearest[:, 2] >= half * (1 - 1e-9)])
        except Exception:  # degenerate (flat) point sets have no 3D Delaunay
            pass
    pairs = np.concatenate(found).astype(int)  # each (i < j): query_pairs' and sorted rows
    if not len(pairs):
        return np.zeros((0, 2), int)
    e = pairs[unique_rows(pairs)[0]]  # distinct, in lexicographic order
    t = np.linspace(0, 1, n_samples)[None, :, None]
    seg = centers[e[:, 0], None] * (1 - t) + centers[e[:, 1], None] * t
    depth = grid.depth_at(seg)
    ok = (depth >= 0.5 * np.minimum(radii[e[:, 0]], radii[e[:, 1]])[:, None]).all(axis=1)
    return e[ok]


BRIDGE_GAP = 0.015  # normalised units (largest extent 0.9): parts this close are one body; the
# tuning characters' hair strands and props stand ≥ 0.02 apart


def bridge_parts(centers: np.ndarray, radii: np.ndarray, edges: np.ndarray,
                 max_gap: float = BRIDGE_GAP) -> np.ndarray:
    """The sphere graph with pieces that nearly touch the torso's joined to it.

    Rigid game characters and robots are built of parts that do not touch (a shin a hair's breadth
    below its thigh): each piece of the graph is joined by one edge, between its two spheres
    nearest surface to surface, to the piece of the largest sphere as it grows (nearest first), if
    their gap is below `max_gap`. Pieces farther off (hair strands, props held apart) stay out."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    n = len(centers)
    a = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    k, label = connected_components(a, directed=False)
    if k < 2:
        return edges
    joined = label == label[0]
    waiting = [c for c in range(k) if c != label[0]]
    added = []
    while waiting:
        best = None
        body = np.flatnonzero(joined)
        for c in waiting:
            part = np.flatnonzero(label == c)
            gap = (np.linalg.norm(centers[part, None] - centers[None, body], axis=2)
                   - radii[part, None] - radii[None, body])
            i, j = np.unravel_index(np.argmin(gap), gap.shape)
            if best is None or gap[i, j] < best[0]:
                best = (gap[i, j], c, part[i], body[j])
        if best[0] >= max_gap:
            break
        _, c, i, j = best
        added.append((min(i, j), max(i, j)))
        joined |= label == c
        waiting.remove(c)
    if not added:
        return edges
    return np.concatenate([edges, np.array(added, dtype=edges.dtype).reshape(-1, 2)])


def discretize(vertices: np.ndarray, faces: np.ndarray, *, resolution: int = 128,
               max_spheres: int = 1000) -> Discretization:
    """Mesh (normalised frame) → depth grid, medial samples, spheres, graph and shortest paths."""
    # the band is exact for everything read here (see depth_band); the far field comes later
    grid, inside, dirs, full = depth_band(vertices, faces, resolution)
    if inside.sum() < 8:
        raise ValueError("mesh encloses no volume (it is open or flat)")
    medial, mdepth = medial_samples(grid, inside, dirs)
    if len(medial) < 10:
        raise ValueError("no medial surface found (the shape is too thin or has no parts)")
    centers, radii = pack_spheres(medial, mdepth, max_spheres)
    pieces = Pieces(centers, radii, sphere_graph(centers, radii, grid))
    return _with_graph(pieces, BRIDGE_GAP, _grid=full, spacing=grid.spacing, medial=medial,
                       medial_depth=mdepth, inside=inside)


def rebridged(disc: Discretization, gap: float) -> Discretization | None:
    """The discretization with pieces up to `gap` apart joined to the body (`bridge_parts`), or
    None if that joins nothing more than `disc` has."""
    p = disc.pieces
    if p is None or gap <= disc.bridge_gap:
        return None
    out = _with_graph(p, gap, _grid=disc._grid, spacing=disc.spacing, medial=disc.medial,
                      medial_depth=disc.medial_depth, inside=disc.inside)
    return out if len(out.centers) > len(disc.centers) else None


def _with_graph(pieces: Pieces, gap: float, **fields) -> Discretization:
    """The sphere graph of the torso's piece (others joined within `gap`), its shortest paths and
    extremities, as a Discretization with `fields`."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components, shortest_path

    centers, radii = pieces.centers, pieces.radii
    edges = bridge_parts(centers, radii, pieces.edges, gap)
    n = len(centers)
    w = np.linalg.norm(centers[edges[:, 0]] - centers[edges[:, 1]], axis=1)
    a = sp.coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    # keep only the component of the largest sphere (the torso); others are props and noise
    _, label = connected_components(a, directed=False)
    main = label == label[0]
    if main.sum() < n:
        keep = np.flatnonzero(main)
        remap = -np.ones(n, int)
        remap[keep] = np.arange(len(keep))
        centers, radii = centers[keep], radii[keep]
        em = main[edges[:, 0]] & main[edges[:, 1]]
        edges = remap[edges[em]]
        w = w[em]
        n = len(keep)
        a = sp.coo_matrix((w, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    dist, pred = shortest_path(a, method="D", directed=False, return_predecessors=True)
    # extremities: local maxima of geodesic distance from the largest sphere (the torso)
    g = dist[0]
    adj = [[] for _ in range(n)]
    for i, j in edges:
        adj[i].append(j)
        adj[j].append(i)
    extremity = np.array([all(g[i] >= g[j] for j in adj[i]) and len(adj[i]) > 0 for i in range(n)])
    return Discretization(centers=centers, radii=radii, edges=edges, dist=dist.astype(np.float64),
                          pred=pred.astype(np.int64), extremity=extremity, root_sphere=0,
                          pieces=pieces, bridge_gap=gap, **fields)
