"""The batch's data: the names of its files, the error kinds of a failed mesh, and the frozen records
that pass between the client, the Dask tasks and the manifest (Job, Settings, Outcome, Record,
BatchResult)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone

MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")
OUTPUT_FILES = ("rig.json", "weights.npz", "character.glb")  # what "done" means for a mesh folder
THUMBNAIL = "thumbnail.png"
MANIFEST = "manifest.jsonl"
REPORT = "report.html"
LOCK = ".diffrig-batch.lock"

#: error kinds of a failed mesh
BAD_FILE, NOT_HUMANOID, SOLVER_FAILURE = "bad file", "not humanoid", "solver failure"
WORKER_CRASH, TIMEOUT, OUT_OF_MEMORY, OTHER = "worker crash", "timeout", "out of memory", "other"
KINDS = (BAD_FILE, NOT_HUMANOID, SOLVER_FAILURE, WORKER_CRASH, TIMEOUT, OUT_OF_MEMORY, OTHER)
#: failures that the same file fails again the same way: a rerun carries them over without work
DETERMINISTIC = (BAD_FILE, NOT_HUMANOID)

DEFAULT_TIMEOUT_S = 600.0  # per mesh; 0 or None: no limit


class BatchError(ValueError):
    """A user mistake in the batch as a whole (missing INPUT, no meshes, bad option). One line."""



@dataclass(frozen=True)
class Job:
    """One mesh to rig. input: absolute path; name: its output folder's name under OUTDIR;
    hash: 'sha256:<hex>' of the file's bytes (None when it cannot be read); duplicate_of: the name of
    the job with the same content that is rigged instead of this one."""

    input: str
    name: str
    hash: str | None
    duplicate_of: str | None = None


@dataclass(frozen=True)
class Settings:
    """What every task needs. memory_limit: bytes for the rig process (None: the Dask worker's own
    limit); cache_dir: the JAX compilation cache (None: the worker's default); hooks: test-only faults
    as (action, name) pairs."""

    method: str = "auto"
    timeout_s: float | None = DEFAULT_TIMEOUT_S
    memory_limit: int | None = None
    cache_dir: str | None = None
    hooks: tuple = ()
    clips: tuple = ()  # absolute paths of BVH clips retargeted onto every mesh
    clip_hashes: tuple = ()  # their content hashes (part of what a rerun compares)
    fix_orientation: bool | None = None  # `pipeline.rig`'s: None auto, True force, False keep


@dataclass(frozen=True)
class Outcome:
    """What a task returns. status: 'ok' or 'failed'; timings_s: per stage (the pipeline's, plus
    'write' and 'thumbnail', and 'rig_process_start' for a task that had to start its worker's rig
    process); worker: the Dask worker's address; wall_s: the task's wall time (all of the above)."""

    status: str
    error: str | None = None
    kind: str | None = None
    timings_s: dict = field(default_factory=dict)
    worker: str | None = None
    wall_s: float = 0.0


@dataclass(frozen=True)
class Record:
    """One line of OUTDIR/manifest.jsonl. status: ok / failed / skipped; output: the folder (relative
    to OUTDIR) holding the mesh's files; reused: the result comes from an earlier run (no work);
    duplicate_of: the name of the mesh with the same content whose result this one shares. A reused
    or duplicate record carries the timings_s of the run that made the result, with wall_s 0 and no
    worker (no work was done for it)."""

    input: str
    name: str
    hash: str | None
    version: str
    method: str
    status: str
    error: str | None = None
    kind: str | None = None
    timings_s: dict = field(default_factory=dict)
    output: str | None = None
    worker: str | None = None
    wall_s: float = 0.0
    finished: str = ""
    duplicate_of: str | None = None
    reused: bool = False
    clips: tuple = ()  # content hashes of the clips added to character.glb
    fix_orientation: bool | None = None  # the fix_orientation the mesh was rigged with

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "Record":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        if "clips" in known:
            known["clips"] = tuple(known["clips"])
        return cls(**known)


@dataclass(frozen=True)
class BatchResult:
    """The records of one batch run, in the order they were written to the manifest."""

    outdir: str
    records: tuple
    wall_s: float
    manifest: str
    report: str | None

    def counts(self) -> dict:
        out = {"ok": 0, "failed": 0, "skipped": 0}
        for r in self.records:
            out[r.status] = out.get(r.status, 0) + 1
        return out

    def failures_by_kind(self) -> dict:
        out: dict = {}
        for r in self.records:
            if r.status == "failed":
                out[r.kind] = out.get(r.kind, 0) + 1
        return out

    def mean_timings(self) -> dict:
        """Mean seconds per stage over the meshes rigged in this run that have it (plus 'wall' per
        task); 'rig_process_start' is thus the mean over the tasks that started a rig process."""
        done = [r for r in self.records if r.status == "ok" and not r.reused and r.duplicate_of is None]
        stages: dict = {}
        for r in done:
            for k, v in list(r.timings_s.items()) + [("wall", r.wall_s)]:
                stages.setdefault(k, []).append(v)
        return {k: sum(v) / len(v) for k, v in stages.items()}

    @property
    def exit_code(self) -> int:
        return 1 if any(r.status == "failed" for r in self.records) else 0


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    first = text.splitlines()[0] if text else ""
    return first or type(exc).__name__
