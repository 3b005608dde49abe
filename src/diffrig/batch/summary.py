"""The end of a batch: its summary (plain text, or rich tables on a terminal) and OUTDIR/report.html."""

from __future__ import annotations

import os
import sys

from .records import THUMBNAIL, BatchResult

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
    from .. import report as html_report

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
