"""Continuous refinement stage: a jitted JAX least-squares energy over joint positions, solved with
optimistix (Levenberg–Marquardt).

Baran & Popović 2007, §3.4, re-written as residuals `residuals(y, args)`; the energy is half their
squared norm (`energy(y, args)`). Summed over bones (10 samples each) and joints:

- medial: distance of the bone samples to the medial surface (a distance field on the grid, read by
  trilinear interpolation), plus a stiff penalty on samples that leave the mesh;
- proportions: within each chain of the reduced skeleton, each bone's share of the chain's length is
  the template's share (scale-free, so any body size works);
- symmetry: mirrored bones have equal lengths (Pinocchio's symmetric-pair term, as a log ratio);
- direction: the unit bone minus the unit template bone, strong for pose-invariant bones (spine,
  girdle, feet), weak for limbs (the pose may differ);
- anchor: the reduced joints stay near the discrete embedding;
- centring: each chain joint sits at the centre of the mesh's cross-section through it, perpendicular
  to the chain (a soft slab of surface samples);
- mirror: mirrored joints are reflections of each other across the sagittal plane and central joints
  lie on it (rest poses are symmetric; set w_mirror = 0 for an asymmetric pose).

After the solve, `calibrate` moves the landmark joints to where rig makers put them (limb joints to
their cross-section's centroid plus learned offsets): `diff.calibration`, whose arithmetic is the
same in numpy and in JAX, so `diffrig.diff.joints` differentiates what `diffrig.rig` returns.

Leaf joints (tips on the surface) are held fixed; the unknowns `y` are the other joints. Because the
solve uses optimistix's implicit adjoint, `jax.grad` of anything computed from the refined joints with
respect to `RefineParams` (template positions, term weights) is the implicit-function-theorem
gradient. The medial field is only piecewise smooth (trilinear), so that gradient is exact for the
smooth terms and approximate across the field's cell faces.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .discretize import Discretization
from .skeleton import Skeleton, reduce

if TYPE_CHECKING:  # annotations only: jax is imported lazily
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
                       w_anchor=1.0, w_centre=1.0, w_mirror=1.0)
SLAB = 0.012  # half-thickness of the cross-section slab (normalised units)
N_SAMPLES = 10
SECTIONLESS_ANCHOR = 0.1  # anchor weight of joints without a cross-section term
LIMB_DIRECTION = 0.02  # direction weight of limb bones relative to torso bones
NEIGHBOURS = 384  # surface samples per joint for the cross-section term
FIELD_SIDE = 136  # grid resolution 128 + margins (discretize.depth_grid)


def _trilinear(field, origin, spacing, pts):
    import jax.numpy as jnp
    from jax.scipy.ndimage import map_coordinates

    g = (pts - origin) / spacing
    shape = jnp.array(field.shape, dtype=g.dtype)
    g = jnp.clip(g, 0.0, shape - 1.0)
    return map_coordinates(field, [g[..., 0], g[..., 1], g[..., 2]], order=1, mode="nearest")


def residuals(y, args):
    """Residual vector of the refinement; the energy is half its squared norm.

    y: (m, 3) positions of the joints that move (`data.free_index`); the others keep `data.anchor`."""
    import jax.numpy as jnp

    params, data = args
    x = data.anchor.at[data.free_index].set(y)
    a, b = x[data.bones[:, 0]], x[data.bones[:, 1]]
    t = (jnp.arange(N_SAMPLES, dtype=x.dtype) + 0.5) / N_SAMPLES
    samples = a[:, None, :] * (1 - t[None, :, None]) + b[:, None, :] * t[None, :, None]
    md = _trilinear(data.medial_dist, data.origin, data.spacing, samples)
    dp = _trilinear(data.depth, data.origin, data.spacing, samples)
    r_med = jnp.sqrt(params.w_medial / N_SAMPLES) * md.ravel()
    r_out = jnp.sqrt(params.w_medial * 100.0 / N_SAMPLES) * jnp.maximum(0.0, 0.002 - dp).ravel()

    tpl = params.template
    tb = tpl[data.bones[:, 1]] - tpl[data.bones[:, 0]]
    tl = jnp.sqrt((tb ** 2).sum(-1) + 1e-12)
    bl = jnp.sqrt(((b - a) ** 2).sum(-1) + 1e-12)
    chain_len = jnp.zeros(bl.shape[0], x.dtype).at[data.chain_of_bone].add(bl)
    tchain_len = jnp.zeros(bl.shape[0], x.dtype).at[data.chain_of_bone].add(tl)
    share = bl / chain_len[data.chain_of_bone]
    tshare = tl / tchain_len[data.chain_of_bone]
    r_prop = jnp.sqrt(params.w_proportion) * (share - tshare)

    la, lb = bl[data.sym_bones[:, 0]], bl[data.sym_bones[:, 1]]
    r_sym = jnp.sqrt(params.w_symmetry) * jnp.log(la / lb)

    r_dir = (jnp.sqrt(params.w_direction * data.dir_weight)[:, None]
             * ((b - a) / bl[:, None] - tb / tl[:, None])).ravel()
    r_anchor = jnp.sqrt(params.w_anchor) * (data.anchor_mask[:, None] * (x - data.anchor)).ravel() / 0.05
    r_centre = jnp.sqrt(params.w_centre) * centring(x, data).ravel()

    # mirror symmetry about the sagittal plane: the mesh's own where the mesh is symmetric, else
    # the mean of the pairs' midpoints
    xl, xr = x[data.sym_joints[:, 0]], x[data.sym_joints[:, 1]]
    plane = (data.use_plane * data.plane
             + (1.0 - data.use_plane) * 0.5 * (xl[:, 0] + xr[:, 0]).mean())
    r_mirror = jnp.sqrt(params.w_mirror) / 0.01 * jnp.concatenate([
        (0.5 * (xl[:, 0] + xr[:, 0]) - plane), xl[:, 1] - xr[:, 1], xl[:, 2] - xr[:, 2],
        data.central * data.free * (x[:, 0] - plane)])
    return jnp.concatenate([r_med, r_out, r_prop, r_sym, r_dir, r_anchor, r_centre, r_mirror])


def energy(y, args):
    """The refinement energy ½‖residuals‖² (a pure fn(y, args) for any optimistix minimiser)."""
    r = residuals(y, args)
    return 0.5 * (r ** 2).sum()


def _section_offset(xp, xj, xc, surface, radius):
    """(x_j − c_j) / 0.01 for one joint from its parent, itself and its child: c_j is the centre of
    the mesh's cross-section through x_j perpendicular to the chain (a soft slab of surface samples)."""
    import jax.numpy as jnp

    unit = lambda v: v / jnp.sqrt((v ** 2).sum(-1) + 1e-12)
    t = unit(unit(xj - xp) + unit(xc - xj))
    rel = surface - xj  # (k, 3)
    along = rel @ t
    radial2 = (rel ** 2).sum(-1) - along ** 2
    # clamp the exponent: underflow to subnormal floats makes CPU arithmetic ~20× slower
    w = jnp.exp(-jnp.minimum((along / SLAB) ** 2 + radial2 / radius ** 2, 25.0))
    c = (w[:, None] * surface).sum(0) / (w.sum() + 1e-20)
    return (xj - c) / 0.01


def _section_jacobians(xp, xj, xc, surface, radius):
    """The 3×3 Jacobians of `_section_offset` w.r.t. xp, xj and xc, written out: with E_i the
    exponent of sample i's weight w_i, the centre c = Σ w_i s_i / Σ w_i moves by
    dc = −Σ w_i (s_i − c) dE_i / Σ w_i, and E_i depends on x_j directly and through the chain
    direction t(xp, xj, xc). Two reductions over the samples instead of nine forward-mode passes
    (the Levenberg–Marquardt Jacobian's costliest part, 3× faster)."""
    import jax
    import jax.numpy as jnp

    unit = lambda v: v / jnp.sqrt((v ** 2).sum(-1) + 1e-12)
    direction = lambda xp, xj, xc: unit(unit(xj - xp) + unit(xc - xj))
    t = direction(xp, xj, xc)
    tp, tj, tc = jax.jacfwd(direction, argnums=(0, 1, 2))(xp, xj, xc)
    rel = surface - xj
    along = rel @ t
    e = (along / SLAB) ** 2 + ((rel ** 2).sum(-1) - along ** 2) / radius ** 2
    w = jnp.exp(-jnp.minimum(e, 25.0))
    total = w.sum() + 1e-20
    c = (w[:, None] * surface).sum(0) / total
    k = 1.0 / SLAB ** 2 - 1.0 / radius ** 2  # E = k·along² + |rel|² / radius²
    q = jnp.where(e < 25.0, w, 0.0)[:, None] * (surface - c)  # the clamp has no derivative
    dc_dxj = -(q.T @ (-2.0 * k * along[:, None] * t - 2.0 * rel / radius ** 2)) / total  # t fixed
    dc_dt = -(q.T @ (2.0 * k * along[:, None] * rel)) / total
    return (-(dc_dt @ tp) / 0.01, (jnp.eye(3, dtype=xj.dtype) - dc_dxj - dc_dt @ tj) / 0.01,
            -(dc_dt @ tc) / 0.01)


def _make_sections():
    """`sections(x, parent, child, surface, radius)` → (n, 3), with a JVP that uses each joint's
    local 3×9 Jacobian: a joint's term depends on three joints only, so forward-mode Jacobians
    (Levenberg–Marquardt) cost 9 tangents per joint instead of one per unknown."""
    import jax

    local = jax.vmap(_section_offset)
    local_jac = jax.vmap(_section_jacobians)

    @jax.custom_jvp
    def sections(x, parent, child, surface, radius):
        return local(x[parent], x, x[child], surface, radius)

    @sections.defjvp
    def _jvp(primals, tangents):
        x, parent, child, surface, radius = primals
        dx = tangents[0]
        out = sections(x, parent, child, surface, radius)
        jp, jj, jc = local_jac(x[parent], x, x[child], surface, radius)
        dout = (jp @ dx[parent][..., None] + jj @ dx[..., None] + jc @ dx[child][..., None])[..., 0]
        return out, dout

    return sections


_SECTIONS = None


def centring(x, data):
    """Residuals (x_j − c_j(x)) / 0.01: each chain joint sits at the centre of the mesh's cross-section
    through it, perpendicular to the chain (see `_section_offset`)."""
    import jax.numpy as jnp

    global _SECTIONS
    if _SECTIONS is None:
        _SECTIONS = _make_sections()
    parent = jnp.maximum(data.bones_parent_of, 0)
    return data.centre_mask[:, None] * _SECTIONS(x, parent, data.first_child, data.surface,
                                                 data.centre_radius)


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


def to_device(tree):
    """The arrays of `tree` (numpy, as `build_arrays` makes them) as JAX arrays, in one `device_put`:
    `jnp.asarray` would run a small jitted program per array, each compiled (or read from the
    persistent cache, ~20 ms) afresh in a new CLI process."""
    import jax

    return jax.device_put(tree)


def build(disc: Discretization, sk: Skeleton, initial: np.ndarray, vertices: np.ndarray,
          faces: np.ndarray):
    """Arrays for `energy`: (RefineParams with default weights, RefineData), on the JAX device."""
    params, data = build_arrays(disc, sk, initial, vertices, faces)
    return to_device((params, padded(data)))


def padded(data: RefineData) -> RefineData:
    """`data` with its fields padded to a cube of side FIELD_SIDE (or more), outside the mesh, so
    that one compiled solver serves every mesh."""
    side = max(FIELD_SIDE, *data.depth.shape)
    if data.depth.shape == (side,) * 3:
        return data

    def cube(field, fill):  # np.full and one copy: 2× faster than np.pad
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
    import scipy.ndimage as ndi

    from .discretize import worker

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
    from .mesh import surface_queries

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


def solve(params: RefineParams, data: RefineData, y0, max_steps: int = 100, rtol: float = 1e-4,
          atol: float = 1e-5):
    """Minimise `energy` (as least squares, optimistix Levenberg–Marquardt); differentiable w.r.t.
    params through the implicit adjoint. y0: (n, 3) start for all joints; returns all joints."""
    return _solve_jit(params, data, y0, max_steps, rtol, atol)


_LM = None


def levenberg_marquardt(rtol: float, atol: float):
    """optimistix's Levenberg–Marquardt (its trust region, damping λ = 1 / step size, Cauchy
    termination) with a descent that forms the normal equations once per accepted point.

    optimistix's own `DampedNewtonDescent` solves the stacked system [J; √λ I] δ = [r; 0] afresh for
    every trial step size, materialising J (one forward pass per unknown) each time, also for the
    trials the trust region rejects, a third of them here. This descent keeps JᵀJ and Jᵀr from the
    accepted point and solves (JᵀJ + λI) δ = Jᵀr by Cholesky for each trial (the same normal
    equations that `lineax.Normal(lineax.Cholesky())` would form): 30-40 % faster solves, the same
    minima to float32 rounding. The ~63×63 Cholesky replaces the default QR of the ~900×63 stack.
    For unknowns y in one array (any shape) and a residual array."""
    global _LM
    if _LM is None:
        from typing import Callable

        import equinox as eqx
        import jax
        import jax.numpy as jnp
        import optimistix as optx

        class _Normal(eqx.Module):
            jtj: jax.Array
            jtr: jax.Array

        class NormalDampedNewton(optx.AbstractDescent):
            def init(self, y, f_info_struct):
                return _Normal(jnp.zeros((y.size, y.size), y.dtype), jnp.zeros(y.shape, y.dtype))

            def query(self, y, f_info, state):
                jac = f_info.jac.as_matrix()  # (residuals, unknowns), once per accepted point
                return _Normal(jac.T @ jac, (jac.T @ f_info.residual.ravel()).reshape(y.shape))

            def step(self, step_size, state):
                ok = step_size > jnp.finfo(step_size.dtype).eps  # as optimistix's damped step
                lam = jnp.where(ok, 1 / jnp.where(ok, step_size, 1), jnp.finfo(step_size.dtype).max)
                eye = jnp.eye(state.jtj.shape[0], dtype=state.jtj.dtype)
                factor = jax.scipy.linalg.cho_factor(state.jtj + lam * eye)
                delta = jax.scipy.linalg.cho_solve(factor, state.jtr.ravel())
                return -delta.reshape(state.jtr.shape), optx.RESULTS.successful

        class LevenbergMarquardt(optx.AbstractGaussNewton):
            rtol: float
            atol: float
            norm: Callable = optx.max_norm
            descent: optx.AbstractDescent = NormalDampedNewton()
            search: optx.AbstractSearch = optx.ClassicalTrustRegion()
            verbose: Callable = lambda **_: None

        _LM = LevenbergMarquardt
    return _LM(rtol=rtol, atol=atol)


def _solve_impl(params, data, y0, max_steps, rtol, atol):
    import optimistix as optx

    solver = levenberg_marquardt(rtol, atol)
    sol = optx.least_squares(residuals, solver, y0[data.free_index], args=(params, data),
                             max_steps=max_steps, throw=False, adjoint=optx.ImplicitAdjoint())
    x = data.anchor.at[data.free_index].set(sol.value)
    return x, sol.stats["num_steps"], sol.result == optx.RESULTS.successful


def _solve_with_energies(params, data, y0, max_steps):
    """One compiled program for `refine`: the solve and the energies before and after it."""
    x, steps, ok = _solve_impl(params, data, y0, max_steps, 1e-4, 1e-5)
    e0 = energy(y0[data.free_index], (params, data))
    e1 = energy(x[data.free_index], (params, data))
    return x, steps, ok, e0, e1


_JIT: dict = {}


def _jitted(fn):
    if fn not in _JIT:
        import jax

        statics = ("max_steps", "rtol", "atol") if fn is _solve_impl else ("max_steps",)
        _JIT[fn] = jax.jit(fn, static_argnames=statics)
    return _JIT[fn]


def _solve_jit(params, data, y0, max_steps, rtol, atol):
    return _jitted(_solve_impl)(params, data, y0, max_steps=max_steps, rtol=rtol, atol=atol)


from .diff.calibration import (HEIGHT_OFFSETS, LEVEL_CENTRED, MIDLINE, ON_CHORD,  # noqa: E402
                               SECTION_OFFSETS)


def calibrate(positions: np.ndarray, sk: Skeleton, vertices: np.ndarray, faces: np.ndarray,
              depth_at, sections: dict = SECTION_OFFSETS, heights: dict = HEIGHT_OFFSETS,
              level: tuple = LEVEL_CENTRED, midline: tuple = MIDLINE, chords: dict = ON_CHORD) -> np.ndarray:
    """The refined joints moved to where rig makers put landmark joints (`diff.calibration.plan`'s
    moves), in numpy: the same arithmetic as the differentiable layer's (`diffrig.diff.joints`)."""
    from .diff import calibration

    return calibration.planned(positions, sk, vertices, faces, depth_at, sections, heights, level, midline,
                               chords)[1]


def solve_arrays(params, data, y0, max_steps: int = 100) -> tuple:
    """`refine`'s solve in this process, through the exported copy where `refine_aot.AOT_ENV` names a folder:
    (x, steps, ok, energy before, energy after) as numpy arrays."""
    from . import refine_aot

    params, data, y0 = to_device((params, padded(data), y0))
    aot = os.environ.get(refine_aot.AOT_ENV)
    out = refine_aot.solve(Path(aot), params, data, y0, max_steps) if aot else None
    if out is None:
        out = _jitted(_solve_with_energies)(params, data, y0, max_steps=max_steps)
    return tuple(np.asarray(o) for o in out)


def refine(disc: Discretization, sk: Skeleton, initial: np.ndarray, vertices: np.ndarray,
           faces: np.ndarray, params: RefineParams | None = None, max_steps: int = 100,
           solver=None) -> Refinement:
    """Refine the discrete embedding's joint positions (normalised frame).

    solver: optional callable with `solve_arrays`' arguments and outputs that solves elsewhere (the
    CLI's `prewarm.SolverProcess`, which has JAX loaded by then), returning None where it failed;
    it gets `build_arrays`' numpy arrays. Default (and fallback): `solve_arrays` in this process."""
    return start(disc, sk, initial, vertices, faces, params, max_steps, solver).result()


def start(disc: Discretization, sk: Skeleton, initial: np.ndarray, vertices: np.ndarray,
          faces: np.ndarray, params: RefineParams | None = None, max_steps: int = 100,
          solver=None):
    """`refine` as a `concurrent.futures.Future` of its `Refinement`: the arrays are built in this
    thread, the solve runs in the stages' worker thread (`discretize.worker`). Both JAX's solve and
    the solver process wait without the GIL, so the caller can do other numpy work meanwhile
    (`pipeline.rig` prepares bone heat)."""
    from .discretize import worker

    p0, data = build_arrays(disc, sk, initial, vertices, faces)
    params = p0 if params is None else params
    y0 = _f32(initial)

    def run() -> Refinement:
        out = solver(params, data, y0, max_steps) if solver is not None else None
        if out is None:
            out = solve_arrays(params, data, y0, max_steps)
        x, steps, ok, e0, e1 = out
        return Refinement(positions=np.asarray(x, np.float64), energy_before=float(e0),
                          energy_after=float(e1), steps=int(steps), success=bool(ok))

    return worker().submit(run)
