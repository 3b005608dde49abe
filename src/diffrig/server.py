"""Local viewer server: the three.js app in ``viewer/`` plus the .glb files it is asked to show.

    >>> from diffrig.server import view, serve
    >>> view("out/demo/character.glb")       # serves http://127.0.0.1:PORT/?model=/files/demo.glb
    >>> serve(workdir="rigs")                # the local app (`diffrig serve`), see below

Standard library only (``http.server``). It binds to 127.0.0.1 unless told otherwise and serves:

- ``GET /`` and the viewer's static files (``index.html``, ``src/*.js``, ``node_modules/...``), read
  from the viewer folder, never outside it: the copy inside the installed package (a wheel,
  ``diffrig/viewer/``, made by ``setup.py``) or else the checkout's ``viewer/`` (an editable install);
- ``GET /files/<name>``: a file registered with :meth:`ViewerServer.add_file` (nothing else on disk);
- ``GET /api/models``: JSON ``{"models": [{"name", "url"}, ...]}`` of the registered files;
- ``GET /api/config``: ``{"app": false}`` (the page shows its upload controls only where this says true).

The routes live in two tables on :class:`ViewerHandler` (``GET_ROUTES``, ``POST_ROUTES``); POST answers
404 (JSON) there.

The local app (``diffrig serve``, :func:`serve`, :class:`AppServer` / :class:`AppHandler`) adds upload
endpoints to those tables: POST a mesh to rig and skin it in a background job, POST a BVH clip to
retarget it onto rigged models; the page polls the job and loads the result::

    POST /api/upload/mesh?name=FILE.obj[&fix_orientation=1]   body: the file's bytes → 202 {"job": {...}}
    POST /api/upload/bvh?name=CLIP.bvh&model=ID|job:RIGJOB|all   body: the file's bytes → 202 {"job": {...}}
    GET  /api/jobs, /api/jobs/<id>       {"id", "kind", "file", "status": queued|running|done|error,
                                          "stage", "step", "steps", "error", "models", "clips",
                                          "targets", ...}
    GET  /api/models                     + {"id", "clips", "version"} for the rigged models
    GET  /api/config                     {"app": true, "max_upload_bytes", "mesh_types", "clip_types"}
    GET  /models/<id>/character.glb      (also rig.json, weights.npz) from WORKDIR/models/<id>/

A clip may be sent before its model exists: ``model=job:RIGJOB`` names the model that a queued or
running rig job will make (``all`` takes those in too). Jobs run one at a time in order, so the clip
job runs once that model is ready; a clip job says which models it is for in ``targets``
(``[{"id", "name", "after"}]``, ``after`` being the rig job still to finish, or null).

Uploads are bounded (a ``Content-Length`` over the limit is answered 413 and none of the body is
stored; no length: 411), streamed in 1 MiB pieces to a temporary file inside WORKDIR/uploads/, checked by extension and by content, and stored under a
server-chosen folder (``uploads/<job id>/<sanitised stem><ext>``): the client's name never becomes a
path. Bad files get a 4xx answer or a failed job with a one-line ``error``; nothing a client sends
stops the server.
"""

from __future__ import annotations

import ipaddress
import json
import mimetypes
import os
import posixpath
import queue
import re
import secrets
import shutil
import sys
import tempfile
import threading
import time
import urllib.parse
import webbrowser
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

# The viewer a wheel carries (setup.py copies it in), and the checkout's, used by an editable install.
PACKAGED_VIEWER_DIR = Path(__file__).resolve().parent / "viewer"
CHECKOUT_VIEWER_DIR = Path(__file__).resolve().parents[2] / "viewer"


def default_viewer_dir() -> Path:
    """The packaged viewer where the install has one, else the checkout's viewer/ folder."""
    return PACKAGED_VIEWER_DIR if (PACKAGED_VIEWER_DIR / "index.html").is_file() else CHECKOUT_VIEWER_DIR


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
            raise ViewerError(f"viewer not found: expected {PACKAGED_VIEWER_DIR / 'index.html'} (installed from "
                              f"a wheel) or {CHECKOUT_VIEWER_DIR / 'index.html'} (a checkout)")
    if not (viewer_dir / "index.html").is_file():
        raise ViewerError(f"viewer not found: expected {viewer_dir / 'index.html'}")
    if not (viewer_dir / "node_modules" / "three" / "build" / "three.module.js").is_file():
        raise ViewerError(f"viewer packages missing: {viewer_dir / 'node_modules'} has no three.js "
                          "(run `make setup` or `npm ci --prefix viewer`)")
    return viewer_dir


def _content_type(path: Path) -> str:
    return _CONTENT_TYPES.get(path.suffix.lower()) or mimetypes.guess_type(path.name)[0] or "application/octet-stream"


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


# ---------------------------------------------------------------------------------------------------------
# The local app (`diffrig serve`): uploads, one background job at a time, rigged models in a work folder.

MESH_TYPES = (".obj", ".ply", ".off", ".stl", ".glb")
CLIP_TYPES = (".bvh",)
MODEL_FILES = ("character.glb", "rig.json", "weights.npz")
RIG_STEPS = ("load", "discretize", "embed", "refine", "skin", "write")  # pipeline.STAGES + writing
MAX_PENDING = 16  # queued or running jobs; more uploads are refused (503) until some finish
_CHUNK = 1 << 20
_ID = re.compile(r"[A-Za-z0-9_-]{1,80}")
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
    import struct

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
    import struct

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


class Job:
    """One background job: ``kind`` "rig" (a mesh upload) or "clip" (a BVH upload). State lives in the
    App and is read with :meth:`App.job`; ``step`` of ``steps`` and ``stage`` say how far it got. A rig
    job knows the id of the model it makes (``model_id``); a clip job the models it is for (``targets``)."""

    def __init__(self, kind: str, file: str, steps: list[str], run, model_name: str | None = None):
        self.id = secrets.token_hex(6)
        self.kind = kind
        self.file = file
        self.steps = steps
        self.run = run
        self.model_name = model_name
        self.model_id = f"{model_name}-{self.id[:6]}" if model_name else None
        self.targets: list[dict] = []
        self.status = "queued"
        self.stage = "queued"
        self.step = 0
        self.error: str | None = None
        self.models: list[dict] = []
        self.clips: list[str] = []
        self.created = time.time()
        self.started: float | None = None
        self.finished: float | None = None

    def to_json(self) -> dict:
        end = self.finished or time.time()
        return {"id": self.id, "kind": self.kind, "file": self.file, "status": self.status,
                "stage": self.stage, "step": self.step, "steps": list(self.steps), "error": self.error,
                "models": list(self.models), "clips": list(self.clips),
                "targets": [dict(t) for t in self.targets],
                "seconds": round(end - self.started, 3) if self.started else None}


class App:
    """The local app's state: the work folder, the rigged models in it, the jobs and their worker.

    WORKDIR/uploads/<job id>/<name> holds the uploaded files (server-chosen names), WORKDIR/models/<id>/
    the outputs of :func:`diffrig.pipeline.write_outputs` (rig.json, weights.npz, character.glb, plus
    meta.json with the model's display name). Models already in WORKDIR/models/ are listed at start.
    One worker thread runs the jobs in order.
    """

    def __init__(self, workdir, max_upload_bytes: int = 50 << 20):
        self.workdir = Path(workdir).resolve()
        self.models_dir = self.workdir / "models"
        self.uploads_dir = self.workdir / "uploads"
        self.models_dir.mkdir(parents=True, exist_ok=True)
        self.uploads_dir.mkdir(parents=True, exist_ok=True)
        self.max_upload_bytes = int(max_upload_bytes)
        self._lock = threading.Lock()
        self._models: dict[str, dict] = {}
        self._jobs: dict[str, Job] = {}
        self._queue: queue.Queue = queue.Queue()
        self._scan()
        self._worker = threading.Thread(target=self._work, name="diffrig-jobs", daemon=True)
        self._worker.start()

    # -- models --------------------------------------------------------------------------------------------

    def _scan(self) -> None:
        for folder in sorted(self.models_dir.iterdir()):
            if _ID.fullmatch(folder.name) and (folder / "character.glb").is_file():
                name = folder.name
                try:
                    name = str(json.loads((folder / "meta.json").read_text())["name"])
                except (OSError, ValueError, KeyError, TypeError):
                    pass
                self._models[folder.name] = {"id": folder.name, "name": name, "version": 1,
                                             "clips": glb_clip_names(folder / "character.glb")}

    def _model_json(self, m: dict) -> dict:
        return {"id": m["id"], "name": m["name"], "clips": list(m["clips"]), "version": m["version"],
                "url": f"/models/{m['id']}/character.glb?v={m['version']}"}

    def models(self) -> list[dict]:
        with self._lock:
            return [self._model_json(m) for m in self._models.values()]

    def model_dir(self, model_id: str) -> Path | None:
        """WORKDIR/models/<id> of a registered model (None for any other id)."""
        with self._lock:
            return self.models_dir / model_id if model_id in self._models else None

    def _coming(self) -> list[Job]:
        """The rig jobs still queued or running (their models are on the way); call with the lock held."""
        return [j for j in self._jobs.values()
                if j.kind == "rig" and j.model_id and j.status in ("queued", "running")]

    def resolve_models(self, which: str) -> list[str]:
        """Model ids for a clip upload's ``model`` parameter: a model id; ``job:RIGJOB``, the model that
        rig job makes (once it is done); or "all", every model rigged or being rigged. LookupError
        (its message says why) for anything else."""
        with self._lock:
            ids = list(self._models)
            coming = [j.model_id for j in self._coming()]
            rig_job = self._jobs.get(which[4:]) if which.startswith("job:") else None
            rig_state = (rig_job.status, rig_job.file, rig_job.model_id) if rig_job and rig_job.kind == "rig" else None
        if which == "all":
            if not ids and not coming:
                raise LookupError("no rigged model yet: upload a mesh first")
            return ids + coming
        if which.startswith("job:"):
            if rig_state is None:
                raise LookupError(f"no such rig job: {which[4:]!r}")
            status, file, model_id = rig_state
            if status == "error":
                raise LookupError(f"{file} could not be rigged, so there is no model for the clip")
            return [model_id]
        if which not in ids:
            raise LookupError(f"no such model: {which!r}" if which else "which model? (model=ID, job:RIGJOB or all)")
        return [which]

    # -- jobs ----------------------------------------------------------------------------------------------

    def pending(self) -> int:
        with self._lock:
            return sum(j.status in ("queued", "running") for j in self._jobs.values())

    def job(self, job_id: str) -> dict | None:
        with self._lock:
            j = self._jobs.get(job_id)
            return j.to_json() if j else None

    def jobs(self) -> list[dict]:
        with self._lock:
            return [j.to_json() for j in self._jobs.values()]

    def incoming(self):
        """A new, exclusively created temporary file in WORKDIR/uploads/ (path, open binary handle)."""
        for _ in range(100):
            path = self.uploads_dir / f".incoming-{secrets.token_hex(8)}"
            try:
                return path, path.open("xb")
            except FileExistsError:
                continue
        raise OSError("cannot create an upload file")

    def _store(self, job: Job, tmp: Path, stem: str, ext: str) -> Path:
        folder = self.uploads_dir / job.id
        folder.mkdir()
        target = folder / f"{stem}{ext}"
        os.replace(tmp, target)
        return target

    def _submit(self, job: Job) -> dict:
        with self._lock:
            self._jobs[job.id] = job
            done = [k for k, j in self._jobs.items() if j.status in ("done", "error")]
            for k in done[:max(0, len(self._jobs) - 200)]:  # keep the last 200 jobs
                del self._jobs[k]
            state = job.to_json()
        self._queue.put(job)
        return state

    def _update(self, job: Job, **fields) -> None:
        with self._lock:
            for k, v in fields.items():
                setattr(job, k, v)

    def submit_rig(self, tmp: Path, stem: str, ext: str, fix_orientation: bool = False) -> dict:
        """Queue rigging + skinning of an uploaded mesh (a temporary file from :meth:`incoming`)."""
        display = stem + ext
        job = Job("rig", display, list(RIG_STEPS), None, model_name=stem)
        upload = self._store(job, tmp, stem, ext)

        def run(job: Job) -> None:
            from .pipeline import rig, write_outputs

            def progress(stage: str) -> None:
                step = RIG_STEPS.index(stage) + 1 if stage in RIG_STEPS else job.step
                self._update(job, stage=stage, step=step)

            result = rig(str(upload), skin="heat", fix_orientation=fix_orientation, progress=progress)
            self._update(job, stage="write", step=len(RIG_STEPS))
            model_id = job.model_id
            outdir = self.models_dir / model_id
            try:
                write_outputs(result, outdir)
                (outdir / "meta.json").write_text(json.dumps({"name": stem, "source": display}))
            except BaseException:
                shutil.rmtree(outdir, ignore_errors=True)
                raise
            with self._lock:
                entry = {"id": model_id, "name": stem, "version": 1, "clips": []}
                self._models[model_id] = entry
                job.models = [self._model_json(entry)]

        job.run = lambda j: self._guarded(j, run, upload, display)
        return self._submit(job)

    def submit_clip(self, tmp: Path, stem: str, ext: str, model_ids: list[str], in_place: bool = False) -> dict:
        """Queue retargeting of an uploaded BVH clip onto the given models (adds one animation each):
        rigged ones, or ones that a queued or running rig job makes (the jobs run in order, so that
        rig job is over when this one starts)."""
        display = stem + ext
        with self._lock:
            # a model not rigged yet is named by its rig job (which may also have failed meanwhile)
            rig_jobs = {j.model_id: j for j in self._jobs.values() if j.kind == "rig"}
            targets = []
            for m in model_ids:
                if m in self._models:
                    targets.append({"id": m, "name": self._models[m]["name"], "after": None})
                elif m in rig_jobs:
                    targets.append({"id": m, "name": rig_jobs[m].model_name, "after": rig_jobs[m].id})
        job = Job("clip", display, ["read"] + [f"retarget onto {t['name']}" for t in targets], None)
        job.targets = targets
        upload = self._store(job, tmp, stem, ext)

        def run(job: Job) -> None:
            from .motion import read_bvh
            from .pipeline import animate

            self._update(job, stage="read", step=1)
            read_bvh(upload)  # a bad clip fails here, before any model is touched
            missing = []
            for k, target in enumerate(targets):
                model_id = target["id"]
                with self._lock:
                    entry = self._models.get(model_id)
                    rig_job = self._jobs.get(target["after"]) if target["after"] else None
                if entry is None:  # its rig job failed (or the model is gone): say so, never skip silently
                    missing.append(f"{rig_job.file} could not be rigged" if rig_job and rig_job.status == "error"
                                   else f"model {target['name']} is gone")
                    continue
                self._update(job, stage=f"retarget onto {entry['name']}", step=k + 2)
                try:
                    report = animate(self.models_dir / model_id, [str(upload)], in_place=in_place)
                except ValueError as exc:
                    raise ValueError(f"{display} onto {entry['name']}: "
                                     f"{self._clean(str(exc), upload, display)}") from None
                clips = glb_clip_names(self.models_dir / model_id / "character.glb")
                with self._lock:
                    entry["clips"] = clips
                    entry["version"] += 1
                    job.models.append(self._model_json(entry))
                    for r in report:
                        if r["animation"] not in job.clips:
                            job.clips.append(r["animation"])
            if missing and not job.models:
                raise ValueError(f"{display}: not added: {'; '.join(missing)}")

        job.run = lambda j: self._guarded(j, run, upload, display)
        return self._submit(job)

    def _clean(self, message: str, upload: Path, display: str) -> str:
        """A one-line message naming files as the user knows them, not by their server paths."""
        text = _one_line(message).replace(str(upload), display).replace(upload.as_posix(), display)
        text = text.replace(str(self.workdir) + os.sep, "")
        text = text.replace("; rerun with --fix-orientation to rotate it", "; upload it again with 'fix orientation' on")
        if text.startswith(display + ": " + display + ": "):
            text = text[len(display) + 2:]
        return text

    def _guarded(self, job: Job, run, upload: Path, display: str) -> None:
        """Run a job; any failure becomes its one-line ``error`` (a failed upload's folder is removed)."""
        # a running job is at its first step until its stages report (never "queued" while running)
        self._update(job, status="running", stage=job.steps[0] if job.steps else "running",
                      step=1 if job.steps else 0, started=time.time())
        try:
            run(job)
        except ValueError as exc:  # MeshError, RigError, BVHError, ...: the user's file
            msg = self._clean(str(exc), upload, display)
            self._update(job, status="error", error=msg if msg.startswith(display) else f"{display}: {msg}")
        except Exception as exc:  # noqa: BLE001 (a bug or a resource problem: report it, keep serving)
            import traceback

            traceback.print_exc(file=sys.stderr)
            msg = self._clean(f"{type(exc).__name__}: {exc}", upload, display)
            self._update(job, status="error", error=f"{display}: internal error ({msg})")
        else:
            self._update(job, status="done", stage="done")
        finally:
            self._update(job, finished=time.time())
            if job.status == "error":
                shutil.rmtree(upload.parent, ignore_errors=True)

    def _work(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            job.run(job)

    def close(self) -> None:
        self._queue.put(None)
        self._worker.join(timeout=1)


class AppHandler(ViewerHandler):
    """:class:`ViewerHandler` plus the local app's endpoints (see the module's docstring)."""

    server: "AppServer"
    server_version = "diffrig-serve"

    GET_ROUTES = (
        ("/api/config", "get_config"),
        ("/api/models", "get_models"),
        ("/api/jobs", "get_jobs"),
        ("/api/jobs/", "get_job"),
        ("/models/", "get_model_file"),
        ("/files/", "get_file"),
        ("/", "get_static"),
    )
    POST_ROUTES = (
        ("/api/upload/mesh", "post_mesh"),
        ("/api/upload/bvh", "post_bvh"),
    )

    def query(self) -> dict[str, str]:
        pairs = urllib.parse.parse_qsl(urllib.parse.urlsplit(self.path).query, keep_blank_values=True)
        return dict(pairs)

    # After refusing a large body: how much more of it to read and throw away, and for how long, so the
    # client (still sending) gets to read the answer before the connection closes.
    LINGER_BYTES = 8 << 20
    LINGER_SECONDS = 2.0

    def refuse(self, status: HTTPStatus, message: str) -> None:
        """Answer an upload with a JSON error without storing its body (a small one is drained to keep
        the connection, a large one only lingered on: see :meth:`linger`)."""
        length = self.body_length()
        if length is not None and length <= self.DRAIN_LIMIT and not self.headers.get("Transfer-Encoding"):
            self.skip_body()
            self.send_json({"error": message}, status)
            return
        self._body_read = True
        self.send_json({"error": message}, status, close=True)
        self.linger()

    def linger(self) -> None:
        """End our side of the connection, then discard what the client still sends (bounded in bytes
        and time) before closing: closing with unread data would reset the connection, and the client
        could lose the answer."""
        import socket

        try:
            self.wfile.flush()
            self.connection.shutdown(socket.SHUT_WR)
            self.connection.settimeout(0.5)
            deadline, seen = time.monotonic() + self.LINGER_SECONDS, 0
            while seen < self.LINGER_BYTES and time.monotonic() < deadline:
                chunk = self.connection.recv(1 << 16)
                if not chunk:
                    break
                seen += len(chunk)
        except OSError:
            pass

    # -- GET -------------------------------------------------------------------------------------------------

    def get_jobs(self, path: str) -> None:
        self.send_json({"jobs": self.server.app.jobs()})

    def get_job(self, path: str) -> None:
        job = self.server.app.job(path[len("/api/jobs/"):])
        if job is None:
            self.send_json({"error": "no such job"}, HTTPStatus.NOT_FOUND)
        else:
            self.send_json(job)

    def get_model_file(self, path: str) -> None:
        parts = path[len("/models/"):].split("/")
        folder = self.server.app.model_dir(parts[0]) if len(parts) == 2 and parts[1] in MODEL_FILES else None
        if folder is None:
            self.send_json({"error": f"not found: {path}"}, HTTPStatus.NOT_FOUND)
            return
        self.send_path(folder / parts[1])

    # -- POST ------------------------------------------------------------------------------------------------

    def receive_upload(self, types: tuple[str, ...]):
        """Stream the body into WORKDIR/uploads/ after the checks; ``(tmp path, stem, ext)`` or None
        (answered already)."""
        app = self.server.app
        client = self.query().get("name") or self.headers.get("X-Filename") or ""
        stem, ext = safe_stem(client)
        shown = stem + ext
        if ext not in types:
            got = f"'{ext}'" if ext else "no extension"
            self.refuse(HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                        f"{shown}: unsupported file type ({got}; expected {', '.join(types)})")
            return None
        if app.pending() >= MAX_PENDING:
            self.refuse(HTTPStatus.SERVICE_UNAVAILABLE, f"{shown}: {MAX_PENDING} jobs are waiting already; try again later")
            return None
        length = self.body_length()
        if self.headers.get("Transfer-Encoding") or length is None:
            self.refuse(HTTPStatus.LENGTH_REQUIRED, f"{shown}: send the file with a Content-Length header")
            return None
        if length > app.max_upload_bytes:
            self.refuse(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                        f"{shown}: {_megabytes(length)} is over the upload limit of "
                        f"{_megabytes(app.max_upload_bytes)} (diffrig serve --max-upload-mb)")
            return None
        if length == 0:
            self.refuse(HTTPStatus.BAD_REQUEST, f"{shown}: file is empty")
            return None
        self._body_read = True
        try:
            tmp, fh = app.incoming()
        except OSError as exc:
            self.refuse(HTTPStatus.INSUFFICIENT_STORAGE, f"{shown}: cannot store the upload ({exc.strerror or exc})")
            return None
        remaining = length
        try:
            with fh:
                while remaining:
                    try:
                        chunk = self.rfile.read(min(_CHUNK, remaining))
                    except OSError:  # the client went away or stalled (the handler's timeout)
                        chunk = b""
                    if not chunk:
                        break
                    fh.write(chunk)
                    remaining -= len(chunk)
            problem = None if remaining else sniff(tmp, ext)
        except OSError as exc:  # writing: a full disk, say
            tmp.unlink(missing_ok=True)
            self.send_json({"error": f"{shown}: cannot store the upload ({exc.strerror or exc})"},
                           HTTPStatus.INSUFFICIENT_STORAGE, close=True)
            return None
        if remaining:
            tmp.unlink(missing_ok=True)
            try:
                self.send_json({"error": f"{shown}: upload incomplete ({length - remaining} of {length} bytes)"},
                               HTTPStatus.BAD_REQUEST, close=True)
            except OSError:
                self.close_connection = True
            return None
        if problem:
            tmp.unlink(missing_ok=True)
            self.send_json({"error": f"{shown}: {problem}"}, HTTPStatus.UNSUPPORTED_MEDIA_TYPE)
            return None
        return tmp, stem, ext

    def post_mesh(self, path: str) -> None:
        got = self.receive_upload(MESH_TYPES)
        if got is None:
            return
        fix = self.query().get("fix_orientation", "").lower() in ("1", "true", "yes", "on")
        self.send_json({"job": self.server.app.submit_rig(*got, fix_orientation=fix)}, HTTPStatus.ACCEPTED)

    def post_bvh(self, path: str) -> None:
        q = self.query()
        try:
            ids = self.server.app.resolve_models(q.get("model", ""))
        except LookupError as exc:
            self.refuse(HTTPStatus.NOT_FOUND if "no such" in str(exc) else HTTPStatus.CONFLICT, str(exc))
            return
        got = self.receive_upload(CLIP_TYPES)
        if got is None:
            return
        in_place = q.get("in_place", "").lower() in ("1", "true", "yes", "on")
        self.send_json({"job": self.server.app.submit_clip(*got, ids, in_place=in_place)}, HTTPStatus.ACCEPTED)


class AppServer(ViewerServer):
    """The viewer plus the local app: ``AppServer(workdir, port=0).start()`` (tests), ``serve()`` (CLI)."""

    def __init__(self, workdir, host: str = "127.0.0.1", port: int = 0, max_upload_mb: float = 50,
                 viewer_dir: Path | None = None, verbose: bool = False):
        super().__init__(host=host, port=port, viewer_dir=viewer_dir, handler=AppHandler, verbose=verbose)
        try:
            self.app = App(workdir, int(max_upload_mb * (1 << 20)))
        except BaseException:
            self.server_close()
            raise

    def models(self) -> list[dict]:
        return super().models() + self.app.models()

    def config(self) -> dict:
        return {"app": True, "max_upload_bytes": self.app.max_upload_bytes, "mesh_types": list(MESH_TYPES),
                "clip_types": list(CLIP_TYPES)}

    def close(self) -> None:
        super().close()
        self.app.close()


def is_loopback(host: str) -> bool:
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def serve(workdir=None, port: int = 0, host: str = "127.0.0.1", max_upload_mb: float = 50,
          open_browser: bool = True) -> None:
    """Run the local app until interrupted (Ctrl-C): the viewer with mesh and clip uploads.

    workdir: where uploads and rigged models go (default: a new folder under the system's temp folder,
    kept afterwards); prints it and the URL. Raises :class:`ViewerError` for a bad work folder, a bad
    upload limit or missing viewer assets, and ``OSError`` when the address cannot be bound.
    """
    if not 0 < max_upload_mb < 1 << 30:  # also refuses nan and inf
        raise ViewerError(f"--max-upload-mb {max_upload_mb:g}: must be a positive number of megabytes")
    if workdir is None:
        workdir = tempfile.mkdtemp(prefix="diffrig-serve-")
    elif os.path.exists(workdir) and not os.path.isdir(workdir):
        raise ViewerError(f"{workdir}: work folder exists and is not a folder")
    try:
        os.makedirs(workdir, exist_ok=True)
        probe = Path(workdir) / "models"
        probe.mkdir(exist_ok=True)
        if not os.access(probe, os.W_OK):
            raise PermissionError(13, "not writable")
    except OSError as exc:
        raise ViewerError(f"{workdir}: cannot use as work folder ({exc.strerror or exc})") from None
    with AppServer(workdir, host=host, port=port, max_upload_mb=max_upload_mb) as server:
        url = server.page_url()
        bound = server.server_address[0]
        if not is_loopback(bound):
            print(f"diffrig: warning: listening on {host or 'all interfaces'}, not only on this machine: "
                  "anyone who can reach it can upload files and run jobs", file=sys.stderr, flush=True)
            if bound == "0.0.0.0":
                url = url.replace("//0.0.0.0:", "//127.0.0.1:", 1)
        print(f"diffrig: work folder {server.app.workdir}", flush=True)
        print(f"diffrig: serving the local app at {url} (Ctrl-C to stop)", flush=True)
        _serve_until_interrupted(server, url, open_browser)
