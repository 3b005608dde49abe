"""Skin-weight priors: an artist's conventions, learned from one example rig, as biases on bone heat.

Bone heat (heat.py) puts the border between two joints' regions where the distances to their bones
balance. Artists put it by convention: MakeHuman's gives the whole head to `Head` (heat leaves its lower
part to the neck bones), each whole hand to `HandFinger1`, hardly anything to the collar bones. No
deformation-quality objective recovers such conventions (the artist's weights stretch the posed mesh
4-7× more than heat's; see fit.py), but one example of them is enough to learn a few numbers:

    w_ij ∝ h_ij^p · exp(b_j)        (over the joints j with heat at vertex i)

h the bone-heat weights, p the sharpness (one per skeleton), b_j the bias of joint j. A prior is
learned from an example (a mesh, its skeleton and its artist's weights) by making linear-blend skinning
with w match skinning with the example's weights over K random poses of the skeleton:

    loss(b, log p) = 100 · mean_k,i |Σ_j w_ij G_kj(v_i) − Σ_j g_ij G_kj(v_i)| / height + ε |b|²

(`prior_loss`, minimised with optimistix's BFGS; the poses use seed 1, the benchmark's seed 0), and
applied to new characters whose skeleton carries the same joint names. This is learning skinning from
artist rigs (as RigNet does, Xu et al. 2020, "RigNet: Neural Rigging for Articulated Characters"),
cut down to one number per joint so that a single example suffices and nothing is tied to its vertices.

diffrig ships `mh_base`, learned on MakeHuman's base mesh with its CMU MotionBuilder rig
(`examples/learn_skin_prior.py` rebuilds it); `skin(..., "fitted")` applies it to skeletons whose
joints it all names (see `resolve`). It carries MakeHuman's conventions, not a law of anatomy: on
CesiumMan's differently-minded artist the same kind of rule (sharper heat, rigid end bones) more than
doubled the error (the analysis is in the README's Skinning section).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

FORMAT = "diffrig-skin-prior/1"
PRIORS_DIR = Path(__file__).resolve().parent.parent / "data" / "priors"
RIDGE = 1e-5  # ε: keeps the biases of joints the example never weights finite (loss in % of height)


def _key(name: str) -> str:
    """Joint names compare case- and separator-blind (LeftArm = left_arm = Left-Arm)."""
    return re.sub(r"[^0-9a-z]", "", name.lower())


@dataclass(frozen=True)
class SkinPrior:
    """sharpness: p; biases: joint name → b_j; source: where it was learned and how well."""

    name: str
    sharpness: float
    biases: dict
    source: dict = field(default_factory=dict)

    def missing(self, names) -> list[str]:
        """The joints of `names` this prior has no bias for (empty: it applies)."""
        known = {_key(n) for n in self.biases}
        return [n for n in names if _key(n) not in known]

    def bias_vector(self, names) -> np.ndarray:
        """(J,) float32: each joint's bias (0 for a joint this prior does not name)."""
        by_key = {_key(n): float(b) for n, b in self.biases.items()}
        return np.array([by_key.get(_key(n), 0.0) for n in names], np.float32)

    def apply(self, heat_w, names) -> np.ndarray:
        """The prior's weights (n, J) float32 from bone-heat weights (n, J) over joints `names`."""
        import jax.numpy as jnp

        w = _blend(jnp.asarray(self.bias_vector(names)), jnp.log(jnp.float32(self.sharpness)),
                   jnp.asarray(heat_w, jnp.float32))
        return np.asarray(w, np.float32)

    def to_dict(self) -> dict:
        return {"format": FORMAT, "name": self.name, "sharpness": self.sharpness,
                "biases": dict(self.biases), "source": dict(self.source)}

    def save(self, path) -> None:
        """Write JSON atomically (`write_json`)."""
        write_json(path, self.to_dict())


def write_json(path, d: dict) -> None:
    """Write d as JSON atomically: to a temporary name beside `path`, then renamed over it."""
    path = os.fspath(path)
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "w") as fh:
            json.dump(d, fh, indent=1)
            fh.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_format_json(p: str, fmt: str, what: str) -> dict:
    """The JSON object in file p whose "format" is fmt; a one-line ValueError naming p and `what` it
    should hold otherwise."""
    try:
        with open(p) as fh:
            d = json.load(fh)
    except OSError as exc:
        raise ValueError(f"{p}: cannot read {what} ({exc.strerror or exc})") from None
    except ValueError:
        raise ValueError(f"{p}: not a JSON file of {what}") from None
    if not isinstance(d, dict) or d.get("format") != fmt:
        raise ValueError(f"{p}: not {what} (expected format '{fmt}')")
    return d


def load_prior(path_or_name) -> SkinPrior:
    """A prior from a JSON file, or a shipped one by name ('mh_base'). Raises ValueError (one line)."""
    p = os.fspath(path_or_name)
    if not os.path.isfile(p) and (PRIORS_DIR / f"{p}.json").is_file():
        p = os.fspath(PRIORS_DIR / f"{p}.json")
    d = read_format_json(p, FORMAT, "a skin prior")
    try:
        biases = {str(k): float(v) for k, v in d["biases"].items()}
        sharpness = float(d["sharpness"])
    except (KeyError, TypeError, ValueError, AttributeError):
        raise ValueError(f"{p}: skin prior without valid 'sharpness' and 'biases'") from None
    if not (np.isfinite(sharpness) and sharpness > 0 and all(np.isfinite(list(biases.values())))):
        raise ValueError(f"{p}: skin prior with a non-finite or non-positive value")
    return SkinPrior(str(d.get("name", Path(p).stem)), sharpness, biases, dict(d.get("source", {})))


_SHIPPED: dict = {}  # name → (file's mtime_ns and size, its prior): 'auto' reads each file once


def _shipped_prior(name: str) -> SkinPrior:
    """A shipped prior, read again only when its file changed (each caller gets its own dicts)."""
    path = PRIORS_DIR / f"{name}.json"
    st = path.stat()
    stamp = (st.st_mtime_ns, st.st_size)
    hit = _SHIPPED.get(name)
    if hit is None or hit[0] != stamp:
        hit = _SHIPPED[name] = (stamp, load_prior(os.fspath(path)))
    return replace(hit[1], biases=dict(hit[1].biases), source=dict(hit[1].source))


def shipped() -> list[str]:
    """Names of the priors that come with diffrig."""
    return sorted(p.stem for p in PRIORS_DIR.glob("*.json"))


def resolve(prior, names) -> tuple[SkinPrior | None, str]:
    """(the prior to use for a skeleton with joints `names`, why).

    prior: 'auto' (the first shipped prior naming every joint, else none), None / 'none', a name or
    path, or a `SkinPrior`. An explicit prior that misses joints raises ValueError."""
    if prior is None or prior == "none":
        return None, "no prior asked for"
    if prior == "auto":
        for name in shipped():
            cand = _shipped_prior(name)
            if not cand.missing(names):
                return cand, f"shipped prior '{name}' names every joint"
        return None, "no shipped prior names every joint of this skeleton"
    cand = prior if isinstance(prior, SkinPrior) else load_prior(prior)
    missing = cand.missing(names)
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise ValueError(f"skin prior '{cand.name}' has no bias for joint(s) {', '.join(missing[:3])}{more}")
    return cand, f"prior '{cand.name}' asked for"


def _blend(biases, log_p, heat):
    """JAX: w ∝ heat^p · exp(b), over each row's joints with heat > 0 (rows without heat stay 0)."""
    import jax
    import jax.numpy as jnp

    has = heat > 0
    logit = jnp.where(has, jnp.exp(log_p) * jnp.log(jnp.where(has, heat, 1.0)) + biases[None], -1e9)
    any_heat = has.any(axis=-1, keepdims=True)
    w = jax.nn.softmax(jnp.where(any_heat, logit, 0.0), axis=-1)
    return jnp.where(any_heat, w, 0.0)


def prior_loss(y, args):
    """The learning objective (module docstring). y: (biases (J,), log p); args: vertices (n, 3),
    heat (n, J), transforms (k, J, 3, 4), target (k, n, 3) (the example's skinned vertices), height."""
    import jax.numpy as jnp

    biases, log_p = y
    w = _blend(biases, log_p, args["heat"])
    B = jnp.einsum("nj,kjab->knab", w, args["transforms"])  # each vertex's blended transform
    x = jnp.einsum("knab,nb->kna", B[..., :3], args["vertices"]) + B[..., 3]
    d = jnp.sqrt(jnp.sum((x - args["target"]) ** 2, axis=-1) + 1e-12)
    return 100.0 * jnp.mean(d) / args["height"] + RIDGE * jnp.sum(biases ** 2)


def learn_prior(mesh, skeleton, weights, *, name: str = "prior", poses: int = 12,
                max_angle_deg: float = 40.0, seed: int = 1, max_steps: int = 500,
                heat_w=None) -> SkinPrior:
    """Learn a prior from an example: `mesh` (a `diffrig.Mesh`), its `skeleton` (input coordinates)
    and the artist's `weights` (n_input_vertices, J) in the input file's vertex order, columns in the
    skeleton's joint order. heat_w: the bone-heat weights on the welded mesh, if already at hand."""
    import jax.numpy as jnp
    import optimistix as optx

    from . import skin
    from .metrics import linear_blend, random_poses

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
