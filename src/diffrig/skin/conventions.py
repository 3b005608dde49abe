"""Skin conventions learned across artists, keyed by the joints' anatomical roles (`roles.py`).

Bone heat (heat.py) puts the border between two joints' regions where the distances to their bones
balance, with a blend as wide as diffusion makes it. Artists put borders and blends by convention: how
much the clavicle or the upper spine takes, how sharp the blend at an elbow or a knee is. Here such
conventions are a bias per role and a sharpness (one for all roles, or one per role), shared by
every skeleton whatever its names:

    w_ij ∝ h_ij^p_r(j) · exp(b_r(j))        (over the joints j with heat at vertex i)

h the bone-heat weights, r(j) the role of joint j, p_r a sharpness (> 1: a narrower blend than
heat's) and b_r a bias (> 0: the role's region grows into its neighbours'). They are learned from many
examples at once (meshes with artists' weights, from several sources) by making linear-blend skinning
with w match skinning with the artists' weights over K random poses of each skeleton:

    loss(b, log p) = Σ_e s_e · 100 · mean_k,i |x_ki(w) − x_ki(g)| / height_e + ε (|b|² + |log p|²)

with s_e the example's share (every source counts the same, split evenly among its examples;
`conventions_loss`, minimised with optimistix's BFGS; the poses use seed 1, the benchmark's seed 0).
This is prior.py's one-example prior made to transfer: keyed by role instead of name, learned over
many artists instead of one (the shipped set's sources are in its `source` field; benchmarks/
bench_skin.py chooses ε and the sharpness's form leave-one-source-out over the tuning sources and
validates the result on sources it never saw).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .prior import read_format_json, write_json
from .roles import ROLES, joint_roles, role_indices

FORMAT = "diffrig-skin-conventions/1"
SHIPPED = Path(__file__).resolve().parent.parent / "data" / "skin_conventions.json"
RIDGE = 0.02  # ε: roles the examples hardly show stay near heat's own (b = 0, p = 1); chosen by
# leave-one-source-out over the tuning sources (benchmarks/results/skin_conventions.md)
SAMPLE = 2500  # vertices per example the loss looks at (a fixed random subset)


@dataclass(frozen=True)
class Conventions:
    """biases, sharpness: role → b_r, p_r (a role not listed: 0, 1); source: how they were learned."""

    biases: dict
    sharpness: dict
    source: dict = field(default_factory=dict)

    def vectors(self, roles) -> tuple[np.ndarray, np.ndarray]:
        """(J,) biases and (J,) log sharpness for joints with these roles."""
        b = np.array([float(self.biases.get(r, 0.0)) for r in roles], np.float32)
        lp = np.log(np.array([float(self.sharpness.get(r, 1.0)) for r in roles], np.float32))
        return b, lp

    def apply(self, heat_w, roles) -> np.ndarray:
        """Weights (n, J) float32 from bone-heat weights (n, J) of joints with these `roles`."""
        b, lp = self.vectors(roles)
        h = np.asarray(heat_w, np.float64)
        has = h > 0
        logit = np.where(has, np.exp(lp)[None] * np.log(np.where(has, h, 1.0)) + b[None], -np.inf)
        top = np.max(logit, axis=1, keepdims=True)
        e = np.where(has, np.exp(logit - np.where(np.isfinite(top), top, 0.0)), 0.0)
        s = e.sum(axis=1, keepdims=True)
        return (e / np.where(s > 0, s, 1.0)).astype(np.float32)  # `blend` in numpy: no JAX at skin time

    def to_dict(self) -> dict:
        return {"format": FORMAT, "biases": dict(self.biases), "sharpness": dict(self.sharpness),
                "source": dict(self.source)}

    def save(self, path) -> None:
        """Write JSON atomically (`write_json`)."""
        write_json(path, self.to_dict())


def load_conventions(path=SHIPPED) -> Conventions:
    """Conventions from a JSON file (default: the shipped ones). Raises ValueError (one line)."""
    p = os.fspath(path)
    d = read_format_json(p, FORMAT, "skin conventions")
    try:
        biases = {str(k): float(v) for k, v in d["biases"].items() if k in ROLES}
        sharp = {str(k): float(v) for k, v in d["sharpness"].items() if k in ROLES}
    except (KeyError, TypeError, ValueError, AttributeError):
        raise ValueError(f"{p}: skin conventions without valid 'biases' and 'sharpness'") from None
    if not all(np.isfinite(list(biases.values()))) or not all(np.isfinite(s) and s > 0 for s in sharp.values()):
        raise ValueError(f"{p}: skin conventions with a non-finite or non-positive value")
    return Conventions(biases, sharp, dict(d.get("source", {})))


def blend(biases, log_p, heat):
    """JAX: w ∝ heat^p · exp(b) per column, over each row's joints with heat > 0 (rows without
    heat stay 0)."""
    import jax
    import jax.numpy as jnp

    has = heat > 0
    logit = jnp.where(has, jnp.exp(log_p)[None] * jnp.log(jnp.where(has, heat, 1.0)) + biases[None], -1e9)
    any_heat = has.any(axis=-1, keepdims=True)
    w = jax.nn.softmax(jnp.where(any_heat, logit, 0.0), axis=-1)
    return jnp.where(any_heat, w, 0.0)


def conventions_loss(y, args):
    """The learning objective (module docstring). y: (biases, log p), each (R,) over `ROLES` or (1,)
    for one value shared by every role (a shared bias is no bias); args: ridge (ε) and examples, a
    list of each a dict of vertices (n, 3), heat (n, J), role (J,) int, transforms
    (k, J, 3, 4), target (k, n, 3) (the artist's skinned vertices), height and share (the shares
    sum to 1)."""
    import jax.numpy as jnp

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
    import jax.numpy as jnp

    return values[role] if values.shape[0] > 1 else jnp.broadcast_to(values[0], role.shape)


def example(vertices, heat_w, parents, positions, weights, roles, *, poses: int = 8,
            max_angle_deg: float = 40.0, seed: int = 1, sample: int = SAMPLE) -> dict:
    """One example for `conventions_loss` (float32): a mesh's welded vertices (n, 3), its bone-heat
    weights and the artist's weights (n, J) on them, its skeleton (same frame) and joint roles."""
    import jax.numpy as jnp

    from .metrics import linear_blend, random_poses

    v = np.asarray(vertices, np.float64)
    keep = np.sort(np.random.default_rng(0).permutation(len(v))[:sample])
    T = random_poses(parents, positions, poses, max_angle_deg, seed)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return {"vertices": f32(v[keep]), "heat": f32(np.asarray(heat_w)[keep]), "role": jnp.asarray(role_indices(roles)),
            "transforms": f32(T), "target": f32(linear_blend(v[keep], np.asarray(weights)[keep], T)),
            "height": f32(np.ptp(v[:, 1])), "share": f32(1.0)}


def shared_by_source(examples: list, sources) -> list:
    """The examples with shares that give every source the same weight."""
    import jax.numpy as jnp

    count = {s: list(sources).count(s) for s in set(sources)}
    return [{**ex, "share": jnp.float32(1.0 / (len(count) * count[s]))} for ex, s in zip(examples, sources)]


def learn_conventions(examples: list, *, biases: bool = True, role_sharpness: bool = False,
                      ridge: float = RIDGE, max_steps: int = 300, source: dict | None = None) -> Conventions:
    """Conventions fitted to `examples` (see `example`); roles no example has keep b = 0, p = 1.
    biases / role_sharpness: a bias per role (else none) / a sharpness per role (else one for all)."""
    import jax.numpy as jnp
    import optimistix as optx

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


def roles_of(skeleton, positions) -> tuple[str, ...]:
    """`joint_roles` of a `Skeleton` posed at `positions` (normalised frame)."""
    return joint_roles(skeleton.names, skeleton.parents, positions)
