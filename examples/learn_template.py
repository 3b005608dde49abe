"""Learn the template's proportions and the refinement energy's weights by gradient descent through
the joints `diffrig.rig` returns (`diffrig.diff.joints`: the refinement's implicit adjoint and the
calibration), on the TUNING characters with landmark ground truth (MakeHuman's rule rigs and
CesiumMan's rig, benchmarks/corpus.py's split); reported on the VALIDATION characters with artists'
rigs (CD-J2J, % of the largest extent) and on the tuning characters (landmark error, % of height).

    python examples/learn_template.py [--steps N]

The loss is the mean landmark distance in % of the height; the parameters are the template's rest
positions and the logarithms of the seven term weights, moved by Adam. The calibration's plan (the
mesh edges its sections cross) is found again at every step, at the current refined joints.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

TUNING = ("mh_base", "mh_male_young", "mh_female_young", "mh_female_child", "CesiumMan")
VALIDATION = ("godot_gdquest_mannequiny", "kaykit_mannequin_medium", "q_men_beach", "q_women_punk")
WEIGHTS = ("w_medial", "w_proportion", "w_symmetry", "w_direction", "w_anchor", "w_centre", "w_mirror")


class Character:
    """One character's fields, its ground truth and how to measure it."""

    def __init__(self, char):
        import rig_accuracy as acc

        from diffrig.diff import joints as J

        self.name = char.name
        self.p = J.problem(str(char.path))
        self.params, self.data = J.fields(self.p)
        sk_gt, skin = acc.read_gt(str(char.rig))
        m, sk = self.p.mesh, self.p.skeleton
        self.height = float(np.ptp(self.p.vertices[:, 1]))
        conv = acc.convention_of(sk_gt)
        self.landmarks = None
        if conv is not None and conv in ("cmu_mb", "cesium"):
            lms = acc._landmarks()["conventions"][conv]
            names = [lm for lm in acc.landmark_order() if lm in lms]
            self.landmarks = (np.array([sk.index(n) for n in names]),
                              m.from_input(np.array([sk_gt.positions[sk_gt.index(lms[n])] for n in names])))
        _, self.gt_weighted = acc.weighted_joints(sk_gt, skin)
        v_in = m.to_input(self.p.vertices)
        self.extent = float(np.ptp(v_in, axis=0).max())

    def plan(self, params):
        from diffrig.diff import joints as J

        return J.calibration(params, self.data, self.p)

    def loss(self, params, cal):
        """Mean landmark distance, % of the height."""
        import jax.numpy as jnp

        from diffrig.diff import joints as J

        idx, gt = self.landmarks
        x = J.joints(params, self.data, cal)
        return jnp.mean(jnp.sqrt(((x[idx] - gt) ** 2).sum(-1) + 1e-12)) / self.height * 100.0

    def measure(self, params) -> dict:
        import rig_accuracy as acc

        from diffrig.diff import joints as J

        x = np.asarray(J.joints(params, self.data, self.plan(params)), np.float64)
        out = {"cd_j2j": acc.chamfer_j2j(self.p.mesh.to_input(x), self.gt_weighted) / self.extent * 100.0}
        if self.landmarks is not None:
            idx, gt = self.landmarks
            out["landmark"] = float(np.linalg.norm(x[idx] - gt, axis=1).mean() / self.height * 100.0)
        return out


def with_theta(params, theta):
    import jax.numpy as jnp

    template, logw = theta
    return params._replace(template=template, **{k: jnp.exp(logw[i]) for i, k in enumerate(WEIGHTS)})


def report(label, chars, theta) -> None:
    for c in chars:
        m = c.measure(with_theta(c.params, theta))
        parts = [f"{k} {v:.3f} %" for k, v in m.items()]
        print(f"  {label:7s} {c.name:26s} " + ", ".join(parts))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--lr", type=float, default=0.0005, help="Adam step on template positions (heights)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    from diffrig import diff

    diff.persistent_cache()
    import jax
    import jax.numpy as jnp

    import corpus

    by_name = {c.name: c for c in corpus.characters()}
    for n in TUNING + VALIDATION:
        if n not in by_name or not by_name[n].path.is_file():
            print(f"{n}: not in ../shared/data", file=sys.stderr)
            return 2
    assert all(by_name[n].split == "tuning" for n in TUNING)
    assert all(by_name[n].split == "validation" for n in VALIDATION)
    tuning = [Character(by_name[n]) for n in TUNING]
    validation = [Character(by_name[n]) for n in VALIDATION]
    p0 = tuning[0].params
    theta = (p0.template, jnp.log(jnp.stack([getattr(p0, k) for k in WEIGHTS])))
    print(f"set up {len(tuning)} tuning and {len(validation)} validation characters in "
          f"{time.perf_counter() - t0:.0f} s")

    def total(theta, cals):
        return sum(c.loss(with_theta(c.params, theta), cal) for c, cal in zip(tuning, cals)) / len(tuning)

    grad_fn = jax.value_and_grad(total)
    lrs = (args.lr, 10 * args.lr)  # log-weights move 10× faster than positions
    m = jax.tree_util.tree_map(jnp.zeros_like, theta)
    v = jax.tree_util.tree_map(jnp.zeros_like, theta)
    start = None
    for step in range(args.steps + 1):
        cals = [c.plan(with_theta(c.params, theta)) for c in tuning]
        value, g = grad_fn(theta, cals)
        if step == 0:
            start = (theta, float(value))
        print(f"step {step:2d}: tuning landmark loss {float(value):.3f} % of height "
              f"({time.perf_counter() - t0:.0f} s)")
        if step == args.steps:
            break
        m = jax.tree_util.tree_map(lambda a, b: 0.9 * a + 0.1 * b, m, g)
        v = jax.tree_util.tree_map(lambda a, b: 0.999 * a + 0.001 * b * b, v, g)
        k = step + 1
        theta = tuple(t - lr * (mi / (1 - 0.9 ** k)) / (jnp.sqrt(vi / (1 - 0.999 ** k)) + 1e-8)
                      for t, lr, mi, vi in zip(theta, lrs, m, v))
    print("before (the default template and weights):")
    report("tuning", tuning, start[0])
    report("valid.", validation, start[0])
    print("after:")
    report("tuning", tuning, theta)
    report("valid.", validation, theta)
    cd = lambda th: np.mean([c.measure(with_theta(c.params, th))["cd_j2j"] for c in validation])
    print(f"VALIDATION mean CD-J2J: before {cd(start[0]):.3f} %, after {cd(theta):.3f} % of the extent")
    w = np.exp(np.asarray(theta[1]))
    print("learned weights: " + ", ".join(f"{k} {x:.3g}" for k, x in zip(WEIGHTS, w)))
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
