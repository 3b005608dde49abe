#!/usr/bin/env python
"""Benchmark skinning on the ground-truth rigs: nearest-joint (the seed app), bone heat, fitted, Pinocchio.

    python benchmarks/bench_skin.py [--out benchmarks/results] [--meshes NAME ...] [--poses 20] [--readme]

The GROUND-TRUTH skeleton of each rig (MakeHuman shapes with their CMU rig, CesiumMan with its artist
rig) is skinned, so that only skinning is compared:

- weight error: mean over vertices of the L1 distance between predicted and true weight vectors, and
  influence precision / recall (influence = weight > 0.01);
- deformation error: K random poses of the ground-truth skeleton (each joint rotated about its rest
  position by a random axis and an angle up to 40°, seed 0; `diffrig.skin.metrics.random_poses`),
  linear-blend skinning with true and predicted weights, mean and max vertex distance in % of the
  mesh height;
- stretch: the fitted objective's own quality measure on the same held-out poses, mean squared
  relative change of squared edge lengths of the skinned mesh (lower = more rigid; the ground
  truth's own value is shown for reference);
- fitted: as `diffrig skin --method fitted` does it, starting from the shipped skin prior where one
  names every joint (`mh_base`, learned from mh_base's artist weights: in-sample on mh_base, and the
  other MakeHuman shapes carry the same weights vertex for vertex, so they test the prior across body
  shapes, not across artists), and without a prior for comparison; "bone heat + prior" is the prior
  alone, before the fit;
- warm time of each method (median of 3 after one warm-up call; bone heat includes the visibility
  field it builds).

Pinocchio, from ../shared/baselines/pinocchio: its bone heat on the ground-truth skeleton
(`gt_skeleton_heat/*.npz`, where present) is scored like ours; its weights on ITS OWN 18-joint
skeleton (`<mesh>/attachment.out.gz`) are scored on deformation only: each of its 17 bones moves
with the ground-truth joint of the same anatomical bone (its skeleton has no hands or neck, so hand
and neck vertices follow the forearm / head bone).

Writes OUT/skin.json and OUT/skin.md; --readme replaces the text between `<!-- bench:skin -->` and
`<!-- /bench:skin -->` in README.md.
"""

from __future__ import annotations

import argparse
import gzip
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / ".." / "shared" / "data"
PINOCCHIO = REPO / ".." / "shared" / "baselines" / "pinocchio"
sys.path.insert(0, str(Path(__file__).resolve().parent))

RIGS = {  # name: (mesh, ground-truth rig, Pinocchio heat on that skeleton)
    "mh_base": ("meshes/makehuman/mh_base/mh_base.obj", "meshes/makehuman/mh_base/mh_base_cmu_mb_rig.txt", None),
    "mh_male_young": ("meshes/makehuman/mh_male_young/mh_male_young.obj",
                      "meshes/makehuman/mh_male_young/mh_male_young_cmu_mb_rig.txt", None),
    "mh_female_young": ("meshes/makehuman/mh_female_young/mh_female_young.obj",
                        "meshes/makehuman/mh_female_young/mh_female_young_cmu_mb_rig.txt", None),
    "mh_female_child": ("meshes/makehuman/mh_female_child/mh_female_child.obj",
                        "meshes/makehuman/mh_female_child/mh_female_child_cmu_mb_rig.txt",
                        "gt_skeleton_heat/mh_female_child_pinocchio_heat.npz"),
    "CesiumMan": ("meshes/cesium/CesiumMan.obj", "meshes/cesium/CesiumMan_rig.txt",
                  "gt_skeleton_heat/CesiumMan_pinocchio_heat_welded_plus_leaf_end_bones.npz"),
}

# Pinocchio bone k ends at its joint k+1 (skeleton.out order; its "l" joints are the character's
# RIGHT): the CMU joint whose outgoing bone is the same anatomical bone.
PINOCCHIO_BONES_CMU = ["Spine1", "LowerBack", "Head", "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot",
                       "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "RightShoulder", "RightArm",
                       "RightForeArm", "LeftShoulder", "LeftArm", "LeftForeArm"]


def ground_truth(name: str):
    import diffrig
    from diffrig.skeleton import read_rignet, rignet_weights

    mesh_rel, rig_rel, _ = RIGS[name]
    m = diffrig.load_mesh(DATA / mesh_rel)
    sk, skin = read_rignet(DATA / rig_rel)
    G = rignet_weights(skin, sk, len(m.input_to_vertex))
    vin = m.to_input(m.vertices)[m.input_to_vertex]
    return m, sk, G, vin


def first_input(m) -> np.ndarray:
    """(n_welded,) each welded vertex's first input vertex."""
    first = np.full(len(m.vertices), -1)
    first[m.input_to_vertex[::-1]] = np.arange(len(m.input_to_vertex))[::-1]
    return first


def stretch(vertices, faces, W, T) -> float:
    from diffrig.skin import metrics as MT

    e = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1), axis=0)
    r2 = ((vertices[e[:, 0]] - vertices[e[:, 1]]) ** 2).sum(1)
    e, r2 = e[r2 > 1e-14], r2[r2 > 1e-14]
    x = MT.linear_blend(vertices, W, T)
    d = x[:, e[:, 0]] - x[:, e[:, 1]]
    return float(np.mean(((d * d).sum(-1) / r2 - 1.0) ** 2))


def score(W, G, vin, faces_in, T, height) -> dict:
    from diffrig.skin import metrics as MT

    return {**MT.weight_error(W, G), **MT.deformation_error(vin, W, G, T, height),
            "stretch": stretch(vin, faces_in, W, T)}


def timed(fn, runs: int = 3):
    """(result, median wall time of `runs` calls after a first one); each call builds its own search
    trees (the per-mesh cache of `diffrig.mesh.surface_queries` is emptied first), as a new mesh would."""
    from diffrig.mesh import clear_surface_queries

    fn()
    ts = []
    for _ in range(runs):
        clear_surface_queries()
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return out, statistics.median(ts)


def pinocchio_own(name: str, sk, n_vertices: int):
    """(n, 17) Pinocchio weights on its own bones and the CMU joint each bone moves with."""
    path = PINOCCHIO / name / "attachment.out.gz"
    if not path.exists() or not all(j in sk.names for j in PINOCCHIO_BONES_CMU):
        return None
    with gzip.open(path, "rt") as fh:
        W = np.array([[float(x) for x in line.split()] for line in fh if line.strip()])
    if W.shape != (n_vertices, 17):
        return None
    return W, [sk.index(j) for j in PINOCCHIO_BONES_CMU]


def bench(name: str, poses: int) -> dict:
    from diffrig import skin as S
    from diffrig.skin import metrics as MT
    from diffrig.skin.prior import resolve

    m, sk, G, vin = ground_truth(name)
    height = float(np.ptp(vin[:, 1]))
    T = MT.random_poses(sk.parents, sk.positions, poses, 40.0, seed=0)
    faces_in = first_input(m)[m.faces]  # faces in input vertex order
    res: dict = {"vertices": int(len(m.input_to_vertex)), "joints": len(sk), "poses": poses, "methods": {}}
    chosen = resolve("auto", sk.names)[0]  # the shipped prior the default fit uses, if any
    for key, method, prior in (("nearest", "nearest", None), ("heat", "heat", None),
                               ("fitted_no_prior", "fitted", None), ("fitted", "fitted", "auto")):
        if key == "fitted_no_prior" and chosen is None:
            continue  # the same as "fitted"
        w, t = timed(lambda: S.skin(m, sk, method, prior=prior), runs=1 if method == "fitted" else 3)
        res["methods"][key] = {**score(w.for_input(m), G, vin, faces_in, T, height), "warm_s": t}
        if method == "fitted":
            res["methods"][key]["fit"] = w.diagnostics["fit"]
        if method == "heat":
            res["methods"][method]["leaf_extensions"] = w.diagnostics["leaf_extensions"]
            # what character.glb and weights.npz hold: at most 4 influences (continuous truncation)
            idx, val = w.top(4, w.for_input(m))
            W4 = np.zeros_like(G)
            np.add.at(W4, (np.arange(len(W4))[:, None], idx), val)  # unused slots: (joint 0, weight 0)
            res["methods"]["heat_exported"] = score(W4, G, vin, faces_in, T, height)
            if chosen is not None:  # the prior alone, before the fit
                res["prior"] = chosen.name
                prior_w = S.Weights(chosen.apply(w.matrix, sk.names), sk.names, "heat+prior")
                res["methods"]["heat_prior"] = score(prior_w.for_input(m), G, vin, faces_in, T, height)
    res["ground_truth_stretch"] = stretch(vin, faces_in, G, T)
    rel = RIGS[name][2]
    if rel and (PINOCCHIO / rel).exists():
        d = np.load(PINOCCHIO / rel)
        names = list(d["joint_names"])
        W = np.zeros_like(G)
        # leaf end bones Pinocchio was given move with their leaf joint
        cols = [sk.index(n) if n in sk.names else sk.index(n.rsplit("_end", 1)[0]) for n in names]
        np.add.at(W, (d["vertex"], np.asarray(cols)[d["joint"]]), d["weight"])
        res["methods"]["pinocchio_heat_gt_skeleton"] = score(W, G, vin, faces_in, T, height)
        res["methods"]["pinocchio_heat_gt_skeleton"]["joints_given"] = len(names)
    po = pinocchio_own(name, sk, len(vin))
    if po is not None:
        Wp, cols = po
        Tp = T[:, cols]  # each Pinocchio bone moves with its CMU joint's transform
        a = MT.linear_blend(vin, Wp, Tp)
        b = MT.linear_blend(vin, G, T)
        dist = np.linalg.norm(a - b, axis=-1) / height * 100
        res["methods"]["pinocchio_own_skeleton"] = {"mean_pct": float(dist.mean()), "max_pct": float(dist.max())}
    return res


def render(results: dict) -> str:
    def f(x, nd=3):
        return "–" if x is None else f"{x:.{nd}f}"

    rows = ["| mesh | method | deformation mean / max (%H) | weight L1 | precision / recall | stretch | warm time |",
            "|---|---|---|---|---|---|---|"]
    label = {"nearest": "nearest joint (seed app)", "heat": "bone heat (diffrig)",
             "heat_exported": "bone heat, ≤ 4 influences (as exported)",
             "heat_prior": "bone heat + the shipped prior (no fit)",
             "fitted_no_prior": "fitted without a prior (≤ 4 influences)",
             "fitted": "fitted (diffrig's default: with the prior where one applies; ≤ 4 influences)",
             "pinocchio_heat_gt_skeleton": "Pinocchio bone heat, same skeleton",
             "pinocchio_own_skeleton": "Pinocchio, its own skeleton (deformation only)"}
    for name, r in results["meshes"].items():
        for k, v in r["methods"].items():
            what = label[k]
            if k in ("heat_prior", "fitted") and r.get("prior"):
                what = what.replace("the shipped prior", f"prior {r['prior']}").replace(
                    "with the prior where one applies", f"prior {r['prior']}")
                if name == r["prior"]:
                    what += ", in-sample: learned here"
            elif k == "fitted":
                what = what.replace("with the prior where one applies", "no shipped prior applies")
            rows.append(f"| {name} | {what} | {f(v['mean_pct'])} / {f(v['max_pct'], 2)} | {f(v.get('l1'))} | "
                        f"{f(v.get('precision'), 2)} / {f(v.get('recall'), 2)} | {f(v.get('stretch'), 4)} | "
                        f"{f(v.get('warm_s'), 2) + ' s' if 'warm_s' in v else '–'} |")
        rows.append(f"| {name} | ground truth | – | – | – | {f(r['ground_truth_stretch'], 4)} | – |")
    s = results["summary"]
    lines = ["\n".join(rows), "",
             f"Held-out meshes (all but mh_base), mean deformation error: bone heat {s['heat_mean']:.3f} %H, "
             f"fitted {s['fitted_mean']:.3f} %H, nearest joint {s['nearest_mean']:.3f} %H. "
             "Fitted / bone heat (goal ≤ 0.7), per mesh: "
             + ", ".join(f"{k} {v:.2f}" for k, v in s["fitted_over_heat_per_mesh"].items())
             + f"; held-out MakeHuman mean {s['fitted_over_heat_makehuman']:.2f} "
             f"({'met' if s['fitted_over_heat_makehuman'] <= 0.7 else 'missed'}; their artist weights are "
             "mh_base's, vertex for vertex, so the prior learned on mh_base is tested across body shapes, not "
             f"across artists), CesiumMan {s['fitted_over_heat_per_mesh'].get('CesiumMan', float('nan')):.2f} "
             f"({'met' if s['fitted_over_heat_per_mesh'].get('CesiumMan', 1) <= 0.7 else 'missed'}: no shipped prior "
             "names its joints). Fitted / Pinocchio's heat on the same skeleton: "
             + ", ".join(f"{k} {v:.2f}" for k, v in s["fitted_over_pinocchio"].items())
             + "; bone heat / Pinocchio's heat: "
             + ", ".join(f"{k} {v:.2f}" for k, v in s["heat_over_pinocchio"].items()) + ". "
             f"With glTF's 4 influences, as exported, the weights fitted without a prior stretch the posed mesh "
             f"less: {s['stretch_fitted']:.4f} against bone heat's {s['stretch_heat_exported']:.4f} (held-out "
             "mean). "
             f"Bone heat warm on 13k-vertex meshes: {s['heat_13k_s']:.2f} s (Pinocchio's attachment stage "
             "0.23–0.46 s). Machine: " + results["machine"] + "."]
    return "\n".join(lines)


def main(argv=None) -> int:
    import platform

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    ap.add_argument("--meshes", nargs="*", default=list(RIGS))
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--readme", action="store_true")
    args = ap.parse_args(argv)
    if not (DATA / "README.md").exists():
        print(f"bench_skin: ../shared/data not found at {DATA}", file=sys.stderr)
        return 2
    import os

    results = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
               "meshes": {}}
    for name in args.meshes:
        print(f"bench_skin: {name}", file=sys.stderr)
        results["meshes"][name] = bench(name, args.poses)
    held = [n for n in results["meshes"] if n != "mh_base"] or list(results["meshes"])
    mean = lambda k: statistics.mean(results["meshes"][n]["methods"][k]["mean_pct"] for n in held)
    ratio = lambda n, a, b: results["meshes"][n]["methods"][a]["mean_pct"] / results["meshes"][n]["methods"][b]["mean_pct"]
    big = [results["meshes"][n]["methods"]["heat"]["warm_s"] for n in results["meshes"]
           if results["meshes"][n]["vertices"] > 10000]
    results["summary"] = {
        "heat_mean": mean("heat"), "fitted_mean": mean("fitted"), "nearest_mean": mean("nearest"),
        "fitted_over_heat": mean("fitted") / mean("heat"),
        "fitted_over_heat_per_mesh": {n: ratio(n, "fitted", "heat") for n in results["meshes"]},
        "fitted_over_heat_makehuman": statistics.mean(ratio(n, "fitted", "heat") for n in held if n.startswith("mh_"))
        if any(n.startswith("mh_") for n in held) else float("nan"),
        "heat_over_pinocchio": {n: ratio(n, "heat", "pinocchio_heat_gt_skeleton") for n, r in results["meshes"].items()
                                if "pinocchio_heat_gt_skeleton" in r["methods"]},
        "fitted_over_pinocchio": {n: ratio(n, "fitted", "pinocchio_heat_gt_skeleton") for n, r in results["meshes"].items()
                                  if "pinocchio_heat_gt_skeleton" in r["methods"]},
        "heat_13k_s": statistics.median(big) if big else float("nan"),
        "stretch_heat_exported": statistics.mean(results["meshes"][n]["methods"]["heat_exported"]["stretch"] for n in held),
        "stretch_fitted": statistics.mean(results["meshes"][n]["methods"].get("fitted_no_prior", results["meshes"][n]["methods"]["fitted"])["stretch"] for n in held),
    }
    from bench_rig import publish

    publish(results, render(results), Path(args.out), "skin", "Skinning benchmark", "skin", args.readme)
    return 0


if __name__ == "__main__":
    sys.exit(main())
