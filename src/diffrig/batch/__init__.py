"""Batch rigging on Dask: `diffrig batch INPUT -o OUTDIR`, or `run_batch(input, outdir)`.

    >>> from diffrig.batch import run_batch
    >>> result = run_batch("meshes/", "out/", workers=2)     # a LocalCluster of 2 worker processes
    >>> result.exit_code, result.counts()                     # 0 / 1, {"ok": 3, "failed": 1, ...}

One Dask task per mesh. The batch layer has no geometry of its own: each task hands its mesh to a
long-lived *rig process* (a child of the Dask worker that imports jax and compiles the objectives once,
by rigging the bundled demo mesh, then runs `pipeline.rig` and `pipeline.write_outputs` per request),
so that a runaway mesh can be stopped (killed at the timeout or the memory limit) without losing the
worker. Outputs go to OUTDIR/<name>/ (rig.json, weights.npz, character.glb,
thumbnail.png), written into OUTDIR/.<name>.tmp-<pid>/ and renamed into place, so each folder is
complete or absent. Only the client appends to OUTDIR/manifest.jsonl, one flushed JSON line per mesh
as its task finishes; a rerun reads it to skip what is done. The client sends paths, not bytes: the
client and every worker must see INPUT and OUTDIR under the same paths.

The modules, client to rig process: `records` (file names, error kinds, the frozen records), `inputs`
(discovery, names, hashes, jobs), `manifest`, `plan` (what a rerun skips or carries over), `run`
(`run_batch`, `run_cli`), `cluster` (Dask clients, `execute`), `task` (the Dask task and its rig
process), `child` (the rig process itself), `hooks` (test-only faults), `summary` (text and report).

Imports at the top of these modules are the standard library only; dask, distributed, rich and the
pipeline (jax) are imported where they are used, so the worker processes (which import this package to
run a task) stay small and `diffrig --help` stays fast.
"""

from __future__ import annotations

# the package's names, from the modules that define them
from .. import __version__
from .child import classify
from .cluster import ALLOWED_FAILURES, DASK_CONFIG, execute, local_cluster, parse_memory, remote_client
from .hooks import HOOK_ENV, _hooks
from .inputs import assign_names, content_hash, discover, make_jobs
from .manifest import ManifestWriter, read_manifest
from .plan import Plan, make_plan
from .records import (BAD_FILE, DEFAULT_TIMEOUT_S, DETERMINISTIC, KINDS, LOCK, MANIFEST, MESH_SUFFIXES,
                      NOT_HUMANOID, OTHER, OUT_OF_MEMORY, OUTPUT_FILES, REPORT, SOLVER_FAILURE, THUMBNAIL,
                      TIMEOUT, WORKER_CRASH, BatchError, BatchResult, Job, Outcome, Record, Settings)
from .run import run_batch, run_cli, skin_methods
from .summary import STAGE_ORDER, print_summary, summary_line, summary_text, write_html_report
from .task import POLL_S, STARTUP_TIMEOUT_S, RigProcess, Stopped, jax_cache_env, rig_task


def __getattr__(name: str):
    # METHODS is read from diffrig.skin when asked for, not at import (see `skin_methods`)
    if name == "METHODS":
        return skin_methods()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["run_batch", "BatchResult", "Record", "Job", "Settings", "Outcome", "BatchError", "discover",
           "assign_names", "content_hash", "make_jobs", "make_plan", "read_manifest", "execute",
           "local_cluster", "remote_client", "rig_task", "classify", "parse_memory", "print_summary",
           "summary_text", "KINDS", "MANIFEST", "OUTPUT_FILES", "DEFAULT_TIMEOUT_S"]
