"""The rig process: a child of the Dask worker that imports the pipeline once, then rigs one mesh per
request line on stdin and answers one JSON line each (`main`, started by `task.RigProcess`).

The pipeline (jax) is imported after stdout is redirected to stderr, so that a library printing at
import cannot corrupt the answers, and after the parent watch starts.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import threading
import time

from .hooks import _hooked
from .records import BAD_FILE, NOT_HUMANOID, OTHER, OUT_OF_MEMORY, SOLVER_FAILURE, THUMBNAIL, _one_line


def classify(exc: BaseException, stage: str | None) -> str:
    """Error kind of an exception raised while rigging, given the stage that was running."""
    from ..mesh import MeshError
    from ..pipeline import RigError

    if isinstance(exc, MeshError):
        return BAD_FILE
    if isinstance(exc, RigError):
        return NOT_HUMANOID
    if isinstance(exc, MemoryError):
        return OUT_OF_MEMORY
    if stage in ("refine", "skin"):
        return SOLVER_FAILURE
    if stage == "load":
        return BAD_FILE
    return OTHER


def _publish(tmp: str, final: str) -> None:
    """Move the finished folder `tmp` to `final`, replacing an older `final` (moved aside first, removed
    after), so that `final` is at every moment absent or complete."""
    try:
        os.rename(tmp, final)  # succeeds when `final` is absent
        return
    except OSError:
        if not os.path.isdir(final):
            raise
    old = os.path.join(os.path.dirname(final), f".{os.path.basename(final)}.old-{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)
    os.rename(final, old)
    try:
        os.rename(tmp, final)
    finally:
        shutil.rmtree(old, ignore_errors=True)


def _rig_one(request: dict) -> dict:
    """Rig one mesh and publish its folder. Never raises for a bad mesh: returns the failure."""
    import numpy as np

    from .. import pipeline

    name, outdir = request["name"], request["outdir"]
    if _hooked(request.get("hooks", ()), "die", name):
        os._exit(3)
    if _hooked(request.get("hooks", ()), "hang", name):
        while True:  # runaway work, for the timeout test
            pass
    stage = [None]
    tmp = os.path.join(outdir, f".{name}.tmp-{os.getpid()}")
    try:
        r = pipeline.rig(request["input"], skin=request["method"],
                         fix_orientation=request.get("fix_orientation"),
                         progress=lambda s: stage.__setitem__(0, s))
        if not np.all(np.isfinite(r.positions)):
            stage[0] = "refine"
            raise FloatingPointError("the solved joint positions are not finite")
        timings = dict(r.timings_s)
        stage[0] = "write"
        shutil.rmtree(tmp, ignore_errors=True)
        t = time.perf_counter()
        pipeline.write_outputs(r, tmp)
        timings["write"] = time.perf_counter() - t
        if request.get("clips"):
            stage[0] = "animate"
            t = time.perf_counter()
            pipeline.animate(tmp, request["clips"])
            timings["animate"] = time.perf_counter() - t
        t = time.perf_counter()
        _write_thumbnail(r, os.path.join(tmp, THUMBNAIL))
        timings["thumbnail"] = time.perf_counter() - t
        _publish(tmp, os.path.join(outdir, name))
        return {"status": "ok", "timings_s": {k: round(v, 4) for k, v in timings.items()}}
    except Exception as exc:  # noqa: BLE001 - every failure of one mesh is recorded, not raised
        return {"status": "failed", "error": _one_line(exc), "kind": classify(exc, stage[0])}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _write_thumbnail(r, path: str) -> None:
    """thumbnail.png of a Rig; best effort: the rig's own outputs do not depend on it."""
    from .. import report

    try:
        png = report.thumbnail_png(r.mesh.vertices, r.mesh.faces, r.normalised, r.skeleton.parents,
                                   r.skeleton.names)
    except (ValueError, IndexError, MemoryError):
        return
    with open(path, "wb") as fh:
        fh.write(png)


def _watch_parent(parent: int) -> None:
    """Exit when the Dask worker that started this process is gone (its worker was killed)."""
    def loop():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=loop, daemon=True, name="diffrig-watch-parent").start()


def main() -> None:
    """Entry point of a rig process: import the pipeline, say ready, answer requests until EOF."""
    answers = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # stray prints from libraries go to stderr, not into the answers
    _watch_parent(os.getppid())
    _warm_up()
    answers.write(json.dumps({"ready": os.getpid()}) + "\n")
    for line in sys.stdin:
        if line.strip():
            answers.write(json.dumps(_rig_one(json.loads(line))) + "\n")


def _warm_up() -> None:
    """Import the pipeline and compile its JAX objectives (or load them from the persistent cache) by
    rigging the bundled demo mesh once, so that no mesh's timeout or timings pay for it."""
    from .. import pipeline

    package = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # diffrig/, above batch/
    demo = os.path.join(package, "data", "default.obj")
    with contextlib.suppress(Exception):
        pipeline.rig(demo, skin=None)
