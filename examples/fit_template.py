#!/usr/bin/env python
"""Fit the template's proportions to a mesh by gradient descent through the differentiable refinement.

    python examples/fit_template.py [--mesh mh_base] [--steps 30] [-o fitted_template.json]

The discrete stages (discretize, A* embedding) run once; then the template's rest positions are
optimised (Adam, written out below) so that the *refined* landmark joints of the mesh come close to
its ground-truth rig (MakeHuman's `*_cmu_mb_rig.txt`, landmarks named in ../shared/data/landmarks.json).
The loss is the mean squared landmark distance in the normalised frame, plus `--prior` times the mean
squared offset of the template from the default one; its gradient with respect to the template flows
through the Levenberg-Marquardt solve by the implicit function theorem. Gradients are symmetrised, so
the template stays left-right symmetric.

Two ways to get that gradient (--adjoint):
- library: `jax.grad` straight through `refine.solve` (optimistix's implicit adjoint);
- manual: a `jax.custom_vjp` around `refine.solve` whose backward pass solves the implicit-function
  system with the Hessian of `refine.energy` over the joints that move (the fallback for versions
  of `refine` whose own adjoint is singular in the fixed leaf joints' coordinates);
- auto (default): library, falling back to manual if the library's adjoint fails.

At the end the kept template is evaluated twice: refined on the same discrete embedding (what was
optimised), and through the whole `diffrig.rig(mesh, template=fitted)`, where the A* search sees
the new template too and may choose another embedding; without the prior that second number gets
worse, not better. Writes the fitted template (Skeleton.to_dict format, usable with
`diffrig rig --template`).
"""

from __future__ import annotations

import argparse
import json
import logging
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


def make_refined_manual(params, data, y0_holder, max_steps):
    """template -> refined joints, with a hand-written implicit-function-theorem backward pass.

    At the minimum y* of E(y; θ) over the joints that move, ∇_y E = 0, so dy*/dθ = -H⁻¹ ∂(∇_y E)/∂θ
    with H the Hessian of `refine.energy`; the backward pass solves H v = x̄ and returns -vᵀ ∂(∇_y E)/∂θ.
    """
    import jax
    import jax.numpy as jnp

    from diffrig import refine

    if hasattr(data, "free_index"):  # energy's unknowns are the moving joints only
        moving = data.free_index
        to_y = lambda u, x: u
    else:  # energy takes all joints and overwrites the fixed ones (so H is singular in those)
        moving = jnp.asarray(np.flatnonzero(np.asarray(data.free) > 0))
        to_y = lambda u, x: x.at[moving].set(u)

    def grad_u(u, x, tpl):  # ∇ of the energy with respect to the moving joints, flattened
        e = lambda uu: refine.energy(to_y(uu, x), (params._replace(template=tpl), data))
        return jax.grad(e)(u).ravel()

    @jax.jit
    def backward(x, tpl, xbar):
        u = x[moving]
        h = jax.jacfwd(lambda uf: grad_u(uf.reshape(u.shape), x, tpl))(u.ravel())
        v = jnp.linalg.solve(h, xbar[moving].ravel())
        _, vjp = jax.vjp(lambda t: grad_u(u, x, t), tpl)
        return (-vjp(v)[0],)

    @jax.custom_vjp
    def refined(tpl):
        x, _, _ = refine.solve(params._replace(template=tpl), data, y0_holder[0], max_steps)
        return x

    def fwd(tpl):
        x = refined(tpl)
        return x, (x, tpl)

    def bwd(res, xbar):
        x, tpl = res
        return backward(x, tpl, xbar)

    refined.defvjp(fwd, bwd)
    return refined


def make_refined_library(params, data, y0_holder, max_steps):
    from diffrig import refine

    def refined(tpl):
        x, _, _ = refine.solve(params._replace(template=tpl), data, y0_holder[0], max_steps)
        return x

    return refined


def symmetrise(g, mirror: np.ndarray):
    """Average each joint's gradient with its mirror partner's (x flipped): the template stays symmetric."""
    flip = np.array([-1.0, 1.0, 1.0], np.float32)
    return 0.5 * (g + g[mirror] * flip)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", default="mh_base", help="MakeHuman shape (mh_base, mh_male_young, ...)")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--lr", type=float, default=0.004, help="Adam step size (template units: height 1)")
    ap.add_argument("--adjoint", choices=("auto", "library", "manual"), default="auto")
    ap.add_argument("--prior", type=float, default=0.1,
                    help="weight of a pull of the template towards the default one (mean squared offset)")
    ap.add_argument("--cold-start", action="store_true",
                    help="start every solve from the discrete embedding (slower; default: previous solution)")
    ap.add_argument("--max-solver-steps", type=int, default=100)
    ap.add_argument("--no-rig", action="store_true", help="skip the final full diffrig.rig check")
    ap.add_argument("-o", "--out", default="fitted_template.json")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import diffrig
    from diffrig import discretize, embed, refine

    t_start = time.perf_counter()
    path = DATA / "meshes" / "makehuman" / args.mesh / f"{args.mesh}.obj"
    mesh = diffrig.load_mesh(path)
    template = diffrig.humanoid()
    disc = discretize.discretize(mesh.vertices, mesh.faces)
    emb = embed.embed(disc, template, mesh.vertices)
    params, data = refine.build(disc, template, emb.positions, mesh.vertices, mesh.faces)
    print(f"{args.mesh}: discrete stages {time.perf_counter() - t_start:.1f} s")

    gt = ground_truth(args.mesh)
    names = [lm for lm in diffrig.LANDMARKS if lm in gt]
    idx = jnp.asarray([template.index(n) for n in names])
    gt_n = jnp.asarray(mesh.from_input(np.array([gt[n] for n in names])), jnp.float32)
    height = mesh.height
    # warm start: each solve starts from the previous step's solution (the discrete embedding first);
    # the implicit gradient does not depend on the starting point, only on the minimum reached
    y_emb = jnp.asarray(emb.positions, jnp.float32)
    y0_holder = [y_emb]
    tpl_default = params.template

    def make_loss(refined):
        def loss(tpl):
            x = refined(tpl)
            fit = jnp.mean(jnp.sum((x[idx] - gt_n) ** 2, axis=-1))
            return fit + args.prior * jnp.mean(jnp.sum((tpl - tpl_default) ** 2, axis=-1)), x
        return jax.value_and_grad(loss, has_aux=True)

    tpl = params.template
    mode = args.adjoint
    vg = make_loss((make_refined_manual if mode == "manual" else make_refined_library)(
        params, data, y0_holder, args.max_solver_steps))
    quiet = logging.getLogger("jax._src.callback")  # it logs the failing callback's whole traceback
    level = quiet.level
    if mode == "auto":
        quiet.setLevel(logging.CRITICAL)
    try:
        (loss0, x0), g = vg(tpl)
        jax.block_until_ready(g)
        if mode == "auto":
            mode = "library"
    except Exception as exc:  # optimistix's adjoint raises (through a callback) if its linear solve fails
        if mode != "auto":
            raise
        first = str(exc).strip().splitlines()
        print("library adjoint failed (" + next((ln for ln in first if "non-finite" in ln or "Error" in ln),
                                                type(exc).__name__)[:120] + "); using the manual adjoint")
        mode = "manual"
        vg = make_loss(make_refined_manual(params, data, y0_holder, args.max_solver_steps))
        (loss0, x0), g = vg(tpl)
    finally:
        quiet.setLevel(level)
    err0 = landmark_error_pct(x0, idx, gt_n, height)
    print(f"adjoint: {mode}; initial loss {float(loss0):.3e}, landmark error {err0.mean():.2f} % "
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
        (loss, x), g = vg(tpl)
        if not args.cold_start:
            y0_holder[0] = x
        if float(loss) < best[0]:
            best = (float(loss), tpl, x)
        err = landmark_error_pct(x, idx, gt_n, height)
        print(f"step {step:3d}  loss {float(loss):.3e}  landmark error {err.mean():.2f} %  "
              f"({time.perf_counter() - t:.1f} s)", flush=True)

    loss_b, tpl_b, _ = best
    # evaluate the kept template as the pipeline would: one solve from the discrete embedding
    x_b, _, _ = refine.solve(params._replace(template=tpl_b), data, y_emb, args.max_solver_steps)
    err1 = landmark_error_pct(x_b, idx, gt_n, height)
    fitted = template.with_positions(np.asarray(tpl_b, np.float64))
    Path(args.out).write_text(json.dumps(fitted.to_dict(), indent=1))
    print(f"\nbest step's loss {float(loss0):.3e} -> {loss_b:.3e}; solved again from the discrete embedding, "
          f"refined landmark error {err0.mean():.2f} % -> {err1.mean():.2f} % of the height")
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
