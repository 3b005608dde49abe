"""Continuous refinement stage: the joints of the discrete embedding moved to the minimum of a
least-squares energy (Baran & Popović 2007, §3.4; the energy and its Levenberg–Marquardt solve are
`refine_solve`'s, in JAX), then calibrated.

This module builds the energy's arrays in numpy (`build_arrays`: `RefineParams`, `RefineData`) and
runs the solve: in a solver process where the caller passes one (the CLI's `prewarm.SolverProcess`),
else in this process (`refine_aot.solve_arrays`). It imports no JAX, so the CLI's own process can
build the arrays while its solver process holds JAX.

After the solve, `calibrate` moves the landmark joints to where rig makers put them (limb joints to
their cross-section's centroid plus learned offsets): `diff.calibration`, whose arithmetic is the
same in numpy and in JAX, so `diffrig.diff.joints` differentiates what `diffrig.rig` returns.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .diff import calibration
from .diff.calibration import HEIGHT_OFFSETS, LEVEL_CENTRED, MIDLINE, ON_CHORD, SECTION_OFFSETS
from .discretize import Discretization
from .geometry import surface_queries
from .skeleton import Skeleton, reduce
from .threads import worker

if TYPE_CHECKING:  # annotations only
    import jax


class RefineParams(NamedTuple):
    """Differentiable parameters of the energy (a pytree of arrays)."""

    template: "jax.Array"  # (n, 3) template rest positions (proportions and directions come from it)
    w_medial: "jax.Array"
    w_proportion: "jax.Array"
    w_symmetry: "jax.Array"
    w_direction: "jax.Array"
    w_anchor: "jax.Array"
    w_centre: "jax.Array"
    w_mirror: "jax.Array"
    w_length: "jax.Array"


class RefineData(NamedTuple):
    """Non-differentiated inputs: fields on the grid and the skeleton's index structure."""

    depth: "jax.Array"  # (nx, ny, nz)
    medial_dist: "jax.Array"  # (nx, ny, nz)
    origin: "jax.Array"  # (3,)
    spacing: "jax.Array"  # ()
    bones: "jax.Array"  # (b, 2) parent, child
    chain_of_bone: "jax.Array"  # (b,) index of the reduced chain holding the bone
    sym_bones: "jax.Array"  # (p, 2) mirrored bone pairs
    free: "jax.Array"  # (n,) 1 for joints that move, 0 for fixed
    free_index: "jax.Array"  # (m,) indices of the joints that move (the unknowns)
    anchor_mask: "jax.Array"  # (n,) 1 for reduced joints
    anchor: "jax.Array"  # (n, 3) the discrete embedding
    surface: "jax.Array"  # (n, k, 3) uniform surface samples near each joint
    centre_mask: "jax.Array"  # (n,) 1 for joints pulled to the centre of their cross-section
    centre_radius: "jax.Array"  # (n,) radial reach of each joint's cross-section
    first_child: "jax.Array"  # (n,) a child of each joint (itself for leaves)
    sym_joints: "jax.Array"  # (p, 2) mirrored joint pairs (left, right)
    central: "jax.Array"  # (n,) 1 for joints without a mirror partner
    dir_weight: "jax.Array"  # (b,) 1 for pose-invariant bones (torso, girdle, feet), else LIMB_DIRECTION
    bones_parent_of: "jax.Array"  # (n,) parent of each joint (-1 for the root)
    plane: "jax.Array"  # () the mesh's own sagittal plane x = plane (where the mesh is symmetric)
    use_plane: "jax.Array"  # () 1 if the mesh is mirror-symmetric (use `plane`), else 0


DEFAULT_WEIGHTS = dict(w_medial=300.0, w_proportion=100.0, w_symmetry=0.5, w_direction=1.0,
                       w_anchor=1.0, w_centre=1.0, w_mirror=1.0, w_length=100.0)
SECTIONLESS_ANCHOR = 0.1  # anchor weight of joints without a cross-section term
LIMB_DIRECTION = 0.02  # direction weight of limb bones relative to torso bones
NEIGHBOURS = 384  # surface samples per joint for the cross-section term
FIELD_SIDE = 136  # grid resolution 128 + margins (discretize.depth_grid)


@dataclass(frozen=True)
class Refinement:
    positions: np.ndarray
    energy_before: float
    energy_after: float
    steps: int
    success: bool


def _f32(a) -> np.ndarray:
    return np.asarray(a, np.float32)


def _i32(a) -> np.ndarray:
    return np.asarray(a, np.int32)


def padded(data: RefineData) -> RefineData:
    """`data` with its fields padded to a cube of side FIELD_SIDE (or more), outside the mesh, so
    that one compiled solver serves every mesh."""
    side = max(FIELD_SIDE, *data.depth.shape)
    if data.depth.shape == (side,) * 3:
        return data

    def cube(field, fill):  # np.full and one copy, cheaper than np.pad
        out = np.full((side,) * 3, fill, field.dtype)
        out[tuple(slice(0, n) for n in field.shape)] = field
        return out

    return data._replace(depth=cube(data.depth, -1.0), medial_dist=cube(data.medial_dist, 1.0))


def _skeleton_arrays(sk: Skeleton) -> dict:
    """The RefineData fields that depend on the skeleton alone (its index structure and roles)."""
    red = reduce(sk)
    bones = sk.bones
    chain_of = np.zeros(len(sk), int)
    for c, chain in enumerate(red.chains):
        for j in chain[1:]:
            chain_of[j] = c
    bone_index = {int(ch): i for i, (_, ch) in enumerate(bones)}
    sym = [(bone_index[a], bone_index[b]) for a, b in sk.symmetric if a in bone_index and b in bone_index]
    kids = sk.children
    free = np.array([1.0 if kids[j] else 0.0 for j in range(len(sk))])
    anchor_mask = np.zeros(len(sk))
    anchor_mask[list(red.joints)] = 1.0
    anchor_mask *= free
    first_child = np.array([kids[j][0] if kids[j] else j for j in range(len(sk))])
    dir_weight, no_section = _bone_roles(sk, red, bones)
    # chain-interior joints (one parent, one child) are centred in their cross-section, except the
    # joints that are not at a limb's cross-section centre (see _bone_roles)
    centre_mask = np.array([1.0 if (sk.parents[j] >= 0 and len(kids[j]) == 1
                                    and j not in no_section) else 0.0
                            for j in range(len(sk))])
    # the joints without a section term are held (weakly) by their discrete position too, so that
    # the energy has no flat directions (a well-posed solve and implicit gradient)
    anchor_mask = np.maximum(anchor_mask, SECTIONLESS_ANCHOR * free * (1.0 - centre_mask))
    return dict(
        bones=_i32(bones), chain_of_bone=_i32(chain_of[bones[:, 1]]),
        sym_bones=_i32(np.array(sym, int).reshape(-1, 2)), free=_f32(free),
        free_index=_i32(np.flatnonzero(free)), anchor_mask=_f32(anchor_mask),
        centre_mask=_f32(centre_mask), sym_joints=_i32(np.array(sk.symmetric, int).reshape(-1, 2)),
        central=_f32(sk.mirror_of() == np.arange(len(sk))), first_child=_i32(first_child),
        dir_weight=_f32(dir_weight), bones_parent_of=_i32(np.array(sk.parents)))


def build_arrays(disc: Discretization, sk: Skeleton, initial: np.ndarray, vertices: np.ndarray,
                 faces: np.ndarray):
    """`build`'s (RefineParams, RefineData) as numpy arrays (float32 / int32), without importing JAX,
    and with the fields on the grid's own shape (`padded` makes them a cube)."""
    import scipy.ndimage as ndi  # here: the solver process imports this module and needs no scipy

    g = disc.grid
    medial_mask = np.zeros(g.depth.shape, bool)
    idx = np.round((disc.medial - g.origin) / g.spacing).astype(int)
    medial_mask[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    medial_job = worker().submit(ndi.distance_transform_edt, ~medial_mask)  # meanwhile, the rest
    near = surface_neighbourhoods(vertices, faces, initial)
    radius = np.maximum(disc.grid.depth_at(initial), 0.01) * 1.5
    plane, use_plane = sagittal_plane(vertices, faces)
    medial_dist = medial_job.result() * g.spacing
    data = RefineData(
        depth=_f32(g.depth), medial_dist=_f32(medial_dist), origin=_f32(g.origin), spacing=_f32(g.spacing),
        anchor=_f32(initial), surface=_f32(near), centre_radius=_f32(radius),
        plane=_f32(plane), use_plane=_f32(use_plane), **_skeleton_arrays(sk))
    return default_params(sk), data


def arg_spec(sk: Skeleton, field_side: int = FIELD_SIDE) -> list:
    """[(shape, dtype string)] of the leaves of `build`'s (params, data) (the fields padded to the
    cube) and of y0 for this skeleton at the default grid resolution, known before any mesh is read:
    a solve compiled for them in advance serves the rig (`refine_aot.prepare_solve`)."""
    n = len(sk)
    shaped = lambda *shape: np.broadcast_to(np.float32(0), shape)
    data = RefineData(
        depth=shaped(field_side, field_side, field_side), medial_dist=shaped(field_side, field_side, field_side),
        origin=shaped(3), spacing=shaped(), anchor=shaped(n, 3), surface=shaped(n, NEIGHBOURS, 3),
        centre_radius=shaped(n), plane=shaped(), use_plane=shaped(), **_skeleton_arrays(sk))
    return [(a.shape, a.dtype.str) for a in (*default_params(sk), *data, shaped(n, 3))]


SYMMETRY_TOLERANCE = 0.004  # mean mirror distance (normalised units) below which a mesh is symmetric


def sagittal_plane(vertices, faces) -> tuple[float, float]:
    """(x of the mesh's mirror plane, 1.0) if the mesh is mirror-symmetric across a plane x = c, else
    (0.0, 0.0). c is the x of the surface's area centroid; symmetric: the vertices mirrored across it
    lie within SYMMETRY_TOLERANCE (mean) of the surface."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    x = v[:, 0]
    c = float(((x[f[:, 0]] + x[f[:, 1]] + x[f[:, 2]]) / 3 * area).sum() / max(area.sum(), 1e-30))
    sample = v[:: max(1, len(v) // 4000)].copy()
    sample[:, 0] = 2 * c - sample[:, 0]
    d2, _, _ = surface_queries(v, f).squared_distance(sample)
    return (c, 1.0) if float(np.sqrt(d2).mean()) < SYMMETRY_TOLERANCE else (0.0, 0.0)


def _bone_roles(sk: Skeleton, red, bones: np.ndarray):
    """Which bones keep the template's direction whatever the pose.

    Pose-invariant: bones of the central chains (spine, neck: chains without a mirror), the first bone
    of every chain (the girdle: hips → hip joint, chest → clavicle) and bones the template holds
    within 45° of horizontal (clavicle → shoulder, the feet). Limb bones (arms, legs) follow the pose.

    Also returns the joints that are not centred in a cross-section: the first joint of a side chain
    (hip, clavicle: inside the torso) and both ends of a flat side-chain bone, where a limb turns
    rather than runs (shoulder = humerus head, ankle, toe): there the section's centre is biased.
    """
    mirror = sk.mirror_of()
    w = np.full(len(bones), LIMB_DIRECTION)
    no_section = set()
    child_bone = {int(c): i for i, (_, c) in enumerate(bones)}
    for chain in red.chains[1:]:
        central = mirror[chain[-1]] == chain[-1]
        for pos, j in enumerate(chain[1:]):
            i = child_bone[j]
            v = sk.positions[j] - sk.positions[sk.parents[j]]
            flat = abs(v[1]) < 0.7 * np.linalg.norm(v)
            if central or pos == 0 or flat:
                w[i] = 1.0
            if not central and flat:
                no_section.update((j, sk.parents[j]))
        if not central and len(chain) > 2:
            no_section.add(chain[1])
    return w, no_section


def surface_neighbourhoods(vertices, faces, joints, n_samples: int = 40000, k: int = NEIGHBOURS,
                           seed: int = 0) -> np.ndarray:
    """(n_joints, k, 3): the k nearest of n_samples area-uniform surface samples to each joint,
    nearest first (found by brute force: a few dozen joints, cheaper than building a KD-tree)."""
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = rng.choice(len(faces), size=n_samples, p=area / area.sum())
    u, v = rng.random(n_samples), rng.random(n_samples)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[f]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    j = np.asarray(joints, np.float64)
    d2 = (j * j).sum(1)[:, None] - 2.0 * (j @ pts.T) + (pts * pts).sum(1)[None]
    idx = np.argpartition(d2, k - 1, axis=1)[:, :k]
    idx = np.take_along_axis(idx, np.argsort(np.take_along_axis(d2, idx, 1), axis=1), 1)
    return pts[idx]


def default_params(sk: Skeleton, **weights) -> RefineParams:
    """The energy's parameters: the template's rest positions and the term weights (numpy float32)."""
    w = {**DEFAULT_WEIGHTS, **weights}
    return RefineParams(template=_f32(sk.positions), **{k: _f32(v) for k, v in w.items()})


def calibrate(positions: np.ndarray, sk: Skeleton, vertices: np.ndarray, faces: np.ndarray,
              depth_at, sections: dict = SECTION_OFFSETS, heights: dict = HEIGHT_OFFSETS,
              level: tuple = LEVEL_CENTRED, midline: tuple = MIDLINE, chords: dict = ON_CHORD) -> np.ndarray:
    """The refined joints moved to where rig makers put landmark joints (`diff.calibration.plan`'s
    moves), in numpy: the same arithmetic as the differentiable layer's (`diffrig.diff.joints`)."""
    return calibration.planned(positions, sk, vertices, faces, depth_at, sections, heights, level, midline,
                               chords)[1]


def refine(disc: Discretization, sk: Skeleton, initial: np.ndarray, vertices: np.ndarray,
           faces: np.ndarray, params: RefineParams | None = None, max_steps: int = 100,
           solver=None) -> Refinement:
    """Refine the discrete embedding's joint positions (normalised frame).

    solver: optional callable with `refine_aot.solve_arrays`' arguments and outputs that solves
    elsewhere (the CLI's `prewarm.SolverProcess`, which has JAX loaded by then), returning None
    where it failed; it gets `build_arrays`' numpy arrays. Default (and fallback):
    `refine_aot.solve_arrays` in this process."""
    return start(disc, sk, initial, vertices, faces, params, max_steps, solver).result()


def start(disc: Discretization, sk: Skeleton, initial: np.ndarray, vertices: np.ndarray,
          faces: np.ndarray, params: RefineParams | None = None, max_steps: int = 100,
          solver=None):
    """`refine` as a `concurrent.futures.Future` of its `Refinement`: the arrays are built in this
    thread, the solve runs in the stages' worker thread (`threads.worker`). Both JAX's solve and
    the solver process wait without the GIL, so the caller can do other numpy work meanwhile
    (`pipeline.rig` prepares bone heat)."""
    p0, data = build_arrays(disc, sk, initial, vertices, faces)
    params = p0 if params is None else params
    y0 = _f32(initial)

    def run() -> Refinement:
        out = solver(params, data, y0, max_steps) if solver is not None else None
        if out is None:
            from . import refine_aot  # JAX, only where this process solves (not in the CLI's)

            out = refine_aot.solve_arrays(params, data, y0, max_steps)
        x, steps, ok, e0, e1 = out
        return Refinement(positions=np.asarray(x, np.float64), energy_before=float(e0),
                          energy_after=float(e1), steps=int(steps), success=bool(ok))

    return worker().submit(run)


# the differentiable solve's names, also reachable from here (`refine.solve`, `refine.residuals`)
# without this module importing JAX
_SOLVE_NAMES = ("build", "solve", "residuals", "energy")


def __getattr__(name: str):
    if name in _SOLVE_NAMES:
        return getattr(importlib.import_module(".refine_solve", __package__), name)
    raise AttributeError(f"module '{__name__}' has no attribute '{name}'")
