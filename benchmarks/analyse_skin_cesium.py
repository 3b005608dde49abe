#!/usr/bin/env python
"""Why CesiumMan's fitted weights stay at bone heat's error: the measurements behind the README.

    python benchmarks/analyse_skin_cesium.py [--out benchmarks/results] [--meshes NAME ...]

On CesiumMan's ground-truth skeleton (as `bench_skin.py` skins it; 20 random poses up to 40° per
joint, seed 0; deformation error in % of the height against the artist's weights):

1. deformation-quality measures of the posed, linear-blend-skinned mesh with the artist's weights and
   with bone heat's: edge stretch (mean squared relative change of squared edge lengths), face-area
   change (mean squared relative change), volume change (mean |ΔV| / V), change of the Laplacian
   coordinates' length (mass-weighted mean |‖Lx‖ − ‖Lv‖| / mean ‖Lv‖). An objective that lowered any
   of them would move away from the artist wherever the artist's value is the higher one;
2. variants of bone heat: Blender's distance (scaled by 2 / (1.001 + cos) of the angle between the
   vertex normal and the direction from the bone), Blender's weight ramp (weights < 0.025 dropped,
   0.025-0.05 ramped to 0-0.05, renormalised), Meyer et al.'s mixed Voronoi areas as the mass,
   other heat constants, one segment per joint (a joint with several children keeps the segment best
   aligned with its own bone), heat smoothed over the surface ((M − t·m̄·L) W' = M W, m̄ the mean
   mass; what a painter's smoothing brush does) and sharpened (W^p, renormalised);
3. an oracle: bone heat with the artist's own weights put in on the vertices whose largest true weight
   is on a torso joint (or the head and neck), to bound what any rule for those regions could gain.

The same is measured on mh_female_child for reference. Writes OUT/skin_cesium.json and .md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sp

sys.path.insert(0, str(Path(__file__).resolve().parent))

TORSO = ("Skeleton_torso_joint_1", "Skeleton_torso_joint_2", "torso_joint_3")
HEAD = ("Skeleton_neck_joint_1", "Skeleton_neck_joint_2")


def mixed_areas(v, f) -> np.ndarray:
    """Meyer et al. 2003's mixed Voronoi area of each vertex (obtuse triangles split ½ / ¼ / ¼)."""
    P = [v[f[:, k]] for k in range(3)]
    area = 0.5 * np.linalg.norm(np.cross(P[1] - P[0], P[2] - P[0]), axis=1)
    cot, obtuse = [], []
    for k in range(3):
        a, b = P[(k + 1) % 3] - P[k], P[(k + 2) % 3] - P[k]
        cot.append((a * b).sum(1) / (np.linalg.norm(np.cross(a, b), axis=1) + 1e-12))
        obtuse.append((a * b).sum(1) < 0)
    any_obtuse = np.any(obtuse, axis=0)
    out = np.zeros(len(v))
    for k in range(3):
        a2 = ((P[(k + 1) % 3] - P[k]) ** 2).sum(1)
        b2 = ((P[(k + 2) % 3] - P[k]) ** 2).sum(1)
        voronoi = (cot[(k + 2) % 3] * a2 + cot[(k + 1) % 3] * b2) / 8.0
        np.add.at(out, f[:, k], np.where(any_obtuse, np.where(obtuse[k], area / 2, area / 4), voronoi))
    return out


def heat_blender_distance(v, f, bones, n_joints, depth_at, tol, ops, *, scaled: bool = True, k: int = 8):
    """`diffrig.skin.heat.bone_heat` (c = 3) with Blender's distance: each vertex's distance to a bone
    divided by ½ (1.001 + cos), cos between its normal and the direction from the bone's closest
    point, for choosing its nearest bones and for their heat. The one variant that needs the inside
    of bone heat; scaled=False is diffrig's own (checked against it). ops: the mesh's
    `heat.heat_operators`."""
    from diffrig.skin.bones import point_segment_distance
    from diffrig.skin.heat import SHARE, factorise, normalise, visibility

    n = len(v)
    dist, t = point_segment_distance(v, bones.start, bones.end)
    dist = np.maximum(dist, 1e-5 * float(np.ptp(v, axis=0).max()))
    if scaled:
        closest = bones.start[None] + t[..., None] * (bones.end - bones.start)[None]
        away = v[:, None] - closest
        away /= np.maximum(np.linalg.norm(away, axis=-1, keepdims=True), 1e-30)
        dist = dist / (0.5 * (np.einsum("nsk,nk->ns", away, ops.normals) + 1.001))
    order = np.argsort(dist, axis=1)[:, :min(k, len(bones))]
    d_k = np.take_along_axis(dist, order, 1)
    tied = d_k <= SHARE * d_k[:, :1]
    rows, cols = np.nonzero(tied)
    b = order[rows, cols]
    closest = bones.start[b] + t[rows, b][:, None] * (bones.end - bones.start)[b]
    seen = np.zeros_like(tied)
    seen[rows, cols] = visibility(v[rows], ops.normals[rows], closest, depth_at, tol)
    h = np.where(seen, 3.0 / d_k ** 2, 0.0)
    rhs = np.zeros((n, n_joints))
    np.add.at(rhs, (np.repeat(np.arange(n), order.shape[1]), bones.owner[order].ravel()), h.ravel())
    A = (-ops.laplacian + sp.diags(ops.mass * h.sum(1))).tocsc()
    used = np.flatnonzero(rhs.any(0))
    w = np.zeros((n, n_joints))
    w[:, used] = factorise(A).solve(np.ascontiguousarray(ops.mass[:, None] * rhs[:, used]))
    return normalise(w)


def blender_ramp(w) -> np.ndarray:
    """Blender's weight limit: weights < 0.025 dropped, 0.025-0.05 ramped to 0-0.05 (renormalised)."""
    from diffrig.skin.heat import normalise

    w = np.asarray(w, np.float64)
    return normalise(np.where(w < 0.025, 0.0, np.where(w < 0.05, (w - 0.025) / 0.025 * 0.05, w)))


def one_segment_per_joint(bones, parents, positions):
    """The bones with, for each joint that owns several segments, only the one best aligned with the
    joint's own bone (the root's: with +Y)."""
    from diffrig.skin.bones import Bones

    keep = np.ones(len(bones), bool)
    for j in range(len(parents)):
        segs = np.flatnonzero((bones.owner == j) & ~bones.extension)
        if len(segs) < 2:
            continue
        own = positions[j] - positions[parents[j]] if parents[j] >= 0 else np.array([0.0, 1.0, 0.0])
        d = bones.end[segs] - bones.start[segs]
        cos = d @ own / np.maximum(np.linalg.norm(d, axis=1) * np.linalg.norm(own), 1e-12)
        keep[segs] = False
        keep[segs[np.argmax(cos)]] = True
    return Bones(bones.start[keep], bones.end[keep], bones.owner[keep], bones.extension[keep])


def quality(v, f, W, T, L, mass) -> dict:
    """The deformation-quality measures of the docstring for weights W (welded vertices)."""
    import bench_skin as B

    from diffrig.skin import metrics as MT

    x = MT.linear_blend(v, W, T)

    def areas(y):
        return 0.5 * np.linalg.norm(np.cross(y[..., f[:, 1], :] - y[..., f[:, 0], :],
                                             y[..., f[:, 2], :] - y[..., f[:, 0], :]), axis=-1)

    def volume(y):
        return np.einsum("...fi,...fi->...f", y[..., f[:, 0], :],
                         np.cross(y[..., f[:, 1], :], y[..., f[:, 2], :])).sum(-1) / 6.0

    a0 = areas(v)
    ok = a0 > 1e-20
    lap0 = np.linalg.norm(L @ v, axis=1)
    lapk = np.stack([np.linalg.norm(L @ xk, axis=1) for xk in x])
    return {"edge_stretch": B.stretch(v, f, W, T),
            "area_change": float(np.mean((areas(x)[:, ok] / a0[ok] - 1.0) ** 2)),
            "volume_change": float(np.mean(np.abs(volume(x) / volume(v) - 1.0))),
            "laplacian_change": float((np.abs(lapk - lap0) * mass).sum(1).mean() / (lap0 * mass).sum())}


def analyse(name: str, poses: int = 20) -> dict:
    import bench_skin as B
    from scipy.sparse.linalg import splu

    from diffrig import skin as S
    from diffrig.skin import metrics as MT, visibility_field
    from diffrig.skin.bones import skin_bones
    from diffrig.skin.heat import HeatOperators, heat_operators, normalise

    m, sk, G, vin = B.ground_truth(name)
    height = float(np.ptp(vin[:, 1]))
    T = MT.random_poses(sk.parents, sk.positions, poses, 40.0, seed=0)
    truth = MT.linear_blend(vin, G, T)
    v, f = m.vertices, m.faces
    p = m.from_input(sk.positions)
    bones = skin_bones(sk.parents, p, v, f)
    depth_at, tol = visibility_field(v, f)

    def error(W_welded=None, W_input=None) -> float:
        W_input = S.Weights(W_welded, sk.names, "x").for_input(m) if W_input is None else W_input
        return float(np.linalg.norm(MT.linear_blend(vin, W_input, T) - truth, axis=-1).mean() / height * 100)

    ops = heat_operators(v, f)
    n_joints = len(sk)

    def heat_with(bones_=bones, c=3.0, operators=ops):
        return S.bone_heat(v, f, bones_, n_joints, depth_at, tol, heat=c, operators=operators)[0]

    heat = heat_with()
    unscaled = heat_blender_distance(v, f, bones, n_joints, depth_at, tol, ops, scaled=False)
    assert np.abs(unscaled - heat).max() < 1e-5, "heat_blender_distance no longer matches diffrig's bone heat"
    mixed = HeatOperators(ops.laplacian, mixed_areas(v, f), ops.normals, ops.components)
    out: dict = {"vertices": int(len(vin)), "poses": poses, "heat_error_pct": error(heat), "variants": {
        "Blender's normal-scaled distance": error(heat_blender_distance(v, f, bones, n_joints, depth_at, tol, ops)),
        "Blender's weight ramp": error(blender_ramp(heat)),
        "mixed Voronoi areas": error(heat_with(operators=mixed)),
        "c = 1": error(heat_with(c=1.0)), "c = 6": error(heat_with(c=6.0)),
        "one segment per joint": error(heat_with(one_segment_per_joint(bones, np.asarray(sk.parents), p)))}}
    for t in (0.3, 3.0):
        smooth = splu((sp.diags(ops.mass) - t * ops.mass.mean() * ops.laplacian).tocsc())
        out["variants"][f"smoothed, t = {t:g}"] = error(normalise(smooth.solve(ops.mass[:, None] * heat)))
    for power in (1.2, 1.5):
        out["variants"][f"sharpened, p = {power:g}"] = error(normalise(heat.astype(np.float64) ** power))

    first = B.first_input(m)  # the artist's weights on the welded vertices (copies agree)
    Tw = MT.random_poses(sk.parents, p, poses, 40.0, seed=0)
    out["quality"] = {"artist": quality(v, f, G[first], Tw, ops.laplacian, ops.mass),
                      "bone heat": quality(v, f, heat.astype(np.float64), Tw, ops.laplacian, ops.mass)}

    if all(n in sk.names for n in TORSO + HEAD):
        dom = G.argmax(1)
        heat_in = S.Weights(heat, sk.names, "x").for_input(m)
        for label, group in (("torso", TORSO), ("head and neck", HEAD), ("torso, head and neck", TORSO + HEAD)):
            sel = np.isin(dom, [sk.index(n) for n in group])
            W = heat_in.copy()
            W[sel] = G[sel]
            out.setdefault("oracle", {})[label] = {"vertices": int(sel.sum()),
                                                   "error_vs_heat": error(W_input=W) / out["heat_error_pct"]}
    return out


def render(results: dict) -> str:
    lines = ["# Bone heat against CesiumMan's artist (analyse_skin_cesium.py)", ""]
    for name, r in results.items():
        lines += [f"## {name} ({r['vertices']} vertices, {r['poses']} poses)", "",
                  f"Bone heat (diffrig): {r['heat_error_pct']:.4f} %H mean deformation error.", "",
                  "| heat variant | deformation error (%H) |", "|---|---|"]
        lines += [f"| {k} | {e:.4f} |" for k, e in r["variants"].items()]
        q = r["quality"]
        lines += ["", "| measure of the posed mesh | artist | bone heat |", "|---|---|---|"]
        lines += [f"| {k} | {q['artist'][k]:.4f} | {q['bone heat'][k]:.4f} |" for k in q["artist"]]
        if "oracle" in r:
            lines += ["", "| artist's weights put into heat on | vertices | error / heat's |", "|---|---|---|"]
            lines += [f"| {k} | {o['vertices']} | {o['error_vs_heat']:.3f} |" for k, o in r["oracle"].items()]
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    ap.add_argument("--meshes", nargs="*", default=["CesiumMan", "mh_female_child"])
    args = ap.parse_args(argv)
    results = {name: analyse(name) for name in args.meshes}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "skin_cesium.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "skin_cesium.md").write_text(render(results))
    print(render(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
