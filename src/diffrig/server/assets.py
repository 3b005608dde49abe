"""The viewer's files on disk: where the viewer folder is, the check that it is complete, and the
content types it is served with."""

from __future__ import annotations

import mimetypes
from pathlib import Path


def _viewer_dirs() -> tuple[Path, Path]:
    """(packaged, checkout) viewer folders, read from the package when called (they are its public
    names, which a test may point elsewhere)."""
    from . import CHECKOUT_VIEWER_DIR, PACKAGED_VIEWER_DIR

    return PACKAGED_VIEWER_DIR, CHECKOUT_VIEWER_DIR


def default_viewer_dir() -> Path:
    """The packaged viewer where the install has one, else the checkout's viewer/ folder."""
    packaged, checkout = _viewer_dirs()
    return packaged if (packaged / "index.html").is_file() else checkout


_CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".mjs": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".glb": "model/gltf-binary",
    ".gltf": "model/gltf+json",
    ".bin": "application/octet-stream",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".svg": "image/svg+xml",
    ".wasm": "application/wasm",
}


class ViewerError(ValueError):
    """A user-facing problem (missing viewer assets, a file that cannot be served); one-line message."""


def check_viewer_assets(viewer_dir: Path | None = None) -> Path:
    """The viewer folder (default: :func:`default_viewer_dir`), after checking that its page and npm
    packages are there."""
    if viewer_dir is None:
        viewer_dir = default_viewer_dir()
        if not (viewer_dir / "index.html").is_file():
            packaged, checkout = _viewer_dirs()
            raise ViewerError(f"viewer not found: expected {packaged / 'index.html'} (installed from "
                              f"a wheel) or {checkout / 'index.html'} (a checkout)")
    if not (viewer_dir / "index.html").is_file():
        raise ViewerError(f"viewer not found: expected {viewer_dir / 'index.html'}")
    if not (viewer_dir / "node_modules" / "three" / "build" / "three.module.js").is_file():
        raise ViewerError(f"viewer packages missing: {viewer_dir / 'node_modules'} has no three.js "
                          "(run `make setup` or `npm ci --prefix viewer`)")
    return viewer_dir


def _content_type(path: Path) -> str:
    return _CONTENT_TYPES.get(path.suffix.lower()) or mimetypes.guess_type(path.name)[0] or "application/octet-stream"
