"""Finite-difference checks (float64) of the four gradients of the differentiable layer
(`diffrig.diff`), on the small low-poly character and a CMU walk:

  (a) the joints `diffrig.rig` returns w.r.t. the template positions (refinement + calibration),
  (b) bone-heat skin weights w.r.t. the joint positions (sparse solve, adjoint from its factor),
  (c) foot sliding of a retargeted walk w.r.t. the character's leg length (IK, implicit adjoint),
  (d) fitted skin weights w.r.t. the joint positions (the fit's minimum, implicit adjoint).

Each line: `max relative error X` over random directions (goal ≤ 1e-3).

    python examples/grad_check.py [MESH] [BVH]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MESH = DATA / "meshes" / "lowpoly" / "human_male.obj"
CLIP = DATA / "bvh" / "cmu_12_01_walk.bvh"


def main(mesh=MESH, clip=CLIP) -> int:
    import numpy as np

    from diffrig import diff

    diff.persistent_cache()
    from diffrig.diff import check, joints
    from diffrig.motion import read_bvh
    from diffrig.motion.retarget import Target
    from diffrig.skin import skin, visibility_field

    for path in (mesh, clip):
        if not Path(path).is_file():
            print(f"{path}: file not found", file=sys.stderr)
            return 2
    t = time.perf_counter()
    p = joints.problem(str(mesh))
    a = check.joints_check(p)
    print(f"(a) joints w.r.t. template:       max relative error {a['error']:.2e}")
    params, data = joints.fields(p)
    x = np.asarray(joints.joints(params, data, joints.calibration(params, data, p)), np.float64)
    v, f, sk = p.vertices, p.faces, p.skeleton  # the normalised frame, the joints diffrig.rig returns
    depth_at, tol = visibility_field(v, f)
    b = check.heat_check(v, f, sk, x, depth_at, tol)
    print(f"(b) bone heat w.r.t. joints:      max relative error {b['error']:.2e}")
    target = Target(sk.names, sk.parents, x, float(v[:, 1].min()), float(np.ptp(v[:, 1])))
    c = check.retarget_check(target, read_bvh(str(clip)))
    print(f"(c) foot sliding w.r.t. legs:     max relative error {c['error']:.2e}")
    start = skin(p.mesh, sk, "learned", positions=x).matrix  # where the fitted method starts
    d = check.fit_check(v, f, sk, x, start)
    print(f"(d) fitted weights w.r.t. joints: max relative error {d['error']:.2e}")
    print(f"({time.perf_counter() - t:.0f} s)")
    return 0 if max(a["error"], b["error"], c["error"], d["error"]) <= 1e-3 else 1


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
