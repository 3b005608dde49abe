"""Skin-weight priors: an artist's conventions, learned from one example rig, as biases on bone heat.

Bone heat (heat.py) puts the border between two joints' regions where the distances to their bones
balance. Artists put it by convention: MakeHuman's gives the whole head to `Head` (heat leaves its lower
part to the neck bones), each whole hand to `HandFinger1`, hardly anything to the collar bones. No
deformation-quality objective recovers such conventions (the artist's weights stretch the posed mesh
more than heat's; see fit.py), but one example of them is enough to learn a few numbers:

    w_ij ∝ h_ij^p · exp(b_j)        (over the joints j with heat at vertex i)

h the bone-heat weights, p the sharpness (one per skeleton), b_j the bias of joint j (`blend`). A
prior is learned from an example (a mesh, its skeleton and its artist's weights) by making
linear-blend skinning with w match skinning with the example's weights over K random poses of the
skeleton:

    loss(b, log p) = 100 · mean_k,i |Σ_j w_ij G_kj(v_i) − Σ_j g_ij G_kj(v_i)| / height + ε |b|²

(`learn.prior_loss`, minimised with optimistix's BFGS by `learn.learn_prior`; the poses use seed 1,
the benchmark's seed 0), and applied to new characters whose skeleton carries the same joint names.
This is learning skinning from artist rigs (as RigNet does, Xu et al. 2020, "RigNet: Neural Rigging
for Articulated Characters"), cut down to one number per joint so that a single example suffices and
nothing is tied to its vertices.

diffrig ships `mh_base`, learned on MakeHuman's base mesh with its CMU MotionBuilder rig
(`examples/learn_skin_prior.py` rebuilds it); `skin(..., "fitted")` applies it to skeletons whose
joints it all names (see `resolve`). It carries MakeHuman's conventions, not a law of anatomy: other
artists weight differently (the README's Skinning section compares them).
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


def blend(heat_w, biases, log_p) -> np.ndarray:
    """(n, J) float32 weights w ∝ heat^p · exp(b) from bone-heat weights (n, J), over each row's
    joints with heat > 0 (rows without heat stay 0); biases (J,), log_p one value or (J,)."""
    h = np.asarray(heat_w, np.float64)
    has = h > 0
    logit = np.where(has, np.exp(log_p) * np.log(np.where(has, h, 1.0)) + np.asarray(biases, np.float64),
                     -np.inf)
    top = np.max(logit, axis=1, keepdims=True)
    e = np.where(has, np.exp(logit - np.where(np.isfinite(top), top, 0.0)), 0.0)
    s = e.sum(axis=1, keepdims=True)
    return (e / np.where(s > 0, s, 1.0)).astype(np.float32)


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
        return blend(heat_w, self.bias_vector(names), np.log(self.sharpness))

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
