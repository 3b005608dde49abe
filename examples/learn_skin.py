"""Learn skin conventions through the bone-heat solve (`diffrig.diff.heat`): the heat constant c per
body part (how strongly a part's bones heat the surface against diffusion: how far its region
reaches and how sharp its blends are) and the bones' length (segments scaled about their middles),
by gradient descent on the deformation error against artists' weights, on TUNING characters with
artists' rigs (benchmarks/corpus.py's split); reported on VALIDATION characters before and after.

    python examples/learn_skin.py [--steps N]

Each character is skinned on its artist's own skeleton (as benchmarks/bench_skin.py does). The loss
is the linear-blend deformation error (the mean vertex distance, % of the height) between its
weights and the artist's under random poses (`diffrig.skin.metrics.random_poses`; seed 1 here, the
reported figures use seed 0 and `diffrig.skin.metrics.deformation_error`). The gradient flows
through the sparse heat solve by its adjoint (one factorisation per character and step).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

TUNING = ("CesiumMan", "m2m_kenney_zombie", "m2m_quaternius_male", "m2m_big_buck_bunny")
VALIDATION = ("godot_gdquest_mannequiny", "kaykit_mannequin_medium", "q_men_beach", "q_women_punk")
PARTS = ("torso", "arm", "hand", "leg", "foot", "head")  # by name keywords, checked in order below
KEYWORDS = (("hand", ("hand", "finger", "thumb", "index", "middle", "ring", "pinky", "wrist", "palm")),
            ("foot", ("foot", "toe", "ankle", "ball")),
            ("head", ("head", "neck", "jaw", "eye", "skull")),
            ("arm", ("arm", "elbow", "shoulder", "clavicle", "collar", "humerus")),
            ("leg", ("leg", "thigh", "knee", "calf", "shin", "hip", "upleg")))
SAMPLE = 2000  # vertices per character in the loss
POSES = 12


def part_of(name: str) -> int:
    low = name.lower()
    if "hips" in low or "pelvis" in low or "root" in low:
        return PARTS.index("torso")
    for part, words in KEYWORDS:
        if any(w in low for w in words):
            return PARTS.index(part)
    return PARTS.index("torso")


class Character:
    def __init__(self, char):
        import diffrig
        from diffrig.diff import heat as H
        from diffrig.skeleton import read_rignet, rignet_weights
        from diffrig.skin import metrics as MT
        from diffrig.skin import visibility_field

        self.name = char.name
        m = diffrig.load_mesh(char.path)
        sk, skin = read_rignet(char.rig)
        G = rignet_weights(skin, sk, len(m.input_to_vertex))
        first = np.full(len(m.vertices), -1)
        first[m.input_to_vertex[::-1]] = np.arange(len(m.input_to_vertex))[::-1]
        self.v = m.vertices
        self.G = np.asarray(G, np.float64)[first]  # welded vertex order
        self.height = float(np.ptp(self.v[:, 1]))
        x = m.from_input(sk.positions)
        depth_at, tol = visibility_field(m.vertices, m.faces)
        self.plan = H.plan(m.vertices, m.faces, sk.parents, x, sk.names, depth_at, tol, dtype=np.float32)
        self.x = x.astype(np.float32)
        self.parts = np.array([part_of(n) for n in sk.names])
        self.T_train = MT.random_poses(sk.parents, x, POSES, 40.0, seed=1).astype(np.float32)
        self.T_report = MT.random_poses(sk.parents, x, 20, 40.0, seed=0)
        rng = np.random.default_rng(0)
        self.sample = rng.choice(len(self.v), size=min(SAMPLE, len(self.v)), replace=False)

    def weights(self, theta):
        import jax.numpy as jnp

        from diffrig.diff import heat as H

        log_c, log_scale = theta
        return H.bone_heat(jnp.asarray(self.x), self.plan, heat=3.0 * jnp.exp(log_c)[self.parts],
                           bone_scale=jnp.exp(log_scale))

    def loss(self, theta):
        import jax.numpy as jnp

        W = self.weights(theta)[self.sample]
        v = jnp.asarray(self.v[self.sample], jnp.float32)
        vh = jnp.concatenate([v, jnp.ones((len(v), 1), v.dtype)], 1)
        T = jnp.asarray(self.T_train)
        blend = lambda w: jnp.einsum("nj,kjab,nb->kna", w, T, vh)
        d = blend(W) - blend(jnp.asarray(self.G[self.sample], jnp.float32))
        return jnp.sqrt((d * d).sum(-1) + 1e-12).mean() / self.height * 100.0

    def measure(self, theta) -> float:
        from diffrig.skin import metrics as MT

        W = np.asarray(self.weights(theta), np.float64)
        return MT.deformation_error(self.v, W, self.G, self.T_report, self.height)["mean_pct"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--lr", type=float, default=0.15)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    import jax
    import jax.numpy as jnp

    import corpus

    found = corpus.named_or_none(TUNING, VALIDATION, need_rig=True)
    if found is None:
        return 2
    tuning, validation = ([Character(c) for c in part] for part in found)
    theta = (jnp.zeros(len(PARTS)), jnp.zeros(()))
    start = theta
    print(f"set up in {time.perf_counter() - t0:.0f} s")
    grad_fn = jax.value_and_grad(lambda th: sum(c.loss(th) for c in tuning) / len(tuning))
    m = jax.tree_util.tree_map(jnp.zeros_like, theta)
    v = jax.tree_util.tree_map(jnp.zeros_like, theta)
    for step in range(args.steps + 1):
        value, g = grad_fn(theta)
        print(f"step {step:2d}: tuning loss {float(value):.3f} % of height ({time.perf_counter() - t0:.0f} s)")
        if step == args.steps:
            break
        m = jax.tree_util.tree_map(lambda a, b: 0.8 * a + 0.2 * b, m, g)
        v = jax.tree_util.tree_map(lambda a, b: 0.99 * a + 0.01 * b * b, v, g)
        k = step + 1
        theta = jax.tree_util.tree_map(
            lambda t, mi, vi: t - args.lr * (mi / (1 - 0.8 ** k)) / (jnp.sqrt(vi / (1 - 0.99 ** k)) + 1e-8),
            theta, m, v)
    for label, chars in (("TUNING", tuning), ("VALIDATION", validation)):
        before = [c.measure(start) for c in chars]
        after = [c.measure(theta) for c in chars]
        for c, b, a in zip(chars, before, after):
            print(f"  {label.lower():10s} {c.name:26s} deformation error {b:.3f} % -> {a:.3f} %")
        print(f"{label} mean deformation error: before {np.mean(before):.3f} %, after {np.mean(after):.3f} % "
              "of the height")
    c = 3.0 * np.exp(np.asarray(theta[0]))
    print("learned heat c per part: " + ", ".join(f"{p} {x:.2f}" for p, x in zip(PARTS, c))
          + f"; bone scale {float(np.exp(theta[1])):.3f}")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
