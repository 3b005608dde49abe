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
`learn.conventions_loss`, minimised with optimistix's BFGS by `learn.learn_conventions`; the poses
use seed 1, the benchmark's seed 0).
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

from .prior import blend, read_format_json, write_json
from .roles import ROLES, joint_roles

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
        return blend(heat_w, b, lp)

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


def roles_of(skeleton, positions) -> tuple[str, ...]:
    """`joint_roles` of a `Skeleton` posed at `positions` (normalised frame)."""
    return joint_roles(skeleton.names, skeleton.parents, positions)
