#!/usr/bin/env python
"""Benchmark `diffrig.rig` on every mesh of ../shared/data/meshes against the recorded Pinocchio baseline.

    python benchmarks/bench_rig.py [--out benchmarks/results] [--meshes NAME ...] [--quick] [--readme]

For each mesh:

- warm, in-process: a fresh worker process (this script with --worker) imports diffrig, calls
  `diffrig.rig` once (JIT compilation, timed as "first call"), then times `--runs` more calls (3, or
  1 with --quick); the median of those is reported, total and per stage (`Rig.timings_s`). The
  worker runs with the library's defaults, so without the CLI's persistent compilation cache, and
  empties the per-mesh search-tree cache (`diffrig.mesh.surface_queries`) before each timed call.
- peak memory: read in the worker from /proc/self/status. VmHWM at the end of the first call is the
  peak of a process that imports diffrig and rigs the mesh once (what a script or the CLI needs);
  then the high-water mark is reset (`echo 5 > /proc/self/clear_refs`) and VmHWM after the timed runs
  is the peak of a warmed process rigging the mesh again. The parent also records the worker's whole
  life ru_maxrss from os.wait4 (per child, unlike RUSAGE_CHILDREN, which is a maximum over all children).
- cold CLI: wall time of `diffrig rig MESH -o TMPDIR` as a subprocess, with its ru_maxrss from
  os.wait4: first one run with an empty private compilation cache (a first-ever start), then
  `--runs` runs with the persistent cache the CLI normally uses (~/.cache/diffrig/jax or
  $DIFFRIG_JAX_CACHE, and beside it the ahead-of-time copies of the refinement, `jax-aot`), whose
  median is the "cold CLI" time; a run that added cache entries found the cache cold, and the
  tables say so.
- status: "ok", or the error message (exit status 2 with a message is a valid outcome).
- Pinocchio's recorded wall time and peak RSS (../shared/baselines/pinocchio/results.json), with
  the ratios ours / Pinocchio.
- landmark accuracy where there is a ground-truth rig (MakeHuman `*_cmu_mb_rig.txt`, CesiumMan):
  |ours - gt| / (mesh Y extent) * 100 per landmark of ../shared/data/landmarks.json, and the same for
  Pinocchio's skeleton.out (mapped by anatomy: its "l" joints lie at -X, the character's right);
  and "torso": the distance of our spine, chest, neck and head joints to the ground truth's central
  chain (the polyline through its hips, spine, neck and head joints), same units, beside the
  same distance for Pinocchio's central joints (back, shoulders, head).

Writes OUT/rig.json and OUT/rig.md; --readme also replaces the text between the
`<!-- bench:timings -->` / `<!-- /bench:timings -->` and `<!-- bench:accuracy -->` /
`<!-- /bench:accuracy -->` markers of README.md (nothing happens where the markers are missing).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from importlib import metadata
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DATA = SHARED / "data"
MESHES_DIR = DATA / "meshes"
PINOCCHIO = SHARED / "baselines" / "pinocchio"
RESULT_MARK = "BENCH_RESULT "

# name, path under meshes/, ground-truth rig (or None), landmark convention
MESHES = [
    ("mh_base", "makehuman/mh_base/mh_base.obj", "makehuman/mh_base/mh_base_cmu_mb_rig.txt", "cmu_mb"),
    ("mh_male_young", "makehuman/mh_male_young/mh_male_young.obj",
     "makehuman/mh_male_young/mh_male_young_cmu_mb_rig.txt", "cmu_mb"),
    ("mh_female_young", "makehuman/mh_female_young/mh_female_young.obj",
     "makehuman/mh_female_young/mh_female_young_cmu_mb_rig.txt", "cmu_mb"),
    ("mh_female_child", "makehuman/mh_female_child/mh_female_child.obj",
     "makehuman/mh_female_child/mh_female_child_cmu_mb_rig.txt", "cmu_mb"),
    ("CesiumMan", "cesium/CesiumMan.obj", "cesium/CesiumMan_rig.txt", "cesium"),
    ("anime_female", "lowpoly/anime_female.obj", None, None),
    ("anime_male", "lowpoly/anime_male.obj", None, None),
    ("human_female", "lowpoly/human_female.obj", None, None),
    ("human_male", "lowpoly/human_male.obj", None, None),
    ("human_half_female", "open/human_half_female.obj", None, None),
    ("human_half_male", "open/human_half_male.obj", None, None),
    ("soma_base_body", "soma/soma_base_body.obj", None, None),
    ("armadillo", "scan/armadillo.obj", None, None),
]

# The ground truth's central chain per convention (root to head), for the "torso" error
CENTRAL_CHAIN = {"cmu_mb": ("Hips", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head", "Head_end"),
                 "cesium": ("Skeleton_torso_joint_1", "Skeleton_torso_joint_2", "torso_joint_3",
                            "Skeleton_neck_joint_1", "Skeleton_neck_joint_2")}
TORSO_JOINTS = ("spine", "chest", "neck", "head")
PINOCCHIO_TORSO = {"back": 1, "shoulders": 0, "head": 3}  # its central joints besides the hips (2)

# Pinocchio's 18-joint skeleton.out, index per anatomical landmark. Its "l" joints (4-7, 12-14) lie at
# -X, which is the character's RIGHT (characters face +Z, left at +X); check_pinocchio_sides() verifies it.
PINOCCHIO_LANDMARKS = {"hips": 2, "left_hip": 8, "left_knee": 9, "left_ankle": 10, "right_hip": 4,
                       "right_knee": 5, "right_ankle": 6, "left_shoulder": 15, "left_elbow": 16,
                       "right_shoulder": 12, "right_elbow": 13}


# ------------------------------------------------------------------------------------------- worker

def _status_mb(field: str, pid="self") -> float | None:
    """A memory field of /proc/PID/status (e.g. VmHWM, VmRSS) in MB, or None where unreadable."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return None


def _vm_hwm_mb() -> float | None:
    return _status_mb("VmHWM")


def _reset_hwm() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def src_fingerprint() -> str:
    """Short hash of the diffrig sources in use (to spot a benchmark that ran over a code change)."""
    import hashlib

    import diffrig

    h = hashlib.sha1()
    for f in sorted(Path(diffrig.__file__).parent.glob("*.py")):
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:10]


def worker(mesh_path: str, runs: int) -> dict:
    """Rig one mesh: a first (compiling) call, then `runs` timed calls. Runs in its own process."""
    t_import = time.perf_counter()
    import numpy as np

    import diffrig
    from diffrig.mesh import clear_surface_queries

    out: dict = {"import_s": time.perf_counter() - t_import, "src_sha": src_fingerprint()}
    t = time.perf_counter()
    try:
        r = diffrig.rig(mesh_path)
    except (diffrig.MeshError, diffrig.RigError) as exc:
        out.update(status=f"error: {exc}", first_call_s=time.perf_counter() - t,
                   peak_rss_first_mb=_vm_hwm_mb())
        return out
    except Exception as exc:  # a crash is a result too; keep the benchmark going
        out.update(status=f"crash: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
                   first_call_s=time.perf_counter() - t, peak_rss_first_mb=_vm_hwm_mb())
        return out
    out["first_call_s"] = time.perf_counter() - t
    out["first_call_timings_s"] = dict(r.timings_s)
    out["peak_rss_first_mb"] = _vm_hwm_mb()
    reset = _reset_hwm()
    walls, cpus, stages = [], [], []
    for _ in range(runs):
        clear_surface_queries()  # each timed run builds its own search trees, as a new mesh would
        t, c = time.perf_counter(), time.process_time()
        r = diffrig.rig(mesh_path)
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)  # all threads: > wall when XLA uses both cores
        stages.append(dict(r.timings_s))
    out["peak_rss_warm_mb"] = _vm_hwm_mb() if reset else None
    out["run_wall_s"] = walls
    out["run_cpu_s"] = cpus
    out["run_timings_s"] = stages
    inp = r.mesh.to_input(r.mesh.vertices)
    rep = r.mesh.report
    out.update(
        status="ok",
        n_input_vertices=rep.n_input_vertices if rep else None,
        n_vertices=int(len(r.mesh.vertices)),
        repairs=list(rep.repairs) if rep else [],
        y_min=float(inp[:, 1].min()), y_extent=float(np.ptp(inp[:, 1])),
        joints={n: [float(c) for c in p] for n, p in zip(r.skeleton.names, r.positions)},
        parents=[(r.skeleton.names[p] if p >= 0 else None) for p in r.skeleton.parents],
        diagnostics=r.diagnostics,
        outside=joints_outside(r),
    )
    return out


def joints_outside(r) -> list:
    """Non-leaf joints that lie outside the (welded) mesh (generalised winding number below 0.5), as
    [name, distance to the surface in % of the mesh height]."""
    import igl
    import numpy as np

    kids = r.skeleton.children
    inner = [j for j in range(len(r.skeleton)) if kids[j]]
    v = np.ascontiguousarray(r.mesh.vertices, np.float64)
    f = np.ascontiguousarray(r.mesh.faces, np.int64)
    p = np.ascontiguousarray(r.normalised[inner], np.float64)
    w = igl.fast_winding_number(v, f, p)
    out = [k for k in range(len(inner)) if w[k] < 0.5]
    if not out:
        return []
    d2, _, _ = igl.point_mesh_squared_distance(p[out], v, f)
    return [[r.skeleton.names[inner[k]], float(np.sqrt(d) / r.mesh.height * 100)] for k, d in zip(out, d2)]


# ------------------------------------------------------------------------------------ subprocesses

def _tree_rss_mb(pid: int) -> float:
    """Resident memory of a process and its descendants now (Linux /proc), MB; 0 once it is gone."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += _status_mb("VmRSS", p) or 0.0
        try:
            with open(f"/proc/{p}/task/{p}/children") as fh:
                todo += [int(c) for c in fh.read().split()]
        except (OSError, ValueError):
            continue
    return total


def run_child(cmd, env=None, timeout: float = 900.0) -> dict:
    """Run cmd; wall time, exit code, stdout, stderr, the child's own ru_maxrss (os.wait4: the
    largest single process of its tree) and the peak of its whole tree's resident memory (sampled
    every 10 ms: the CLI and its solver process together)."""
    with tempfile.TemporaryFile() as fo, tempfile.TemporaryFile() as fe:
        t = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=fo, stderr=fe, env=env, cwd=REPO)
        killer = threading.Timer(timeout, p.kill)
        killer.start()
        tree_peak = [0.0]
        done = threading.Event()

        def sample():
            while not done.wait(0.01):
                tree_peak[0] = max(tree_peak[0], _tree_rss_mb(p.pid))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            _, status, ru = os.wait4(p.pid, 0)
        finally:
            killer.cancel()
            done.set()
            sampler.join()
        wall = time.perf_counter() - t
        p.returncode = os.waitstatus_to_exitcode(status)
        fo.seek(0)
        fe.seek(0)
        return {"wall_s": wall, "rc": p.returncode, "maxrss_mb": ru.ru_maxrss / 1024.0, "tree_peak_mb": tree_peak[0],
                "stdout": fo.read().decode(errors="replace"), "stderr": fe.read().decode(errors="replace")}


def _worker_env() -> dict:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")  # as the CLI does
    for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
              "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"):
        env.pop(k, None)  # the library, unlike the CLI, does not use the persistent cache
    return env


def bench_warm(mesh: Path, runs: int) -> dict:
    res = run_child([sys.executable, str(Path(__file__).resolve()), "--worker", str(mesh), "--runs", str(runs)],
                    env=_worker_env())
    lines = [ln for ln in res["stdout"].splitlines() if ln.startswith(RESULT_MARK)]
    if not lines:
        tail = (res["stderr"].strip().splitlines() or ["no output"])[-1]
        return {"status": f"crash: worker exit {res['rc']}: {tail[:200]}", "worker_maxrss_mb": res["maxrss_mb"]}
    out = json.loads(lines[-1][len(RESULT_MARK):])
    out["worker_maxrss_mb"] = res["maxrss_mb"]
    out["worker_wall_s"] = res["wall_s"]
    if out.get("run_wall_s"):
        out["median_wall_s"] = statistics.median(out["run_wall_s"])
        out["median_cpu_s"] = statistics.median(out["run_cpu_s"])
        out["median_timings_s"] = {k: statistics.median(t[k] for t in out["run_timings_s"])
                                   for k in out["run_timings_s"][0]}
    return out


def _cli_command() -> list[str]:
    exe = Path(sys.executable).parent / "diffrig"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("diffrig")
    return [found] if found else [sys.executable, "-m", "diffrig.cli"]


def _cache_dir() -> Path:
    return Path(os.environ.get("DIFFRIG_JAX_CACHE") or Path.home() / ".cache" / "diffrig" / "jax")


def _aot_dir(cache: Path) -> Path:
    """Where the CLI keeps its ahead-of-time refinement copies for this compilation cache."""
    return Path(os.environ.get("DIFFRIG_AOT_CACHE") or str(cache).rstrip(os.sep) + "-aot")


def _count_files(d: Path) -> int:
    return sum(len(f) for _, _, f in os.walk(d)) if d.is_dir() else 0


def bench_cli(mesh: Path, runs: int) -> dict:
    """One CLI run with an empty, private compilation cache (a first-ever start: it compiles), then
    `runs` timed runs with the user's persistent cache."""
    cache = _cache_dir()
    out: dict = {"command": " ".join(_cli_command() + ["rig", "MESH", "-o", "TMPDIR"]), "cache_dir": str(cache)}
    timed = []
    with tempfile.TemporaryDirectory(prefix="diffrig-bench-") as tmp:
        env = {k: v for k, v in os.environ.items()
               if not k.startswith("JAX_COMPILATION_CACHE") and k != "DIFFRIG_AOT_CACHE"}
        env["DIFFRIG_JAX_CACHE"] = os.path.join(tmp, "empty-cache")
        res = run_child(_cli_command() + ["rig", str(mesh), "-o", os.path.join(tmp, "empty")], env=env)
        empty = Path(env["DIFFRIG_JAX_CACHE"])
        out["empty_cache_run"] = {"wall_s": res["wall_s"], "rc": res["rc"], "maxrss_mb": res["maxrss_mb"],
                                  "cache_entries_written": _count_files(empty) + _count_files(_aot_dir(empty))}
        aot = _aot_dir(cache)
        for i in range(runs):
            before = _count_files(cache) + _count_files(aot)
            res = run_child(_cli_command() + ["rig", str(mesh), "-o", os.path.join(tmp, f"run{i}")])
            rec = {"wall_s": res["wall_s"], "rc": res["rc"], "maxrss_mb": res["maxrss_mb"],
                   "tree_peak_mb": res["tree_peak_mb"], "cache_entries_before": before,
                   "cache_entries_added": _count_files(cache) + _count_files(aot) - before}
            if res["rc"] != 0:
                rec["error"] = (res["stderr"].strip().splitlines() or [""])[-1][:300]
            timed.append(rec)
    out["runs"] = timed
    out["median_wall_s"] = statistics.median(r["wall_s"] for r in timed)
    out["peak_rss_mb"] = max(r["maxrss_mb"] for r in timed)
    out["tree_peak_mb"] = max(r["tree_peak_mb"] for r in timed)
    out["rc"] = timed[-1]["rc"]
    out["error"] = timed[-1].get("error")
    # a run that added entries compiled something: the cache was cold for it
    out["cache_warm"] = [r["cache_entries_added"] == 0 for r in timed]
    return out


# ----------------------------------------------------------------------------------------- accuracy

def read_pinocchio_skeleton(name: str):
    path = PINOCCHIO / name / "skeleton.out"
    if not path.exists():
        return None
    pts = {}
    for line in path.read_text().split("\n"):
        t = line.split()
        if len(t) >= 4:
            pts[int(t[0])] = [float(x) for x in t[1:4]]
    return pts


def check_pinocchio_sides(pts: dict) -> bool:
    """True if the joints mapped to the character's left (+X) really have larger x than their right twins."""
    pairs = [("left_hip", "right_hip"), ("left_knee", "right_knee"), ("left_ankle", "right_ankle"),
             ("left_shoulder", "right_shoulder"), ("left_elbow", "right_elbow")]
    return all(pts[PINOCCHIO_LANDMARKS[a]][0] > pts[PINOCCHIO_LANDMARKS[b]][0] for a, b in pairs)


def landmark_errors(joints: dict, gt: dict, y_extent: float) -> dict:
    import numpy as np

    return {lm: float(np.linalg.norm(np.subtract(joints[lm], gt[lm])) / y_extent * 100.0)
            for lm in gt if lm in joints}


def torso_errors(joints: dict, sk, chain, y_extent: float, names=TORSO_JOINTS) -> dict:
    """Distance of each joint `names` (ours by default) to the ground truth's central chain, % of
    the height."""
    import numpy as np

    from diffrig.skin.bones import point_segment_distance

    P = sk.positions[[sk.index(n) for n in chain]]
    return {n: float(point_segment_distance(np.asarray([joints[n]]), P[:-1], P[1:])[0].min() / y_extent * 100)
            for n in names}


def accuracy(name: str, gt_rel: str, convention: str, warm: dict) -> dict | None:
    import diffrig

    landmarks = json.loads((DATA / "landmarks.json").read_text())
    conv = landmarks["conventions"][convention]
    sk, _ = diffrig.read_rignet(MESHES_DIR / gt_rel)
    gt = {lm: [float(c) for c in sk.positions[sk.index(jn)]] for lm, jn in conv.items()}
    order = [lm for lm in landmarks["landmarks"] if lm in gt]
    out: dict = {"convention": convention, "landmarks": order}
    if warm.get("status") == "ok":
        ours = landmark_errors(warm["joints"], gt, warm["y_extent"])
        out["ours"] = {lm: ours[lm] for lm in order}
        out["ours_mean"] = statistics.fmean(ours.values())
        out["ours_max"] = max(ours.values())
        y_extent = warm["y_extent"]
        if convention in CENTRAL_CHAIN and all(n in warm["joints"] for n in TORSO_JOINTS):
            out["torso"] = torso_errors(warm["joints"], sk, CENTRAL_CHAIN[convention], y_extent)
            out["torso_mean"] = statistics.fmean(out["torso"].values())
    else:
        y_extent = float(diffrig.load_mesh(MESHES_DIR / dict((m[0], m[1]) for m in MESHES)[name]).input_height)
    pts = read_pinocchio_skeleton(name)
    if pts is not None:
        out["pinocchio_sides_verified"] = check_pinocchio_sides(pts)
        pin = {lm: pts[i] for lm, i in PINOCCHIO_LANDMARKS.items()}
        perr = landmark_errors(pin, gt, y_extent)
        out["pinocchio"] = {lm: perr[lm] for lm in order}
        out["pinocchio_mean"] = statistics.fmean(perr.values())
        out["pinocchio_max"] = max(perr.values())
        if convention in CENTRAL_CHAIN:
            out["pinocchio_torso"] = torso_errors({n: pts[i] for n, i in PINOCCHIO_TORSO.items()}, sk,
                                                  CENTRAL_CHAIN[convention], y_extent, tuple(PINOCCHIO_TORSO))
            out["pinocchio_torso_mean"] = statistics.fmean(out["pinocchio_torso"].values())
    return out


# ----------------------------------------------------------------------------------- sanity checks

def sanity(warm: dict) -> list[str]:
    """Cheap plausibility checks of an embedded humanoid (input frame: +Y up, character's left at +X)."""
    j = warm.get("joints")
    if not j:
        return []
    bad = []
    for n in j:
        if n.startswith("left_") and "right_" + n[5:] in j and not j[n][0] > j["right_" + n[5:]][0]:
            bad.append(f"{n} not at +X of its mirror")
    chains = [["hips", "spine", "chest", "neck", "head", "head_end"]]
    for s in ("left_", "right_"):
        chains.append([s + "ankle", s + "knee", s + "hip"])
        chains.append([s + "elbow", s + "shoulder"])
    for ch in chains:
        ch = [n for n in ch if n in j]
        for a, b in zip(ch, ch[1:]):
            if not j[a][1] < j[b][1]:
                bad.append(f"{a} not below {b}")
    bad += [f"{n} outside the mesh by {d:.2f} % of the height" for n, d in warm.get("outside", [])]
    feet = [n for n in ("left_toe_end", "right_toe_end", "left_ankle", "right_ankle") if n in j]
    if feet and min(j[n][1] for n in feet) - warm["y_min"] > 0.1 * warm["y_extent"]:
        bad.append("feet more than 10% of the height above the mesh bottom")
    return bad


# ------------------------------------------------------------------------------------------ machine

def machine_info() -> dict:
    cpu = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem = round(int(line.split()[1]) / 1024 / 1024, 1)
    except OSError:
        pass
    ver = {}
    for pkg in ("diffrig", "jax", "jaxlib", "numpy", "scipy", "optimistix", "libigl", "trimesh"):
        try:
            ver[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            ver[pkg] = None
    git = {}
    try:
        git["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                                       text=True).stdout.strip()
        st = subprocess.run(["git", "status", "--porcelain", "--", "src"], cwd=REPO, capture_output=True,
                            text=True).stdout.splitlines()
        git["modified_src"] = [ln[3:] for ln in st]
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(),
            "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "memory_gb": mem, "python": platform.python_version(), "platform": platform.platform(),
            "versions": ver, "git": git, "loadavg_start": list(os.getloadavg())}


# ------------------------------------------------------------------------------------------ reports

def _f(x, nd=2):
    return "–" if x is None else f"{x:.{nd}f}"


def _short_status(s: str) -> str:
    if s == "ok":
        return "ok"
    s = s.replace(str(MESHES_DIR) + "/", "")
    return s if len(s) <= 60 else s[:57] + "…"


def timings_table(res: dict) -> str:
    rows = ["| mesh | verts | status | warm total s | warm CPU s | load | discretize | embed | refine | skin | first call s "
            "| cold CLI s | CLI empty cache s | peak MB (1 rig / warm) | CLI peak MB (largest / all) | Pinocchio s | Pinocchio MB "
            "| warm/P | cold/P |",
            "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, m in res["meshes"].items():
        w, c, p = m["warm"], m.get("cli") or {}, m["pinocchio"]
        mt = w.get("median_timings_s", {})
        er = c.get("empty_cache_run") or {}
        cold = c.get("cache_warm") or []
        cli = _f(c.get("median_wall_s")) + ("" if all(cold) else f" ({sum(not w for w in cold)} compiled)")
        rows.append("| " + " | ".join([
            name, str(w.get("n_input_vertices", "–")), _short_status(m["status"]),
            _f(mt.get("total")), _f(w.get("median_cpu_s")), _f(mt.get("load")), _f(mt.get("discretize")), _f(mt.get("embed")),
            _f(mt.get("refine")), _f(mt.get("skin")), _f(w.get("first_call_s")), cli if c else "–", _f(er.get("wall_s")),
            f"{_f(w.get('peak_rss_first_mb'), 0)} / {_f(w.get('peak_rss_warm_mb'), 0)}",
            f"{_f(c.get('peak_rss_mb'), 0)} / {_f(c.get('tree_peak_mb'), 0)}", _f(p.get("wall_s")), _f(p.get("peak_rss_mb"), 0),
            _f(m.get("ratio_warm_pinocchio")), _f(m.get("ratio_cold_pinocchio"))]) + " |")
    return "\n".join(rows)


def accuracy_tables(res: dict) -> str:
    acc = {n: m["accuracy"] for n, m in res["meshes"].items() if m.get("accuracy")}
    if not acc:
        return "(no mesh with a ground-truth rig was benchmarked)"
    rows = ["| mesh | convention | landmarks | ours mean % | ours max % | Pinocchio mean % | Pinocchio max % "
            "| torso: spine / chest / neck / head % (mean) | Pinocchio torso: back / shoulders / head % (mean) |",
            "|---|---|---:|---:|---:|---:|---:|---|---|"]
    for n, a in acc.items():
        torso, ptorso = "–", "–"
        if a.get("torso"):
            torso = " / ".join(_f(a["torso"][j]) for j in TORSO_JOINTS) + f" ({_f(a['torso_mean'])})"
        if a.get("pinocchio_torso"):
            ptorso = (" / ".join(_f(a["pinocchio_torso"][j]) for j in PINOCCHIO_TORSO)
                      + f" ({_f(a['pinocchio_torso_mean'])})")
        rows.append(f"| {n} | {a['convention']} | {len(a['landmarks'])} | {_f(a.get('ours_mean'))} | "
                    f"{_f(a.get('ours_max'))} | {_f(a.get('pinocchio_mean'))} | {_f(a.get('pinocchio_max'))} "
                    f"| {torso} | {ptorso} |")
    lms = json.loads((DATA / "landmarks.json").read_text())["landmarks"]
    rows += ["", "Per landmark, error in % of the mesh height, ours / Pinocchio:", "",
             "| landmark | " + " | ".join(acc) + " |", "|---|" + "---:|" * len(acc)]
    for lm in lms:
        cells = []
        for a in acc.values():
            o, p = (a.get("ours") or {}).get(lm), (a.get("pinocchio") or {}).get(lm)
            cells.append("–" if o is None and p is None else f"{_f(o)} / {_f(p)}")
        rows.append(f"| {lm} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def summary_line(res: dict) -> str:
    mh = [m for n, m in res["meshes"].items() if n.startswith("mh_") and m.get("accuracy")]
    parts = []
    ours = [m["accuracy"]["ours_mean"] for m in mh if "ours_mean" in m["accuracy"]]
    pin = [m["accuracy"]["pinocchio_mean"] for m in mh if "pinocchio_mean" in m["accuracy"]]
    if ours:
        parts.append(f"mean landmark error over {len(ours)} MakeHuman shapes: ours {statistics.fmean(ours):.2f} % "
                     f"vs Pinocchio {statistics.fmean(pin):.2f} % of the mesh height" if pin else
                     f"mean landmark error over {len(ours)} MakeHuman shapes: ours {statistics.fmean(ours):.2f} %")
    big = [(n, m) for n, m in res["meshes"].items()
           if 12_000 <= (m["warm"].get("n_input_vertices") or 0) <= 15_000 and m.get("ratio_warm_pinocchio")]
    if big:
        rw = statistics.fmean(m["ratio_warm_pinocchio"] for _, m in big)
        txt = f"on the {len(big)} ~13k-vertex meshes with a Pinocchio time ({', '.join(n for n, _ in big)}): " \
              f"warm/Pinocchio {rw:.2f}×"
        rc = [m["ratio_cold_pinocchio"] for _, m in big if m.get("ratio_cold_pinocchio")]
        if rc:
            txt += f", cold CLI/Pinocchio {statistics.fmean(rc):.2f}×"
        parts.append(txt)
    return "; ".join(parts) + "." if parts else ""


def render_markdown(res: dict) -> tuple[str, str, str]:
    mi = res["machine"]
    head = (f"Machine: {mi['cpu']}, {mi['cores']} cores, Python {mi['python']}, jax {mi['versions'].get('jax')}, "
            f"diffrig {mi['versions'].get('diffrig')} (git {mi['git'].get('commit')}"
            + (f", modified: {', '.join(mi['git']['modified_src'])}" if mi['git'].get('modified_src') else "")
            + f"; sources {', '.join(sorted({m['warm'].get('src_sha', '?') for m in res['meshes'].values()}))}"
            + f"); load average at start {mi['loadavg_start'][0]:.2f}, end {mi.get('loadavg_end', [0])[0]:.2f}. "
            f"{'Quick run: 1 timed run, no CLI. ' if res['quick'] else ''}"
            + "".join(f"Rerun later (load average {r['machine']['loadavg_start'][0]:.2f} at its start, "
                      f"{r['machine']['loadavg_end'][0]:.2f} at its end): {', '.join(r['meshes'])}. "
                      for r in res.get("reruns", [])))
    timings = (
        timings_table(res) + "\n\n"
        f"Warm: median of {res['runs']} `diffrig.rig` calls in a process that has already rigged the mesh once "
        "(each building its own search trees; stage columns are medians of `Rig.timings_s`; warm CPU: median process CPU time of those calls, all threads, which shows when the wall time was inflated by other load on the machine); first call: the compiling call in a fresh process "
        "(library default, no persistent cache). Cold CLI: median wall time of "
        f"{res['runs']} `diffrig rig MESH -o DIR` processes using the persistent JAX compilation cache "
        f"({_cache_dir()}, with the refinement's ahead-of-time copy beside it; \"(k compiled)\" marks runs that added cache entries, i.e. found the cache cold; "
        "no mark: the cache was warm for every run). CLI empty cache: one such process with an empty, "
        "private cache (a first-ever start, which compiles). Peak MB: VmHWM of a fresh process that imports diffrig and rigs once / of the "
        "warmed process over the timed runs (high-water mark reset in between); CLI peak: the largest single "
        "process (ru_maxrss from wait4: the command or its solver child) / the command and its child together (their "
        "resident memory summed, sampled every 10 ms). Pinocchio: its recorded `AttachWeights` process (embedding and bone-heat skinning, as "
        "diffrig's totals include its own bone heat; measured single-threaded on another 2-core machine).")
    accuracy_md = accuracy_tables(res) + "\n\nError = |joint - ground truth| / (mesh Y extent) × 100. " \
        "Pinocchio joints mapped by anatomy (its \"l\" joints lie at -X, the character's right)."
    return head, timings, accuracy_md


def write_markdown(res: dict, path: Path) -> tuple[str, str]:
    head, timings, acc = render_markdown(res)
    checks = [f"- {n}: " + "; ".join(m["sanity"]) for n, m in res["meshes"].items() if m.get("sanity")]
    text = ("# diffrig rig benchmark\n\n" + head + "\n\n" + (res.get("summary") or "") + "\n\n## Timings\n\n"
            + timings + "\n\n## Accuracy\n\n" + acc + "\n\n## Sanity checks\n\n"
            + ("\n".join(checks) if checks else "All embedded skeletons pass the plausibility checks "
               "(left at +X, spine and limbs ordered bottom to top, feet at the bottom, inner joints inside the mesh).") + "\n")
    path.write_text(text)
    return timings, acc


def replace_between_markers(text: str, tag: str, content: str) -> tuple[str, bool]:
    pat = re.compile(r"(<!-- bench:%s -->)(.*?)(<!-- /bench:%s -->)" % (tag, tag), re.DOTALL)
    if not pat.search(text):
        return text, False
    return pat.sub(lambda m: m.group(1) + "\n" + content.strip() + "\n" + m.group(3), text, count=1), True


def publish(results: dict, md: str, out: Path, stem: str, title: str, tag: str, readme: bool) -> None:
    """OUT/<stem>.json and OUT/<stem>.md; with `readme`, md also replaces README's <!-- bench:TAG --> section."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(results, indent=1))
    (out / f"{stem}.md").write_text(f"# {title}\n\n{md}\n")
    print(md)
    if readme:
        path = REPO / "README.md"
        text, ok = replace_between_markers(path.read_text(), tag, md)
        if ok:
            path.write_text(text)
        else:
            print(f"--readme: no <!-- bench:{tag} --> markers in README.md", file=sys.stderr)


def update_readme(timings: str, acc: str, summary: str = "", readme: Path = REPO / "README.md") -> bool:
    """Replace the benchmark sections of README.md between its markers; False (no change) if absent."""
    if not readme.exists():
        print(f"--readme: {readme} does not exist, nothing replaced")
        return False
    text = readme.read_text()
    text, a = replace_between_markers(text, "timings", (summary + "\n\n" if summary else "") + timings)
    text, b = replace_between_markers(text, "accuracy", acc)
    if not (a or b):
        print(f"--readme: no <!-- bench:timings --> / <!-- bench:accuracy --> markers in {readme}, nothing replaced")
        return False
    readme.write_text(text)
    print(f"--readme: replaced {'timings ' if a else ''}{'accuracy' if b else ''} in {readme}")
    return True


# --------------------------------------------------------------------------------------------- main

def bench_mesh(name, rel, gt, conv, runs, quick, pinocchio) -> dict:
    mesh = MESHES_DIR / rel
    warm = bench_warm(mesh, runs)
    cli = None if quick else bench_cli(mesh, runs)
    p = pinocchio.get(name, {})
    entry = {"mesh": str(mesh.relative_to(DATA)), "status": warm.get("status", "?"), "warm": warm, "cli": cli,
             "pinocchio": {"status": p.get("status"), "wall_s": p.get("wall_s"), "peak_rss_mb": p.get("peak_rss_mb")}}
    if cli and cli.get("rc") not in (0, None) and entry["status"] == "ok":
        entry["status"] = f"CLI exit {cli['rc']}: {cli.get('error')}"
    if p.get("wall_s"):
        if warm.get("median_timings_s"):
            entry["ratio_warm_pinocchio"] = warm["median_timings_s"]["total"] / p["wall_s"]
        if cli:
            entry["ratio_cold_pinocchio"] = cli["median_wall_s"] / p["wall_s"]
    if gt:
        entry["accuracy"] = accuracy(name, gt, conv, warm)
    entry["sanity"] = sanity(warm)
    return entry


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results"), help="results folder")
    ap.add_argument("--meshes", nargs="+", metavar="NAME", help="only these meshes (names as in the tables)")
    ap.add_argument("--quick", action="store_true", help="1 timed run per mesh, skip the CLI")
    ap.add_argument("--runs", type=int, default=None, help="timed runs per mesh (default 3, 1 with --quick)")
    ap.add_argument("--readme", action="store_true", help="also update README.md between its bench markers")
    ap.add_argument("--merge", action="store_true",
                    help="replace only these meshes' entries in an existing OUT/rig.json (e.g. to rerun some)")
    ap.add_argument("--worker", metavar="MESH", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    runs = args.runs or (1 if args.quick else 3)

    if args.worker:
        print(RESULT_MARK + json.dumps(worker(args.worker, runs)), flush=True)
        return 0

    if not MESHES_DIR.is_dir():
        print(f"bench_rig: {MESHES_DIR} not found (the shared data lives in ../shared/data)", file=sys.stderr)
        return 2
    todo = MESHES
    if args.meshes:
        known = {m[0] for m in MESHES}
        unknown = [n for n in args.meshes if n not in known]
        if unknown:
            print(f"bench_rig: unknown mesh {', '.join(unknown)} (known: {', '.join(sorted(known))})", file=sys.stderr)
            return 2
        todo = [m for m in MESHES if m[0] in args.meshes]
    pinocchio = json.loads((PINOCCHIO / "results.json").read_text()) if (PINOCCHIO / "results.json").exists() else {}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"format": "diffrig-bench-rig/1", "quick": args.quick, "runs": runs, "machine": machine_info(),
           "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "meshes": {}}
    t0 = time.perf_counter()
    for name, rel, gt, conv in todo:
        t = time.perf_counter()
        print(f"[{name}] ...", end=" ", flush=True)
        e = bench_mesh(name, rel, gt, conv, runs, args.quick, pinocchio)
        res["meshes"][name] = e
        mt = e["warm"].get("median_timings_s", {})
        acc = e.get("accuracy") or {}
        print(f"{_short_status(e['status'])}; warm {_f(mt.get('total'))} s"
              + (f", cold CLI {_f(e['cli']['median_wall_s'])} s" if e.get("cli") else "")
              + (f", landmark error {_f(acc.get('ours_mean'))} %" if acc.get("ours_mean") is not None else "")
              + (f", CHECKS: {'; '.join(e['sanity'])}" if e["sanity"] else "")
              + f" ({time.perf_counter() - t:.0f} s)", flush=True)
        tmp = out / "rig.json.tmp"
        tmp.write_text(json.dumps(res, indent=1))  # progress so far
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    res["elapsed_s"] = time.perf_counter() - t0
    if args.merge and (out / "rig.json").exists():
        old = json.loads((out / "rig.json").read_text())
        if old.get("quick") == res["quick"] and old.get("runs") == res["runs"]:
            merged = {**old["meshes"], **res["meshes"]}
            order = [m[0] for m in MESHES]
            old["meshes"] = {n: merged[n] for n in sorted(merged, key=lambda n: order.index(n) if n in order else 99)}
            old.setdefault("reruns", []).append({"meshes": list(res["meshes"]), "started": res["started"],
                                                 "elapsed_s": res["elapsed_s"], "machine": res["machine"]})
            old["machine"]["loadavg_end"] = res["machine"]["loadavg_end"]
            res = old
        else:
            print("--merge: OUT/rig.json was made with other --quick/--runs settings; not merged")
    res["summary"] = summary_line(res)
    (out / "rig.json.tmp").write_text(json.dumps(res, indent=1))
    os.replace(out / "rig.json.tmp", out / "rig.json")
    timings, acc = write_markdown(res, out / "rig.md")
    print(f"wrote {out / 'rig.json'} and {out / 'rig.md'} ({time.perf_counter() - t0:.0f} s)")
    if res["summary"]:
        print(res["summary"])
    if args.readme:
        update_readme(timings, acc, res["summary"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
