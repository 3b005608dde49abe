"""Resume planning: which jobs a rerun skips or carries over from the manifest, and which it runs."""

from __future__ import annotations

import os
from dataclasses import dataclass

from .. import __version__
from .records import BAD_FILE, DETERMINISTIC, OUTPUT_FILES, Job, Record, Settings, _now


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
