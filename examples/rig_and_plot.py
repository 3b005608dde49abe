#!/usr/bin/env python
"""Rig a mesh with diffrig and draw the skeleton inside it: front (X-Y) and side (Z-Y) views.

    python examples/rig_and_plot.py [MESH] [-o out.png]

MESH defaults to the bundled demo mesh (src/diffrig/data/default.obj), or, where that is missing, the
low-poly body ../shared/data/meshes/lowpoly/human_female.obj. The character's left (+X, joints named
left_*) is drawn in blue, its right in red, the centre line in black.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MESHES = [REPO / "src" / "diffrig" / "data" / "default.obj",
                  REPO.parent / "shared" / "data" / "meshes" / "lowpoly" / "human_female.obj"]
COLOURS = {"left": "tab:blue", "right": "tab:red", "centre": "black"}


def side_of(name: str) -> str:
    return "left" if name.startswith("left_") else "right" if name.startswith("right_") else "centre"


def draw(ax, verts, faces, sk, h: int, v: int, title: str) -> None:
    """The mesh's triangles as a light grey silhouette and the skeleton's bones, projected on axes (h, v)."""
    from matplotlib.collections import PolyCollection

    tri = verts[faces][:, :, [h, v]]
    ax.add_collection(PolyCollection(tri, facecolors="0.88", edgecolors="0.8", linewidths=0.15, zorder=1))
    ax.update_datalim(verts[:, [h, v]])
    ax.autoscale_view()
    pos = sk.positions
    # right side first, so that in the side view the left side is drawn on top
    order = sorted(range(len(sk)), key=lambda j: {"right": 0, "centre": 1, "left": 2}[side_of(sk.names[j])])
    for j in order:
        p = sk.parents[j]
        if p < 0:
            continue
        c = COLOURS[side_of(sk.names[j])]
        ax.plot([pos[p, h], pos[j, h]], [pos[p, v], pos[j, v]], "-", color=c, lw=2.0, zorder=2)
    for j in order:
        c = COLOURS[side_of(sk.names[j])]
        ax.plot(pos[j, h], pos[j, v], "o", ms=4, mfc=c, mec="white", mew=0.6, zorder=3)
    ax.set_aspect("equal")
    ax.set_xlabel("XYZ"[h] + (" (character's left →)" if h == 0 else " (forward →)"))
    ax.set_ylabel("Y (up)")
    ax.set_title(title)


def plot_rig(r, out: Path, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    verts = r.mesh.to_input(r.mesh.vertices)  # the welded mesh, back in the file's coordinates
    ext = np.ptp(verts, axis=0)
    widths = [max(ext[0], 0.25 * ext[1]), max(ext[2], 0.25 * ext[1])]
    fig_w = min(16.0, 2.8 + 5.6 * sum(widths) / ext[1])  # panels about 5.6 in tall, drawn to scale
    fig, axes = plt.subplots(1, 2, figsize=(max(fig_w, 6.5), 7), gridspec_kw={"width_ratios": widths})
    draw(axes[0], verts, r.mesh.faces, r.skeleton, 0, 1, "front (X-Y)")
    draw(axes[1], verts, r.mesh.faces, r.skeleton, 2, 1, "side (Z-Y)")
    t = r.timings_s
    fig.suptitle(f"{name}\n{len(r.skeleton)} joints, {len(r.mesh.vertices)} vertices, "
                 f"rigged in {t['total']:.2f} s", fontsize=11)
    handles = [Line2D([], [], color=COLOURS[s], lw=2, marker="o", label=lab)
               for s, lab in (("left", "left (+X)"), ("right", "right (-X)"), ("centre", "centre"))]
    fig.legend(handles=handles, loc="lower center", ncol=3, frameon=False)
    fig.tight_layout(rect=(0, 0.04, 1, 0.95))
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mesh", nargs="?", help="mesh file (default: the demo mesh)")
    ap.add_argument("-o", "--out", help="PNG to write (default: MESHNAME_rig.png in the current folder)")
    ap.add_argument("--fix-orientation", action="store_true", help="rotate a lying / backward mesh upright")
    args = ap.parse_args(argv)

    import diffrig

    mesh = Path(args.mesh) if args.mesh else next((p for p in DEFAULT_MESHES if p.exists()), None)
    if mesh is None:
        print("rig_and_plot: no mesh given and no default mesh found", file=sys.stderr)
        return 2
    try:
        r = diffrig.rig(mesh, fix_orientation=args.fix_orientation)
    except (diffrig.MeshError, diffrig.RigError) as exc:
        print(f"rig_and_plot: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(f"{mesh.stem}_rig.png")
    plot_rig(r, out, mesh.name)
    for name in diffrig.LANDMARKS:
        if name in r.skeleton.names:
            x, y, z = r.joint(name)
            print(f"{name:>15s}  {x:9.4f} {y:9.4f} {z:9.4f}")
    repairs = r.mesh.report.repairs if r.mesh.report else ()
    if repairs:
        print("repairs:", "; ".join(repairs))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
