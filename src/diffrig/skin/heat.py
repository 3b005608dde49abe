"""Bone heat skin weights (Baran & Popović 2007, §4), as Pinocchio computes them, made robust.

Each joint's weight w_j is the steady state of heat diffusion over the surface, where every vertex is
heated by its nearest *visible* bone:  (-L + M H) w_j = M H p_j, with L the cotangent Laplacian, M the
lumped mass, H_ii = Σ c / d_ib² over the nearest bones b of vertex i (bones within 1.0001× the nearest
share) that are visible from it, and p_ij the share of H_ii that belongs to joint j. A vertex whose
nearest bone is hidden gets no heat and takes its weights from diffusion alone (Pinocchio's rule,
closer to artists' weights than heating it from farther visible bones). One sparse LU
factorisation (`factorise`) is reused for every joint; the weights are clipped to [0, 1], values
≤ 1e-8 dropped and rows normalised.

Visibility: the segment from a vertex to its closest point on the bone must stay inside the mesh
(the sampled depth field ≥ -tolerance), and the bone must lie behind the surface as seen along the
vertex normal. Where Blender's version fails ("Bone Heat Weighting: failed to find solution") —
a component that no bone can see, a vertex seeing none — this one falls back per component to the
nearest bone and reports it in the diagnostics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .bones import Bones, point_segment_distance
from .laplacian import components, cotangent_laplacian, mass_matrix

SHARE = 1.0001  # bones within this factor of the nearest visible one share a vertex (Pinocchio)


def vertex_normals(vertices, faces) -> np.ndarray:
    """Area-weighted unit vertex normals."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def visibility(vertices, normals, closest, depth_at, tolerance: float, *, samples: int = 12,
               facing: float = 0.0) -> np.ndarray:
    """(n,) whether the segment vertices[i] → closest[i] stays inside and faces the normal.

    depth_at: callable giving the depth (> 0 inside) at points (..., 3); tolerance: how far outside
    a sample may read (the field is coarse next to the surface, where every segment starts)."""
    v = np.asarray(vertices)
    dv = closest - v
    length = np.linalg.norm(dv, axis=-1)
    face = np.einsum("nk,nk->n", -np.asarray(normals), dv) >= facing * length
    t = np.linspace(0.0, 1.0, samples + 1)[1:]
    pts = v[:, None, :] + t[None, :, None] * dv[:, None, :]
    inside = (depth_at(pts) >= -tolerance).all(axis=-1)
    return inside & face


@dataclass(frozen=True)
class HeatOperators:
    """What bone heat needs of a mesh whatever the skeleton (computed ahead by `heat_operators`,
    e.g. while the refinement solves): the cotangent Laplacian and the lumped mass (n,) of the faces
    with an area (`solid_faces`), unit vertex normals (n, 3), each vertex's connected component (n,)
    through those faces, and how many faces were left out as degenerate."""

    laplacian: sp.csr_matrix
    mass: np.ndarray
    normals: np.ndarray
    components: np.ndarray
    degenerate_faces: int = 0


DEGENERATE = 1e-8  # a face whose twice-area is below this × its longest edge² is a needle or a cap


def solid_faces(vertices, faces, tolerance: float = DEGENERATE) -> np.ndarray:
    """(m,) bool: faces with a usable area. Zero-area faces make cotangents of ±1/ε that swamp the
    Laplacian's other entries, so they are left out of it (and of the mass) instead."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    longest = np.max([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)], axis=0)
    return np.linalg.norm(np.cross(b - a, c - a), axis=1) > tolerance * longest


def heat_operators(vertices, faces) -> HeatOperators:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    good = f[solid_faces(v, f)]
    return HeatOperators(cotangent_laplacian(v, good), mass_matrix(v, good).diagonal(), vertex_normals(v, f),
                         components(good, len(v)), int(len(f) - len(good)))


def visible_bones(v: np.ndarray, ops: HeatOperators, bones: Bones, depth_at, tolerance: float,
                  candidates: int = 8, facing: float = 0.0):
    """Which bones each vertex takes heat from: its `candidates` nearest bones by distance (order,
    (n, k); distances d_k), those within SHARE of the nearest (tied), and of those the ones it sees
    (share; Pinocchio tests only the nearest and tied). A component that sees no bone takes its tied
    ones; their indices are the last value returned."""
    extent = float(np.ptp(v, axis=0).max())
    dist, t = point_segment_distance(v, bones.start, bones.end)
    dist = np.maximum(dist, 1e-5 * extent)
    k = min(candidates, len(bones))
    order = np.argsort(dist, axis=1)[:, :k]
    d_k = np.take_along_axis(dist, order, 1)
    tied = d_k <= SHARE * d_k[:, :1]
    rows, cols_k = np.nonzero(tied)
    b = order[rows, cols_k]
    closest = bones.start[b] + t[rows, b][:, None] * (bones.end - bones.start)[b]
    share = np.zeros_like(tied)
    share[rows, cols_k] = visibility(v[rows], ops.normals[rows], closest, depth_at, tolerance, facing=facing)
    seen = share.any(axis=1)
    fallback = []
    for c in np.unique(ops.components):
        members = ops.components == c
        if not seen[members].any():
            share[members] = tied[members]
            fallback.append(int(c))
    return order, d_k, tied, share, fallback


def bone_heat(vertices, faces, bones: Bones, n_joints: int, depth_at, tolerance: float, *,
              heat: float = 3.0, candidates: int = 8, facing: float = 0.0,
              operators: HeatOperators | None = None):
    """Bone-heat weights (n_vertices, n_joints) float32 and a diagnostics dict.

    depth_at / tolerance: the inside test for visibility (see `visibility`); heat: c. Pinocchio's
    c = 1 is c = 3 here: its Laplacian sums full cotangents and scales heat by twice the one-ring
    area, (−2L + 6MH) = 2(−L + 3MH). operators: this mesh's `heat_operators`, if already at hand.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v)
    ops = heat_operators(v, f) if operators is None else operators
    order, d_k, tied, share, fallback = visible_bones(v, ops, bones, depth_at, tolerance, candidates,
                                                     facing=facing)
    diag: dict = {"method": "heat", "fallback_components": fallback, "degenerate_faces": ops.degenerate_faces}
    comp = ops.components
    diag["vertices_without_visible_bone"] = int((~share.any(axis=1)).sum())
    diag["components"] = int(comp.max() + 1)
    M = ops.mass
    isolated = M <= 0  # no face with an area: nothing diffuses there, it takes its nearest bones
    diag["isolated_vertices"] = int(isolated.sum())

    h_ib = np.where(share, heat / d_k**2, 0.0)  # (n, k) heat each vertex gets from each candidate
    owner = bones.owner[order]
    # Σ of each vertex's heat per owning joint (bincount sums in the same order as np.add.at)
    rhs = np.bincount((np.arange(n)[:, None] * n_joints + owner).ravel(), h_ib.ravel(),
                      minlength=n * n_joints).reshape(n, n_joints)
    H = h_ib.sum(axis=1)
    nearest = nearest_bone_weights(tied, d_k, owner, heat, n_joints)
    # an isolated vertex's row is the identity, its right-hand side its nearest bones' shares
    diagonal = np.where(isolated, 1.0, M * H)
    B = np.where(isolated[:, None], nearest, M[:, None] * rhs)
    A = (-ops.laplacian + sp.diags(diagonal)).tocsc()
    cols = np.flatnonzero(B.any(axis=0))
    w = np.zeros((n, n_joints))
    w[:, cols], diag["regularised"] = solve(A, np.ascontiguousarray(B[:, cols]))
    w = normalise(w)
    lost = ~(w.sum(axis=1) > 0.5)  # rows the solve left empty or not finite
    w[lost] = nearest[lost]
    diag["nearest_bone_vertices"] = int(lost.sum())
    return w, diag


def nearest_bone_weights(tied, d_k, owner, heat: float, n_joints: int) -> np.ndarray:
    """(n, n_joints) float32: each vertex's heat shares of its nearest (tied) bones, the weights a
    vertex takes where diffusion cannot reach it."""
    n = len(tied)
    h = np.where(tied, heat / d_k**2, 0.0)
    out = np.bincount((np.arange(n)[:, None] * n_joints + owner).ravel(), h.ravel(),
                      minlength=n * n_joints).reshape(n, n_joints)
    return (out / np.maximum(out.sum(axis=1, keepdims=True), 1e-300)).astype(np.float32)


def solve(A, B, shift: float = 1e-9):
    """A⁻¹ B by one factorisation and whether it had to be regularised: a factor that is exactly
    singular (a block no heat reaches, round-off in a badly graded block) is retried on A + δI, δ a
    `shift` of A's largest diagonal entry, which leaves a well-posed system's solution unchanged to
    that order."""
    try:
        return factorise(A).solve(B), False
    except RuntimeError:
        delta = shift * float(np.abs(A.diagonal()).max() or 1.0)
        return factorise((A + delta * sp.identity(A.shape[0], format="csc")).tocsc()).solve(B), True


def factorise(A):
    """Sparse LU of the heat system (−L + MH), symmetric positive definite where every component
    is heated: ordered on A + Aᵀ, preferring diagonal pivots (SuperLU's symmetric mode, faster than
    its default column ordering for the same solution; SuperLU still exchanges rows where a
    diagonal pivot is zero), one column per panel (a surface Laplacian's supernodes are narrow, so
    SuperLU's wider default panels only cost time)."""
    return splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                options={"SymmetricMode": True, "PanelSize": 1})


def normalise(w) -> np.ndarray:
    """Clip to [0, 1], drop values ≤ 1e-8, rows to sum 1 (a row of zeros stays zero)."""
    w = np.clip(np.asarray(w, dtype=np.float64), 0.0, 1.0)
    w[w <= 1e-8] = 0.0
    s = w.sum(axis=1, keepdims=True)
    return (w / np.where(s > 0, s, 1.0)).astype(np.float32)
