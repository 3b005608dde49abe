#!/usr/bin/env python
"""Learn a skin-weight prior (an artist's conventions) from one rigged example, and use it.

    python examples/learn_skin_prior.py [MESH RIG] [-o prior.json] [--check MESH2 RIG2]

MESH is a mesh file and RIG its RigNet `*_rig.txt` with the artist's skin weights (the default is
MakeHuman's base mesh and its CMU rig in ../shared/data, which is how diffrig's shipped `mh_base`
prior was made: `-o src/diffrig/data/priors/mh_base.json`). The prior is a sharpness and one bias per
joint on top of bone heat (`diffrig.skin.prior`); it applies to any character whose skeleton has the
same joint names:

    diffrig skin OTHER.obj --skeleton OTHER_rig.txt --method fitted --prior prior.json -o OUTDIR

--check skins a second rigged character with bone heat and with the prior and prints how far each
deforms from that character's own artist weights (mean over random poses, % of its height).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MH = REPO.parent / "shared" / "data" / "meshes" / "makehuman"


def example(mesh_path, rig_path):
    """(mesh, skeleton, artist weights in the mesh file's vertex order)."""
    import diffrig
    from diffrig.skeleton import read_rignet, rignet_weights

    mesh = diffrig.load_mesh(mesh_path)
    sk, skin = read_rignet(rig_path)
    return mesh, sk, rignet_weights(skin, sk, len(mesh.input_to_vertex))


def deformation(mesh, sk, W_welded, W_true_input) -> float:
    from diffrig.skin import Weights, metrics

    v = mesh.vertices[mesh.input_to_vertex]
    T = metrics.random_poses(sk.parents, mesh.from_input(sk.positions), 20, 40.0, seed=0)
    W = Weights(W_welded, sk.names, "check").for_input(mesh)
    return metrics.deformation_error(v, W, W_true_input, T, float(np.ptp(v[:, 1])))["mean_pct"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mesh", nargs="?", default=str(MH / "mh_base" / "mh_base.obj"))
    ap.add_argument("rig", nargs="?", default=str(MH / "mh_base" / "mh_base_cmu_mb_rig.txt"))
    ap.add_argument("-o", "--out", default="prior.json")
    ap.add_argument("--name", default=None, help="the prior's name (default: the mesh file's stem)")
    ap.add_argument("--check", nargs=2, metavar=("MESH2", "RIG2"))
    args = ap.parse_args(argv)
    for p in [args.mesh, args.rig] + (args.check or []):
        if not Path(p).is_file():
            print(f"learn_skin_prior: {p}: no such file", file=sys.stderr)
            return 2
    from diffrig.skin import skin
    from diffrig.skin.learn import learn_prior
    from diffrig.skin.prior import load_prior

    mesh, sk, W = example(args.mesh, args.rig)
    prior = learn_prior(mesh, sk, W, name=args.name or Path(args.mesh).stem)
    prior.save(args.out)
    s = prior.source
    print(f"{args.out}: sharpness {prior.sharpness:.3f}, {len(prior.biases)} joint biases; on the example "
          f"{s['loss_before_pct']:.3f} → {s['loss_after_pct']:.3f} %H mean deformation ({s['steps']} BFGS steps)")
    if args.check:
        mesh2, sk2, W2 = example(*args.check)
        heat = skin(mesh2, sk2, "heat").matrix
        with_prior = load_prior(args.out).apply(heat, sk2.names)
        print(f"{args.check[0]}: bone heat {deformation(mesh2, sk2, heat, W2):.3f} %H, "
              f"with the prior {deformation(mesh2, sk2, with_prior, W2):.3f} %H")
    return 0


if __name__ == "__main__":
    sys.exit(main())
