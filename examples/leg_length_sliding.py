"""How foot sliding depends on a character's leg length, by differentiating through the retargeting
and its IK (`diffrig.diff.retarget`: the legs' Levenberg–Marquardt solves with the implicit adjoint),
checked against central finite differences (float64).

    python examples/leg_length_sliding.py [MESH] [BVH] [--frames N]

The character's legs are scaled about the hips by s (s = 1: the rig as made); the clip's root path
scales with the leg length, the feet are held where their contacts began and the IK puts them there.
Printed: the sliding of the held ankles (heights per second) at s = 0.9, 1, 1.1, and d sliding / d s
at s = 1 from jax.grad and from finite differences.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mesh", nargs="?", default=str(DATA / "meshes" / "cesium" / "CesiumMan.glb"))
    ap.add_argument("clip", nargs="?", default=str(DATA / "bvh" / "cmu_12_01_walk.bvh"))
    ap.add_argument("--frames", type=int, default=120)
    args = ap.parse_args(argv)
    for path in (args.mesh, args.clip):
        if not Path(path).is_file():
            print(f"{path}: file not found", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    import diffrig
    from diffrig import diff

    diff.persistent_cache()
    import jax
    import jax.numpy as jnp

    from diffrig.diff import check
    from diffrig.diff import retarget as R
    from diffrig.motion import read_bvh
    from diffrig.motion.retarget import Target

    target = Target.from_rig(diffrig.rig(args.mesh, skin=None))
    with check.float64():
        clip = R.prepare(target, read_bvh(args.clip), slice(0, args.frames))
        joints = jnp.asarray(target.positions)

        def sliding(s):
            j = R.scale_legs(joints, clip, s)
            rot, root = R.retarget(j, clip, rtol=1e-10, atol=1e-12, max_steps=200)
            return R.foot_sliding(j, rot, root, clip)

        f = jax.jit(sliding)
        for s in (0.9, 1.0, 1.1):
            print(f"legs × {s:.1f}: sliding of the held ankles {float(f(s)):.5f} heights/s")
        grad = float(jax.jit(jax.grad(sliding))(1.0))
        eps = 1e-5
        fd = (float(f(1.0 + eps)) - float(f(1.0 - eps))) / (2 * eps)
    print(f"d sliding / d leg scale at 1: jax.grad (IK implicit adjoint) {grad:.6f}, "
          f"finite differences {fd:.6f} (relative difference {abs(grad - fd) / abs(fd):.1e})")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
