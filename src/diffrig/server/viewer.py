"""The plain viewer: `ViewerHandler` (route tables, static files, registered model files, JSON
answers), `ViewerServer` (the registry of files it may serve) and `view` (`diffrig view`)."""

from __future__ import annotations

import json
import posixpath
import shutil
import sys
import threading
import urllib.parse
import webbrowser
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from .assets import ViewerError, _content_type, check_viewer_assets


class ViewerHandler(BaseHTTPRequestHandler):
    """Static viewer files, registered model files and the JSON API.

    Routes are ``(path, method name)`` pairs, tried in order: a path ending in ``/`` matches everything
    under it, any other only itself; ``"/"`` comes last (the viewer's static files). Add endpoints by extending the
    tables in a subclass or here, e.g. ``("/api/upload/obj", "post_upload_obj")``.
    """

    server: "ViewerServer"
    server_version = "diffrig-viewer"
    protocol_version = "HTTP/1.1"
    timeout = 60  # seconds an idle keep-alive connection is held open

    GET_ROUTES: tuple[tuple[str, str], ...] = (
        ("/api/config", "get_config"),
        ("/api/models", "get_models"),
        ("/files/", "get_file"),
        ("/", "get_static"),
    )
    # The local app's upload endpoints (AppHandler) go here.
    POST_ROUTES: tuple[tuple[str, str], ...] = ()
    # A request body left unread is drained (keeping the connection usable) up to this size; a larger
    # one closes the connection instead of reading it.
    DRAIN_LIMIT = 1 << 20

    # -- dispatch -----------------------------------------------------------------------------------

    def _dispatch(self, routes) -> None:
        path = urllib.parse.urlsplit(self.path).path
        for prefix, name in routes:
            # "/files/" matches everything under it ("/" is the catch-all); "/api/models" only itself.
            if path.startswith(prefix) if prefix.endswith("/") else path == prefix:
                getattr(self, name)(path)
                return
        self.send_json({"error": f"no such endpoint: {self.command} {path}"}, HTTPStatus.NOT_FOUND)

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        self._head_only = False
        self._dispatch(self.GET_ROUTES)

    def do_HEAD(self) -> None:  # noqa: N802
        self._head_only = True
        self._dispatch(self.GET_ROUTES)

    def do_POST(self) -> None:  # noqa: N802
        self._head_only = False
        self._body_read = False
        self._dispatch(self.POST_ROUTES)
        if not self._body_read:
            self.skip_body()

    def body_length(self) -> int | None:
        """The request's Content-Length (None when missing or not a non-negative integer)."""
        text = self.headers.get("Content-Length")
        if text is None or not text.strip().isdigit():
            return None
        return int(text)

    def skip_body(self) -> None:
        """Drain a small unread request body (so keep-alive goes on), or close the connection."""
        self._body_read = True
        length = self.body_length()
        if self.headers.get("Transfer-Encoding") or length is None and self.command == "POST":
            self.close_connection = True
        elif length and length <= self.DRAIN_LIMIT:
            self.rfile.read(length)
        elif length:
            self.close_connection = True

    # -- responses ----------------------------------------------------------------------------------

    def send_bytes(self, body: bytes, content_type: str, status: HTTPStatus = HTTPStatus.OK,
                   close: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-cache")
        if close:
            self.send_header("Connection", "close")
            self.close_connection = True
        self.end_headers()
        if not getattr(self, "_head_only", False):
            self.wfile.write(body)

    def send_json(self, obj, status: HTTPStatus = HTTPStatus.OK, close: bool = False) -> None:
        self.send_bytes(json.dumps(obj).encode(), "application/json", status, close=close)

    def send_path(self, path: Path) -> None:
        try:
            size = path.stat().st_size
            f = path.open("rb")
        except OSError:
            self.send_json({"error": "not found"}, HTTPStatus.NOT_FOUND)
            return
        with f:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", _content_type(path))
            self.send_header("Content-Length", str(size))
            self.send_header("Cache-Control", "no-cache")
            self.end_headers()
            if not getattr(self, "_head_only", False):
                shutil.copyfileobj(f, self.wfile)

    # -- GET routes ---------------------------------------------------------------------------------

    def get_config(self, path: str) -> None:
        self.send_json(self.server.config())

    def get_models(self, path: str) -> None:
        self.send_json({"models": self.server.models()})

    def get_file(self, path: str) -> None:
        name = urllib.parse.unquote(path[len("/files/"):])
        target = self.server.file(name)
        if target is None:
            self.send_json({"error": f"no such file: {name}"}, HTTPStatus.NOT_FOUND)
            return
        self.send_path(target)

    def get_static(self, path: str) -> None:
        rel = posixpath.normpath(urllib.parse.unquote(path)).lstrip("/")
        root = self.server.viewer_dir
        target = (root / (rel or "index.html")).resolve()
        if target.is_dir():
            target = target / "index.html"
        if not target.is_relative_to(root.resolve()) or not target.is_file():
            self.send_json({"error": f"not found: {path}"}, HTTPStatus.NOT_FOUND)
            return
        self.send_path(target)

    def log_message(self, format, *args) -> None:  # noqa: A002 (http.server's signature)
        if self.server.verbose:
            super().log_message(format, *args)


class ViewerServer(ThreadingHTTPServer):
    """The viewer's HTTP server with a registry of the model files it may serve.

    ``ViewerServer(port=0)`` picks a free port; :meth:`start` serves from a background thread (tests,
    notebooks), :meth:`serve_forever` blocks (the command line).
    """

    daemon_threads = True

    def __init__(self, host: str = "127.0.0.1", port: int = 0, viewer_dir: Path | None = None,
                 handler=ViewerHandler, verbose: bool = False):
        self.viewer_dir = check_viewer_assets(Path(viewer_dir) if viewer_dir else None)
        self.verbose = verbose
        self._files: dict[str, Path] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        super().__init__((host, port), handler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}"

    def add_file(self, path, name: str | None = None) -> str:
        """Register a file to serve at ``/files/<name>`` (default: its file name, but ``<folder>.glb`` for
        diffrig's generic ``<folder>/character.glb``); returns that URL path."""
        path = Path(path).resolve()
        if not path.is_file():
            raise ViewerError(f"{path}: no such file")
        if name is None and path.name == "character.glb" and path.parent.name:
            name = path.parent.name + ".glb"
        name = name or path.name
        if "/" in name or name in ("", ".", ".."):
            raise ViewerError(f"bad file name {name!r}")
        with self._lock:
            self._files[name] = path
        return "/files/" + urllib.parse.quote(name)

    def file(self, name: str) -> Path | None:
        with self._lock:
            return self._files.get(name)

    def models(self) -> list[dict]:
        with self._lock:
            names = list(self._files)
        return [{"name": n, "url": "/files/" + urllib.parse.quote(n)} for n in names]

    def config(self) -> dict:
        """What the page may do here (GET /api/config): no uploads on the plain viewer."""
        return {"app": False}

    def page_url(self, *model_urls: str) -> str:
        """The viewer's URL, showing the given model URL paths."""
        query = urllib.parse.urlencode([("model", u) for u in model_urls], safe="/")
        return f"{self.url}/" + (f"?{query}" if query else "")

    def start(self) -> "ViewerServer":
        """Serve from a daemon thread; :meth:`close` stops it."""
        self._thread = threading.Thread(target=self.serve_forever, name="diffrig-viewer", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        if self._thread is not None:
            self.shutdown()
            self._thread.join(timeout=5)
            self._thread = None
        self.server_close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def view(glb_path, port: int = 0, host: str = "127.0.0.1", open_browser: bool = True) -> None:
    """Serve the viewer showing one .glb file until interrupted (Ctrl-C); prints the URL.

    Raises :class:`ViewerError` for a missing file, a file that is not .glb, or missing viewer assets,
    and ``OSError`` when the address cannot be bound.
    """
    path = Path(glb_path)
    if not path.is_file():
        raise ViewerError(f"{glb_path}: no such file")
    if path.suffix.lower() != ".glb":
        raise ViewerError(f"{glb_path}: not a .glb file")
    with ViewerServer(host=host, port=port) as server:
        url = server.page_url(server.add_file(path))
        print(f"diffrig: viewing {path} at {url} (Ctrl-C to stop)", flush=True)
        _serve_until_interrupted(server, url, open_browser)


def _serve_until_interrupted(server, url: str, open_browser: bool) -> None:
    """Open `url` in a browser (optionally, without waiting), then serve until Ctrl-C."""
    if open_browser:
        threading.Thread(target=webbrowser.open, args=(url,), daemon=True).start()
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        print("", file=sys.stderr)
