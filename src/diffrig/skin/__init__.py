"""Skin stage: skin weights for any joint tree inside a mesh.

Methods: `nearest` (the seed app's rigid nearest-joint binding, kept as a reference), `heat` (bone
heat, Baran & Popović 2007, on the segments of `bones.py`), `learned` (bone heat with skin conventions
learned across artists by the joints' anatomical roles, `conventions.py`; or, where a shipped prior
names every joint, that artist's own, `prior.py`) and `fitted` (`learned` refined by a JAX objective
over sampled poses, `fit.py`). `DEFAULT` is the one that measures best on the validation sources
(benchmarks/bench_skin.py); 'auto' means it everywhere (`skin`, `pipeline.rig`, `diffrig rig/skin`).
All return `Weights` on the welded mesh's vertices; `Weights.for_input` maps them to the input
file's vertex order and `Weights.top` gives glTF's ≤ 4 influences.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..discretize import depth_grid
from .bones import Bones, skin_bones
from .conventions import load_conventions, roles_of
from .heat import bone_heat, normalise
from .nearest import nearest_joint
from .prior import resolve

METHODS = ("nearest", "heat", "learned", "fitted")
DEFAULT = "learned"  # what 'auto' means: the best on the validation sources (benchmarks/results/skin.md)
VISIBILITY_RESOLUTION = 64  # grid of the depth field used for the visibility test


@dataclass(frozen=True)
class Weights:
    """matrix: (n_vertices, n_joints) float32, rows on the simplex (welded-mesh vertex order);
    names: joint names (columns); method: how they were made; diagnostics: what the method found."""

    matrix: np.ndarray
    names: tuple[str, ...]
    method: str
    diagnostics: dict = field(default_factory=dict)

    def for_input(self, mesh) -> np.ndarray:
        """(n_input_vertices, n_joints): each input vertex takes its welded vertex's row (zeros if
        the input vertex is unreferenced)."""
        idx = np.asarray(mesh.input_to_vertex)
        out = np.zeros((len(idx), self.matrix.shape[1]), np.float32)
        out[idx >= 0] = self.matrix[idx[idx >= 0]]
        return out

    def top(self, k: int = 4, matrix=None) -> tuple[np.ndarray, np.ndarray]:
        """The k largest influences per row: joint indices (n, k) and weights (n, k) summing to 1.

        Truncation is continuous: the (k+1)-th largest weight is subtracted from the k kept ones
        before normalising, so a joint's weight reaches 0 exactly where it leaves a vertex's top k
        and neighbouring vertices do not tear apart (cutting the tail off instead would stretch the
        edges where a joint leaves the top k). A row whose kept
        weights would all vanish (ties) keeps its plain top k. A skeleton of fewer than k joints is
        padded with (joint 0, weight 0) slots."""
        w = np.asarray(self.matrix if matrix is None else matrix, dtype=np.float64)
        if w.shape[1] < k:
            w = np.concatenate([w, np.zeros((len(w), k - w.shape[1]))], axis=1)
        idx = np.argsort(-w, axis=1, kind="stable")[:, :k]
        val = np.take_along_axis(w, idx, 1)
        if w.shape[1] > k:
            nxt = np.take_along_axis(w, np.argsort(-w, axis=1, kind="stable")[:, k:k + 1], 1)
            cut = np.maximum(val - nxt, 0.0)
            val = np.where(cut.sum(axis=1, keepdims=True) > 0, cut, val)
        s = val.sum(axis=1, keepdims=True)
        val = np.where(s > 0, val / np.where(s > 0, s, 1.0), 0.0)
        idx = np.where(val > 0, idx, 0)
        return idx.astype(np.int64), val.astype(np.float32)


def visibility_field(vertices, faces, resolution: int = VISIBILITY_RESOLUTION, grid=None):
    """(depth_at, tolerance) for the heat visibility test: from `grid` (a `discretize.Grid` of this
    mesh, e.g. the rig's own) if given, else from a coarse depth grid made here."""
    if grid is None:
        grid, _, _ = depth_grid(np.asarray(vertices), np.asarray(faces), resolution=resolution)
    return grid.depth_at, 0.5 * grid.spacing


def skin(mesh, skeleton, method: str = "auto", *, positions=None, heat: float = 3.0,
         fit_options: dict | None = None, grid=None, prior="auto", operators=None) -> Weights:
    """Skin weights for `skeleton` inside `mesh` (a `diffrig.Mesh`).

    skeleton: any `Skeleton`; its positions are in the mesh's INPUT coordinates unless `positions`
    (normalised frame) is given. method: one of `METHODS`, or 'auto' (`DEFAULT`). grid: a depth
    grid of the mesh already at hand (normalised frame; `rig` passes its discretization's) for the
    visibility test, saving the coarse one otherwise made for it. prior ('learned', 'fitted'): the
    conventions applied to bone heat: 'auto' (a shipped name prior naming every joint, else the
    shipped role conventions), 'roles' (the role conventions), a `prior.SkinPrior`, a name prior's
    name or JSON path, or None (none: plain heat). operators: the mesh's `heat.heat_operators`, if
    already at hand (`rig` makes them while the refinement solves).
    """
    if method not in METHODS + ("auto",):
        raise ValueError(f"unknown skinning method '{method}' (expected one of {', '.join(METHODS)} or auto)")
    method = DEFAULT if method == "auto" else method
    p = mesh.from_input(skeleton.positions) if positions is None else np.asarray(positions, float)
    v, f = mesh.vertices, mesh.faces
    if method == "nearest":
        return Weights(nearest_joint(v, p), skeleton.names, "nearest", {"method": "nearest"})
    bones = skin_bones(skeleton.parents, p, v, f, skeleton.names)
    depth_at, tol = visibility_field(v, f, grid=grid)
    w, diag = bone_heat(v, f, bones, len(skeleton), depth_at, tol, heat=heat, operators=operators)
    diag["leaf_extensions"] = [skeleton.names[j] for j in bones.owner[bones.extension]]
    if method == "heat":
        return Weights(w, skeleton.names, "heat", diag)
    start, conv = conventions_for(w, skeleton, p, prior)
    if method == "learned":
        return Weights(start, skeleton.names, "learned", {**diag, "method": "learned", "conventions": conv})
    from .fit import FitOptions, fit_weights  # JAX: imported only for 'fitted'

    wf, fdiag = fit_weights(v, f, skeleton.parents, p, start, bones, FitOptions(**(fit_options or {})))
    return Weights(wf, skeleton.names, "fitted", {**diag, "method": "fitted", "conventions": conv, "fit": fdiag})


def conventions_for(heat_w, skeleton, positions, prior="auto"):
    """(bone-heat weights with the conventions `prior` names applied, what was applied and why);
    see `skin`'s prior."""
    if prior is None or prior == "none":
        return heat_w, {"name": None, "why": "no conventions asked for"}
    if prior != "roles":
        chosen, why = resolve(prior, skeleton.names)
        if chosen is not None:
            return chosen.apply(heat_w, skeleton.names), {"name": chosen.name, "why": why}
    roles = roles_of(skeleton, positions)
    return load_conventions().apply(heat_w, roles), {"name": "roles", "why": "learned across artists, by role",
                                                     "roles": list(roles)}


__all__ = ["Weights", "Bones", "METHODS", "DEFAULT", "skin", "conventions_for", "skin_bones", "bone_heat", "nearest_joint", "normalise"]
