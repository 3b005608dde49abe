"""Mesh stage: load, validate, weld, repair and normalise a humanoid mesh.

Everything downstream works in a *normalised frame*: the mesh is translated so that its bounding-box
centre is the origin and scaled so that its largest extent is 0.9 (Pinocchio's convention, Baran &
Popović 2007), so all distances and thresholds are in the same units on every mesh. `Mesh.to_input`
maps points back to the input file's coordinates; `Mesh.input_to_vertex` maps each vertex of the
input file to its welded vertex.

Orientation convention (as in ../shared/data): +Y up, facing +Z, character's left at +X; `orientation`
detects it and `geometry` holds the surface queries and plane sections the later stages ask of a mesh.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from .orientation import Orientation, detect_orientation, orientation_rotation

# also importable from here: the orientation test from `orientation`, the surface queries and plane
# sections from `geometry`
from .geometry import (INSIDE_MARGIN, Section, SurfaceQueries, clear_surface_queries,  # noqa: F401
                       enclosing_section, plane_sections, surface_queries)
from .orientation import (HEAD_DOUBT, LYING_RATIO, MIRROR_SURE, TOE_SURE, UP_SURE, settle_head,  # noqa: F401
                          turned)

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
    orientation: Orientation | None = None

    def as_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "orientation"}
        d["repairs"] = list(self.repairs)
        if self.orientation is not None:
            d["orientation"] = self.orientation.as_dict()
        return d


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
    ignored. Reading an OBJ this way spares the command line trimesh's import."""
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
    # far cheaper than substituting them too), texture / normal indices cut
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
    import trimesh  # only for the files read_obj leaves to it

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
    and is much faster than unique over rows."""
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
    maxima (numpy sorts short rows one call at a time, slowly for a mesh's many faces or edges)."""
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


def edge_topology(faces: np.ndarray, n_vertices: int) -> tuple[int, int, int]:
    """(boundary edges, non-manifold edges, connected components) of a triangle mesh."""
    import scipy.sparse as sp  # where used: `diffrig animate` imports this module and needs no scipy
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
    v_norm.flags.writeable = f.flags.writeable = False  # made here: read-only (see geometry.surface_queries)
    return Mesh(vertices=v_norm, faces=f, input_to_vertex=in2v, scale=scale, offset=offset,
                rotation=rotation, path=path, report=report)
