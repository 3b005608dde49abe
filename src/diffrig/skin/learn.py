"""Learning skin conventions from artists' weights, in JAX: a name prior from one example rig
(`learn_prior`, `prior.py`) and role conventions from many (`learn_conventions`, `conventions.py`).

Both fit w ∝ h^p · exp(b) (`blend`) so that linear-blend skinning with w matches skinning with the
artists' weights over random poses of each skeleton, minimised with optimistix's BFGS (the
objectives `prior_loss` and `conventions_loss` are written out in those modules' docstrings).
Applying what was learned needs no JAX (`prior.blend`); only learning imports this module.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from . import skin
from .conventions import RIDGE, SAMPLE, Conventions
from .metrics import linear_blend, random_poses
from .prior import RIDGE as PRIOR_RIDGE
from .prior import SkinPrior
from .roles import ROLES, role_indices


def blend(biases, log_p, heat):
    """`prior.blend` in JAX: w ∝ heat^p · exp(b) per column (log_p one value or one per column),
    over each row's joints with heat > 0 (rows without heat stay 0)."""
    has = heat > 0
    logit = jnp.where(has, jnp.exp(log_p)[None] * jnp.log(jnp.where(has, heat, 1.0)) + biases[None], -1e9)
    any_heat = has.any(axis=-1, keepdims=True)
    w = jax.nn.softmax(jnp.where(any_heat, logit, 0.0), axis=-1)
    return jnp.where(any_heat, w, 0.0)


def prior_loss(y, args):
    """The name prior's objective (`prior` module docstring). y: (biases (J,), log p); args:
    vertices (n, 3), heat (n, J), transforms (k, J, 3, 4), target (k, n, 3) (the example's skinned
    vertices), height."""
    biases, log_p = y
    w = blend(biases, log_p, args["heat"])
    B = jnp.einsum("nj,kjab->knab", w, args["transforms"])  # each vertex's blended transform
    x = jnp.einsum("knab,nb->kna", B[..., :3], args["vertices"]) + B[..., 3]
    d = jnp.sqrt(jnp.sum((x - args["target"]) ** 2, axis=-1) + 1e-12)
    return 100.0 * jnp.mean(d) / args["height"] + PRIOR_RIDGE * jnp.sum(biases ** 2)


def learn_prior(mesh, skeleton, weights, *, name: str = "prior", poses: int = 12,
                max_angle_deg: float = 40.0, seed: int = 1, max_steps: int = 500,
                heat_w=None) -> SkinPrior:
    """Learn a prior from an example: `mesh` (a `diffrig.Mesh`), its `skeleton` (input coordinates)
    and the artist's `weights` (n_input_vertices, J) in the input file's vertex order, columns in the
    skeleton's joint order. heat_w: the bone-heat weights on the welded mesh, if already at hand."""
    W_in = np.asarray(weights, np.float64)
    idx = np.asarray(mesh.input_to_vertex)
    if W_in.shape != (len(idx), len(skeleton)):
        raise ValueError(f"example weights have shape {W_in.shape}, expected ({len(idx)}, {len(skeleton)})")
    G = np.zeros((len(mesh.vertices), len(skeleton)))  # welded vertices: mean of their input rows
    np.add.at(G, idx[idx >= 0], W_in[idx >= 0])
    G /= np.maximum(G.sum(axis=1, keepdims=True), 1e-12)
    if heat_w is None:
        heat_w = skin(mesh, skeleton, "heat").matrix
    positions = mesh.from_input(skeleton.positions)
    T = random_poses(skeleton.parents, positions, poses, max_angle_deg, seed)
    v = np.asarray(mesh.vertices, np.float64)
    height = float(np.ptp(v[:, 1]))
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    args = {"vertices": f32(v), "heat": f32(heat_w), "transforms": f32(T),
            "target": f32(linear_blend(v, G, T)), "height": f32(height)}
    y0 = (jnp.zeros(len(skeleton), jnp.float32), jnp.zeros((), jnp.float32))
    solver = optx.BFGS(rtol=1e-6, atol=1e-7)
    sol = optx.minimise(prior_loss, solver, y0, args, max_steps=max_steps, throw=False)
    biases, log_p = sol.value
    before, after = float(prior_loss(y0, args)), float(prior_loss(sol.value, args))
    return SkinPrior(name, float(np.exp(log_p)),
                     {n: round(float(b), 4) for n, b in zip(skeleton.names, np.asarray(biases))},
                     {"vertices": int(len(v)), "poses": poses, "seed": seed, "max_angle_deg": max_angle_deg,
                      "steps": int(sol.stats["num_steps"]),
                      "loss_before_pct": round(before, 4), "loss_after_pct": round(after, 4)})


def conventions_loss(y, args):
    """The role conventions' objective (`conventions` module docstring). y: (biases, log p), each
    (R,) over `ROLES` or (1,) for one value shared by every role (a shared bias is no bias); args:
    ridge (ε) and examples, a list of each a dict of vertices (n, 3), heat (n, J), role (J,) int,
    transforms (k, J, 3, 4), target (k, n, 3) (the artist's skinned vertices), height and share
    (the shares sum to 1)."""
    biases, log_p = y
    total = 0.0
    for ex in args["examples"]:
        w = blend(_per_joint(biases, ex["role"]), _per_joint(log_p, ex["role"]), ex["heat"])
        B = jnp.einsum("nj,kjab->knab", w, ex["transforms"])
        x = jnp.einsum("knab,nb->kna", B[..., :3], ex["vertices"]) + B[..., 3]
        d = jnp.sqrt(jnp.sum((x - ex["target"]) ** 2, axis=-1) + 1e-12)
        total = total + ex["share"] * 100.0 * jnp.mean(d) / ex["height"]
    return total + args["ridge"] * (jnp.sum(biases ** 2) + jnp.sum(log_p ** 2))


def _per_joint(values, role):
    """A value per role (R,) read per joint, or one value (1,) shared by every joint."""
    return values[role] if values.shape[0] > 1 else jnp.broadcast_to(values[0], role.shape)


def example(vertices, heat_w, parents, positions, weights, roles, *, poses: int = 8,
            max_angle_deg: float = 40.0, seed: int = 1, sample: int = SAMPLE) -> dict:
    """One example for `conventions_loss` (float32): a mesh's welded vertices (n, 3), its bone-heat
    weights and the artist's weights (n, J) on them, its skeleton (same frame) and joint roles."""
    v = np.asarray(vertices, np.float64)
    keep = np.sort(np.random.default_rng(0).permutation(len(v))[:sample])
    T = random_poses(parents, positions, poses, max_angle_deg, seed)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return {"vertices": f32(v[keep]), "heat": f32(np.asarray(heat_w)[keep]), "role": jnp.asarray(role_indices(roles)),
            "transforms": f32(T), "target": f32(linear_blend(v[keep], np.asarray(weights)[keep], T)),
            "height": f32(np.ptp(v[:, 1])), "share": f32(1.0)}


def shared_by_source(examples: list, sources) -> list:
    """The examples with shares that give every source the same weight."""
    count = {s: list(sources).count(s) for s in set(sources)}
    return [{**ex, "share": jnp.float32(1.0 / (len(count) * count[s]))} for ex, s in zip(examples, sources)]


def learn_conventions(examples: list, *, biases: bool = True, role_sharpness: bool = False,
                      ridge: float = RIDGE, max_steps: int = 300, source: dict | None = None) -> Conventions:
    """Conventions fitted to `examples` (see `example`); roles no example has keep b = 0, p = 1.
    biases / role_sharpness: a bias per role (else none) / a sharpness per role (else one for all)."""
    R = len(ROLES)
    y0 = (jnp.zeros(R if biases else 1, jnp.float32), jnp.zeros(R if role_sharpness else 1, jnp.float32))
    args = {"examples": examples, "ridge": jnp.float32(ridge)}
    solver = optx.BFGS(rtol=1e-6, atol=1e-7)
    sol = optx.minimise(conventions_loss, solver, y0, args, max_steps=max_steps, throw=False)
    b = np.asarray(sol.value[0], np.float64)
    b = b if len(b) == R else np.zeros(R)  # one shared bias is no bias
    lp = np.broadcast_to(np.asarray(sol.value[1], np.float64), (R,))
    seen = np.zeros(R, bool)
    for ex in examples:
        seen[np.asarray(ex["role"])] = True
    before, after = float(conventions_loss(y0, args)), float(conventions_loss(sol.value, args))
    info = {"examples": len(examples), "steps": int(sol.stats["num_steps"]),
            "loss_before_pct": round(before, 4), "loss_after_pct": round(after, 4), **(source or {})}
    return Conventions({r: round(float(b[i]), 4) for i, r in enumerate(ROLES) if seen[i]},
                       {r: round(float(np.exp(lp[i])), 4) for i, r in enumerate(ROLES) if seen[i]}, info)
