#!/usr/bin/env python
"""Fit the template's proportions to a mesh by gradient descent through the differentiable refinement.

    python examples/fit_template.py [--mesh mh_base] [--steps 30] [-o fitted_template.json]

The discrete stages (discretize, A* embedding) run once; then the template's rest positions are
optimised (Adam, written out below) so that the landmark joints `diffrig.rig` would return for the mesh come close to
its ground-truth rig (MakeHuman's `*_cmu_mb_rig.txt`, landmarks named in ../shared/data/landmarks.json).
The loss is the mean squared landmark distance in the normalised frame, plus `--prior` times the mean
squared offset of the template from the default one; its gradient with respect to the template flows
through the Levenberg-Marquardt solve by the implicit function theorem. Gradients are symmetrised, so
the template stays left-right symmetric.

The joints are `diffrig.diff.joints.joints`: the refinement's solve (optimistix's implicit adjoint)
and the landmark calibration, i.e. the joints `diffrig.rig` returns; the calibration's plan (the mesh
edges its sections cross) is found again at each step's refined joints.

At the end the kept template is evaluated twice: refined on the same discrete embedding (what was
optimised), and through the whole `diffrig.rig(mesh, template=fitted)`, where the A* search sees
the new template too and may choose another embedding; without the prior that second number gets
worse, not better. Writes the fitted template (Skeleton.to_dict format, usable with
`diffrig rig --template`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def ground_truth(name: str):
    """Landmark name -> ground-truth joint position (input coordinates) for a MakeHuman shape."""
    import diffrig

    conv = json.loads((DATA / "landmarks.json").read_text())["conventions"]["cmu_mb"]
    sk, _ = diffrig.read_rignet(DATA / "meshes" / "makehuman" / name / f"{name}_cmu_mb_rig.txt")
    return {lm: sk.positions[sk.index(j)] for lm, j in conv.items()}


def landmark_error_pct(x, idx, gt_n, height) -> np.ndarray:
    """Per-landmark distance, % of the mesh height (both in the normalised frame)."""
    return np.linalg.norm(np.asarray(x)[idx] - gt_n, axis=1) / height * 100.0


def symmetrise(g, mirror: np.ndarray):
    """Average each joint's gradient with its mirror partner's (x flipped): the template stays symmetric."""
    flip = np.array([-1.0, 1.0, 1.0], np.float32)
    return 0.5 * (g + g[mirror] * flip)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", default="mh_base", help="MakeHuman shape (mh_base, mh_male_young, ...)")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--lr", type=float, default=0.004, help="Adam step size (template units: height 1)")
    ap.add_argument("--prior", type=float, default=0.1,
                    help="weight of a pull of the template towards the default one (mean squared offset)")
    ap.add_argument("--max-solver-steps", type=int, default=100)
    ap.add_argument("--no-rig", action="store_true", help="skip the final full diffrig.rig check")
    ap.add_argument("-o", "--out", default="fitted_template.json")
    args = ap.parse_args(argv)

    import diffrig
    from diffrig import diff

    diff.persistent_cache()
    import jax
    import jax.numpy as jnp

    from diffrig.diff import joints as J

    t_start = time.perf_counter()
    path = DATA / "meshes" / "makehuman" / args.mesh / f"{args.mesh}.obj"
    mesh = diffrig.load_mesh(path)
    template = diffrig.humanoid()
    problem = J.problem(mesh, template)
    params, data = J.fields(problem)
    print(f"{args.mesh}: discrete stages {time.perf_counter() - t_start:.1f} s")

    gt = ground_truth(args.mesh)
    names = [lm for lm in diffrig.LANDMARKS if lm in gt]
    idx = jnp.asarray([template.index(n) for n in names])
    gt_n = jnp.asarray(mesh.from_input(np.array([gt[n] for n in names])), jnp.float32)
    height = mesh.height
    tpl_default = params.template
    solve = dict(max_steps=args.max_solver_steps)

    def loss(tpl, cal):
        x = J.joints(params._replace(template=tpl), data, cal, **solve)
        fit = jnp.mean(jnp.sum((x[idx] - gt_n) ** 2, axis=-1))
        return fit + args.prior * jnp.mean(jnp.sum((tpl - tpl_default) ** 2, axis=-1)), x

    vg = jax.value_and_grad(loss, has_aux=True)
    plan = lambda tpl: J.calibration(params._replace(template=tpl), data, problem, **solve)
    tpl = params.template
    (loss0, x0), g = vg(tpl, plan(tpl))
    err0 = landmark_error_pct(x0, idx, gt_n, height)
    print(f"initial loss {float(loss0):.3e}, landmark error {err0.mean():.2f} % "
          f"(max {err0.max():.2f} %)   [{time.perf_counter() - t_start:.1f} s]")

    mirror = template.mirror_of()
    m = jnp.zeros_like(tpl)
    v = jnp.zeros_like(tpl)
    b1, b2, eps = 0.9, 0.999, 1e-8
    best = (float(loss0), tpl, x0)
    for step in range(1, args.steps + 1):
        t = time.perf_counter()
        g = symmetrise(g, mirror)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        tpl = tpl - args.lr * (m / (1 - b1 ** step)) / (jnp.sqrt(v / (1 - b2 ** step)) + eps)
        (loss, x), g = vg(tpl, plan(tpl))
        if float(loss) < best[0]:
            best = (float(loss), tpl, x)
        err = landmark_error_pct(x, idx, gt_n, height)
        print(f"step {step:3d}  loss {float(loss):.3e}  landmark error {err.mean():.2f} %  "
              f"({time.perf_counter() - t:.1f} s)", flush=True)

    loss_b, tpl_b, _ = best
    # evaluate the kept template as the pipeline would (its solve starts from the discrete embedding)
    x_b = J.joints(params._replace(template=tpl_b), data, plan(tpl_b), **solve)
    err1 = landmark_error_pct(x_b, idx, gt_n, height)
    fitted = template.with_positions(np.asarray(tpl_b, np.float64))
    Path(args.out).write_text(json.dumps(fitted.to_dict(), indent=1))
    print(f"\nbest step's loss {float(loss0):.3e} -> {loss_b:.3e}; "
          f"landmark error {err0.mean():.2f} % -> {err1.mean():.2f} % of the height")
    print("per landmark (%):")
    for n, a, b in zip(names, err0, err1):
        print(f"  {n:>15s} {a:6.2f} -> {b:6.2f}")
    print(f"wrote {args.out}")

    if not args.no_rig:  # the whole pipeline with the fitted template (the A* search sees it too)
        r = diffrig.rig(mesh, template=fitted)
        e_rig = np.array([np.linalg.norm(r.joint(n) - gt[n]) for n in names]) / mesh.input_height * 100
        emb_d = r.diagnostics.get("embedding", {})
        print(f"diffrig.rig(template=fitted), A* included: landmark error {e_rig.mean():.2f} % "
              f"(default template: {err0.mean():.2f} %); A* penalty {emb_d.get('penalty', float('nan')):.3f}"
              + (f" ({emb_d['warning']})" if "warning" in emb_d else ""))
    print(f"total {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
