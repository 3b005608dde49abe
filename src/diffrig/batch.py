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

Imports here are the standard library only; dask, distributed and the pipeline (jax) are imported
where they are used, so the worker processes stay small and `diffrig --help` stays fast.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone

from . import __version__

MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")
OUTPUT_FILES = ("rig.json", "weights.npz", "character.glb")  # what "done" means for a mesh folder
THUMBNAIL = "thumbnail.png"
MANIFEST = "manifest.jsonl"
REPORT = "report.html"
LOCK = ".diffrig-batch.lock"
METHODS = ("heat", "fitted", "nearest")

#: error kinds of a failed mesh
BAD_FILE, NOT_HUMANOID, SOLVER_FAILURE = "bad file", "not humanoid", "solver failure"
WORKER_CRASH, TIMEOUT, OUT_OF_MEMORY, OTHER = "worker crash", "timeout", "out of memory", "other"
KINDS = (BAD_FILE, NOT_HUMANOID, SOLVER_FAILURE, WORKER_CRASH, TIMEOUT, OUT_OF_MEMORY, OTHER)
#: failures that the same file fails again the same way: a rerun carries them over without work
DETERMINISTIC = (BAD_FILE, NOT_HUMANOID)

DEFAULT_TIMEOUT_S = 600.0  # per mesh; 0 or None: no limit
ALLOWED_FAILURES = 1  # Dask retries a task whose worker died once; the second death fails it
STARTUP_TIMEOUT_S = 180.0  # for a rig process to import jax and the pipeline
POLL_S = 0.2  # how often a waiting task checks its rig process (exit, memory)
HOOK_ENV = "DIFFRIG_BATCH_TEST_HOOK"  # test-only fault injection, see `_hooks`

#: dask settings of a local cluster (a remote scheduler keeps its own: see the README)
DASK_CONFIG = {
    "distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
    # one task per worker thread at a time, so a dying worker takes only the task it was running
    "distributed.scheduler.worker-saturation": 1.0,
}


class BatchError(ValueError):
    """A user mistake in the batch as a whole (missing INPUT, no meshes, bad option). One line."""


# --------------------------------------------------------------------------------------------------
# records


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

    method: str = "heat"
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


# --------------------------------------------------------------------------------------------------
# inputs: discovery, names, hashes


def _is_mesh(path: str) -> bool:
    return path.lower().endswith(MESH_SUFFIXES)


def _under(path: str, folder: str | None) -> bool:
    if folder is None:
        return False
    path, folder = os.path.abspath(path), os.path.abspath(folder)
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def _walk(folder: str, exclude: str | None) -> list[str]:
    found = []
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith(".")
                         and not _under(os.path.join(root, d), exclude))
        found += [os.path.join(root, f) for f in sorted(files) if _is_mesh(f) and not f.startswith(".")]
    return found


def _read_list(path: str) -> list[str]:
    """Paths listed one a line ('#' comments and blank lines skipped), relative to the list's folder."""
    try:
        with open(path, encoding="utf-8") as fh:
            lines = fh.read().splitlines()
    except UnicodeDecodeError:
        raise BatchError(f"{path}: not a mesh or a text file listing mesh paths") from None
    base = os.path.dirname(os.path.abspath(path))
    entries = [ln.strip() for ln in lines]
    return [os.path.join(base, os.path.expanduser(e)) for e in entries if e and not e.startswith("#")]


def discover(input_path, exclude=None) -> list[str]:
    """Absolute paths of the meshes named by INPUT: a folder (searched recursively for .obj .off .ply
    .stl .glb .gltf, skipping hidden entries and anything under `exclude`, e.g. OUTDIR), a text file
    listing one path a line, or one mesh file. Raises BatchError for a missing or empty INPUT."""
    path = os.fspath(input_path)
    if os.path.isdir(path):
        found = _walk(path, exclude)
    elif os.path.isfile(path):
        found = [path] if _is_mesh(path) else _read_list(path)
    else:
        raise BatchError(f"{path}: no such file or folder")
    if not found:
        raise BatchError(f"{path}: no meshes found ({', '.join(MESH_SUFFIXES)})")
    unique = dict.fromkeys(os.path.abspath(p) for p in found)  # a path listed twice is one job
    return list(unique)


_RESERVED = {MANIFEST, REPORT, LOCK}


def assign_names(paths) -> dict:
    """Output folder name per path: the file's stem, or '<stem>-<8 hex of sha1(path)>' for every path
    whose stem is shared (or reserved); stable for a given path."""
    stems = {p: os.path.splitext(os.path.basename(p))[0] for p in paths}
    taken: dict = {}
    for stem in stems.values():
        taken[stem.lower()] = taken.get(stem.lower(), 0) + 1

    def name(p: str) -> str:
        stem = stems[p]
        if taken[stem.lower()] == 1 and stem not in _RESERVED and not stem.startswith("."):
            return stem
        return f"{stem.lstrip('.')}-{hashlib.sha1(p.encode()).hexdigest()[:8]}"

    return {p: name(p) for p in paths}


def content_hash(path) -> str | None:
    """'sha256:<hex>' of the file's bytes, or None when it cannot be read."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return None
    return "sha256:" + h.hexdigest()


def make_jobs(paths) -> list[Job]:
    """A Job per path, in order; a path whose content equals an earlier one's becomes its duplicate."""
    names = assign_names(paths)
    first_of: dict = {}
    jobs = []
    for p in paths:
        digest = content_hash(p)
        primary = first_of.setdefault(digest, names[p]) if digest else names[p]
        jobs.append(Job(input=p, name=names[p], hash=digest,
                        duplicate_of=primary if primary != names[p] else None))
    return jobs


# --------------------------------------------------------------------------------------------------
# manifest


def read_manifest(path) -> dict:
    """The latest Record per output name in a manifest (lines that do not parse are ignored, e.g. a
    line cut short by a crash)."""
    latest: dict = {}
    if not os.path.isfile(path):
        return latest
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            try:
                rec = Record.from_json(json.loads(line))
            except (ValueError, TypeError):
                continue
            latest[rec.name] = rec
    return latest


class ManifestWriter:
    """Appends records to OUTDIR/manifest.jsonl, one JSON object a line, flushed and synced each."""

    def __init__(self, path: str):
        self.path = path
        needs_newline = os.path.isfile(path) and os.path.getsize(path) > 0 and _last_byte(path) != b"\n"
        self._fh = open(path, "a", encoding="utf-8")
        if needs_newline:  # a line cut short by a crash stays on its own (unparsable) line
            self._fh.write("\n")

    def write(self, record: Record) -> None:
        self._fh.write(json.dumps(record.to_json(), separators=(",", ":")) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


def _last_byte(path: str) -> bytes:
    with open(path, "rb") as fh:
        fh.seek(-1, os.SEEK_END)
        return fh.read(1)


# --------------------------------------------------------------------------------------------------
# planning: what to skip, what to carry over, what to run


@dataclass(frozen=True)
class Plan:
    """decided: records that need no task (skipped, carried-over failures, unreadable files,
    duplicates of decided meshes); run: jobs to submit; followers: primary name → its duplicates."""

    decided: tuple
    run: tuple
    followers: dict


def _outputs_exist(outdir: str, output: str | None) -> bool:
    return bool(output) and all(os.path.isfile(os.path.join(outdir, output, f)) for f in OUTPUT_FILES)


def _same_input(prev: Record | None, job: Job, settings: Settings) -> bool:
    return (prev is not None and prev.hash == job.hash and prev.version == __version__
            and prev.method == settings.method and tuple(prev.clips) == tuple(settings.clip_hashes)
            and prev.fix_orientation == settings.fix_orientation)


def _record(job: Job, settings: Settings, status: str, **fields) -> Record:
    return Record(input=job.input, name=job.name, hash=job.hash, version=__version__,
                  method=settings.method, status=status, finished=_now(), clips=settings.clip_hashes,
                  fix_orientation=settings.fix_orientation, **fields)


def _reuse(prev: Record, job: Job, settings: Settings, outdir: str) -> Record | None:
    """The record a rerun writes for `job` without doing work, or None if it must be rigged."""
    if not _same_input(prev, job, settings):
        return None
    if prev.status in ("ok", "skipped") and _outputs_exist(outdir, prev.output):
        return _record(job, settings, "skipped", output=prev.output, duplicate_of=prev.duplicate_of,
                       timings_s=prev.timings_s, reused=True)
    if prev.status == "failed" and prev.kind in DETERMINISTIC:
        return _record(job, settings, "failed", error=prev.error, kind=prev.kind,
                       duplicate_of=prev.duplicate_of, reused=True)
    return None


def _follow(primary: Record, job: Job, settings: Settings) -> Record:
    """The record of a duplicate, from its primary's: the same status, error and output folder."""
    status = "failed" if primary.status == "failed" else "ok"
    return _record(job, settings, status, error=primary.error, kind=primary.kind, output=primary.output,
                   timings_s=primary.timings_s, duplicate_of=primary.name, reused=primary.reused)


def make_plan(jobs, outdir: str, settings: Settings, force: bool = False,
              previous: dict | None = None) -> Plan:
    """Split jobs into decided records and jobs to run. previous: read_manifest's latest records."""
    previous = {} if (force or previous is None) else previous
    decided, run, followers, by_name = [], [], {}, {}
    for job in jobs:
        if job.hash is None:
            problem = "cannot read the file" if os.path.exists(job.input) else "no such file"
            rec = _record(job, settings, "failed", error=f"{job.input}: {problem}", kind=BAD_FILE)
        elif job.duplicate_of is not None:
            rec = _reuse(previous.get(job.name), job, settings, outdir)
            if rec is None and job.duplicate_of in by_name:
                rec = _follow(by_name[job.duplicate_of], job, settings)
            if rec is None:
                followers.setdefault(job.duplicate_of, []).append(job)
                continue
        else:
            rec = _reuse(previous.get(job.name), job, settings, outdir)
            if rec is None:
                run.append(job)
                continue
        by_name[job.name] = rec
        decided.append(rec)
    return Plan(decided=tuple(decided), run=tuple(run),
                followers={k: tuple(v) for k, v in followers.items()})


# --------------------------------------------------------------------------------------------------
# the rig process (a child of the Dask worker; one request a line on stdin, one answer a line)


def _hooks() -> tuple:
    """Test-only faults from $DIFFRIG_BATCH_TEST_HOOK: 'ACTION:NAME[,ACTION:NAME...]' with ACTION
    'crash' (the Dask worker process exits: os._exit(1)), 'die' (the rig process exits) or 'hang'
    (the rig process spins forever); NAME is a mesh's output name."""
    spec = os.environ.get(HOOK_ENV, "")
    pairs = [item.split(":", 1) for item in spec.split(",") if ":" in item]
    return tuple((a.strip(), n.strip()) for a, n in pairs)


def _hooked(settings_hooks, action: str, name: str) -> bool:
    return (action, name) in tuple(tuple(h) for h in settings_hooks)


def jax_cache_env(cache_dir: str | None) -> dict:
    """Environment that makes JAX use the persistent compilation cache in `cache_dir` (default:
    $DIFFRIG_JAX_CACHE, $JAX_COMPILATION_CACHE_DIR or ~/.cache/diffrig/jax), caching every
    compilation. Set in each rig process before it imports jax."""
    cache = (cache_dir or os.environ.get("DIFFRIG_JAX_CACHE") or os.environ.get("JAX_COMPILATION_CACHE_DIR")
             or os.path.join(os.path.expanduser("~"), ".cache", "diffrig", "jax"))
    return {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1"}


def classify(exc: BaseException, stage: str | None) -> str:
    """Error kind of an exception raised while rigging, given the stage that was running."""
    from .mesh import MeshError
    from .pipeline import RigError

    if isinstance(exc, MeshError):
        return BAD_FILE
    if isinstance(exc, RigError):
        return NOT_HUMANOID
    if isinstance(exc, MemoryError):
        return OUT_OF_MEMORY
    if stage in ("refine", "skin"):
        return SOLVER_FAILURE
    if stage == "load":
        return BAD_FILE
    return OTHER


def _publish(tmp: str, final: str) -> None:
    """Move the finished folder `tmp` to `final`, replacing an older `final` (moved aside first, removed
    after), so that `final` is at every moment absent or complete."""
    try:
        os.rename(tmp, final)  # succeeds when `final` is absent
        return
    except OSError:
        if not os.path.isdir(final):
            raise
    old = os.path.join(os.path.dirname(final), f".{os.path.basename(final)}.old-{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)
    os.rename(final, old)
    try:
        os.rename(tmp, final)
    finally:
        shutil.rmtree(old, ignore_errors=True)


def _rig_one(request: dict) -> dict:
    """Rig one mesh and publish its folder. Never raises for a bad mesh: returns the failure."""
    import numpy as np

    from . import pipeline

    name, outdir = request["name"], request["outdir"]
    if _hooked(request.get("hooks", ()), "die", name):
        os._exit(3)
    if _hooked(request.get("hooks", ()), "hang", name):
        while True:  # runaway work, for the timeout test
            pass
    stage = [None]
    tmp = os.path.join(outdir, f".{name}.tmp-{os.getpid()}")
    try:
        r = pipeline.rig(request["input"], skin=request["method"],
                         fix_orientation=request.get("fix_orientation"),
                         progress=lambda s: stage.__setitem__(0, s))
        if not np.all(np.isfinite(r.positions)):
            stage[0] = "refine"
            raise FloatingPointError("the solved joint positions are not finite")
        timings = dict(r.timings_s)
        stage[0] = "write"
        shutil.rmtree(tmp, ignore_errors=True)
        t = time.perf_counter()
        pipeline.write_outputs(r, tmp)
        timings["write"] = time.perf_counter() - t
        if request.get("clips"):
            stage[0] = "animate"
            t = time.perf_counter()
            pipeline.animate(tmp, request["clips"])
            timings["animate"] = time.perf_counter() - t
        t = time.perf_counter()
        _write_thumbnail(r, os.path.join(tmp, THUMBNAIL))
        timings["thumbnail"] = time.perf_counter() - t
        _publish(tmp, os.path.join(outdir, name))
        return {"status": "ok", "timings_s": {k: round(v, 4) for k, v in timings.items()}}
    except Exception as exc:  # noqa: BLE001 - every failure of one mesh is recorded, not raised
        return {"status": "failed", "error": _one_line(exc), "kind": classify(exc, stage[0])}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _write_thumbnail(r, path: str) -> None:
    """thumbnail.png of a Rig; best effort: the rig's own outputs do not depend on it."""
    from . import report

    try:
        png = report.thumbnail_png(r.mesh.vertices, r.mesh.faces, r.normalised, r.skeleton.parents,
                                   r.skeleton.names)
    except (ValueError, IndexError, MemoryError):
        return
    with open(path, "wb") as fh:
        fh.write(png)


def _watch_parent(parent: int) -> None:
    """Exit when the Dask worker that started this process is gone (its worker was killed)."""
    def loop():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=loop, daemon=True, name="diffrig-watch-parent").start()


def _child_main() -> None:
    """Entry point of a rig process: import the pipeline, say ready, answer requests until EOF."""
    answers = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # stray prints from libraries go to stderr, not into the answers
    _watch_parent(os.getppid())
    _warm_up()
    answers.write(json.dumps({"ready": os.getpid()}) + "\n")
    for line in sys.stdin:
        if line.strip():
            answers.write(json.dumps(_rig_one(json.loads(line))) + "\n")


def _warm_up() -> None:
    """Import the pipeline and compile its JAX objectives (or load them from the persistent cache) by
    rigging the bundled demo mesh once, so that no mesh's timeout or timings pay for it."""
    from . import pipeline

    demo = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "default.obj")
    with contextlib.suppress(Exception):
        pipeline.rig(demo, skin=None)


class Stopped(Exception):
    """The rig process was stopped or died; kind and message say why."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class RigProcess:
    """A child process that rigs meshes one request at a time, stoppable from its Dask task."""

    def __init__(self, cache_dir: str | None):
        env = {**os.environ, **jax_cache_env(cache_dir)}
        self._log = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from diffrig.batch import _child_main; _child_main()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, env=env)
        self._buffer = b""
        self._answer(STARTUP_TIMEOUT_S, None,
                     f"the rig process did not start within {STARTUP_TIMEOUT_S:g} s (killed)")

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def request(self, request: dict, timeout_s: float | None, memory_limit: int | None) -> dict:
        """Send one mesh, wait for its answer (timeout_s counts from the request; the JAX compilation
        happened at the process's start). Raises Stopped (and kills the process) on timeout, memory
        over the limit, or the process dying."""
        try:
            self.proc.stdin.write((json.dumps(request) + "\n").encode())
            self.proc.stdin.flush()
        except OSError:
            raise self._died() from None
        return self._answer(timeout_s, memory_limit, f"stopped after {timeout_s:g} s (timeout; rig "
                                                     f"process {self.proc.pid} killed)")

    def _answer(self, timeout_s, memory_limit, timeout_message: str) -> dict:
        deadline = None if not timeout_s else time.monotonic() + timeout_s
        fd = self.proc.stdout.fileno()
        while b"\n" not in self._buffer:
            wait = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
            if wait <= 0:
                self.kill()
                raise Stopped(TIMEOUT, timeout_message)
            ready, _, _ = select.select([fd], [], [], wait)
            if ready:
                chunk = os.read(fd, 1 << 16)
                if not chunk:
                    raise self._died()
                self._buffer += chunk
            self._check_memory(memory_limit)
        line, self._buffer = self._buffer.split(b"\n", 1)
        return json.loads(line)

    def _check_memory(self, limit: int | None) -> None:
        if not limit:
            return
        rss = _rss(self.proc.pid)
        if rss is not None and rss > limit:
            self.kill()
            raise Stopped(OUT_OF_MEMORY, f"rig process used {rss / 2**20:.0f} MiB, over the memory "
                                         f"limit of {limit / 2**20:.0f} MiB (killed)")

    def _died(self) -> Stopped:
        code = self.proc.wait()
        why = f"killed by signal {-code}" if code < 0 else f"exit status {code}"
        return Stopped(WORKER_CRASH, f"the rig process died ({why}){self._last_log_line()}")

    def _last_log_line(self) -> str:
        try:
            self._log.seek(0)
            lines = [ln for ln in self._log.read().decode(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return f": {lines[-1].strip()[:300]}" if lines else ""

    def kill(self) -> None:
        if self.alive:
            self.proc.kill()
        self.proc.wait()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.kill()


def _rss(pid: int) -> int | None:
    try:
        import psutil

        return psutil.Process(pid).memory_info().rss
    except Exception:  # noqa: BLE001 - no psutil, or the process just ended
        return None


_local = threading.local()  # one rig process per worker thread


def _rig_process(cache_dir: str | None) -> RigProcess:
    proc = getattr(_local, "proc", None)
    if proc is None or not proc.alive:
        proc = _local.proc = RigProcess(cache_dir)
    return proc


def _worker_info() -> tuple[str | None, int | None]:
    """(address, memory limit in bytes) of the Dask worker running this task (None outside one)."""
    try:
        from distributed import get_worker

        w = get_worker()
    except (ImportError, ValueError):
        return None, None
    limit = getattr(getattr(w, "memory_manager", None), "memory_limit", None)
    return w.address, limit


def rig_task(job: Job, outdir: str, settings: Settings) -> Outcome:
    """The Dask task: rig `job` in this worker's rig process; every failure becomes an Outcome."""
    if _hooked(settings.hooks, "crash", job.name):
        os._exit(1)
    start = time.perf_counter()
    worker, worker_limit = _worker_info()
    request = {"input": job.input, "name": job.name, "outdir": outdir, "method": settings.method,
               "hooks": [list(h) for h in settings.hooks], "clips": list(settings.clips),
               "fix_orientation": settings.fix_orientation}
    try:
        proc = _rig_process(settings.cache_dir)
        started = time.perf_counter() - start
        answer = proc.request(request, settings.timeout_s, settings.memory_limit or worker_limit)
    except Stopped as exc:
        started, answer = None, {"status": "failed", "error": str(exc), "kind": exc.kind}
    timings = dict(answer.get("timings_s", {}))
    if started is not None and started > 0.05:  # this task started the worker's rig process
        timings["rig_process_start"] = round(started, 4)
    return Outcome(status=answer["status"], error=answer.get("error"), kind=answer.get("kind"),
                   timings_s=timings, worker=worker, wall_s=round(time.perf_counter() - start, 4))


# --------------------------------------------------------------------------------------------------
# the client


@contextlib.contextmanager
def local_cluster(n_workers: int | None = None, memory_limit="auto"):
    """A Client on a LocalCluster of `n_workers` (default: one per core) single-threaded worker
    processes, with the batch's Dask settings (allowed failures, one task per worker at a time)."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    n = n_workers or _cores()
    with dask.config.set(DASK_CONFIG):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               memory_limit=memory_limit, dashboard_address=None,
                               silence_logs=logging.CRITICAL)
        try:
            client = Client(cluster)
        except BaseException:
            cluster.close()
            raise
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def _cores() -> int:
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


@contextlib.contextmanager
def remote_client(address: str, timeout_s: float = 10.0):
    """A Client on a running scheduler; BatchError when it cannot be reached or has no worker."""
    from distributed import Client

    try:
        client = Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise BatchError(f"cannot connect to the Dask scheduler at {address}: {_one_line(exc)}") from None
    try:
        try:
            client.wait_for_workers(1, timeout=timeout_s)
        except (OSError, TimeoutError) as exc:
            raise BatchError(f"no Dask worker joined the scheduler at {address} "
                             f"within {timeout_s:g} s") from exc
        yield client
    finally:
        client.close()


def _slots(client) -> int:
    """How many tasks to keep submitted: the cluster's worker threads (at least 1)."""
    try:
        return max(1, sum(client.nthreads().values()))
    except Exception:  # noqa: BLE001 - a scheduler that went away: keep one in flight
        return 1


def _outcome(future) -> Outcome:
    """The task's Outcome, or a failed one when Dask gave up on it."""
    from distributed import KilledWorker

    try:
        return future.result()
    except KilledWorker as exc:
        last = getattr(exc.last_worker, "address", None)
        return Outcome(status="failed", kind=WORKER_CRASH, worker=last,
                       error=f"the Dask worker died {exc.allowed_failures + 1} time(s) while rigging this "
                             f"mesh (last on {last})")
    except Exception as exc:  # noqa: BLE001 - anything else about this one task is recorded
        return Outcome(status="failed", kind=OTHER, error=f"{type(exc).__name__}: {_one_line(exc)}")


def execute(client, jobs, outdir: str, settings: Settings):
    """Run jobs on the cluster, keeping one task per worker thread in flight; yield (job, Outcome)
    as each finishes."""
    from distributed import as_completed

    pending = deque(jobs)
    running = as_completed()
    job_of: dict = {}
    tag = uuid.uuid4().hex[:8]

    def submit() -> None:
        job = pending.popleft()
        future = client.submit(rig_task, job, outdir, settings, key=f"diffrig-rig-{tag}-{job.name}",
                               pure=False, retries=0)
        job_of[future.key] = job
        running.add(future)

    for _ in range(min(len(pending), _slots(client))):
        submit()
    for future in running:
        job = job_of.pop(future.key)
        outcome = _outcome(future)
        future.release()
        yield job, outcome
        while pending and running.count() < _slots(client):
            submit()


@contextlib.contextmanager
def _locked(outdir: str):
    """Hold OUTDIR's lock file for the batch: one batch per OUTDIR at a time."""
    import fcntl

    fh = open(os.path.join(outdir, LOCK), "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise BatchError(f"{outdir}: another diffrig batch is writing to this folder") from None
    try:
        yield
    finally:
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()


def _clean_temporaries(outdir: str) -> None:
    """Remove half-written folders left by killed rig processes (all tasks are over)."""
    for entry in os.listdir(outdir):
        if entry.startswith(".") and (".tmp-" in entry or ".old-" in entry):
            shutil.rmtree(os.path.join(outdir, entry), ignore_errors=True)


class _Progress:
    """A rich progress bar on stderr when it is a terminal (or when asked); silent otherwise."""

    def __init__(self, total: int, enabled: bool | None):
        enabled = sys.stderr.isatty() if enabled is None else enabled
        self._bar = None
        if enabled and total:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)

            self._bar = Progress(TextColumn("diffrig batch"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[last]}"), TimeElapsedColumn(),
                                 TimeRemainingColumn(), console=Console(stderr=True), transient=True)
            self._task = self._bar.add_task("rig", total=total, last="")
            self._bar.start()

    def advance(self, record: Record) -> None:
        if self._bar is not None:
            self._bar.update(self._task, advance=1, last=f"{record.name}: {record.status}")

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def _from_outcome(job: Job, settings: Settings, outcome: Outcome) -> Record:
    ok = outcome.status == "ok"
    return _record(job, settings, outcome.status, error=outcome.error, kind=outcome.kind,
                   timings_s=outcome.timings_s, output=job.name if ok else None,
                   worker=outcome.worker, wall_s=outcome.wall_s)


def _inputs(input_path, outdir: str) -> list[str]:
    if isinstance(input_path, (str, os.PathLike)):
        return discover(input_path, exclude=outdir)
    paths = [os.path.abspath(os.fspath(p)) for p in input_path]
    if not paths:
        raise BatchError("no meshes given")
    return list(dict.fromkeys(paths))


def _check_outdir(outdir: str) -> None:
    if os.path.exists(outdir) and not os.path.isdir(outdir):
        raise BatchError(f"{outdir}: output exists and is not a folder")
    try:
        os.makedirs(outdir, exist_ok=True)
    except OSError as exc:
        raise BatchError(f"{outdir}: cannot create the output folder ({exc.strerror or exc})") from None


def _check_clips(clips) -> tuple[tuple, tuple]:
    """Absolute paths and content hashes of the clips; a missing or malformed clip is a BatchError."""
    from .motion import BVHError, read_bvh

    paths, hashes = [], []
    for c in clips or ():
        path = os.path.abspath(os.fspath(c))
        if not os.path.isfile(path):
            raise BatchError(f"{c}: no such file")
        try:
            read_bvh(path)
        except BVHError as exc:
            raise BatchError(str(exc).splitlines()[0]) from None
        paths.append(path)
        hashes.append(content_hash(path))
    return tuple(paths), tuple(hashes)


def run_batch(input_path, outdir, *, workers: int | None = None, scheduler: str | None = None,
              client=None, method: str = "heat", force: bool = False,
              timeout_s: float | None = DEFAULT_TIMEOUT_S, memory_limit=None,
              progress: bool | None = None, on_record=None, report: bool = True,
              clips=(), fix_orientation: bool | None = None) -> BatchResult:
    """Rig every mesh of `input_path` (a folder, a text file of paths, one mesh, or a list of paths)
    on Dask and write OUTDIR/<name>/, OUTDIR/manifest.jsonl and OUTDIR/report.html.

    client: an existing distributed Client to use; else scheduler: the address of a running
    scheduler ('tcp://host:8786'); else a LocalCluster of `workers` processes (default one per core).
    method: skin weights (heat, fitted, nearest); force: redo meshes that a rerun would skip;
    timeout_s: per mesh (None or 0: none); memory_limit: per worker ('2GB' or bytes; local cluster:
    default 'auto', i.e. the machine's memory shared by the workers; the rig process is held to it
    too); progress: a progress bar (None: when stderr is a terminal); on_record: called with each
    Record right after it is written to the manifest; clips: BVH files retargeted onto every mesh
    (one glTF animation each, `pipeline.animate`), checked before anything runs; fix_orientation:
    as `pipeline.rig`'s (None: rotate meshes that surely lie down or face away). Raises BatchError
    for user mistakes.
    """
    started = time.perf_counter()
    outdir = os.path.abspath(os.fspath(outdir))
    if method not in METHODS:
        raise BatchError(f"unknown skin method {method!r} (choose from {', '.join(METHODS)})")
    limit = parse_memory(memory_limit)
    paths = _inputs(input_path, outdir)
    _check_outdir(outdir)
    clip_paths, clip_hashes = _check_clips(clips)
    settings = Settings(method=method, timeout_s=timeout_s or None, memory_limit=limit,
                        cache_dir=_cache_dir(local=client is None and scheduler is None),
                        hooks=_hooks(), clips=clip_paths, clip_hashes=clip_hashes,
                        fix_orientation=fix_orientation)
    manifest_path = os.path.join(outdir, MANIFEST)
    records: list = []
    with _locked(outdir):
        plan = make_plan(make_jobs(paths), outdir, settings, force, read_manifest(manifest_path))
        writer = ManifestWriter(manifest_path)
        bar = _Progress(len(plan.decided) + len(plan.run) + sum(map(len, plan.followers.values())),
                        progress)

        def emit(record: Record) -> None:
            writer.write(record)
            records.append(record)
            bar.advance(record)
            if on_record is not None:
                on_record(record)

        try:
            for rec in plan.decided:
                emit(rec)
            if plan.run:
                with _cluster(client, scheduler, workers, memory_limit) as c:
                    for job, outcome in execute(c, plan.run, outdir, settings):
                        rec = _from_outcome(job, settings, outcome)
                        emit(rec)
                        for dup in plan.followers.get(job.name, ()):
                            emit(_follow(rec, dup, settings))
        finally:
            bar.close()
            writer.close()
            _clean_temporaries(outdir)
        result = BatchResult(outdir=outdir, records=tuple(records),
                             wall_s=time.perf_counter() - started, manifest=manifest_path, report=None)
        if report:
            result = replace(result, report=write_html_report(result))
    return result


def _cache_dir(local: bool) -> str | None:
    """The JAX cache every worker uses: the client's $DIFFRIG_JAX_CACHE or $JAX_COMPILATION_CACHE_DIR;
    on a local cluster also the default; on a remote one, without either, each worker's default."""
    explicit = os.environ.get("DIFFRIG_JAX_CACHE") or os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if explicit or not local:
        return explicit or None
    return jax_cache_env(None)["JAX_COMPILATION_CACHE_DIR"]


@contextlib.contextmanager
def _cluster(client, scheduler, workers, memory_limit):
    if client is not None:
        yield client
    elif scheduler:
        with remote_client(scheduler) as c:
            yield c
    else:
        with local_cluster(workers, memory_limit if memory_limit is not None else "auto") as c:
            yield c


def parse_memory(value) -> int | None:
    """Bytes of a memory limit given as '2GB', '512 MiB', a number of bytes, or None / 'auto'."""
    if value is None or value == "auto":
        return None
    if isinstance(value, (int, float)):
        return int(value)
    from dask.utils import parse_bytes

    try:
        n = parse_bytes(str(value))
    except (ValueError, TypeError):
        raise BatchError(f"bad memory limit {value!r} (e.g. 2GB, 512MiB)") from None
    if n <= 0:
        raise BatchError(f"bad memory limit {value!r} (must be positive)")
    return n


# --------------------------------------------------------------------------------------------------
# summary and report


STAGE_ORDER = ("load", "discretize", "embed", "refine", "skin", "total", "write", "thumbnail",
               "rig_process_start", "wall")


def _ordered(timings: dict) -> list:
    return sorted(timings.items(), key=lambda kv: (STAGE_ORDER.index(kv[0])
                                                   if kv[0] in STAGE_ORDER else len(STAGE_ORDER), kv[0]))


def summary_line(result: BatchResult) -> str:
    c = result.counts()
    text = (f"{len(result.records)} meshes: {c['ok']} ok, {c['failed']} failed, {c['skipped']} skipped "
            f"in {result.wall_s:.1f} s")
    kinds = result.failures_by_kind()
    if kinds:
        text += " (failed: " + ", ".join(f"{n} {k}" for k, n in sorted(kinds.items())) + ")"
    return text


def summary_text(result: BatchResult) -> str:
    """The end-of-batch summary as plain text: counts, failures by kind and error, mean stage times."""
    lines = [summary_line(result)]
    means = result.mean_timings()
    if means:
        lines.append("mean s per mesh rigged: " + ", ".join(f"{k} {v:.2f}" for k, v in _ordered(means)))
    for r in result.records:
        if r.status == "failed":
            lines.append(f"  failed {r.name} [{r.kind}]: {r.error}")
    lines.append(f"manifest: {result.manifest}" + (f", report: {result.report}" if result.report else ""))
    return "\n".join(lines)


def print_summary(result: BatchResult, file=None) -> None:
    """Print the summary: rich tables on a terminal, plain text otherwise."""
    file = sys.stdout if file is None else file
    if not file.isatty():
        print(summary_text(result), file=file)
        return
    from rich.console import Console
    from rich.table import Table

    console = Console(file=file)
    counts = Table(title="diffrig batch", show_header=True)
    for col in ("meshes", "ok", "failed", "skipped", "wall s"):
        counts.add_column(col, justify="right")
    c = result.counts()
    counts.add_row(str(len(result.records)), str(c["ok"]), str(c["failed"]), str(c["skipped"]),
                   f"{result.wall_s:.1f}")
    console.print(counts)
    means = result.mean_timings()
    if means:
        stages = Table(title="mean seconds per mesh rigged")
        for k, _ in _ordered(means):
            stages.add_column(k, justify="right")
        stages.add_row(*(f"{v:.2f}" for _, v in _ordered(means)))
        console.print(stages)
    failed = [r for r in result.records if r.status == "failed"]
    if failed:
        table = Table(title="failures by kind: " + ", ".join(
            f"{k} {n}" for k, n in sorted(result.failures_by_kind().items())))
        for col in ("mesh", "kind", "error"):
            table.add_column(col)
        for r in failed:
            table.add_row(r.name, r.kind or "", r.error or "")
        console.print(table)
    console.print(f"manifest: {result.manifest}" + (f", report: {result.report}" if result.report else ""))


def write_html_report(result: BatchResult) -> str:
    """OUTDIR/report.html with a row per mesh of this run (reused results show their own run's
    timings) and its thumbnail."""
    from . import report as html_report

    rows = []
    for r in result.records:
        thumb = os.path.join(r.output, THUMBNAIL) if r.output else None
        if thumb and not os.path.isfile(os.path.join(result.outdir, thumb)):
            thumb = None
        notes = ([f"duplicate of {r.duplicate_of}"] if r.duplicate_of else []) + (
            ["from an earlier run"] if r.reused else [])
        rows.append(html_report.ReportRow(
            name=r.name, input=r.input, status=r.status, kind=r.kind, error=r.error,
            timings_s=r.timings_s, wall_s=r.wall_s or None, worker=r.worker, thumbnail=thumb,
            note=" · ".join(notes)))
    return html_report.write_report(result.outdir, rows, summary=summary_line(result))


# --------------------------------------------------------------------------------------------------
# command line (wired into `diffrig batch` by cli.py)


def run_cli(args) -> int:
    """`diffrig batch`: run the batch, print the summary; 0 if nothing failed, 1 otherwise. User
    mistakes raise BatchError (cli.py prints one line and exits 2)."""
    if args.workers is not None and args.workers < 1:
        raise BatchError(f"--workers must be at least 1 (got {args.workers})")
    if args.timeout is not None and args.timeout < 0:
        raise BatchError(f"--timeout must be positive or 0 for none (got {args.timeout:g})")
    if args.scheduler and args.workers is not None:
        raise BatchError("--workers starts a local cluster; with --scheduler start the workers yourself")
    timeout = DEFAULT_TIMEOUT_S if args.timeout is None else args.timeout
    try:
        result = run_batch(args.input, args.out, workers=args.workers, scheduler=args.scheduler,
                           method=args.method, force=args.force, timeout_s=timeout,
                           memory_limit=args.memory_limit, fix_orientation=args.fix_orientation,
                           clips=[c for group in (args.clip or []) for c in group])
    except KeyboardInterrupt:
        print("diffrig: interrupted; the meshes finished so far are in the manifest, rerun to resume",
              file=sys.stderr)
        return 130
    print_summary(result)
    return result.exit_code


__all__ = ["run_batch", "BatchResult", "Record", "Job", "Settings", "Outcome", "BatchError", "discover",
           "assign_names", "content_hash", "make_jobs", "make_plan", "read_manifest", "execute",
           "local_cluster", "remote_client", "rig_task", "classify", "parse_memory", "print_summary",
           "summary_text", "KINDS", "MANIFEST", "OUTPUT_FILES", "DEFAULT_TIMEOUT_S"]
