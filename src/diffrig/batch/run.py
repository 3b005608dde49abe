"""A batch run: `run_batch` checks its inputs, plans against the manifest, runs the rest on Dask and
writes the manifest and report; `run_cli` is `diffrig batch` (wired in by cli.py)."""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import time
from dataclasses import replace

from .cluster import _cluster, execute, parse_memory
from .hooks import _hooks
from .inputs import content_hash, discover, make_jobs
from .manifest import ManifestWriter, read_manifest
from .plan import _follow, _record, make_plan
from .records import DEFAULT_TIMEOUT_S, LOCK, MANIFEST, BatchError, BatchResult, Job, Outcome, Record, Settings
from .summary import print_summary, write_html_report
from .task import jax_cache_env


def skin_methods() -> tuple:
    """The skin methods a batch takes: `diffrig.skin.METHODS` and 'auto'. Imported when called, not at
    the top, so that the Dask workers (which import this package to run tasks) do not load scipy."""
    from ..skin import METHODS

    return METHODS + ("auto",)


@contextlib.contextmanager
def _locked(outdir: str):
    """Hold OUTDIR's lock file for the batch: one batch per OUTDIR at a time."""
    import fcntl  # POSIX only: imported here so that the package imports everywhere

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
    from ..motion import BVHError, read_bvh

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
              client=None, method: str = "auto", force: bool = False,
              timeout_s: float | None = DEFAULT_TIMEOUT_S, memory_limit=None,
              progress: bool | None = None, on_record=None, report: bool = True,
              clips=(), fix_orientation: bool | None = None) -> BatchResult:
    """Rig every mesh of `input_path` (a folder, a text file of paths, one mesh, or a list of paths)
    on Dask and write OUTDIR/<name>/, OUTDIR/manifest.jsonl and OUTDIR/report.html.

    client: an existing distributed Client to use; else scheduler: the address of a running
    scheduler ('tcp://host:8786'); else a LocalCluster of `workers` processes (default one per core).
    method: skin weights (one of `skin_methods()`: diffrig.skin's methods or 'auto'); force: redo
    meshes that a rerun would skip; timeout_s: per mesh (None or 0: none); memory_limit: per worker
    ('2GB' or bytes; local cluster: default 'auto', i.e. the machine's memory shared by the workers;
    the rig process is held to it too); progress: a progress bar (None: when stderr is a terminal);
    on_record: called with each Record right after it is written to the manifest; clips: BVH files
    retargeted onto every mesh (one glTF animation each, `pipeline.animate`), checked before anything
    runs; fix_orientation: as `pipeline.rig`'s (None: rotate meshes that surely lie down or face
    away). Raises BatchError for user mistakes.
    """
    started = time.perf_counter()
    outdir = os.path.abspath(os.fspath(outdir))
    methods = skin_methods()
    if method not in methods:
        raise BatchError(f"unknown skin method {method!r} (choose from {', '.join(methods)})")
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
