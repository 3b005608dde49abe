"""Mesh stage: load, validate, weld, repair and normalise a humanoid mesh.

Everything downstream works in a *normalised frame*: the mesh is translated so that its bounding-box
centre is the origin and scaled so that its largest extent is 0.9 (Pinocchio's convention, Baran &
Popović 2007), so all distances and thresholds are in the same units on every mesh. `Mesh.to_input`
maps points back to the input file's coordinates; `Mesh.input_to_vertex` maps each vertex of the
input file to its welded vertex.

Orientation convention (as in ../shared/data): +Y up, facing +Z, character's left at +X.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace

import numpy as np

NORMALISED_EXTENT = 0.9
SUPPORTED_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")


class MeshError(ValueError):
    """A user-facing problem with an input mesh: one line, naming the file."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


@dataclass(frozen=True)
class MeshReport:
    """What was found in, and done to, the input geometry."""

    n_input_vertices: int
    n_input_faces: int
    n_vertices: int
    n_faces: int
    n_components: int
    n_boundary_edges: int
    n_nonmanifold_edges: int
    n_unreferenced_dropped: int
    n_welded: int
    repairs: tuple[str, ...] = ()
    orientation: "Orientation | None" = None

    def as_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "orientation"}
        d["repairs"] = list(self.repairs)
        if self.orientation is not None:
            d["orientation"] = self.orientation.as_dict()
        return d


HEAD_DOUBT = "the head may be at -Y"  # the doubt a +Y-up guess can keep (Orientation.head_in_question)


@dataclass(frozen=True)
class Orientation:
    """Detected axes of the character in the input frame (indices 0=X, 1=Y, 2=Z, with sign)."""

    up: tuple[int, int]  # (axis, sign)
    forward: tuple[int, int]
    ok: bool  # the file is already +Y up, facing +Z
    message: str
    sure: bool = True  # every cue agreed clearly (else `doubts` says which did not)
    doubts: tuple[str, ...] = ()
    head_evidence: float = 1.0  # `_up_sign` for the head at the detected up: > 0 agrees with it

    def as_dict(self) -> dict:
        names = "XYZ"
        fmt = lambda a: ("+" if a[1] > 0 else "-") + names[a[0]]
        return {"up": fmt(self.up), "forward": fmt(self.forward), "ok": self.ok, "sure": self.sure,
                "message": self.message, "doubts": list(self.doubts)}

    def head_in_question(self, reoriented: bool) -> bool:
        """Whether the head end is worth checking by embedding: the frame in use is thought
        upright (the file's, or the one applied) but the width cues are weak or against it."""
        upright = reoriented or self.ok or self.up == (1, 1)
        return upright and (HEAD_DOUBT in self.doubts or self.head_evidence < UP_SURE)


@dataclass(frozen=True)
class Mesh:
    """A welded triangle mesh in the normalised frame.

    vertices: (n, 3) float64, normalised frame (input = vertices @ rotation.T / scale + offset... see to_input)
    faces: (m, 3) int64 into vertices (both read-only when made by `load_mesh` / `mesh_from_arrays`)
    input_to_vertex: (n_input,) int64, the welded vertex of each input vertex (-1 if unreferenced)
    """

    vertices: np.ndarray
    faces: np.ndarray
    input_to_vertex: np.ndarray
    scale: float
    offset: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    path: str | None = None
    report: MeshReport | None = None

    @property
    def height(self) -> float:
        """Extent along +Y in the normalised frame."""
        return float(np.ptp(self.vertices[:, 1]))

    def to_input(self, points) -> np.ndarray:
        """Normalised-frame points → input-file coordinates."""
        p = np.asarray(points, dtype=np.float64)
        return (p / self.scale) @ self.rotation + self.offset

    def from_input(self, points) -> np.ndarray:
        """Input-file coordinates → normalised frame."""
        p = np.asarray(points, dtype=np.float64)
        return ((p - self.offset) @ self.rotation.T) * self.scale

    @property
    def input_height(self) -> float:
        return self.height / self.scale

    @property
    def reoriented(self) -> bool:
        """True if the input was rotated upright (loaded with fix_orientation)."""
        return not np.allclose(self.rotation, np.eye(3))


# ----------------------------------------------------------------------------------------- loading

def read_obj(path: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertex positions and triangles of an OBJ file's `v` and `f` statements, in the file's order,
    or None where the file holds anything this reader leaves to trimesh (not UTF-8, indented or
    continued lines, free-form geometry, unparsable numbers). Faces are triangulated as trimesh does
    (the triangles, then each quad's 0-1-2 halves, then its 2-3-0 halves, then fans of larger
    polygons), so the two give the same mesh (trimesh skips `v` and `f` followed by a tab, which this
    reader reads, as OBJ allows); other statements (vt, vn, groups, materials) are
    ignored. Reading an OBJ this way spares the command line trimesh's import, 0.1-0.15 s."""
    import re

    with open(path, "rb") as fh:
        raw = fh.read()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        return None
    verts, faces, before = [], [], []
    for line in text.splitlines():
        head = line[:2]
        if head in ("v ", "v\t"):  # a statement's keyword ends at a space or a tab
            verts.append(line[2:])
        elif head in ("f ", "f\t"):
            faces.append(line[2:])
            before.append(len(verts))
        elif line[:1] in (" ", "\t") or line.endswith("\\") or head in ("cs", "cu", "su"):
            return None
    # one token list per face line: whitespace runs made single spaces (single spaces left alone,
    # 5× faster than substituting them too), texture / normal indices cut
    body = re.sub(r"/\S*", "", re.sub(r"\t[ \t]*| [ \t]+", " ", "\n".join(ln.strip() for ln in faces)))
    v, idx = _parse_numbers(" ".join(verts), np.float64), _parse_numbers(body, np.int64)
    if idx is None:
        return None
    if v is None or v.size != 3 * len(verts):  # w or vertex colours after x y z, or garbage: line by line
        try:
            v = np.array([ln.split()[:3] for ln in verts], dtype=np.float64)
        except ValueError:
            return None
        if v.shape != (len(verts), 3):
            return None
    v = v.reshape(-1, 3)
    chars = np.frombuffer(body.encode(), np.uint8)
    line_of = np.cumsum(chars == 10)
    counts = np.bincount(line_of[chars == 32], minlength=len(faces)) + 1 if faces else np.zeros(0, np.int64)
    if idx.size != counts.sum() or (counts < 3).any() or (idx == 0).any():
        return None
    # 1-based, or negative: relative to the vertices defined before the face
    idx = np.where(idx > 0, idx - 1, np.repeat(np.array(before, np.int64), counts) + idx)
    start = np.cumsum(counts) - counts
    corner = lambda n, k: idx[start[counts == n][:, None] + np.asarray(k)]
    fans = [np.stack([np.full(n - 2, idx[s]), idx[s + 1:s + n - 1], idx[s + 2:s + n]], axis=1)
            for s, n in zip(start[counts > 4], counts[counts > 4])]
    tri = np.vstack([corner(3, [0, 1, 2]), corner(4, [0, 1, 2]), corner(4, [2, 3, 0]), *fans])
    return v, tri.reshape(-1, 3).astype(np.int64)


def _parse_numbers(text: str, dtype) -> np.ndarray | None:
    """The whitespace-separated numbers in text, or None where something else is in it."""
    import warnings

    with warnings.catch_warnings():  # older numpy warns, newer raises, where text does not parse
        warnings.simplefilter("error")
        try:
            return np.fromstring(text, dtype=dtype, sep=" ")
        except (ValueError, DeprecationWarning):
            return None


def read_arrays(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, triangles) of a mesh file as written: OBJ by `read_obj`, the rest (and the OBJ
    files it declines) by trimesh. Raises MeshError for a file with no triangles."""
    arrays = read_obj(path) if path.lower().endswith(".obj") else None
    v, f = _read_with_trimesh(path) if arrays is None else arrays
    if len(f) == 0:
        raise MeshError(path, "mesh has no vertices" if len(v) == 0 else "mesh has no triangle faces (only points)")
    return v, f


def _read_with_trimesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        loaded = trimesh.load(path, process=False, force="mesh")
    except (ImportError, UnicodeDecodeError):  # undecodable bytes in a text format
        raise MeshError(path, f"not a readable {os.path.splitext(path)[1][1:].upper()} file") from None
    except Exception as exc:  # trimesh raises many types on garbage
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise MeshError(path, f"cannot read mesh ({msg[:120]})") from None
    if not hasattr(loaded, "vertices"):
        raise MeshError(path, "file holds no triangle mesh")
    faces = loaded.faces if hasattr(loaded, "faces") else np.zeros((0, 3))
    return np.asarray(loaded.vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For an (n, k) integer array, `np.unique(a, axis=0, return_index=True, return_inverse=True)`
    without the unique rows: each distinct row's first index (rows in lexicographic order) and each
    row's group. Rows are packed into one int64 key where their ranges allow, which keeps the order
    and is 5-10× faster than unique over rows."""
    if not len(a):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    lo = a.min(0)
    span = a.max(0).astype(np.float64) - lo.astype(np.float64) + 1
    if float(np.prod(span)) >= 2.0 ** 62:
        _, first, inverse = np.unique(a, axis=0, return_index=True, return_inverse=True)
        return first, inverse.ravel()
    r = a - lo
    key = r[:, 0]
    for k in range(1, a.shape[1]):
        key = key * int(span[k]) + r[:, k]
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    return first, inverse


def sorted_rows(a: np.ndarray) -> np.ndarray:
    """`np.sort(a, axis=1)` for an integer array of 2 or 3 columns, through elementwise minima and
    maxima (numpy sorts short rows one call at a time: 10× slower on a mesh's faces or edges)."""
    c = [a[:, k] for k in range(a.shape[1])]
    if len(c) == 2:
        return np.stack([np.minimum(*c), np.maximum(*c)], axis=1)
    lo, hi = np.minimum(np.minimum(c[0], c[1]), c[2]), np.maximum(np.maximum(c[0], c[1]), c[2])
    return np.stack([lo, c[0] + c[1] + c[2] - lo - hi, hi], axis=1)


def weld(vertices: np.ndarray, faces: np.ndarray, tol: float):
    """Merge vertices closer than `tol` (grid-quantised), drop unreferenced vertices and degenerate faces.

    Returns (vertices, faces, input_to_vertex, n_welded, n_unreferenced).
    """
    n = len(vertices)
    referenced = np.zeros(n, bool)
    referenced[faces.ravel()] = True
    keys = np.round(vertices / tol).astype(np.int64)
    if referenced.any() and not referenced.all():  # never merge with unreferenced ones: they sort last
        keys[~referenced] = keys[referenced].max(0) + 1
    first, inverse = unique_rows(keys)
    # compact: keep only groups that are referenced
    group_ref = np.zeros(len(first), bool)
    group_ref[inverse[referenced]] = True
    new_id = -np.ones(len(first), np.int64)
    new_id[group_ref] = np.arange(group_ref.sum())
    input_to_vertex = new_id[inverse]
    input_to_vertex[~referenced] = -1
    # position of each welded vertex = mean of its members
    counts = np.bincount(input_to_vertex[referenced], minlength=group_ref.sum())
    out_v = np.zeros((group_ref.sum(), 3))
    np.add.at(out_v, input_to_vertex[referenced], vertices[referenced])
    out_v /= counts[:, None]
    f = input_to_vertex[faces]
    good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[good]
    # drop exact duplicate faces (same vertex set)
    uniq, _ = unique_rows(sorted_rows(f))
    f = f[np.sort(uniq)]
    n_welded = int(referenced.sum() - group_ref.sum())
    return out_v, f, input_to_vertex, n_welded, int((~referenced).sum())


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by the triangles (divergence theorem), negative when they face inwards."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


INSIDE_MARGIN = 0.3  # |w - 1/2| under which SurfaceQueries.inside re-evaluates a quick winding number


class SurfaceQueries:
    """Inside and distance queries against one triangle mesh, through libigl's fast-winding-number
    BVH (Barill et al. 2018) and AABB tree, each built once on first use and reused: a rig asks
    ~10 such queries of the same mesh, and building the trees was ~0.2 s of a 13k-vertex rig."""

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

        A quick pass at β = 1 (about 4× faster) settles every point it puts farther than
        INSIDE_MARGIN from 1/2; only the others are evaluated at β = 2. On the shared meshes the two
        passes differ by at most 0.2, and the result is β = 2's at every grid point tried."""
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
    them, so the identity stays theirs); other arrays by a hash of their contents (0.5 ms a call on a
    13k-vertex mesh, which a rig asks ~8 times)."""
    import hashlib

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


@dataclass(frozen=True)
class Section:
    """One loop of a plane section of a mesh: its perimeter-weighted centroid, its mean distance from
    that centroid (radius), its perimeter, and how many times it winds around the query point."""

    centroid: np.ndarray
    radius: float
    perimeter: float
    winding: float


def plane_sections(vertices: np.ndarray, faces: np.ndarray, point, normal) -> list[Section]:
    """The loops in which the plane through `point` with `normal` cuts the mesh.

    Each crossed triangle gives one segment, oriented by the triangle's normal (so that the loops of a
    closed, outward-facing surface all turn the same way); segments sharing a crossed edge belong to
    the same loop. The winding number about `point` is the sum of the segments' signed angles / 2π:
    ±1 for a loop around the point, 0 for one beside it."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    point = np.asarray(point, np.float64)
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    s = (v - point) @ n
    side = s > 0
    sf = side[f]
    crossed = (sf[:, 0] != sf[:, 1]) | (sf[:, 0] != sf[:, 2])  # corners on both sides (9× faster
    # than any & ~all along the rows)
    fc = f[crossed]
    if not len(fc):
        return []
    edges = np.sort(np.stack([fc[:, [0, 1]], fc[:, [1, 2]], fc[:, [2, 0]]], 1), axis=-1)
    cuts = side[edges[..., 0]] != side[edges[..., 1]]  # exactly two per crossed triangle
    edges = edges[cuts].reshape(-1, 2, 2)
    a, b = edges[..., 0], edges[..., 1]
    t = s[a] / (s[a] - s[b])
    seg = v[a] + t[..., None] * (v[b] - v[a])  # (m, 2, 3)
    fn = np.cross(v[fc[:, 1]] - v[fc[:, 0]], v[fc[:, 2]] - v[fc[:, 0]])
    backwards = np.einsum("ij,ij->i", seg[:, 1] - seg[:, 0], np.cross(n, fn)) < 0
    seg[backwards] = seg[backwards][:, ::-1]
    _, ends = np.unique(edges[..., 0] * np.int64(len(v)) + edges[..., 1], return_inverse=True)
    ends = ends.reshape(-1, 2)  # each segment's two crossed edges, numbered
    k = int(ends.max()) + 1
    by_first = np.argsort(ends[:, 0], kind="stable")  # the graph in CSR form, built directly
    indptr = np.concatenate([[0], np.cumsum(np.bincount(ends[:, 0], minlength=k))])
    graph = sp.csr_matrix((np.ones(len(ends)), ends[by_first, 1], indptr), shape=(k, k))
    _, label = connected_components(graph, directed=False)
    label = label[ends[:, 0]]
    u0 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u0 /= np.linalg.norm(u0)
    basis = np.stack([u0, np.cross(n, u0)], 1)
    out = []
    for loop in np.unique(label):
        p = seg[label == loop]
        length = np.linalg.norm(p[:, 1] - p[:, 0], axis=1)
        if length.sum() <= 0.0:
            continue
        mid = 0.5 * (p[:, 0] + p[:, 1])
        c = (mid * length[:, None]).sum(0) / length.sum()
        q0, q1 = (p[:, 0] - point) @ basis, (p[:, 1] - point) @ basis
        turn = np.arctan2(q0[:, 0] * q1[:, 1] - q0[:, 1] * q1[:, 0], (q0 * q1).sum(1)).sum()
        r = float((np.linalg.norm(mid - c, axis=1) * length).sum() / length.sum())
        out.append(Section(c, r, float(length.sum()), float(turn / (2 * np.pi))))
    return out


def enclosing_section(vertices, faces, point, normal) -> Section | None:
    """The shortest loop of the plane section (`plane_sections`) that winds around `point`, e.g. the
    limb's outline around a joint; None if no loop does (a point outside, or an open surface)."""
    around = [sec for sec in plane_sections(vertices, faces, point, normal) if abs(sec.winding) > 0.5]
    return min(around, key=lambda sec: sec.perimeter) if around else None


def edge_topology(faces: np.ndarray, n_vertices: int) -> tuple[int, int, int]:
    """(boundary edges, non-manifold edges, connected components) of a triangle mesh."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    e = sorted_rows(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2))
    _, counts = np.unique(e[:, 0] * np.int64(n_vertices) + e[:, 1], return_counts=True)
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    n_comp, _ = connected_components(a, directed=False)
    used = np.zeros(n_vertices, bool)
    used[faces.ravel()] = True
    n_comp -= int((~used).sum())  # isolated vertices are not components
    return int((counts == 1).sum()), int((counts > 2).sum()), int(n_comp)


def find_mirror_plane(vertices: np.ndarray, extent: float) -> tuple[int, float, int] | None:
    """Detect a half-body from mirror modelling: many vertices on a flat cut at one side of the box.

    Returns (axis, plane coordinate, side sign: +1 if the body lies at coordinates > plane) or None.
    Only the left-right axis X is considered, as mirror modelling of humanoids is about the sagittal plane.
    """
    axis = 0
    ext = np.ptp(vertices, axis=0)
    if ext[1] < ext.max():  # a standing half-body is tallest along Y (a body lying down is not one)
        return None
    x = vertices[:, axis]
    tol = 1e-4 * extent
    vals, counts = np.unique(np.round(x / tol).astype(np.int64), return_counts=True)
    best = int(np.argmax(counts))
    plane = vals[best] * tol
    on = np.abs(x - plane) <= 2 * tol
    if on.sum() < 12 or np.ptp(vertices[on, 1]) < 0.3 * np.ptp(vertices[:, 1]):
        return None
    lo, hi = x.min(), x.max()
    if plane - lo < 0.05 * (hi - lo):
        return axis, float(plane), +1
    if hi - plane < 0.05 * (hi - lo):
        return axis, float(plane), -1
    return None


def mirror_half_body(vertices, faces, axis: int, plane: float, tol: float):
    """Complete a half-body by reflecting it across `plane`; faces lying in the plane (caps) are removed."""
    v = vertices.copy()
    on = np.abs(v[:, axis] - plane) <= tol
    v[on, axis] = plane
    cap = on[faces].all(axis=1)
    f = faces[~cap]
    m = v.copy()
    m[:, axis] = 2 * plane - m[:, axis]
    n = len(v)
    mirrored_faces = f[:, ::-1] + n
    # mirrored on-plane vertices are the originals
    remap = np.arange(2 * n)
    remap[n + np.flatnonzero(on)] = np.flatnonzero(on)
    all_f = remap[np.vstack([f, mirrored_faces])]
    return np.vstack([v, m]), all_f


# Thresholds of the orientation test, fitted on the tuning sources of ../shared/data (their
# characters and their 24 axis-aligned rotations; benchmarks/corpus.py has the split).
LYING_RATIO = 0.6  # the Y extent below this fraction of the largest, and the smallest: lying down
MIRROR_SURE = 0.35  # lateral axis: its mirror gap below this fraction of the other candidate's
TOE_SURE = 0.05  # forward sign: feet reaching this fraction of the height further forward than back
UP_SURE = 0.3  # up sign: the width cues' evidence (see _up_sign) needed to turn a mesh over


def _mirror_gaps(p: np.ndarray, ext: np.ndarray) -> np.ndarray:
    """Mean gap between a sample of the points mirrored about each axis and the points (÷ extent)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    sample = p[rng.choice(len(p), size=min(len(p), 2000), replace=False)]
    mirrored = np.repeat(sample[None], 3, axis=0)
    for a in range(3):
        mirrored[a, :, a] *= -1
    # gaps are capped at 5 % of the extent: a larger one says "not the mirror axis" as well as its
    # exact value would, and the search for it is the slow part
    cap = 0.05 * ext.max()
    gap = cKDTree(p).query(mirrored.reshape(-1, 3), distance_upper_bound=cap, workers=-1)[0]
    return np.minimum(gap, cap).reshape(3, -1).mean(axis=1) / ext.max()


def _up_sign(p: np.ndarray, up: int, lr: int) -> float:
    """Evidence that the head is at +up (> 0) or at -up (< 0), in [-1, 1].

    Two cues of a standing humanoid: the feet at the bottom are spread wider than the head at the
    top, and the widest horizontal span (the arms, in T- or A-pose) lies above mid-height."""
    h = p[:, up]
    lo, hi = h.min(), h.max()
    t = (h - lo) / max(hi - lo, 1e-12)
    spread = lambda s: np.abs(p[s, lr]).mean() if s.any() else 0.0
    bottom, top = spread(t < 0.05), spread(t > 0.95)
    feet = (bottom - top) / max(bottom + top, 1e-12)
    bands = np.minimum((t * 20).astype(int), 19)
    width = np.zeros(20)
    np.maximum.at(width, bands, np.abs(p[:, lr]))
    arms = (np.argmax(width) + 0.5) / 20 - 0.5
    return float(np.clip(0.5 * feet + arms, -1, 1))


def detect_orientation(vertices: np.ndarray) -> Orientation:
    """Guess the up and forward axes of a standing humanoid, and whether the guess is sure.

    The file's +Y is taken as up unless the mesh is clearly lying down (its Y extent the smallest
    and well below the largest, or Y its mirror axis). The left-right axis is the horizontal one the body is most
    mirror-symmetric about; forward is the remaining one, its sign where the toes stick out of the
    lowest slab. Only a sure guess (`Orientation.sure`) is applied by default; anything else is
    reported as a doubt."""
    c = 0.5 * (vertices.min(0) + vertices.max(0))
    p = vertices - c
    ext = np.ptp(vertices, axis=0)
    gaps = _mirror_gaps(p, ext)
    doubts = []
    lying = ext[1] == ext.min() and ext[1] < LYING_RATIO * ext.max()
    on_side = gaps[1] < MIRROR_SURE * min(gaps[0], gaps[2])  # Y is the left-right axis
    if lying or on_side:
        others = [0, 2]
        if on_side:
            lr, up = 1, others[int(np.argmax(ext[others]))]  # the depth is the smallest extent
        else:
            lr = others[int(np.argmin(gaps[others]))]
            up = [a for a in others if a != lr][0]
        cue = _up_sign(p, up, lr)
        up_sign = 1 if cue >= 0 else -1
        evidence = abs(cue)
        if abs(cue) < UP_SURE:
            doubts.append("which end is the head is unclear")
    else:
        up, up_sign = 1, 1
        lr = 0 if gaps[0] <= gaps[2] else 2
        evidence = _up_sign(p, up, lr)
        if evidence < 0:  # head and feet look swapped: then the feet cue below is moot
            doubts.append(HEAD_DOUBT)
    fwd = 3 - up - lr
    if gaps[lr] > MIRROR_SURE * gaps[fwd]:
        doubts.append("the left-right axis is unclear (the body is not mirror-symmetric)")
    h = p[:, up] * up_sign
    foot = h < h.min() + 0.04 * ext[up]
    shin = (h > h.min() + 0.08 * ext[up]) & (h < h.min() + 0.2 * ext[up])
    z = p[:, fwd]
    shin_mid = np.median(z[shin]) if shin.any() else np.median(z)
    toe = ((z[foot].max() - shin_mid) - (shin_mid - z[foot].min())) / ext[up]
    fwd_sign = 1 if toe >= 0 else -1
    if abs(toe) < TOE_SURE:
        doubts.append("which way it faces is unclear")
    canonical = (up, up_sign) == (1, 1) and (fwd, fwd_sign) == (2, 1)
    names = "XYZ"
    fmt = lambda a, s: f"{'+-'[s < 0]}{names[a]}"
    msg = "upright, facing +Z" if canonical else (
        f"character appears to have up = {fmt(up, up_sign)} and forward = {fmt(fwd, fwd_sign)} "
        "(expected +Y up, facing +Z)")
    if canonical:  # the guess agrees with the file's frame: only a doubt about up remains
        doubts = [d for d in doubts if d == HEAD_DOUBT]
    return Orientation((up, up_sign), (fwd, fwd_sign), canonical, msg, sure=not doubts,
                       doubts=tuple(doubts), head_evidence=float(evidence))


def orientation_rotation(o: Orientation) -> np.ndarray:
    """Rotation R (rows = new axes) taking the detected frame to +Y up, +Z forward."""
    up = np.zeros(3)
    up[o.up[0]] = o.up[1]
    fw = np.zeros(3)
    fw[o.forward[0]] = o.forward[1]
    x = np.cross(up, fw)
    return np.stack([x, up, fw])




def turned(m: Mesh, turn: np.ndarray, why: str) -> Mesh:
    """`m` turned by `turn` (a rotation between signed axes) in its normalised frame, which keeps
    the box centred on the origin and its largest extent; then turned to face +Z where the
    orientation test is sure of that. `why` is recorded in the repairs."""
    head_up = detect_orientation(m.vertices @ turn.T)
    if not head_up.ok and head_up.sure and head_up.up == (1, 1):
        turn = orientation_rotation(head_up) @ turn
    doubts = tuple(d for d in head_up.doubts if d != HEAD_DOUBT)
    v = np.ascontiguousarray(m.vertices @ turn.T)
    v.flags.writeable = False
    o = replace(m.report.orientation, ok=False, doubts=doubts, sure=not doubts, message=why)
    report = replace(m.report, orientation=o, repairs=m.report.repairs + (f"re-oriented: {why}",))
    return replace(m, vertices=v, rotation=turn @ m.rotation, report=report)


def settle_head(m: Mesh, turn: np.ndarray | None) -> Mesh:
    """`m` with its doubt about which end is the head settled (by the embedding, see
    `embed.upside_down`): turned head up by `turn` (a half turn) if it was upside down, else
    (None) the doubt dropped."""
    if turn is not None:
        return turned(m, turn, "the character was upside down (its embedding fits far better "
                               "head down)")
    o = m.report.orientation
    doubts = tuple(d for d in o.doubts if d != HEAD_DOUBT)
    o = replace(o, doubts=doubts, sure=not doubts)
    return replace(m, report=replace(m.report, orientation=o))


def load_mesh(path, *, fix_orientation: bool | None = None, repair: bool = True) -> Mesh:
    """Read a mesh file (OBJ, OFF, PLY, STL, glTF/GLB), validate, weld and normalise it.

    fix_orientation: None rotates a mesh that lies down or faces away into +Y up, facing +Z when
    `detect_orientation` is sure of it; True applies the detected frame even when unsure; False
    keeps the file's frame.
    Raises MeshError with a one-line message on any problem a user can fix.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise MeshError(path, "no such file")
    if os.path.isdir(path):
        raise MeshError(path, "is a folder, not a mesh file")
    if not path.lower().endswith(SUPPORTED_SUFFIXES):
        raise MeshError(path, f"unsupported file type (expected one of {', '.join(SUPPORTED_SUFFIXES)})")
    if os.path.getsize(path) == 0:
        raise MeshError(path, "file is empty")
    v, f = read_arrays(path)
    return mesh_from_arrays(v, f, path=path, fix_orientation=fix_orientation, repair=repair)


def mesh_from_arrays(vertices, faces, *, path=None, fix_orientation=None, repair=True) -> Mesh:
    """Build a normalised `Mesh` from raw arrays (see `load_mesh`)."""
    where = path or "<arrays>"
    v_in = np.asarray(vertices, dtype=np.float64)
    f_in = np.asarray(faces, dtype=np.int64)
    if v_in.ndim != 2 or v_in.shape[1] != 3 or len(v_in) == 0:
        raise MeshError(where, "mesh has no vertices")
    if f_in.ndim != 2 or f_in.shape[1] != 3 or len(f_in) == 0:
        raise MeshError(where, "mesh has no triangle faces")
    if f_in.min() < 0 or f_in.max() >= len(v_in):
        raise MeshError(where, "faces index vertices that do not exist")
    if not np.isfinite(v_in).all():
        bad = int((~np.isfinite(v_in)).any(axis=1).sum())
        raise MeshError(where, f"{bad} vertices have NaN or infinite coordinates")
    used = np.zeros(len(v_in), bool)
    used[f_in.ravel()] = True
    extent = float(np.ptp(v_in[used], axis=0).max())
    if not extent > 0:
        raise MeshError(where, "mesh is degenerate (all vertices coincide)")

    v, f, in2v, n_welded, n_unref = weld(v_in, f_in, tol=1e-6 * extent)
    if len(f) < 4:
        raise MeshError(where, "mesh has fewer than 4 non-degenerate faces")
    repairs: list[str] = []
    if n_welded:
        repairs.append(f"welded {n_welded} coincident vertices")
    n_boundary, n_nonman, n_comp = edge_topology(f, len(v))

    if repair:
        mp = find_mirror_plane(v, extent)
        if mp is not None:
            axis, plane, side = mp
            n_half = len(v)
            v2, f2 = mirror_half_body(v, f, axis, plane, tol=2e-4 * extent)
            v, f, remap, _, _ = weld(v2, f2, tol=1e-6 * extent)
            in2v = np.where(in2v >= 0, remap[np.maximum(in2v, 0)], -1)
            repairs.append(f"half-body completed by mirroring across x = {plane:.4g} "
                           f"({n_half} → {len(v)} vertices)")
            n_boundary, n_nonman, n_comp = edge_topology(f, len(v))
        if signed_volume(v, f) < 0:  # wound inside out: every inside test would say "outside"
            f = np.ascontiguousarray(f[:, ::-1])
            repairs.append("faces were wound inside out (negative volume): flipped")

    orient = detect_orientation(v)
    rotation = np.eye(3)
    apply = orient.sure if fix_orientation is None else bool(fix_orientation)
    if not orient.ok and apply:
        rotation = orientation_rotation(orient)
        repairs.append(f"re-oriented: {orient.message}")
    elif not orient.ok:
        orient = replace(orient, doubts=orient.doubts + (
            f"{orient.message}; the file's own frame was kept",))
    vr = v @ rotation.T
    lo, hi = vr.min(0), vr.max(0)
    centre = 0.5 * (lo + hi)
    scale = NORMALISED_EXTENT / float((hi - lo).max())
    v_norm = (vr - centre) * scale
    offset = centre @ rotation  # input = (p/scale + centre) @ R  = p/scale @ R + centre @ R
    report = MeshReport(
        n_input_vertices=len(v_in), n_input_faces=len(f_in), n_vertices=len(v), n_faces=len(f),
        n_components=n_comp, n_boundary_edges=n_boundary, n_nonmanifold_edges=n_nonman,
        n_unreferenced_dropped=n_unref, n_welded=n_welded, repairs=tuple(repairs), orientation=orient,
    )
    v_norm.flags.writeable = f.flags.writeable = False  # made here: read-only (see surface_queries)
    return Mesh(vertices=v_norm, faces=f, input_to_vertex=in2v, scale=scale, offset=offset,
                rotation=rotation, path=path, report=report)
