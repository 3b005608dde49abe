"""Throughput of `diffrig batch` (meshes per minute) with 1 and 2 local workers, and its overhead per mesh
against a plain rig: `pipeline.rig` + `write_outputs` in a warm process, and a cold `diffrig rig` CLI.

    python benchmarks/bench_batch.py                      # 50 tasks, 1 and 2 workers
    python benchmarks/bench_batch.py --tasks 12           # a reduced run

The tasks are the dev-set meshes (../shared/data/meshes/lowpoly/*.obj and makehuman/*/*.obj) repeated to
--tasks, each copy with its own comment line appended (same geometry, different bytes) so that the
batch does not deduplicate them. Every batch run starts its own LocalCluster with a fresh OUTDIR (no
resume). The persistent JAX compilation cache is the user's default one, as for a normal user.
Writes benchmarks/results/batch.json and batch.md.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MESHES = os.path.join(ROOT, "..", "shared", "data", "meshes")
RESULTS = os.path.join(ROOT, "benchmarks", "results")


def dev_set() -> list[str]:
    found = sorted(glob.glob(os.path.join(MESHES, "lowpoly", "*.obj")))
    found += sorted(glob.glob(os.path.join(MESHES, "makehuman", "*", "*.obj")))
    if not found:
        sys.exit(f"bench_batch: no dev-set meshes under {os.path.abspath(MESHES)}")
    return [os.path.abspath(p) for p in found]


def make_tasks(folder: str, meshes: list[str], n: int) -> list[str]:
    """n mesh files in `folder`: the dev set repeated, each copy with a distinct trailing comment."""
    paths = []
    for i in range(n):
        src = meshes[i % len(meshes)]
        stem = os.path.splitext(os.path.basename(src))[0]
        dst = os.path.join(folder, f"{stem}_{i:03d}.obj")
        with open(src, "rb") as fh:
            data = fh.read()
        with open(dst, "wb") as fh:
            fh.write(data + f"\n# bench_batch copy {i}\n".encode())
        paths.append(dst)
    return paths


def run_batch_once(folder: str, outdir: str, workers: int, method: str) -> dict:
    from diffrig.batch import run_batch

    stamps: list[float] = []
    start = time.perf_counter()
    result = run_batch(folder, outdir, workers=workers, method=method, progress=False,
                       on_record=lambda r: stamps.append(time.perf_counter()))
    total = time.perf_counter() - start
    recs = result.records
    n = len(recs)
    ok = [r for r in recs if r.status == "ok"]
    steady = (n - workers) / (stamps[-1] - stamps[workers - 1]) * 60 if n > workers else None
    work = [r.timings_s.get("total", 0) + r.timings_s.get("write", 0) + r.timings_s.get("thumbnail", 0)
            + r.timings_s.get("rig_process_start", 0) for r in ok]
    starts = [r.timings_s["rig_process_start"] for r in recs if "rig_process_start" in r.timings_s]
    return {
        "workers": workers, "tasks": n, "ok": len(ok), "failed": n - len(ok),
        "total_s": round(total, 2),
        "first_result_s": round(stamps[0] - start, 2),
        "meshes_per_min": round(n / total * 60, 2),
        "steady_meshes_per_min": round(steady, 2) if steady else None,
        "mean_task_wall_s": round(statistics.mean(r.wall_s for r in ok), 3),
        "mean_rig_total_s": round(statistics.mean(r.timings_s["total"] for r in ok), 3),
        "mean_write_thumbnail_s": round(statistics.mean(
            r.timings_s.get("write", 0) + r.timings_s.get("thumbnail", 0) for r in ok), 3),
        "mean_in_task_overhead_s": round(statistics.mean(r.wall_s - w for r, w in zip(ok, work)), 3),
        "rig_process_starts": len(starts),
        "mean_rig_process_start_s": round(statistics.mean(starts), 2) if starts else None,
        "tasks_per_worker": _per_worker(ok),
    }


def _per_worker(recs) -> dict:
    out: dict = {}
    for r in recs:
        out[r.worker] = out.get(r.worker, 0) + 1
    return dict(sorted(out.items()))


def warm_in_process(paths: list[str], meshes: list[str], method: str, outdir: str) -> dict:
    """pipeline.rig + write_outputs per task in this (warmed) process."""
    from diffrig.cli import _enable_compilation_cache

    _enable_compilation_cache()
    from diffrig import pipeline

    for m in meshes:  # warm-up: compile (or load from the cache) and touch every mesh once
        pipeline.rig(m, skin=method)
    times = []
    for i, p in enumerate(paths):
        t = time.perf_counter()
        r = pipeline.rig(p, skin=method)
        pipeline.write_outputs(r, os.path.join(outdir, str(i)))
        times.append(time.perf_counter() - t)
    return {"tasks": len(paths), "mean_s": round(statistics.mean(times), 3),
            "median_s": round(statistics.median(times), 3),
            "meshes_per_min": round(len(times) / sum(times) * 60, 2)}


def cold_cli(meshes: list[str], method: str, outdir: str) -> dict:
    """One `python -m diffrig.cli rig MESH -o DIR` process per dev-set mesh (persistent cache on)."""
    times = []
    for i, m in enumerate(meshes):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "diffrig.cli", "rig", m, "-o", os.path.join(outdir, str(i)),
                        "--method", method], check=True, capture_output=True, cwd=ROOT)
        times.append(time.perf_counter() - t)
    return {"runs": len(times), "mean_s": round(statistics.mean(times), 3),
            "median_s": round(statistics.median(times), 3),
            "meshes_per_min": round(len(times) / sum(times) * 60, 2)}


def machine() -> dict:
    import dask
    import distributed

    import diffrig

    return {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "diffrig": diffrig.__version__, "dask": dask.__version__, "distributed": distributed.__version__}


def analyse(batches: list[dict], warm: dict, cli: dict) -> dict:
    by = {b["workers"]: b for b in batches}
    out: dict = {}
    if 1 in by and 2 in by:
        out["scaling_efficiency_total"] = round(by[2]["meshes_per_min"] / (2 * by[1]["meshes_per_min"]), 3)
        if by[1]["steady_meshes_per_min"] and by[2]["steady_meshes_per_min"]:
            out["scaling_efficiency_steady"] = round(
                by[2]["steady_meshes_per_min"] / (2 * by[1]["steady_meshes_per_min"]), 3)
    if 1 in by:
        one = by[1]
        per_mesh_total = one["total_s"] / one["tasks"]
        per_mesh_steady = 60 / one["steady_meshes_per_min"] if one["steady_meshes_per_min"] else None
        out["batch_1worker_s_per_mesh_total"] = round(per_mesh_total, 3)
        out["batch_1worker_s_per_mesh_steady"] = round(per_mesh_steady, 3) if per_mesh_steady else None
        out["overhead_vs_warm_s_per_mesh_total"] = round(per_mesh_total - warm["mean_s"], 3)
        if per_mesh_steady:
            out["overhead_vs_warm_s_per_mesh_steady"] = round(per_mesh_steady - warm["mean_s"], 3)
        out["cold_cli_minus_batch_1worker_steady_s"] = (round(cli["mean_s"] - per_mesh_steady, 3)
                                                        if per_mesh_steady else None)
    return out


def markdown(report: dict) -> str:
    s, a = report["settings"], report["analysis"]
    lines = [
        "# diffrig batch: throughput", "",
        f"{report['date']}; {s['tasks']} tasks (the {len(s['dev_set'])} dev-set meshes repeated, each copy "
        f"with distinct bytes), skin `{s['method']}`, workers {s['workers']}, one fresh LocalCluster and "
        f"OUTDIR per run; {report['machine']['cpus']} CPUs; load average before/after "
        f"{report['load_before']} / {report['load_after']}.", "",
        "The numbers on this 2-core VM are noisy (a few tens of %: its speed varies with other load on "
        "the host), compare them only within this file.", "",
        "| workers | tasks | failed | total s | first result s | meshes/min (total) | meshes/min (steady) "
        "| mean task wall s | mean rig s | write+thumbnail s | in-task overhead s | rig process start s |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for b in report["batches"]:
        lines.append(f"| {b['workers']} | {b['tasks']} | {b['failed']} | {b['total_s']} | {b['first_result_s']} "
                     f"| {b['meshes_per_min']} | {b['steady_meshes_per_min']} | {b['mean_task_wall_s']} "
                     f"| {b['mean_rig_total_s']} | {b['mean_write_thumbnail_s']} | {b['mean_in_task_overhead_s']} "
                     f"| {b.get('mean_rig_process_start_s')} × {b.get('rig_process_starts')} |")
    w, c = report["warm_in_process"], report["cold_cli"]
    lines += [
        "", "| comparison | s per mesh | meshes/min |", "|---|---:|---:|",
        f"| warm process: `pipeline.rig` + `write_outputs` ({w['tasks']} tasks) | {w['mean_s']} | {w['meshes_per_min']} |",
        f"| cold CLI `diffrig rig` ({c['runs']} runs, one per dev-set mesh) | {c['mean_s']} | {c['meshes_per_min']} |",
    ]
    if "batch_1worker_s_per_mesh_total" in a:
        lines.append(f"| batch, 1 worker, incl. cluster start | {a['batch_1worker_s_per_mesh_total']} | – |")
        lines.append(f"| batch, 1 worker, steady state | {a['batch_1worker_s_per_mesh_steady']} | – |")
    lines += ["", "Derived:", ""] + [f"- {k}: {v}" for k, v in a.items()]
    lines += [
        "", "Definitions: total = wall time of `run_batch` (cluster start to report written); first result = "
        "until the first manifest line (cluster start, rig process start with its warm-up rig of the demo "
        "mesh, first mesh); steady = (tasks - workers) / (time between the workers-th and the last "
        "manifest line); in-task overhead = task wall time minus rig, write, thumbnail and rig process "
        "start (the request and answer through the rig process); rig process start = mean × count (once "
        "per worker: import, JAX compilation or cache load, warm-up rig); scaling efficiency = meshes/min with 2 "
        "workers / (2 × with 1). Overhead vs warm = batch s per mesh (1 worker) - warm s per mesh; "
        "the batch also writes a thumbnail per mesh, the manifest and the report." + _thread_note(report),
        "",
        f"Command: `{s['command']}`", ""]
    return "\n".join(lines)


def _thread_note(report: dict) -> str:
    one = [b for b in report["batches"] if b["workers"] == 1]
    warm = report["warm_in_process"]["mean_s"]
    if not one or one[0]["mean_rig_total_s"] <= 1.1 * warm:
        return ""
    return (f" The rig itself is slower in the 1-worker batch ({one[0]['mean_rig_total_s']} s) than in the "
            f"warm process ({warm} s with its writes): Dask starts its workers with "
            "OMP/MKL/OPENBLAS_NUM_THREADS=1 (right for one worker per core, a cost for a single worker), "
            "and the other load on the machine varied between the runs; the two were not measured apart.")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", type=int, default=50)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--method", default="heat", choices=("heat", "fitted", "nearest"))
    p.add_argument("--out", default=RESULTS, help="folder for batch.json and batch.md")
    p.add_argument("--markdown-only", action="store_true", help="rewrite batch.md from batch.json")
    args = p.parse_args(argv)
    if args.markdown_only:
        with open(os.path.join(args.out, "batch.json")) as fh:
            report = json.load(fh)
        with open(os.path.join(args.out, "batch.md"), "w") as fh:
            fh.write(markdown(report))
        return 0
    meshes = dev_set()
    load_before = [round(x, 2) for x in os.getloadavg()]
    tmp = tempfile.mkdtemp(prefix="bench-batch-")
    try:
        folder = os.path.join(tmp, "in")
        os.makedirs(folder)
        paths = make_tasks(folder, meshes, args.tasks)
        batches = []
        for w in args.workers:
            print(f"batch: {args.tasks} tasks on {w} worker(s)...", file=sys.stderr)
            batches.append(run_batch_once(folder, os.path.join(tmp, f"out-{w}"), w, args.method))
            print(f"  {batches[-1]}", file=sys.stderr)
        print("warm in-process baseline...", file=sys.stderr)
        warm = warm_in_process(paths, meshes, args.method, os.path.join(tmp, "warm"))
        print(f"  {warm}", file=sys.stderr)
        print("cold CLI baseline...", file=sys.stderr)
        cli = cold_cli(meshes, args.method, os.path.join(tmp, "cli"))
        print(f"  {cli}", file=sys.stderr)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "settings": {"tasks": args.tasks, "workers": args.workers, "method": args.method,
                     "dev_set": [os.path.relpath(m, MESHES) for m in meshes],
                     "command": "python benchmarks/bench_batch.py " + " ".join(argv or sys.argv[1:])},
        "machine": machine(), "load_before": load_before,
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "batches": batches, "warm_in_process": warm, "cold_cli": cli,
        "analysis": analyse(batches, warm, cli),
    }
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "batch.json"), "w") as fh:
        json.dump(report, fh, indent=1)
    with open(os.path.join(args.out, "batch.md"), "w") as fh:
        fh.write(markdown(report))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
