"""The local app over HTTP (`diffrig serve`): `AppHandler` (upload, job and model endpoints added to the
viewer's), `AppServer` (the viewer server holding an `App`) and `serve`."""

from __future__ import annotations

import ipaddress
import os
import socket
import sys
import tempfile
import time
import urllib.parse
from http import HTTPStatus
from pathlib import Path

from .assets import ViewerError
from .jobs import MAX_PENDING, App
from .uploads import _CHUNK, CLIP_TYPES, MESH_TYPES, _megabytes, safe_stem, sniff
from .viewer import ViewerHandler, ViewerServer, _serve_until_interrupted

MODEL_FILES = ("character.glb", "rig.json", "weights.npz")


class AppHandler(ViewerHandler):
    """:class:`ViewerHandler` plus the local app's endpoints (see the package's docstring)."""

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
