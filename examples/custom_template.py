#!/usr/bin/env python
"""Rig a mesh with a custom skeleton template: an 18-joint humanoid (no spine, head, clavicle, wrist
or toe joints; the default template has 26).

    python examples/custom_template.py [MESH] [-o simple18.json] [--png rig.png]

The template is written as a plain dictionary (`Skeleton.from_dict` format): joint names with their
parents and rest positions in units of standing height (feet at y = 0, head top at y = 1, A-pose,
facing +Z, the character's left at +X), the joints that should be lowest ("feet") and the joints that
may only sit on the largest spheres ("fat"). Mirrored pairs come from the left_/right_ prefixes.
The JSON file it writes works with the command line too:

    diffrig rig MESH -o OUTDIR --template simple18.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MESHES = [REPO / "src" / "diffrig" / "data" / "default.obj",
                  REPO.parent / "shared" / "data" / "meshes" / "lowpoly" / "human_female.obj"]

# (name, parent, position) of the left side; the right side mirrors x
LEFT = [
    ("shoulder", "chest", (0.105, 0.815, 0.000)),
    ("elbow", "shoulder", (0.225, 0.676, -0.005)),
    ("hand_end", "elbow", (0.388, 0.481, 0.010)),  # forearm and hand as one bone
    ("hip", "hips", (0.065, 0.515, 0.000)),
    ("knee", "hip", (0.080, 0.285, 0.010)),
    ("ankle", "knee", (0.090, 0.039, -0.015)),
    ("foot_end", "ankle", (0.098, 0.005, 0.130)),  # one foot bone to the toe tip: no toe joint
]
CENTRE = [
    ("hips", None, (0.0, 0.540, 0.000)),
    ("chest", "hips", (0.0, 0.740, -0.005)),  # branch point of neck and arms
    ("neck", "chest", (0.0, 0.845, -0.005)),
    ("head_end", "neck", (0.0, 1.000, 0.000)),  # one neck-to-head-top bone: no head joint
]


def simple18() -> dict:
    joints = [{"name": n, "parent": p, "position": list(x)} for n, p, x in CENTRE]
    for side, sx in (("left_", 1.0), ("right_", -1.0)):
        for n, p, (x, y, z) in LEFT:
            parent = p if p in ("hips", "chest") else side + p
            joints.append({"name": side + n, "parent": parent, "position": [sx * x, y, z]})
    return {"joints": joints, "feet": ["left_foot_end", "right_foot_end"], "fat": ["hips", "chest"]}


def check_structure(sk) -> list[str]:
    """The parts Pinocchio's reduced skeleton needs: a root, a branch for neck and arms, five ends."""
    import diffrig

    red = diffrig.reduce(sk)
    kept = {sk.names[j] for j in red.joints}
    need = {"hips", "chest", "head_end", "left_hand_end", "right_hand_end", "left_foot_end", "right_foot_end"}
    problems = [f"reduced skeleton lacks {n}" for n in sorted(need - kept)]
    if sk.names[0] != "hips":
        problems.append("root is not hips")
    return problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mesh", nargs="?", help="mesh file (default: the demo mesh)")
    ap.add_argument("-o", "--out", default="simple18.json", help="where to write the template JSON")
    ap.add_argument("--png", help="also draw the rig (as examples/rig_and_plot.py does)")
    args = ap.parse_args(argv)

    import diffrig

    template = diffrig.Skeleton.from_dict(simple18())
    problems = check_structure(template)
    if problems:
        print("custom_template: " + "; ".join(problems), file=sys.stderr)
        return 1
    red = diffrig.reduce(template)
    print(f"template: {len(template)} joints, reduced skeleton: "
          + ", ".join(template.names[j] for j in red.joints))
    print("mirrored pairs:", ", ".join(f"{template.names[a]}/{template.names[b]}" for a, b in template.symmetric))
    Path(args.out).write_text(json.dumps(template.to_dict(), indent=1))
    assert diffrig.Skeleton.load(args.out).names == template.names  # the file reads back

    mesh = Path(args.mesh) if args.mesh else next((p for p in DEFAULT_MESHES if p.exists()), None)
    if mesh is None:
        print("custom_template: no mesh given and no default mesh found", file=sys.stderr)
        return 2
    try:
        r = diffrig.rig(mesh, template=template)
    except (diffrig.MeshError, diffrig.RigError) as exc:
        print(f"custom_template: {exc}", file=sys.stderr)
        return 2
    print(f"\n{mesh.name}: rigged in {r.timings_s['total']:.2f} s; joints in the mesh's coordinates:")
    for name, parent, pos in zip(r.skeleton.names, r.skeleton.parents, r.positions):
        up = r.skeleton.names[parent] if parent >= 0 else "-"
        print(f"  {name:>15s}  ({up:>13s})  {pos[0]:9.4f} {pos[1]:9.4f} {pos[2]:9.4f}")
    if args.png:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from rig_and_plot import plot_rig

        plot_rig(r, Path(args.png), f"{mesh.name} (custom {len(template)}-joint template)")
        print(f"drew {args.png}")
    print(f"\nwrote {args.out}; use it with: diffrig rig {mesh} -o OUTDIR --template {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
