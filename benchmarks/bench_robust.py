"""Augmented characters: how far the rig of a turned, tilted, remeshed or holed copy lands from the
rig of the original, for every shared humanoid (benchmarks/corpus.py), tuning and validation apart.

Each copy is rigged (no skinning), its joints mapped back to the original's frame, and the largest
joint displacement taken in % of the original's height. Augmentations:

- roll +10: turned 10° about Z (a sideways lean; levelled by the mirror plane);
- pitch ±10: turned 10° about X (leaning forward or back; levelled by the floor);
- hair 0.15: turned 0.15° about X (no level applies: the discretization's own jitter);
- remesh: every triangle split in four (meshes up to 20k vertices);
- holes: 2 % of the faces removed at random.

    python benchmarks/bench_robust.py [--meshes NAME ...] [--out benchmarks/results]

writes robust.json and robust.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import corpus  # noqa: E402
from bench_rig import machine_info  # noqa: E402

AUGMENTATIONS = ("roll +10", "pitch +10", "pitch -10", "hair 0.15", "remesh", "holes")
WITHIN = 3.0  # % of the height: a copy's rig this near the original's counts as the same rig
REMESH_MAX_VERTICES = 20_000


def _turn(axis: int, degrees: float) -> np.ndarray:
    from diffrig.motion.rotations import axis_rotation

    return axis_rotation(axis, np.radians(degrees))


def augmented(name: str, v: np.ndarray, f: np.ndarray):
    """(vertices, faces, rotation applied) of one augmentation, or None where it does not apply."""
    import trimesh

    if name == "remesh":
        if len(v) > REMESH_MAX_VERTICES:
            return None
        v2, f2 = trimesh.remesh.subdivide(v, f)
        return v2, f2, np.eye(3)
    if name == "holes":
        keep = np.random.default_rng(0).random(len(f)) > 0.02
        return v, f[keep], np.eye(3)
    kind, degrees = name.split()
    turn = _turn({"roll": 2, "pitch": 0, "hair": 0}[kind], float(degrees))
    return v @ turn.T, f, turn


def shift(c: corpus.Character) -> dict:
    """Largest joint displacement (% of height) of each augmentation's rig from the original's."""
    import diffrig
    from diffrig.mesh import mesh_from_arrays, read_arrays
    from diffrig.pipeline import RigError

    v, f = read_arrays(str(c.path))
    try:
        base = diffrig.rig(mesh_from_arrays(v, f, path=c.path.name), skin=None)
    except RigError as exc:
        return {"error": str(exc)}
    height = base.mesh.input_height
    out = {}
    for name in AUGMENTATIONS:
        aug = augmented(name, v, f)
        if aug is None:
            continue
        va, fa, turn = aug
        try:
            r = diffrig.rig(mesh_from_arrays(va, fa, path=c.path.name), skin=None)
        except RigError as exc:
            out[name] = {"refused": str(exc)}
            continue
        gap = np.linalg.norm(np.asarray(r.positions) @ turn - base.positions, axis=1) / height * 100
        worst = int(np.argmax(gap))
        out[name] = {"max_pct": float(gap[worst]), "joint": base.skeleton.names[worst],
                     "mean_pct": float(gap.mean())}
    return out


def summary_rows(results: dict) -> list[dict]:
    rows = []
    for split in ("tuning", "validation", "all"):
        for name in AUGMENTATIONS:
            vals = [r[name]["max_pct"] for r in results.values()
                    if (split == "all" or r["split"] == split) and "max_pct" in r.get(name, {})]
            refused = sum(1 for r in results.values()
                          if (split == "all" or r["split"] == split) and "refused" in r.get(name, {}))
            if vals or refused:
                rows.append({"split": split, "augmentation": name, "n": len(vals) + refused,
                             "within": sum(x < WITHIN for x in vals), "refused": refused,
                             "median_pct": float(np.median(vals)) if vals else None,
                             "max_pct": float(max(vals)) if vals else None})
    return rows


def markdown(results: dict, meta: dict) -> str:
    fmt = lambda x: "–" if x is None else f"{x:.2f}"
    lines = ["# diffrig augmented-rig benchmark", "",
             f"Machine: {meta['machine']}; diffrig git {meta['git']}; {meta['elapsed_s']:.0f} s.", "",
             f"Largest joint displacement of the copy's rig from the original's, % of the height; "
             f"within: under {WITHIN:g} %.", "",
             "| split | augmentation | characters | within | refused | median % | max % |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for r in summary_rows(results):
        lines.append(f"| {r['split']} | {r['augmentation']} | {r['n']} | {r['within']} | {r['refused']} | "
                     f"{fmt(r['median_pct'])} | {fmt(r['max_pct'])} |")
    lines += ["", "## Characters", "", "| character | split | " + " | ".join(AUGMENTATIONS) + " |",
              "|---|---|" + "---:|" * len(AUGMENTATIONS)]
    for name, r in results.items():
        cells = []
        for a in AUGMENTATIONS:
            x = r.get(a)
            cells.append("–" if x is None else "refused" if "refused" in x
                         else f"{x['max_pct']:.1f} ({x['joint']})")
        lines.append(f"| {name} | {r['split']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", nargs="+", help="only these characters")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    machine = machine_info()
    results = {}
    for c in corpus.characters():
        if not c.humanoid or (args.meshes and c.name not in args.meshes):
            continue
        t = time.perf_counter()
        r = shift(c)
        results[c.name] = {"split": c.split, "category": c.category, **r}
        shown = ", ".join(f"{a} {x['max_pct']:.1f}" if "max_pct" in x else f"{a} refused"
                          for a, x in r.items() if isinstance(x, dict))
        print(f"[{c.name}] {shown or r.get('error')} ({time.perf_counter() - t:.0f} s)", flush=True)
    meta = {"machine": f"{machine['cpu']}, {machine['cores']} cores, Python {machine['python']}",
            "git": machine["git"].get("commit"), "machine_info": machine, "elapsed_s": time.perf_counter() - t0}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "robust.json").write_text(json.dumps({"meta": meta, "summary": summary_rows(results),
                                                 "characters": results}, indent=1))
    (out / "robust.md").write_text(markdown(results, meta))
    print(f"wrote {out / 'robust.json'} and {out / 'robust.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
