"""The local app's state (`App`): the work folder, its rigged models, and the background jobs (`Job`)
that rig an uploaded mesh or retarget an uploaded clip, run one at a time by a worker thread.

The pipeline (numpy, scipy, JAX) is imported by the jobs that use it, so that `diffrig view` and the
server's start do not load it.
"""

from __future__ import annotations

import json
import os
import queue
import re
import secrets
import shutil
import sys
import threading
import time
import traceback
from pathlib import Path

from .uploads import _one_line, glb_clip_names

RIG_STEPS = ("load", "discretize", "embed", "refine", "skin", "write")  # pipeline.STAGES + writing
MAX_PENDING = 16  # queued or running jobs; more uploads are refused (503) until some finish
_ID = re.compile(r"[A-Za-z0-9_-]{1,80}")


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
            from ..pipeline import rig, write_outputs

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
            from ..motion import read_bvh
            from ..pipeline import animate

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
