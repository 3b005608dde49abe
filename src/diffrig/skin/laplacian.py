"""Cotangent Laplacian and lumped mass matrix of a triangle mesh.

The discrete Laplace-Beltrami operator of Pinkall & Polthier (1993) / Meyer et al. (2003):
L[i, j] = ½ (cot α_ij + cot β_ij) for an edge (i, j) with opposite angles α, β, and L[i, i] = -Σ_j L[i, j],
so L is symmetric, its rows sum to zero and -L is positive semi-definite. The mass matrix is the
barycentric lumped one, M[i, i] = ⅓ of the area of the triangles around i. Cotangents are computed as
dot / (|cross| + ε), as Pinocchio does, so degenerate triangles give large but finite weights.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csg


def _corner_cotangents(v: np.ndarray, f: np.ndarray, eps: float) -> np.ndarray:
    """(m, 3) cotangent of the angle at each corner of each face."""
    cots = np.empty(f.shape, dtype=np.float64)
    for k in range(3):
        a = v[f[:, (k + 1) % 3]] - v[f[:, k]]
        b = v[f[:, (k + 2) % 3]] - v[f[:, k]]
        cots[:, k] = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(np.cross(a, b), axis=1) + eps)
    return cots


def cotangent_laplacian(vertices, faces, eps: float = 1e-12) -> sp.csr_matrix:
    """(n, n) symmetric cotangent Laplacian, rows summing to 0, negative semi-definite."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v)
    cots = _corner_cotangents(v, f, eps)
    # the corner k faces the edge (k+1, k+2)
    i = np.concatenate([f[:, (k + 1) % 3] for k in range(3)])
    j = np.concatenate([f[:, (k + 2) % 3] for k in range(3)])
    w = 0.5 * np.concatenate([cots[:, k] for k in range(3)])
    off = sp.coo_matrix((w, (i, j)), shape=(n, n))
    off = (off + off.T).tocsr()
    diag = sp.diags(-np.asarray(off.sum(axis=1)).ravel())
    return (off + diag).tocsr()


def mass_matrix(vertices, faces) -> sp.dia_matrix:
    """(n, n) diagonal barycentric mass: a third of the area of the faces around each vertex."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    m = np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(v))
    return sp.diags(m)


def components(faces, n_vertices: int) -> np.ndarray:
    """Connected-component label of each vertex (through faces)."""
    f = np.asarray(faces, dtype=np.int64)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    g = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n_vertices, n_vertices))
    return csg.connected_components(g, directed=False)[1]
