#!/usr/bin/env python
"""Benchmark retargeting: every clip of ../shared/data/bvh onto rigged characters.

    python benchmarks/bench_motion.py [--out benchmarks/results] [--clips NAME ...] [--characters NAME ...]
                                      [--quick] [--no-cold] [--readme]

Characters (rigged here with `diffrig.rig`, default settings): the MakeHuman child and young male,
the low-poly female and male (tuning sources, `corpus.py`), and two validation-source characters
(GDQuest's mannequin, KayKit's medium mannequin). Methods, side by side: `naive` (the seed app:
local rotations copied by joint name, root path scaled by height), `rotation` (rest-aligned rotation
copy, root scaled by leg length) and `full` (rotation + contacts + IK). Clips converted from glTF
(manifest `converted`) are read +Y up as the manifest gives them; the others with the detected axis.
A clip that `retarget` refuses (the quadruped) is listed with its one-line message.

Measures (`diffrig.motion.metrics`):

- sliding, per foot joint (left/right ankle and toe): the target joint's horizontal speed over the
  frame pairs where the SOURCE joint is planted (low and slower than 5 % of the actor's height per
  second, `contacts.planted`), % of the target's height per second, beside the source joint's own
  speed on the same frames (% of the actor's height per second); "ok" when every joint's sliding
  is at most the actor's (and at most 1 %H/s where the actor's is below that);
- floor: frames with an ankle, toe or toe end below the floor (the mesh's lowest point);
- bone length: largest relative change of any bone over the clip;
- effector paths and rest alignment as before (`effector_path_error`, `limb_direction_error`);
- pops: `correction_speed` of the feet, full against rotation (max over frames, and p99);
- speed of `full`: warm frames/s (the best of 3 calls in this process, per pair; and all pairs'
  frames over their summed time), and cold: `diffrig animate` of a 1,247-frame clip in a fresh
  process, with an empty JAX cache (first run on a machine) and with the cache the first run left.

Writes OUT/motion.json and OUT/motion.md; --readme replaces the text between `<!-- bench:motion -->`
and `<!-- /bench:motion -->` in README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / ".." / "shared" / "data"
sys.path.insert(0, str(Path(__file__).resolve().parent))

CHARACTERS = {"mh_female_child": ("meshes/makehuman/mh_female_child/mh_female_child.obj", "tuning"),
              "mh_male_young": ("meshes/makehuman/mh_male_young/mh_male_young.obj", "tuning"),
              "human_female": ("meshes/lowpoly/human_female.obj", "tuning"),
              "human_male": ("meshes/lowpoly/human_male.obj", "tuning"),
              "godot_gdquest_mannequiny": ("meshes/adult_tpose/godot_gdquest_mannequiny/godot_gdquest_mannequiny.obj",
                                           "validation"),
              "kaykit_mannequin_medium": ("meshes/cartoon/kaykit_mannequin_medium/kaykit_mannequin_medium.obj",
                                          "validation")}
QUICK_CLIPS = ("cmu_131_01", "cmu_jumping_jacks", "kaykit_jump_full_long", "fair_dab", "m2m_fox_walk")
QUICK_CHARACTERS = ("human_male", "kaykit_mannequin_medium")
FOOT_JOINTS = ("left_ankle", "left_toe", "right_ankle", "right_toe")
COLD_CLIP, COLD_FRAMES = "cmu_01_01", "0:1247"


def clips_in(data: Path) -> dict:
    """{clip name: manifest entry} of every BVH in data/bvh."""
    manifest = {c["name"]: c for c in json.loads((data / "manifest.json").read_text())["clips"]}
    return {p.stem: manifest.get(p.stem, {}) for p in sorted((data / "bvh").glob("*.bvh"))}


def read_clip(data: Path, name: str, entry: dict):
    from diffrig.motion import read_bvh

    return read_bvh(data / "bvh" / f"{name}.bvh", up="y" if entry.get("converted") else "auto")


def within(target: float, source: float) -> bool:
    """The issue's criterion: at most the actor's sliding, and at most 1 %H/s where that is below 1."""
    if np.isnan(source):
        return True
    return bool(target <= max(source, 1.0)) if source < 1.0 else bool(target <= source + 1e-9)


def measure(target, motion, r, maps, reference=None) -> dict:
    from diffrig.motion import metrics as MM
    from diffrig.motion.retarget import EFFECTORS, LIMB_ROOTS, effector_goals

    x = r.positions(target)
    idx = lambda names: [target.names.index(n) for n in names]
    src_pos, _ = motion.global_pose()
    src = maps["source"]
    pairs = [(n, target.names.index(n), motion.names.index(src[n])) for n in FOOT_JOINTS if src[n] is not None]
    per = MM.sliding_beside_source(x, [p[1] for p in pairs], src_pos, [p[2] for p in pairs], motion.frame_time,
                                   target.height, motion.height) if pairs else []
    sliding = {n: {"target": t, "source": s, "ok": within(t, s)} for (n, _, _), (t, s) in zip(pairs, per)}
    floor_joints = idx(("left_toe", "left_toe_end", "right_toe", "right_toe_end", "left_ankle", "right_ankle"))
    out = {
        "sliding": sliding, "sliding_ok": all(v["ok"] for v in sliding.values()),
        "frames_below_floor": MM.frames_below_floor(x, floor_joints, target.floor, target.height),
        "bone_length_error": MM.bone_length_error(x, target.parents, target.positions),
        "effector_error_pct_h": MM.effector_path_error(x, idx(EFFECTORS), idx(LIMB_ROOTS),
                                                       effector_goals(target, motion, maps), target.height),
        "limb_direction_error_deg": MM.limb_direction_error(x, target.names, src_pos, motion.names, src.as_dict()),
    }
    if reference is not None:
        feet = idx(FOOT_JOINTS)
        out["pop_max_pct_h_s"] = MM.correction_speed(x, reference, feet, motion.frame_time, target.height)
        out["pop_p99_pct_h_s"] = MM.correction_speed(x, reference, feet, motion.frame_time, target.height, 99.0)
    return out


def bench_pair(target, motion) -> dict:
    from diffrig.motion.retarget import correspondence, retarget

    try:
        _, maps = correspondence(target, motion)
        runs = {m: retarget(target, motion, method=m) for m in ("naive", "rotation", "full")}
    except ValueError as exc:
        return {"frames": motion.n_frames, "fps": motion.fps, "refused": str(exc).splitlines()[0]}
    out: dict = {"frames": motion.n_frames, "fps": motion.fps}
    ref = runs["rotation"].positions(target)
    for method, r in runs.items():
        out[method] = measure(target, motion, r, maps, ref if method == "full" else None)
    warm = []
    for _ in range(3):
        t = time.perf_counter()
        retarget(target, motion)
        warm.append(time.perf_counter() - t)
    out["full"].update({"warm_s": min(warm), "warm_fps": motion.n_frames / min(warm),
                        "polished": runs["full"].info.get("polished", 0),
                        "root_drop_max": runs["full"].info.get("root_drop_max", 0.0),
                        "root_lift_max": runs["full"].info.get("root_lift_max", 0.0)})
    return out


def bench_cold(data: Path, work: Path) -> dict:
    """`diffrig animate` of COLD_FRAMES of COLD_CLIP (and of cmu_131_01, whose legs need the JAX
    polish) in fresh processes onto the low-poly male: with an empty JAX cache, then with the
    cache the first left (twice, the best kept)."""
    env = {**os.environ, "DIFFRIG_JAX_CACHE": str(work / "jax")}
    char = work / "char"
    rig = subprocess.run([sys.executable, "-m", "diffrig.cli", "rig", str(data / CHARACTERS["human_male"][0]),
                          "-o", str(char)], capture_output=True, text=True, env=env, cwd=REPO)
    if rig.returncode != 0:
        return {"error": rig.stderr.strip().splitlines()[-1:]}
    glb = (char / "character.glb").read_bytes()
    shutil.rmtree(work / "jax", ignore_errors=True)
    shutil.rmtree(work / "jax-aot", ignore_errors=True)
    out = {}
    for clip, frames in ((COLD_CLIP, COLD_FRAMES), ("cmu_131_01", None)):
        times = []
        for _ in range(3):
            (char / "character.glb").write_bytes(glb)
            args = [sys.executable, "-m", "diffrig.cli", "animate", str(char), str(data / "bvh" / f"{clip}.bvh"),
                    "--json"] + (["--frames", frames] if frames else [])
            t = time.perf_counter()
            p = subprocess.run(args, capture_output=True, text=True, env=env, cwd=REPO)
            times.append(time.perf_counter() - t)
            if p.returncode != 0:
                return {"error": p.stderr.strip().splitlines()[-1:]}
        n = json.loads(p.stdout)["clips"][0]["frames"]
        out[clip] = {"frames": n, "empty_cache_s": times[0], "cached_s": min(times[1:])}
    return out


def render(res: dict) -> str:
    f = lambda x, nd=2: "–" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.{nd}f}"
    head = ("| clip → character | split | frames (fps) | sliding %H/s, full (actor's own): L ankle · L toe · "
            "R ankle · R toe | ok | rotation sliding (mean) | floor n / r / f | bone err | effector %H r / f | "
            "pop max / p99 %H/s | warm fps |")
    rows = [head, "|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, r in res["pairs"].items():
        split = res["characters"][key.split(" → ")[1]]
        if "refused" in r:
            rows.append(f"| {key} | {split} | {r['frames']} ({r['fps']:g}) | refused: {r['refused']} "
                        "| – | – | – | – | – | – | – |")
            continue
        fu, ro, na = r["full"], r["rotation"], r["naive"]
        cell = " · ".join(f"{f(fu['sliding'][n]['target'])} ({f(fu['sliding'][n]['source'])})"
                          if n in fu["sliding"] else "–" for n in FOOT_JOINTS)
        rot = [v["target"] for v in ro["sliding"].values() if not np.isnan(v["target"])]
        rows.append(
            f"| {key} | {split} | {r['frames']} ({r['fps']:g}) | {cell} | {'yes' if fu['sliding_ok'] else '**no**'} | "
            f"{f(float(np.mean(rot)) if rot else float('nan'))} | {na['frames_below_floor']} / "
            f"{ro['frames_below_floor']} / **{fu['frames_below_floor']}** | {fu['bone_length_error']:.0e} | "
            f"{f(ro['effector_error_pct_h'])} / {f(fu['effector_error_pct_h'])} | "
            f"{f(fu['pop_max_pct_h_s'], 0)} / {f(fu['pop_p99_pct_h_s'], 0)} | {f(fu['warm_fps'], 0)} |")
    s = res["summary"]
    text = "\n".join(rows) + (
        f"\n\nPairs measured: {s['pairs']} ({s['refused']} refused: the quadruped); sliding within the actor's own "
        f"(and ≤ 1 %H/s where the actor's is below that) on every foot joint: {s['ok']} of {s['measured']} "
        f"(tuning characters {s['ok_tuning']}, validation characters {s['ok_validation']}); pairs with planted "
        f"frames: {s['with_contacts']}. Mean sliding over joints with planted frames: full {s['full_sliding']:.2f}, "
        f"rotation {s['rotation_sliding']:.2f} %H/s; the actors' own {s['source_sliding']:.2f}. "
        f"Frames below the floor: naive {s['naive_below']}, rotation {s['rotation_below']}, full {s['full_below']} "
        f"of {s['frames']}; largest bone length change {s['bone_max']:.0e}. Warm: {s['warm_fps_total']:.0f} frames/s "
        f"over all pairs (frames / summed time of one `retarget` each), median per pair {s['warm_fps_median']:.0f}, "
        f"clips of 500+ frames {s['warm_fps_long']:.0f}.")
    cold = res.get("cold")
    if cold and "error" not in cold:
        text += " Cold `diffrig animate` in a fresh process onto the low-poly male: " + "; ".join(
            f"{c} ({v['frames']} frames) {v['empty_cache_s']:.2f} s with an empty JAX cache, {v['cached_s']:.2f} s "
            "with the cache" for c, v in cold.items()) + "."
    elif cold:
        text += f" Cold run failed: {cold['error']}."
    return text + f" Machine: {res['machine']}."


def summarise(res: dict) -> dict:
    P = {k: p for k, p in res["pairs"].items() if "refused" not in p}
    split = lambda k: res["characters"][k.split(" → ")[1]]
    joints = lambda m: [v for p in P.values() for v in p[m]["sliding"].values() if not np.isnan(v["source"])]
    mean = lambda vals: float(np.mean(vals)) if vals else float("nan")
    warm_s = sum(p["full"]["warm_s"] for p in P.values())
    long = [p for p in P.values() if p["frames"] >= 500]
    return {
        "pairs": len(res["pairs"]), "refused": len(res["pairs"]) - len(P), "measured": len(P),
        "ok": sum(p["full"]["sliding_ok"] for p in P.values()),
        "ok_tuning": f"{sum(p['full']['sliding_ok'] for k, p in P.items() if split(k) == 'tuning')}/"
                     f"{sum(split(k) == 'tuning' for k in P)}",
        "ok_validation": f"{sum(p['full']['sliding_ok'] for k, p in P.items() if split(k) == 'validation')}/"
                         f"{sum(split(k) == 'validation' for k in P)}",
        "with_contacts": sum(any(not np.isnan(v["source"]) for v in p["full"]["sliding"].values()) for p in P.values()),
        "full_sliding": mean([v["target"] for v in joints("full")]),
        "rotation_sliding": mean([v["target"] for v in joints("rotation")]),
        "source_sliding": mean([v["source"] for v in joints("full")]),
        "naive_below": sum(p["naive"]["frames_below_floor"] for p in P.values()),
        "rotation_below": sum(p["rotation"]["frames_below_floor"] for p in P.values()),
        "full_below": sum(p["full"]["frames_below_floor"] for p in P.values()),
        "frames": sum(p["frames"] for p in P.values()),
        "bone_max": max(p["full"]["bone_length_error"] for p in P.values()),
        "warm_fps_total": sum(p["frames"] for p in P.values()) / warm_s,
        "warm_fps_median": float(np.median([p["full"]["warm_fps"] for p in P.values()])),
        "warm_fps_long": (sum(p["frames"] for p in long) / sum(p["full"]["warm_s"] for p in long)
                          if long else float("nan")),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    ap.add_argument("--clips", nargs="*")
    ap.add_argument("--characters", nargs="*")
    ap.add_argument("--quick", action="store_true", help=f"clips {', '.join(QUICK_CLIPS)} onto "
                                                          f"{', '.join(QUICK_CHARACTERS)}, no cold runs")
    ap.add_argument("--no-cold", action="store_true", help="skip the fresh-process `diffrig animate` runs")
    ap.add_argument("--readme", action="store_true")
    args = ap.parse_args(argv)
    if not (DATA / "README.md").exists():
        print(f"bench_motion: ../shared/data not found at {DATA}", file=sys.stderr)
        return 2
    import diffrig
    from diffrig.motion.retarget import Target

    clips = clips_in(DATA)
    names = args.clips or (list(QUICK_CLIPS) if args.quick else list(clips))
    chars = args.characters or (list(QUICK_CHARACTERS) if args.quick else list(CHARACTERS))
    for n in names:
        if n not in clips:
            print(f"bench_motion: no clip {n} in {DATA / 'bvh'}", file=sys.stderr)
            return 2
    load = "load average {:.1f} at the start".format(os.getloadavg()[0]) if hasattr(os, "getloadavg") else ""
    res = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {load}", "pairs": {},
           "characters": {c: CHARACTERS[c][1] for c in chars}}
    targets = {}
    for c in chars:
        print(f"bench_motion: rigging {c}", file=sys.stderr)
        targets[c] = Target.from_rig(diffrig.rig(DATA / CHARACTERS[c][0], skin=None))
    for clip in names:
        motion = read_clip(DATA, clip, clips[clip])
        for c, target in targets.items():
            print(f"bench_motion: {clip} → {c}", file=sys.stderr)
            res["pairs"][f"{clip} → {c}"] = bench_pair(target, motion)
    res["summary"] = summarise(res)
    if not (args.quick or args.no_cold):
        print("bench_motion: cold runs", file=sys.stderr)
        with tempfile.TemporaryDirectory() as tmp:
            res["cold"] = bench_cold(DATA, Path(tmp))
    from bench_rig import publish

    publish(res, render(res), Path(args.out), "motion", "Retargeting benchmark", "motion", args.readme)
    return 0


if __name__ == "__main__":
    sys.exit(main())
