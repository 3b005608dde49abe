"""Uploaded files: the accepted types, a safe stored name from the client's, a cheap content check,
and the animation names of a rigged .glb."""

from __future__ import annotations

import json
import os
import re
import struct
from pathlib import Path

MESH_TYPES = (".obj", ".ply", ".off", ".stl", ".glb")
CLIP_TYPES = (".bvh",)
_CHUNK = 1 << 20
_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")


def safe_stem(client_name: str, default: str = "upload") -> tuple[str, str]:
    """``(stem, extension)`` of an uploaded file's name, safe as one path component.

    Only the last component of the client's name counts (``/`` or ``\\``), every run of characters other
    than letters, digits, ``_`` and ``-`` becomes ``_``, the stem is cut to 48 characters (``default``
    when nothing is left) and the extension is lower-cased (empty unless it is ``.`` + 1-8 letters or
    digits). ``"../../x y.OBJ"`` → ``("x_y", ".obj")``.
    """
    base = re.split(r"[\\/]", client_name or "")[-1]
    stem, ext = os.path.splitext(base)
    stem = _UNSAFE.sub("_", stem).strip("_-")[:48] or default
    ext = ext.lower() if re.fullmatch(r"\.[A-Za-z0-9]{1,8}", ext) else ""
    return stem, ext


def sniff(path: Path, ext: str) -> str | None:
    """Why the file does not look like its extension's type, or None. Cheap: the size and first 64 KiB."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(1 << 16)
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if ext == ".glb":
        if len(head) < 12 or head[:4] != b"glTF":
            return "not a binary glTF file (no glTF header)"
        version, length = struct.unpack_from("<II", head, 4)
        if version != 2:
            return f"glTF version {version} is not supported (expected 2)"
        if length != size:
            return f"truncated binary glTF (its header says {length} bytes, the file has {size})"
        return None
    if ext == ".stl":
        if text[:5].lower() == b"solid" and b"\x00" not in head:
            return None
        if size >= 84 and 84 + 50 * struct.unpack_from("<I", head, 80)[0] == size:
            return None
        return "not an STL file (neither ASCII 'solid' nor a binary STL of the right size)"
    if ext == ".ply":
        return None if head[:3] == b"ply" and head[3:4] in (b"\n", b"\r") else "not a PLY file (no 'ply' header)"
    if b"\x00" in head:
        return f"not a text {ext[1:].upper()} file (binary data)"
    if ext == ".off":
        lines = (ln.strip() for ln in text.splitlines())
        first = next((ln for ln in lines if ln and not ln.startswith(b"#")), b"")
        if not first.split()[:1] or not first.split()[0].upper().endswith(b"OFF"):
            return "not an OFF file (no OFF header)"
    if ext == ".bvh" and text[:9].upper() != b"HIERARCHY":
        return "not a BVH file (it does not start with HIERARCHY)"
    return None


def glb_clip_names(path) -> list[str]:
    """The animation names of a .glb (its JSON chunk only); [] when it has none or cannot be read."""
    try:
        with open(path, "rb") as fh:
            magic, _, _, chunk_len, chunk_type = struct.unpack("<4sIIII", fh.read(20))
            if magic != b"glTF" or chunk_type != 0x4E4F534A:
                return []
            doc = json.loads(fh.read(chunk_len))
    except (OSError, ValueError, struct.error):
        return []
    return [a.get("name") or f"animation_{i}" for i, a in enumerate(doc.get("animations") or [])]


def _one_line(text: str, limit: int = 300) -> str:
    line = (str(text).strip().splitlines() or [""])[0].strip()
    return line if len(line) <= limit else line[:limit - 1] + "…"


def _megabytes(n: int) -> str:
    return f"{n / (1 << 20):.3g} MB"
