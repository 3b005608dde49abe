"""OUTDIR/manifest.jsonl: one JSON Record a line, appended by the client only, read back by a rerun."""

from __future__ import annotations

import json
import os

from .records import Record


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
