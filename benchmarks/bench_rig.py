#!/usr/bin/env python
"""Benchmark `diffrig.rig` on every shared character (benchmarks/corpus.py) against the ground truth and
the recorded Pinocchio baseline.

    python benchmarks/bench_rig.py [--out benchmarks/results] [--meshes NAME ...] [--quick] [--no-cli]
                                   [--runs N] [--readme] [--merge]

For each character:

- outcome: "ok", "refused: MESSAGE" (`diffrig.MeshError` / `RigError`) or "crash: ..."; correct
  when a humanoid is rigged or a non-humanoid refused (`rig_accuracy.outcome_correct`); the doubts
  the rig's diagnostics list (`rig_accuracy.doubts_of`).
- warm, in-process: a fresh worker process (this script with --worker) imports diffrig, calls
  `diffrig.rig` once (JIT compilation, timed as "first call"), then times `--runs` more calls (3, or
  1 with --quick; 0 gives the outcome and accuracy only); the median of those is reported, total and
  per stage (`Rig.timings_s`). The worker runs with the library's defaults, so without the CLI's
  persistent compilation cache, and empties the per-mesh search-tree cache
  (`diffrig.mesh.surface_queries`) before each timed call.
- peak memory: read in the worker from /proc/self/status. VmHWM at the end of the first call is the
  peak of a process that imports diffrig and rigs the mesh once; then the high-water mark is reset
  (`echo 5 > /proc/self/clear_refs`) and VmHWM after the timed runs is the peak of a warmed process
  rigging the mesh again. The parent also records the worker's whole life ru_maxrss from os.wait4.
- cold CLI (not with --quick or --no-cli): wall time of `diffrig rig MESH -o TMPDIR` as a
  subprocess, with its ru_maxrss from os.wait4: first one run with an empty private compilation
  cache (a first-ever start), then `--runs` runs with the persistent cache the CLI normally uses
  (~/.cache/diffrig/jax or $DIFFRIG_JAX_CACHE, and beside it the ahead-of-time copies of the
  refinement, `jax-aot`), whose median is the "cold CLI" time; a run that added cache entries found
  the cache cold, and the tables say so.
- Pinocchio's recorded status, wall time and peak RSS (../shared/baselines/pinocchio/results.json),
  with the ratios ours / Pinocchio where it ran.
- accuracy (benchmarks/rig_accuracy.py): landmark error (% of the height) and "torso" error on the
  rule rigs (MakeHuman shapes, CesiumMan); CD-J2J (% of the largest bounding-box extent) on the
  artists' rigs; the same for Pinocchio's skeleton.out where it has one.

Then summary rows per category and overall, tuning and validation apart. Writes OUT/rig.json,
OUT/rig.md and OUT/rigs.png (benchmarks/contact_sheet.py: front and side view of every character);
--readme also replaces the text between the `<!-- bench:timings -->`, `<!-- bench:accuracy -->` and
`<!-- bench:characters -->` markers of README.md and their `<!-- /bench:... -->` ends (each only
where its markers exist).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from importlib import metadata
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import corpus  # noqa: E402
import rig_accuracy  # noqa: E402
import rig_report  # noqa: E402
from rig_report import replace_in_documents  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DATA = SHARED / "data"
MESHES_DIR = DATA / "meshes"
PINOCCHIO = SHARED / "baselines" / "pinocchio"
RESULT_MARK = "BENCH_RESULT "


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
    """This process's peak resident memory (VmHWM), MB."""
    return _status_mb("VmHWM")


def _reset_hwm() -> bool:
    """Reset this process's VmHWM to its current RSS (Linux clear_refs); False where not allowed."""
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
        out.update(status="refused: " + rig_accuracy.short_message(exc, mesh_path), first_call_s=time.perf_counter() - t,
                   peak_rss_first_mb=_vm_hwm_mb())
        return out
    except Exception as exc:  # a crash is a result too; keep the benchmark going
        out.update(status=f"crash: {type(exc).__name__}: {rig_accuracy.short_message(exc, mesh_path)}",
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
    """The environment of a worker: CPU JAX, and none of the persistent compilation cache's settings."""
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")  # as the CLI does
    for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
              "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"):
        env.pop(k, None)  # the library, unlike the CLI, does not use the persistent cache
    return env


def bench_warm(mesh: Path, runs: int) -> dict:
    """Run the worker on a mesh in a fresh process; its result with the medians of the timed runs."""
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
    """The command that runs diffrig's CLI: the virtualenv's script, one on PATH, or `python -m`."""
    exe = Path(sys.executable).parent / "diffrig"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("diffrig")
    return [found] if found else [sys.executable, "-m", "diffrig.cli"]


def _cache_dir() -> Path:
    """The CLI's persistent JAX compilation cache folder."""
    return Path(os.environ.get("DIFFRIG_JAX_CACHE") or Path.home() / ".cache" / "diffrig" / "jax")


def _aot_dir(cache: Path) -> Path:
    """Where the CLI keeps its ahead-of-time refinement copies for this compilation cache."""
    return Path(os.environ.get("DIFFRIG_AOT_CACHE") or str(cache).rstrip(os.sep) + "-aot")


def _count_files(d: Path) -> int:
    """Number of files under a folder (0 if it does not exist)."""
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
    """CPU, cores, memory, versions, git commit and modified sources, load average now."""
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

def publish(results: dict, md: str, out: Path, stem: str, title: str, tag: str, readme: bool) -> None:
    """OUT/<stem>.json and OUT/<stem>.md; with `readme`, md also replaces the <!-- bench:TAG --> section
    of README.md or docs/*.md."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(results, indent=1))
    (out / f"{stem}.md").write_text(f"# {title}\n\n{md}\n")
    print(md)
    if readme and not replace_in_documents(tag, md):
        print(f"--readme: no <!-- bench:{tag} --> markers in README.md or docs/", file=sys.stderr)



# --------------------------------------------------------------------------------------------- main

def bench_mesh(char, runs: int, cli: bool, pinocchio: dict, mesh_data) -> dict:
    """Time, judge and measure one character; its entry of rig.json. `mesh_data`: its (vertices, faces)."""
    warm = bench_warm(char.path, runs)
    status = warm.get("status", "?")
    cli_res = bench_cli(char.path, runs) if cli else None
    p = pinocchio.get(char.name, {})
    entry = {"mesh": str(char.path.relative_to(DATA)), "category": char.category, "source": char.source,
             "split": char.split, "humanoid": char.humanoid, "expected": char.expected, "status": status,
             "correct": rig_accuracy.outcome_correct(char, status),
             "doubts": rig_accuracy.doubts_of(warm.get("diagnostics")) if status == "ok" else [],
             "warm": warm, "cli": cli_res,
             "pinocchio": {"status": p.get("status"), "wall_s": p.get("wall_s"), "peak_rss_mb": p.get("peak_rss_mb")},
             "pinocchio_correct": rig_accuracy.pinocchio_correct(char, p)}
    if cli_res and cli_res.get("rc") not in (0, None) and status == "ok":
        entry["status"] = f"CLI exit {cli_res['rc']}: {cli_res.get('error')}"
        entry["correct"] = False
    if rig_accuracy.pinocchio_ran(p) and p.get("wall_s"):
        if warm.get("median_timings_s"):
            entry["ratio_warm_pinocchio"] = warm["median_timings_s"]["total"] / p["wall_s"]
        if cli_res:
            entry["ratio_cold_pinocchio"] = cli_res["median_wall_s"] / p["wall_s"]
    joints = warm.get("joints") if status == "ok" else None
    entry["accuracy"] = rig_accuracy.evaluate(char, joints, rig_accuracy.extents(*mesh_data), p)
    entry["sanity"] = sanity(warm)
    return entry


def sheet_item(char, entry: dict, mesh_data) -> tuple:
    """The contact sheet's item for one benchmarked character."""
    import contact_sheet

    w = entry.get("warm") or {}
    joints = w.get("joints") if entry["status"] == "ok" else None
    names = list(joints) if joints else None
    parents = [names.index(p) if p is not None else -1 for p in w["parents"]] if joints else None
    sub, colour = contact_sheet.subtitle(char, entry["status"], entry.get("doubts") or [], entry.get("accuracy"))
    return (char.name, mesh_data[0], mesh_data[1], list(joints.values()) if joints else None, parents, sub, names,
            colour)


def _merge(old: dict, res: dict, order: list[str]) -> dict:
    """Old results with these characters' entries replaced (in the corpus order), or res if incompatible."""
    if old.get("quick") != res["quick"] or old.get("runs") != res["runs"] or old.get("format") != res["format"]:
        print("--merge: OUT/rig.json was made with other settings or format; not merged")
        return res
    merged = {**old["meshes"], **res["meshes"]}
    old["meshes"] = {n: merged[n] for n in sorted(merged, key=lambda n: order.index(n) if n in order else 999)}
    old.setdefault("reruns", []).append({"meshes": list(res["meshes"]), "started": res["started"],
                                         "elapsed_s": res["elapsed_s"], "machine": res["machine"]})
    old["machine"]["loadavg_end"] = res["machine"]["loadavg_end"]
    return old


def main(argv=None) -> int:
    """Benchmark the chosen characters; write rig.json, rig.md, rigs.png (and README sections)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results"), help="results folder")
    ap.add_argument("--meshes", nargs="+", metavar="NAME", help="only these characters (names as in the manifest)")
    ap.add_argument("--quick", action="store_true", help="1 timed run per character, skip the CLI")
    ap.add_argument("--no-cli", action="store_true", help="skip the cold-CLI timing")
    ap.add_argument("--runs", type=int, default=None, help="timed runs per character (default 3, 1 with --quick)")
    ap.add_argument("--readme", action="store_true", help="also update README.md between its bench markers")
    ap.add_argument("--merge", action="store_true",
                    help="replace only these characters' entries in an existing OUT/rig.json (e.g. to rerun some)")
    ap.add_argument("--worker", metavar="MESH", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    runs = args.runs if args.runs is not None else (1 if args.quick else 3)

    if args.worker:
        print(RESULT_MARK + json.dumps(worker(args.worker, runs), default=_jsonable), flush=True)
        return 0

    if not MESHES_DIR.is_dir():
        print(f"bench_rig: {MESHES_DIR} not found (the shared data lives in ../shared/data)", file=sys.stderr)
        return 2
    chars = corpus.characters()
    order = [c.name for c in chars]
    if args.meshes:
        unknown = [n for n in args.meshes if n not in order]
        if unknown:
            print(f"bench_rig: unknown character {', '.join(unknown)} (known: {', '.join(order)})", file=sys.stderr)
            return 2
        chars = [c for c in chars if c.name in args.meshes]
    cli = not (args.quick or args.no_cli) and runs > 0
    pinocchio = json.loads((PINOCCHIO / "results.json").read_text()) if (PINOCCHIO / "results.json").exists() else {}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"format": "diffrig-bench-rig/2", "quick": args.quick, "no_cli": not cli, "runs": runs,
           "machine": machine_info(), "cache_dir": str(_cache_dir()),
           "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "meshes": {}}
    t0 = time.perf_counter()
    meshes = {}
    for c in chars:
        t = time.perf_counter()
        print(f"[{c.name}] ...", end=" ", flush=True)
        meshes[c.name] = rig_accuracy.read_obj(c.path)
        e = bench_mesh(c, runs, cli, pinocchio, meshes[c.name])
        res["meshes"][c.name] = e
        mt = e["warm"].get("median_timings_s", {})
        lm, cd = rig_report._lm(e, "ours"), rig_report._cd(e, "ours")
        print(f"{rig_report.short_status(e['status'], 100)} ({'correct' if e['correct'] else 'WRONG'})"
              + (f"; {len(e['doubts'])} doubt(s)" if e["doubts"] else "")
              + (f"; warm {mt['total']:.2f} s" if mt.get("total") is not None else "")
              + (f", cold CLI {e['cli']['median_wall_s']:.2f} s" if e.get("cli") else "")
              + (f", landmark error {lm:.2f} %" if lm is not None else "")
              + (f", CD-J2J {cd:.2f} %" if cd is not None else "")
              + (f", CHECKS: {'; '.join(e['sanity'])}" if e["sanity"] else "")
              + f" ({time.perf_counter() - t:.0f} s)", flush=True)
        (out / "rig.json.tmp").write_text(json.dumps(res, indent=1, default=_jsonable))  # progress so far
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    res["elapsed_s"] = time.perf_counter() - t0
    if args.merge and (out / "rig.json").exists():
        res = _merge(json.loads((out / "rig.json").read_text()), res, order)
    res["summary_rows"] = rig_report.summarise(res)
    res["summary"] = rig_report.summary_line(res)
    (out / "rig.json.tmp").write_text(json.dumps(res, indent=1, default=_jsonable))
    os.replace(out / "rig.json.tmp", out / "rig.json")
    import contact_sheet

    t = time.perf_counter()
    by_name = {c.name: c for c in corpus.characters()}
    items = [sheet_item(by_name[n], e, meshes[n] if n in meshes else rig_accuracy.read_obj(DATA / e["mesh"]))
             for n, e in res["meshes"].items() if n in by_name]
    sheet = contact_sheet.draw(items, out / "rigs.png")
    print(f"wrote {sheet} ({time.perf_counter() - t:.1f} s)")
    sections = rig_report.write_markdown(res, out / "rig.md", sheet=sheet.name)
    print(f"wrote {out / 'rig.json'} and {out / 'rig.md'} ({time.perf_counter() - t0:.0f} s)")
    if res["summary"]:
        print(res["summary"])
    if args.readme:  # a quick run times nothing, so it leaves the timings section as it is
        rig_report.update_readme(sections, res["summary"], timings=not args.quick)
    return 0


def _jsonable(x):
    """JSON for what json cannot write itself: numpy arrays and scalars as lists and numbers, else str."""
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


if __name__ == "__main__":
    sys.exit(main())
