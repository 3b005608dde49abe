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

The modules: ``assets`` (the viewer folder), ``viewer`` (:class:`ViewerHandler`, :class:`ViewerServer`,
:func:`view`), ``uploads`` (file types, names, content checks), ``jobs`` (:class:`App`, :class:`Job`),
``app`` (:class:`AppHandler`, :class:`AppServer`, :func:`serve`).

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

from pathlib import Path

# the package's names, from the modules that define them
from .app import MODEL_FILES, AppHandler, AppServer, is_loopback, serve
from .assets import ViewerError, check_viewer_assets, default_viewer_dir
from .jobs import MAX_PENDING, RIG_STEPS, App, Job
from .uploads import CLIP_TYPES, MESH_TYPES, glb_clip_names, safe_stem, sniff
from .viewer import ViewerHandler, ViewerServer, view

# The viewer a wheel carries (setup.py copies it into diffrig/viewer/), and the checkout's, used by an
# editable install; `default_viewer_dir` and `check_viewer_assets` read them from here when called.
PACKAGED_VIEWER_DIR = Path(__file__).resolve().parents[1] / "viewer"
CHECKOUT_VIEWER_DIR = Path(__file__).resolve().parents[3] / "viewer"
