#!/usr/bin/env python
"""Benchmark skinning on every shared character with ground-truth weights: nearest joint (the seed app), bone heat, learned conventions, fitted, Pinocchio.

    python benchmarks/bench_skin.py [--out benchmarks/results] [--meshes NAME ...]
                                    [--methods nearest heat learned learned:roles fitted] [--poses 20] [--readme]
    python benchmarks/bench_skin.py --learn-conventions   # relearn diffrig/data/skin_conventions.json

The GROUND-TRUTH skeleton of each rigged character of benchmarks/corpus.py (MakeHuman's rule rigs,
the artists' rigs of the game characters) is skinned as `diffrig skin MESH --skeleton RIG` does it,
control joints included, so that only skinning is compared; tuning and validation sources apart.
Methods: `diffrig.skin`'s, and `learned:roles` (the role conventions even where a shipped name prior
applies, i.e. on MakeHuman's CMU rigs).

- weight error: mean over vertices of the L1 distance between predicted and true weight vectors, and
  influence precision / recall (influence = weight > 0.01);
- deformation error: K random poses of the ground-truth skeleton (each joint rotated about its rest
  position by a random axis and an angle up to 40°, seed 0; `diffrig.skin.metrics.random_poses`),
  linear-blend skinning with true and predicted weights, mean and max vertex distance in % of the
  mesh height;
- stretch: mean squared relative change of squared edge lengths of the skinned mesh;
- a crash is recorded as the method's result for that character, never hidden;
- warm time of each method (median of 3 after one warm-up call; `fitted`: one call, compiling
  included).

Pinocchio's bone heat on the ground-truth skeleton (../shared/baselines/pinocchio, where present) is
scored like ours. Writes OUT/skin.json, OUT/skin.md and OUT/skin_worst.png (the characters the
default deforms worst, each in its worst pose, coloured by the distance from the artist's skinning);
--readme replaces the text between `<!-- bench:skin -->` and `<!-- /bench:skin -->` in README.md.
--learn-conventions learns the role conventions from the tuning sources (`learn_conventions`).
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

# Pinocchio's bone heat on the ground-truth skeleton, where it was recorded
PINOCCHIO_HEAT = {"mh_female_child": "gt_skeleton_heat/mh_female_child_pinocchio_heat.npz",
                  "CesiumMan": "gt_skeleton_heat/CesiumMan_pinocchio_heat_welded_plus_leaf_end_bones.npz"}
LARGE = 10000  # MakeHuman meshes above this many vertices time bone heat against the 13k-vertex goal


def rigged():
    """Every shared character with ground-truth (artist or MakeHuman rule) weights, in manifest order."""
    import corpus

    return {c.name: c for c in corpus.characters(DATA) if c.rig is not None}


# Pinocchio bone k ends at its joint k+1 (skeleton.out order; its "l" joints are the character's
# RIGHT): the CMU joint whose outgoing bone is the same anatomical bone.
PINOCCHIO_BONES_CMU = ["Spine1", "LowerBack", "Head", "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot",
                       "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "RightShoulder", "RightArm",
                       "RightForeArm", "LeftShoulder", "LeftArm", "LeftForeArm"]


def ground_truth(char):
    import diffrig
    from diffrig.skeleton import read_rignet, rignet_weights

    m = diffrig.load_mesh(char.path)
    sk, skin = read_rignet(char.rig)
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


METHODS = ("nearest", "heat", "learned", "learned:roles", "fitted")  # measured by default


def run_method(m, sk, spec: str):
    """`skin` by a method spec: a method name, or 'learned:roles' (the role conventions even where a
    name prior applies)."""
    from diffrig import skin as S

    method, _, prior = spec.partition(":")
    return S.skin(m, sk, method, prior=prior or "auto")


def bench(char, poses: int, methods=METHODS, keep=None) -> dict:
    """One character's entry: every method's scores, and (in `keep`, if given) what the picture of the
    worst deformations needs."""
    from diffrig import skin as S
    from diffrig.skin import metrics as MT

    m, sk, G, vin = ground_truth(char)
    height = float(np.ptp(vin[:, 1]))
    T = MT.random_poses(sk.parents, sk.positions, poses, 40.0, seed=0)
    faces_in = first_input(m)[m.faces]  # faces in input vertex order
    res: dict = {"category": char.category, "source": char.source, "split": char.split,
                 "artist": not char.rule_rig, "vertices": int(len(m.input_to_vertex)), "joints": len(sk),
                 "weighted_joints": int((G > 0).any(axis=0).sum()), "poses": poses, "methods": {}}
    for method in methods:
        try:
            if method == "fitted":  # one call (its time includes compiling the fit for this skeleton)
                t0 = time.perf_counter()
                w, t = run_method(m, sk, method), None
                t = time.perf_counter() - t0
            else:
                w, t = timed(lambda: run_method(m, sk, method), runs=3)
        except Exception as exc:  # a crash is a result here: counted, never hidden
            res["methods"][method] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        W = w.for_input(m)
        res["methods"][method] = {**score(W, G, vin, faces_in, T, height), "warm_s": t,
                                  "chose": w.method, "repairs": repairs(w.diagnostics)}
        if keep is not None:
            keep[method] = W
    if keep is not None:
        keep.update(vertices=vin, faces=faces_in, T=T, G=G, height=height)
    res["ground_truth_stretch"] = stretch(vin, faces_in, G, T)
    rel = PINOCCHIO_HEAT.get(char.name)
    if rel and (PINOCCHIO / rel).exists():
        d = np.load(PINOCCHIO / rel)
        names = list(d["joint_names"])
        W = np.zeros_like(G)
        # leaf end bones Pinocchio was given move with their leaf joint
        cols = [sk.index(n) if n in sk.names else sk.index(n.rsplit("_end", 1)[0]) for n in names]
        np.add.at(W, (d["vertex"], np.asarray(cols)[d["joint"]]), d["weight"])
        res["methods"]["pinocchio_heat"] = score(W, G, vin, faces_in, T, height)
    po = pinocchio_own(char.name, sk, len(vin))
    if po is not None:
        Wp, cols = po
        Tp = T[:, cols]  # each Pinocchio bone moves with its CMU joint's transform
        dist = np.linalg.norm(MT.linear_blend(vin, Wp, Tp) - MT.linear_blend(vin, G, T), axis=-1) / height * 100
        res["methods"]["pinocchio_own_skeleton"] = {"mean_pct": float(dist.mean()), "max_pct": float(dist.max())}
    return res


def repairs(diag: dict) -> dict:
    """What a method had to repair or fall back on (the counts that are not zero)."""
    keys = ("degenerate_faces", "isolated_vertices", "regularised", "nearest_bone_vertices")
    out = {k: diag[k] for k in keys if diag.get(k)}
    if diag.get("fallback_components"):
        out["fallback_components"] = len(diag["fallback_components"])
    return out


def worst_picture(kept: dict, results: dict, method: str, path: Path, count: int = 6) -> None:
    """The `count` characters `method` deforms worst, each in its worst pose: the posed mesh (front
    view) with every face coloured by its vertices' mean distance from the artist's skinning."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from diffrig.skin import metrics as MT

    order = sorted((n for n in kept if "mean_pct" in results["meshes"][n]["methods"].get(method, {})),
                   key=lambda n: -results["meshes"][n]["methods"][method]["mean_pct"])[:count]
    if not order:
        return
    fig, axes = plt.subplots(1, len(order), figsize=(3.2 * len(order), 4.2), squeeze=False)
    vmax = 0.0
    panels = []
    for name in order:
        k = kept[name]
        a = MT.linear_blend(k["vertices"], k[method], k["T"])
        b = MT.linear_blend(k["vertices"], k["G"], k["T"])
        err = np.linalg.norm(a - b, axis=-1) / k["height"] * 100
        pose = int(err.mean(axis=1).argmax())
        tri = a[pose][k["faces"]]
        depth = tri[:, :, 2].mean(1)
        panels.append((name, tri, err[pose][k["faces"]].mean(1), np.argsort(depth), err[pose].mean()))
        vmax = max(vmax, float(np.percentile(err[pose], 99)))
    for ax, (name, tri, fe, back_to_front, mean) in zip(axes[0], panels):
        pc = PolyCollection(tri[back_to_front][:, :, :2], array=fe[back_to_front], cmap="inferno",
                            clim=(0, vmax), edgecolors="none")
        ax.add_collection(pc)
        ax.autoscale()
        ax.set_aspect("equal")
        ax.axis("off")
        ax.set_title(f"{name}\n{results['meshes'][name]['split']}, worst pose {mean:.2f} %H", fontsize=8)
    fig.colorbar(pc, ax=axes[0].tolist(), shrink=0.7, label="distance from the artist's skinning (% of height)")
    fig.suptitle(f"Worst deformations of '{method}' (20 random poses ≤ 40°, seed 0)", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


LABELS = {"nearest": "nearest joint", "heat": "bone heat", "learned": "learned", "learned:roles": "learned, roles only",
          "auto": "default (auto)", "fitted": "fitted",
          "pinocchio_heat": "Pinocchio heat, same skeleton", "pinocchio_own_skeleton": "Pinocchio, own skeleton"}


def summarise(results: dict, methods) -> dict:
    from diffrig import skin as S

    meshes = results["meshes"]
    ok = lambda r, k: "mean_pct" in r["methods"].get(k, {})
    out: dict = {"crashes": {k: [n for n, r in meshes.items() if "error" in r["methods"].get(k, {})]
                             for k in methods}, "default": S.DEFAULT}
    keys = ("mean_pct", "l1", "precision", "recall")
    for split in ("tuning", "validation", "all"):
        names = [n for n, r in meshes.items() if split in ("all", r["split"])]
        out[split] = {k: {q: statistics.mean(meshes[n]["methods"][k][q] for n in names) for q in keys}
                      for k in methods if names and all(ok(meshes[n], k) for n in names)}
        out[split]["characters"] = len(names)
    out["worse_than_nearest"] = {k: [n for n, r in meshes.items() if ok(r, k) and ok(r, "nearest")
                                     and r["methods"][k]["mean_pct"] > r["methods"]["nearest"]["mean_pct"]]
                                 for k in methods if k != "nearest"}
    out["heat_worse_than_nearest"] = out["worse_than_nearest"].get("heat", [])
    for k in ("heat", S.DEFAULT):
        big = [r["methods"][k]["warm_s"] for r in meshes.values() if ok(r, k) and r["vertices"] > LARGE
               and r["category"] == "makehuman" and r["joints"] < 100]
        out[f"{k}_13k_s"] = statistics.median(big) if big else None
    return out


def render(results: dict, methods) -> str:
    def f(x, nd=3):
        return "–" if x is None else f"{x:.{nd}f}"

    s = results["summary"]
    cols = list(methods) + ["pinocchio_heat"]
    head = "| character | split | vertices | " + " | ".join(LABELS.get(k, k) for k in cols) + " |"
    rows = ["Deformation error, mean over vertices and 20 random poses ≤ 40° (% of height) / weight L1 against "
            "the artist's (or MakeHuman's) weights, on each character's ground-truth skeleton; ✗ = crashed.", "",
            head, "|" + "---|" * (len(cols) + 3)]
    for split in ("tuning", "validation"):
        for name, r in results["meshes"].items():
            if r["split"] != split:
                continue
            cells = []
            for k in cols:
                v = r["methods"].get(k)
                cells.append("–" if v is None else "✗" if "error" in v else f"{f(v['mean_pct'])} / {f(v.get('l1'), 2)}")
            rows.append(f"| {name} | {split} | {r['vertices']} | " + " | ".join(cells) + " |")
    lines = ["\n".join(rows), "", "Mean over characters: deformation error (%H) / weight L1 / influence precision / "
             "recall (weight > 0.01).", "",
             "| split | characters | " + " | ".join(LABELS.get(k, k) for k in methods) + " |",
             "|---|---|" + "---|" * len(methods)]
    for split in ("tuning", "validation", "all"):
        lines.append(f"| {split} | {s[split]['characters']} | " + " | ".join(
            " / ".join(f(s[split][k][q], 3 if q == "mean_pct" else 2) for q in ("mean_pct", "l1", "precision", "recall"))
            if k in s[split] else "–" for k in methods) + " |")
    crash = ", ".join(f"{LABELS.get(k, k)} {len(v)}" for k, v in s["crashes"].items())
    worse = "; ".join(f"{LABELS.get(k, k)}: {', '.join(v) or 'none'}" for k, v in s["worse_than_nearest"].items())
    tail = [f"Crashes: {crash}. Worse than nearest joint on: {worse}.",
            f"Default ('auto'): {LABELS.get(s['default'], s['default'])}."]
    for k in ("heat", s["default"]):
        if s.get(f"{k}_13k_s"):
            tail.append(f"{LABELS.get(k, k)} warm on the 13k-vertex MakeHuman meshes: {s[f'{k}_13k_s']:.2f} s (median).")
    tail.append("Machine: " + results["machine"] + ". Worst deformations of the default: `skin_worst.png`.")
    return "\n".join(lines + ["", " ".join(tail)])


# ---------------------------------------------------------------------- learning the role conventions
GRID = ((0.02, False), (0.05, False), (0.2, False), (0.05, True))  # (ridge, a sharpness per role)


def convention_examples(chars) -> dict:
    """name → (example for `conventions_loss`, source, roles, bone heat) for every character in
    `chars`, from bone heat on its ground-truth skeleton and its artist's weights."""
    from diffrig import skin as S
    from diffrig.skin import conventions as C
    from diffrig.skin import learn as L

    out = {}
    for c in chars:
        m, sk, G, _ = ground_truth(c)
        p = m.from_input(sk.positions)
        roles = C.roles_of(sk, p)
        heat = S.skin(m, sk, "heat").matrix
        out[c.name] = (L.example(m.vertices, heat, sk.parents, p, G[first_input(m)], roles), c.source, roles, heat)
    return out


def learn_from(examples: dict, names, ridge: float, role_sharpness: bool, info: dict | None = None):
    from diffrig.skin import learn as L

    ex = L.shared_by_source([examples[n][0] for n in names], [examples[n][1] for n in names])
    return L.learn_conventions(ex, ridge=ridge, role_sharpness=role_sharpness,
                               source={"sources": sorted({examples[n][1] for n in names}),
                                       "ridge": ridge, "role_sharpness": role_sharpness, **(info or {})})


def learn_conventions(out: Path) -> int:
    """Learn the shipped role conventions from the TUNING sources: each setting of `GRID` is scored
    leave-one-source-out over them (learned without a source, measured on it: 20 poses, seed 0);
    the best is learned on all of them and written to diffrig/data/skin_conventions.json; the
    scores go to OUT/skin_conventions.{md,json}."""
    from diffrig import skin as S
    from diffrig.skin import conventions as C
    from diffrig.skin import metrics as MT

    chars = [c for c in rigged().values() if c.split == "tuning"]
    examples = convention_examples(chars)
    truth = {c.name: ground_truth(c) for c in chars}
    sources = sorted({c.source for c in chars})

    def held_out_error(conv, c) -> float:
        m, sk, G, vin = truth[c.name]
        T = MT.random_poses(sk.parents, sk.positions, 20, 40.0, seed=0)
        W = conv.apply(examples[c.name][3], examples[c.name][2])[m.input_to_vertex]
        return MT.deformation_error(vin, W, G, T, float(np.ptp(vin[:, 1])))["mean_pct"]

    table = {}
    for ridge, per_role in GRID:
        key = f"ridge {ridge}, {'a sharpness per role' if per_role else 'one sharpness'}"
        errs = {}
        for src in sources:
            conv = learn_from(examples, [c.name for c in chars if c.source != src], ridge, per_role)
            errs.update({c.name: held_out_error(conv, c) for c in chars if c.source == src})
        table[key] = {"ridge": ridge, "role_sharpness": per_role, "characters": errs,
                      "mean_pct": statistics.mean(errs.values()),
                      "by_source": {s: statistics.mean(e for n, e in errs.items() if examples[n][1] == s)
                                    for s in sources}}
        print(f"bench_skin: {key}: held out {table[key]['mean_pct']:.4f} %H", file=sys.stderr)
    best = min(table, key=lambda k: table[k]["mean_pct"])
    b = table[best]
    conv = learn_from(examples, [c.name for c in chars], b["ridge"], b["role_sharpness"],
                      {"leave_one_source_out_pct": round(b["mean_pct"], 4)})
    conv.save(C.SHIPPED)
    heat_err = {c.name: held_out_error(C.Conventions({}, {}), c) for c in chars}
    rows = ["Role conventions, leave-one-source-out over the tuning sources (learned without a source, "
            "deformation error on it, %H, 20 random poses ≤ 40°, seed 0; mean over its characters).", "",
            "| setting | " + " | ".join(sources) + " | mean over characters |", "|---|" + "---|" * (len(sources) + 1),
            "| bone heat (no conventions) | " + " | ".join(
                f"{statistics.mean(e for n, e in heat_err.items() if examples[n][1] == s):.3f}" for s in sources)
            + f" | {statistics.mean(heat_err.values()):.3f} |"]
    for k, v in table.items():
        rows.append(f"| {k}{' (chosen)' if k == best else ''} | " + " | ".join(f"{v['by_source'][s]:.3f}" for s in sources)
                    + f" | {v['mean_pct']:.3f} |")
    from bench_rig import publish

    publish({"settings": table, "heat": heat_err, "chosen": best, "shipped": conv.to_dict()}, "\n".join(rows),
            out, "skin_conventions", "Skin conventions by role: leave-one-source-out", "skin_conventions", False)
    return 0


def main(argv=None) -> int:
    import os
    import platform

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    ap.add_argument("--meshes", nargs="*", default=None, help="names (default: every rigged character)")
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--readme", action="store_true")
    ap.add_argument("--learn-conventions", action="store_true",
                    help="learn the shipped role conventions from the tuning sources instead (see learn_conventions)")
    args = ap.parse_args(argv)
    if not (DATA / "README.md").exists():
        print(f"bench_skin: ../shared/data not found at {DATA}", file=sys.stderr)
        return 2
    if args.learn_conventions:
        return learn_conventions(Path(args.out))
    chars = rigged()
    names = args.meshes or list(chars)
    results = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
               "methods": args.methods, "meshes": {}}
    kept: dict = {}
    for name in names:
        print(f"bench_skin: {name}", file=sys.stderr)
        kept[name] = {}
        results["meshes"][name] = bench(chars[name], args.poses, args.methods, kept[name])
    results["summary"] = summarise(results, args.methods)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from diffrig import skin as S

    worst = S.DEFAULT if S.DEFAULT in args.methods else args.methods[-1]
    worst_picture(kept, results, worst, out / "skin_worst.png")
    from bench_rig import publish

    publish(results, render(results, args.methods), out, "skin", "Skinning benchmark", "skin", args.readme)
    return 0


if __name__ == "__main__":
    sys.exit(main())
