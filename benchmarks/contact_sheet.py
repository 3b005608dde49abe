#!/usr/bin/env python
"""A contact sheet of rigs: front and side view of every character with its skeleton, in one PNG.

    python benchmarks/contact_sheet.py [--out benchmarks/results/rigs.png] [--meshes NAME ...] [--per-row 5]

Standalone, it rigs the shared characters (benchmarks/corpus.py) in this process with
`diffrig.rig(path, skin=None)`, prints one line per character (status, doubts, landmark error or
CD-J2J where there is a ground truth, time) and draws the sheet. benchmarks/bench_rig.py calls
`draw` with its own results.

Front view: X right, Y up (the character faces the viewer); side view: Z right, Y up (the
character faces right). The mesh is a shaded light-grey silhouette; bones are coloured by the side
of their child joint (names left_* / right_*, else centre).
"""

from __future__ import annotations

import argparse
import math
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import corpus  # noqa: E402
import rig_accuracy  # noqa: E402

DEFAULT_OUT = HERE / "results" / "rigs.png"
SIDE_COLOURS = {"left": "#1f6fd1", "right": "#e8590c", "centre": "#2b9348"}
REFUSED_COLOUR = "#c92a2a"
DOUBT_COLOUR = "#b35c00"
TEXT_COLOUR = "#333333"
PANEL_IN = 2.0  # inches per panel, at DPI dots per inch
DPI = 100
MAX_FACES = 60_000  # above this, the silhouette is drawn from an even subset of the faces


def _side(name: str | None, x: float, mid: float, tol: float) -> str:
    """'left', 'right' or 'centre' for a joint, by its name's prefix or, without a name, by its x."""
    if name is not None:
        if name.startswith("left_"):
            return "left"
        if name.startswith("right_"):
            return "right"
        return "centre"
    return "left" if x > mid + tol else "right" if x < mid - tol else "centre"


def _silhouette(ax, v2: np.ndarray, depth: np.ndarray, faces: np.ndarray, shade: np.ndarray) -> None:
    """Fill the projected triangles far to near, grey by `shade` (0..1), on one axis."""
    from matplotlib.collections import PolyCollection

    order = np.argsort(depth[faces].mean(axis=1))
    tri = v2[faces[order]]
    g = 0.64 + 0.28 * shade[order]
    colours = np.stack([g, g, g * 1.01, np.ones_like(g)], axis=1).clip(0, 1)
    ax.add_collection(PolyCollection(tri, facecolors=colours, edgecolors="none", linewidths=0,
                                     antialiaseds=False, zorder=1))


def _shade(vertices: np.ndarray, faces: np.ndarray, view: np.ndarray) -> np.ndarray:
    """|cos| of the angle between each face's normal and the view direction (two-sided lighting)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    ln = np.linalg.norm(n, axis=1)
    return np.abs(n @ view) / np.where(ln > 0, ln, 1.0)


def _skeleton(ax, p2: np.ndarray, parents, sides: list[str], lw: float) -> None:
    """Bones (parent to child) coloured by the child's side, and joint dots."""
    for j, p in enumerate(parents):
        if p is not None and p >= 0:
            ax.plot(p2[[p, j], 0], p2[[p, j], 1], color=SIDE_COLOURS[sides[j]], lw=lw,
                    solid_capstyle="round", zorder=3)
    ax.scatter(p2[:, 0], p2[:, 1], s=7, c=[SIDE_COLOURS[s] for s in sides], edgecolors="white",
               linewidths=0.4, zorder=4)


def _unpack(item):
    """(title, vertices, faces, joints, parents, subtitle, names, colour) from a 6- to 8-tuple or a dict."""
    if isinstance(item, dict):
        keys = ("title", "vertices", "faces", "joints", "parents", "subtitle", "names", "colour")
        return tuple(item.get(k) for k in keys)
    t = tuple(item)
    return t + (None,) * (8 - len(t))


def draw(items, path=DEFAULT_OUT, per_row: int = 5, header: str | None = None) -> Path:
    """Draw each item (title, vertices (n,3), faces (m,3), joints (J,3) or None, parents (J ints,
    -1 at the root) or None, subtitle[, joint names[, subtitle colour]]) as a front and a side panel,
    `per_row` characters a row, and save the PNG at `path`. Without a colour, the subtitle of an item
    without joints is red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    items = [_unpack(it) for it in items]
    n = max(len(items), 1)
    cols = min(per_row, n)
    rows = math.ceil(n / cols)
    title_in, head_in = 0.72, 0.62
    cell_h = PANEL_IN + title_in
    fig = plt.figure(figsize=(2 * cols * PANEL_IN, rows * cell_h + head_in), dpi=DPI)
    H = rows * cell_h + head_in
    fig.text(0.5, 1 - 0.12 / H, header or "diffrig rigs: front (X right, Y up) and side (Z right, Y up)",
             ha="center", va="top", fontsize=11, weight="bold", color=TEXT_COLOUR)
    for k, (side, col) in enumerate(SIDE_COLOURS.items()):
        fig.text(0.5 + (k - 1) * 0.09, 1 - 0.36 / H, f"— {side}", ha="center", va="top", fontsize=9, color=col,
                 weight="bold")
    for i, (title, V, F, J, parents, subtitle, names, colour) in enumerate(items):
        r, c = divmod(i, cols)
        top = 1 - (head_in + r * cell_h) / H
        x0 = c * 2 / (2 * cols)
        wrap = textwrap.wrap(str(subtitle or ""), width=int(2 * PANEL_IN * 16)) or [""]
        if len(wrap) > 3:
            wrap = wrap[:2] + [wrap[2][: int(2 * PANEL_IN * 16) - 1] + "…"]
        colour = colour or (REFUSED_COLOUR if J is None else TEXT_COLOUR)
        fig.add_artist(Rectangle((x0 + 0.002, top - cell_h / H + 0.004), 1 / cols - 0.004, cell_h / H - 0.008,
                                 transform=fig.transFigure, fill=False, edgecolor="#dddddd", lw=0.8))
        fig.text(x0 + 1 / (2 * cols), top - 0.05 / H, str(title), ha="center", va="top", fontsize=9.5,
                 weight="bold", color=TEXT_COLOUR)
        fig.text(x0 + 1 / (2 * cols), top - 0.24 / H, "\n".join(wrap), ha="center", va="top",
                 fontsize=7.5, linespacing=1.05, color=colour)
        V = np.asarray(V, np.float64) if V is not None else np.zeros((0, 3))
        F = np.asarray(F, np.int64).reshape(-1, 3) if F is not None else np.zeros((0, 3), np.int64)
        if len(F) > MAX_FACES:
            F = F[:: math.ceil(len(F) / MAX_FACES)]
        used = V[np.unique(F)] if len(F) else V
        lo, hi = (used.min(axis=0), used.max(axis=0)) if len(used) else (np.zeros(3), np.ones(3))
        mid, half = (lo + hi) / 2, max(float(np.max(hi - lo)), 1e-9) / 2 * 1.06
        P = None if J is None else np.asarray(J, np.float64).reshape(-1, 3)
        if P is not None:
            half = max(half, float(np.max(np.abs(P - mid))) * 1.03)
            sides = [_side(names[j] if names is not None else None, P[j, 0], mid[0], 0.02 * half)
                     for j in range(len(P))]
        for k, (ax_i, depth_sign, view) in enumerate(((0, 2, 1.0), (2, 0, -1.0))):
            # front: screen (x, y), viewer at +z; side: screen (z, y), viewer at -x
            ax = fig.add_axes([x0 + k / (2 * cols), top - cell_h / H + 0.07 / H, 1 / (2 * cols),
                               (PANEL_IN - 0.07) / H])
            ax.set_axis_off()
            ax.set_xlim(mid[ax_i] - half, mid[ax_i] + half)
            ax.set_ylim(mid[1] - half, mid[1] + half)
            ax.set_aspect("equal")
            if len(F):
                vdir = np.zeros(3)
                vdir[depth_sign] = 1.0
                v2 = V[:, [ax_i, 1]]
                _silhouette(ax, v2, view * V[:, depth_sign], F, _shade(V, F, vdir))
            if P is not None and parents is not None:
                _skeleton(ax, P[:, [ax_i, 1]], list(parents), sides, lw=1.4)
            ax.text(0.02, 0.01, "front" if k == 0 else "side", transform=ax.transAxes, fontsize=6.5,
                    color="#888888", va="bottom")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, facecolor="white")
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------- standalone

def subtitle(char, status: str, doubts: list, acc: dict | None = None) -> tuple[str, str]:
    """The sheet's text under a title and its colour: category · split, then the status (with the
    refusal, or "ok" / the doubts), the accuracy where there is a ground truth; red where the outcome
    is a refusal or wrong, orange where the rig has doubts."""
    head = f"{char.category} · {char.split}"
    good = rig_accuracy.outcome_correct(char, status)
    if status != "ok":
        return f"{head} · {status}" + ("" if good else " (wrong)"), REFUSED_COLOUR
    bits = [f"{len(doubts)} doubt{'s' * (len(doubts) != 1)}" if doubts else "ok"]
    acc = acc or {}
    lm = (acc.get("landmarks") or {}).get("ours")
    cd = (acc.get("cd_j2j") or {}).get("ours")
    if lm:
        bits.append(f"landmarks {lm['mean']:.1f} %")
    if cd is not None:
        bits.append(f"CD-J2J {cd:.1f} %")
    if not good:
        bits.append("rigged a non-humanoid (wrong)")
    text = f"{head} · " + ", ".join(bits) + (": " + "; ".join(doubts) if doubts else "")
    return text, (REFUSED_COLOUR if not good else DOUBT_COLOUR if doubts else TEXT_COLOUR)


def rig_one(char) -> dict:
    """Rig one character in this process without skinning; status, joints, doubts, seconds."""
    import diffrig

    t = time.perf_counter()
    try:
        r = diffrig.rig(str(char.path), skin=None)
    except (diffrig.MeshError, diffrig.RigError) as exc:
        return {"status": "refused: " + rig_accuracy.short_message(exc, char.path), "seconds": time.perf_counter() - t}
    except Exception as exc:  # a crash is a result too
        return {"status": f"crash: {type(exc).__name__}: {rig_accuracy.short_message(exc, char.path)}",
                "seconds": time.perf_counter() - t}
    sk = r.skeleton
    return {"status": "ok", "seconds": time.perf_counter() - t, "names": list(sk.names),
            "positions": np.asarray(r.positions, np.float64), "parents": [int(p) for p in sk.parents],
            "doubts": rig_accuracy.doubts_of(r.diagnostics)}


def main(argv=None) -> int:
    """Rig the chosen characters, print a line each, draw the sheet."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="PNG to write")
    ap.add_argument("--meshes", nargs="+", metavar="NAME", help="only these characters")
    ap.add_argument("--per-row", type=int, default=5, help="characters per row")
    args = ap.parse_args(argv)
    chars = corpus.characters()
    if args.meshes:
        known = {c.name for c in chars}
        unknown = [n for n in args.meshes if n not in known]
        if unknown:
            print(f"contact_sheet: unknown character {', '.join(unknown)}", file=sys.stderr)
            return 2
        chars = [c for c in chars if c.name in args.meshes]
    t0 = time.perf_counter()
    items, n_ok = [], 0
    for c in chars:
        res = rig_one(c)
        V, F = rig_accuracy.read_obj(c.path)
        joints = dict(zip(res["names"], res["positions"].tolist())) if res["status"] == "ok" else None
        acc = rig_accuracy.evaluate(c, joints, rig_accuracy.extents(V, F))
        doubts = res.get("doubts", [])
        good = rig_accuracy.outcome_correct(c, res["status"])
        n_ok += good
        sub, colour = subtitle(c, res["status"], doubts, acc)
        print(f"{c.name:28s} {'correct' if good else 'WRONG  '} {sub} ({res['seconds']:.1f} s)", flush=True)
        items.append((c.name, V, F, res.get("positions"), res.get("parents"), sub, res.get("names"), colour))
    t = time.perf_counter()
    out = draw(items, args.out, per_row=args.per_row)
    print(f"{n_ok}/{len(chars)} correct; wrote {out} (drawing {time.perf_counter() - t:.1f} s, "
          f"total {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
