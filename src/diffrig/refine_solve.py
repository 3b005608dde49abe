"""The refinement's energy and its solve in JAX: a least-squares energy over joint positions,
minimised with optimistix (Levenberg–Marquardt) on the arrays of `refine.build_arrays`.

Baran & Popović 2007, §3.4, re-written as residuals `residuals(y, args)`; the energy is half their
squared norm (`energy(y, args)`). Summed over bones (N_SAMPLES samples each) and joints:

- medial: distance of the bone samples to the medial surface (a distance field on the grid, read by
  trilinear interpolation), plus a stiff penalty on samples that leave the mesh;
- proportions: within each chain of the reduced skeleton, each bone's share of the chain's length is
  the template's share (scale-free, so any body size works);
- length: no chain shorter than LENGTH_FLOOR × its template length at the skeleton's scale (the
  proportions alone are scale-free, so a chain could shrink to a point, e.g. the spine into the hips);
- symmetry: mirrored bones have equal lengths (Pinocchio's symmetric-pair term, as a log ratio);
- direction: the unit bone minus the unit template bone, strong for pose-invariant bones (spine,
  girdle, feet), weak for limbs (the pose may differ);
- anchor: the reduced joints stay near the discrete embedding;
- centring: each chain joint sits at the centre of the mesh's cross-section through it, perpendicular
  to the chain (a soft slab of surface samples);
- mirror: mirrored joints are reflections of each other across the sagittal plane and central joints
  lie on it (rest poses are symmetric; set w_mirror = 0 for an asymmetric pose).

Leaf joints (tips on the surface) are held fixed; the unknowns `y` are the other joints. Because the
solve uses optimistix's implicit adjoint, `jax.grad` of anything computed from the refined joints with
respect to `RefineParams` (template positions, term weights) is the implicit-function-theorem
gradient. The medial field is only piecewise smooth (trilinear), so that gradient is exact for the
smooth terms and approximate across the field's cell faces.

The command line's processes never import this module: they build the arrays with `refine` and
solve through `refine_aot`'s exported copy of `solve_with_energies`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optimistix as optx
from jax.scipy.ndimage import map_coordinates

from .discretize import Discretization
from .least_squares import LevenbergMarquardt
from .refine import RefineData, RefineParams, build_arrays, padded
from .skeleton import Skeleton

SLAB = 0.012  # half-thickness of the cross-section slab (normalised units)
N_SAMPLES = 10  # samples per bone for the medial term
LENGTH_FLOOR = 0.5  # a chain's length / its template length × the skeleton's scale, below which it
# is pulled out (the tuning humanoids' torsos: 0.51-1.14)


def _trilinear(field, origin, spacing, pts):
    g = (pts - origin) / spacing
    shape = jnp.array(field.shape, dtype=g.dtype)
    g = jnp.clip(g, 0.0, shape - 1.0)
    return map_coordinates(field, [g[..., 0], g[..., 1], g[..., 2]], order=1, mode="nearest")


def residuals(y, args):
    """Residual vector of the refinement; the energy is half its squared norm.

    y: (m, 3) positions of the joints that move (`data.free_index`); the others keep `data.anchor`."""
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
    scale = bl.sum() / tl.sum()
    stretch = chain_len[data.chain_of_bone] / (scale * tchain_len[data.chain_of_bone])
    r_len = jnp.sqrt(params.w_length * tshare) * jnp.minimum(0.0, jnp.log(stretch / LENGTH_FLOOR))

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
    return jnp.concatenate([r_med, r_out, r_prop, r_len, r_sym, r_dir, r_anchor, r_centre, r_mirror])


def energy(y, args):
    """The refinement energy ½‖residuals‖² (a pure fn(y, args) for any optimistix minimiser)."""
    r = residuals(y, args)
    return 0.5 * (r ** 2).sum()


def _unit(v):
    return v / jnp.sqrt((v ** 2).sum(-1) + 1e-12)


def _chain_direction(xp, xj, xc):
    return _unit(_unit(xj - xp) + _unit(xc - xj))


def _section_offset(xp, xj, xc, surface, radius):
    """(x_j − c_j) / 0.01 for one joint from its parent, itself and its child: c_j is the centre of
    the mesh's cross-section through x_j perpendicular to the chain (a soft slab of surface samples)."""
    t = _chain_direction(xp, xj, xc)
    rel = surface - xj  # (k, 3)
    along = rel @ t
    radial2 = (rel ** 2).sum(-1) - along ** 2
    # clamp the exponent: weights that underflow to subnormal floats make CPU arithmetic crawl
    w = jnp.exp(-jnp.minimum((along / SLAB) ** 2 + radial2 / radius ** 2, 25.0))
    c = (w[:, None] * surface).sum(0) / (w.sum() + 1e-20)
    return (xj - c) / 0.01


def _section_jacobians(xp, xj, xc, surface, radius):
    """The 3×3 Jacobians of `_section_offset` w.r.t. xp, xj and xc, written out: with E_i the
    exponent of sample i's weight w_i, the centre c = Σ w_i s_i / Σ w_i moves by
    dc = −Σ w_i (s_i − c) dE_i / Σ w_i, and E_i depends on x_j directly and through the chain
    direction t(xp, xj, xc). Two reductions over the samples instead of nine forward-mode passes
    (the Levenberg–Marquardt Jacobian's costliest part)."""
    t = _chain_direction(xp, xj, xc)
    tp, tj, tc = jax.jacfwd(_chain_direction, argnums=(0, 1, 2))(xp, xj, xc)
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


_local_offsets = jax.vmap(_section_offset)
_local_jacobians = jax.vmap(_section_jacobians)


@jax.custom_jvp
def sections(x, parent, child, surface, radius):
    """(n, 3) `_section_offset` of every joint, with a JVP through each joint's local 3×9 Jacobian:
    a joint's term depends on three joints only, so forward-mode Jacobians (Levenberg–Marquardt)
    cost 9 tangents per joint instead of one per unknown."""
    return _local_offsets(x[parent], x, x[child], surface, radius)


@sections.defjvp
def _sections_jvp(primals, tangents):
    x, parent, child, surface, radius = primals
    dx = tangents[0]
    out = sections(x, parent, child, surface, radius)
    jp, jj, jc = _local_jacobians(x[parent], x, x[child], surface, radius)
    dout = (jp @ dx[parent][..., None] + jj @ dx[..., None] + jc @ dx[child][..., None])[..., 0]
    return out, dout


def centring(x, data):
    """Residuals (x_j − c_j(x)) / 0.01: each chain joint sits at the centre of the mesh's cross-section
    through it, perpendicular to the chain (see `_section_offset`)."""
    parent = jnp.maximum(data.bones_parent_of, 0)
    return data.centre_mask[:, None] * sections(x, parent, data.first_child, data.surface,
                                                data.centre_radius)


def build(disc: Discretization, sk: Skeleton, initial, vertices, faces):
    """Arrays for `energy`: (RefineParams with default weights, RefineData), on the JAX device."""
    params, data = build_arrays(disc, sk, initial, vertices, faces)
    return jax.device_put((params, padded(data)))


def _solve(params, data, y0, max_steps, rtol, atol):
    sol = optx.least_squares(residuals, LevenbergMarquardt(rtol=rtol, atol=atol), y0[data.free_index],
                             args=(params, data), max_steps=max_steps, throw=False,
                             adjoint=optx.ImplicitAdjoint())
    x = data.anchor.at[data.free_index].set(sol.value)
    return x, sol.stats["num_steps"], sol.result == optx.RESULTS.successful


_solve_jit = jax.jit(_solve, static_argnames=("max_steps", "rtol", "atol"))


def solve(params: RefineParams, data: RefineData, y0, max_steps: int = 100, rtol: float = 1e-4,
          atol: float = 1e-5):
    """Minimise `energy` (as least squares, `LevenbergMarquardt`); differentiable w.r.t. params
    through the implicit adjoint. y0: (n, 3) start for all joints; returns (all joints, steps,
    converged)."""
    return _solve_jit(params, data, y0, max_steps=max_steps, rtol=rtol, atol=atol)


def _solve_with_energies(params, data, y0, max_steps):
    x, steps, ok = _solve(params, data, y0, max_steps, 1e-4, 1e-5)
    e0 = energy(y0[data.free_index], (params, data))
    e1 = energy(x[data.free_index], (params, data))
    return x, steps, ok, e0, e1


# one compiled program for `refine.refine`: the solve and the energies before and after it
solve_with_energies = jax.jit(_solve_with_energies, static_argnames=("max_steps",))
