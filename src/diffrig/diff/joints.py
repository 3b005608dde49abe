"""(a) Joint positions from the template's parameters and the mesh's fields, as `diffrig.rig` returns
them: the refinement's least-squares solve (optimistix, implicit adjoint) followed by the landmark
calibration (`calibration.apply` in JAX).

    params, data = joints.fields(problem)              # RefineParams, RefineData (JAX arrays)
    cal = joints.calibration(params, data, problem)    # the calibration's discrete plan, at the solve
    x = joints.joints(params, data, cal)               # (n, 3), differentiable w.r.t. params

`joints` is a pure function of JAX pytrees (jit, grad, vmap over params). The plan holds what is
piecewise constant (which mesh edges each section crosses, how far a move is shortened); it is
found at the refined joints, so the gradient is that of `rig()`'s joints wherever a small change of
the parameters keeps the plan, as it is for the medial field's trilinear cells.
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import pipeline, refine
from . import calibration as cal_mod


def _register():
    """Calibration as a pytree: the section edges' corners are leaves, the moves' structure static."""
    def flatten(cal):
        leaves = tuple(m.ends for m in cal.moves if m.ends is not None)
        shells = tuple(m if m.ends is None else _shell(m) for m in cal.moves)
        return leaves, (shells, cal.height, cal.hips)

    def unflatten(aux, leaves):
        shells, height, hips = aux
        it = iter(leaves)
        moves = tuple(_fill(m, next(it)) if m.ends == "leaf" else m for m in shells)
        return cal_mod.Calibration(moves, height, hips)

    try:
        jax.tree_util.register_pytree_node(cal_mod.Calibration, flatten, unflatten)
    except ValueError:  # already registered (a module reload)
        pass


def _shell(m):
    return replace(m, ends="leaf")


def _fill(m, ends):
    return replace(m, ends=ends)


_register()


class Problem(NamedTuple):
    """What the fields are made of: the discretization, the embedded skeleton (the template the
    embedding used), its discrete joints and the welded mesh (normalised frame; `mesh` maps it
    back to the file's coordinates)."""

    disc: object
    skeleton: object
    initial: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    mesh: object = None


def problem(mesh, template=None) -> Problem:
    """The stages before the refinement on `mesh` (a path or a `diffrig.Mesh`), as `diffrig.rig` runs
    them by default (its levelling, orientation and second tries included)."""
    m, d, e, posed = pipeline.embedded(mesh, template)
    return Problem(d, posed, np.asarray(e.positions, np.float64), m.vertices, m.faces, m)


def fields(p: Problem, dtype=np.float32):
    """(RefineParams with the default weights, RefineData) of the problem, as JAX arrays of `dtype`
    (float64 for gradient checks; integer fields stay int32)."""
    params, data = refine.build(p.disc, p.skeleton, p.initial, p.vertices, p.faces)
    cast = lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a
    return jax.tree_util.tree_map(cast, params), jax.tree_util.tree_map(cast, data)


def refined(params, data, *, max_steps: int = 100, rtol: float = 1e-4, atol: float = 1e-5):
    """The refinement's joints (n, 3) from the discrete embedding (`data.anchor`), before the
    calibration (optimistix Levenberg–Marquardt with its implicit adjoint)."""
    x, _, _ = refine.solve(params, data, data.anchor, max_steps=max_steps, rtol=rtol, atol=atol)
    return x


def calibration(params, data, p: Problem, **solve) -> cal_mod.Calibration:
    """The calibration's plan at the refined joints of (params, data) (numpy, not differentiated);
    its edge corners in the fields' float dtype."""
    x = np.asarray(refined(params, data, **solve), np.float64)
    cal = cal_mod.plan(x, p.skeleton, p.vertices, p.faces, p.disc.grid.depth_at)
    dtype = np.asarray(data.anchor).dtype
    return jax.tree_util.tree_map(lambda a: np.asarray(a, dtype), cal)


def calibrated(x, cal: cal_mod.Calibration):
    """The calibration (`calibration.apply`) of refined joints x (n, 3) in JAX."""
    return cal_mod.apply(x, cal, jnp)


def joints(params, data, cal: cal_mod.Calibration, **solve):
    """The joints (n, 3) that `diffrig.rig` returns (normalised frame), from the template parameters
    `params` and the mesh's fields `data`: the refinement's solve, then the calibration `cal`."""
    return calibrated(refined(params, data, **solve), cal)
