"""What a batch rigs: the meshes named by INPUT, their output folder names and content hashes, and
the Job per mesh (a file whose bytes equal an earlier one's becomes its duplicate)."""

from __future__ import annotations

import hashlib
import os

from .records import LOCK, MANIFEST, MESH_SUFFIXES, REPORT, BatchError, Job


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
