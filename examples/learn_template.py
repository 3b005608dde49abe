"""Learn the template's proportions and the refinement energy's weights by gradient descent through
the joints `diffrig.rig` returns (`diffrig.diff.joints`: the refinement's implicit adjoint and the
calibration), on TUNING characters (MakeHuman's rule rigs: landmarks; CesiumMan's and two
Mesh2Motion rigs: landmarks where named and CD-J2J; benchmarks/corpus.py's split); reported on the VALIDATION characters with artists'
rigs (CD-J2J, % of the largest extent) and on the tuning characters (landmark error, % of height).

    python examples/learn_template.py [--steps N] [--template]

The loss is the mean landmark distance in % of the height plus, for artists' rigs, CD-J2J in % of
the largest extent, averaged over the characters; the parameters are the logarithms of the seven
term weights and, with --template, the template's rest positions (gradients symmetrised
left-right), moved by Adam. The calibration's plan (the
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

TUNING = ("mh_base", "mh_male_young", "mh_female_young", "mh_female_child", "CesiumMan", "m2m_quaternius_male",
          "m2m_kenney_zombie")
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
        self.artist = not char.rule_rig
        self.gt_n = m.from_input(np.asarray(self.gt_weighted, np.float64))  # normalised frame
        self.extent_n = float(np.ptp(self.p.vertices, axis=0).max())

    def plan(self, params):
        from diffrig.diff import joints as J

        return J.calibration(params, self.data, self.p)

    def loss(self, params, cal):
        """Mean landmark distance (% of the height) where the rig names landmarks, plus CD-J2J (% of
        the largest extent) where it is an artist's."""
        import jax.numpy as jnp

        from diffrig.diff import joints as J

        x = J.joints(params, self.data, cal)
        out = 0.0
        if self.landmarks is not None:
            idx, gt = self.landmarks
            out = out + jnp.mean(jnp.sqrt(((x[idx] - gt) ** 2).sum(-1) + 1e-12)) / self.height * 100.0
        if self.artist:
            d = jnp.sqrt(((x[:, None, :] - self.gt_n[None]) ** 2).sum(-1) + 1e-12)
            out = out + 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean()) / self.extent_n * 100.0
        return out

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
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--lr", type=float, default=0.0005, help="Adam step on template positions (heights)")
    ap.add_argument("--weights-lr", type=float, default=0.1, help="Adam step on the log-weights")
    ap.add_argument("--template", action="store_true",
                    help="learn the template's rest positions too (fits the tuning characters better, "
                         "the validation ones worse)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    from diffrig import diff

    diff.persistent_cache()
    import jax
    import jax.numpy as jnp

    import corpus

    found = corpus.named_or_none(TUNING, VALIDATION, need_rig=False)
    if found is None:
        return 2
    tuning, validation = ([Character(c) for c in part] for part in found)
    p0 = tuning[0].params
    theta = (p0.template, jnp.log(jnp.stack([getattr(p0, k) for k in WEIGHTS])))
    print(f"set up {len(tuning)} tuning and {len(validation)} validation characters in "
          f"{time.perf_counter() - t0:.0f} s")

    mirror = tuning[0].p.skeleton.mirror_of()
    flip = jnp.asarray([-1.0, 1.0, 1.0])

    def total(theta, cals):
        return sum(c.loss(with_theta(c.params, theta), cal) for c, cal in zip(tuning, cals)) / len(tuning)

    grad_fn = jax.value_and_grad(total)
    lrs = (args.lr if args.template else 0.0, args.weights_lr)
    m = jax.tree_util.tree_map(jnp.zeros_like, theta)
    v = jax.tree_util.tree_map(jnp.zeros_like, theta)
    start = None
    for step in range(args.steps + 1):
        cals = [c.plan(with_theta(c.params, theta)) for c in tuning]
        value, g = grad_fn(theta, cals)
        g = (0.5 * (g[0] + g[0][mirror] * flip), g[1])  # the template stays left-right symmetric
        if step == 0:
            start = (theta, float(value))
        print(f"step {step:2d}: tuning loss (landmark + CD-J2J) {float(value):.3f} % of height "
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
