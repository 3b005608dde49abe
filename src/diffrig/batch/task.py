"""The Dask task (`rig_task`) and its worker thread's rig process (`RigProcess`, running `child.main`),
which it can stop at the timeout or the memory limit without losing the worker."""

from __future__ import annotations

import contextlib
import json
import os
import select
import subprocess
import sys
import tempfile
import threading
import time

from .hooks import _hooked
from .records import OUT_OF_MEMORY, TIMEOUT, WORKER_CRASH, Job, Outcome, Settings

STARTUP_TIMEOUT_S = 180.0  # for a rig process to import jax and the pipeline
POLL_S = 0.2  # how often a waiting task checks its rig process (exit, memory)


def jax_cache_env(cache_dir: str | None) -> dict:
    """Environment that makes JAX use the persistent compilation cache in `cache_dir` (default:
    $DIFFRIG_JAX_CACHE, $JAX_COMPILATION_CACHE_DIR or ~/.cache/diffrig/jax), caching every
    compilation. Set in each rig process before it imports jax."""
    cache = (cache_dir or os.environ.get("DIFFRIG_JAX_CACHE") or os.environ.get("JAX_COMPILATION_CACHE_DIR")
             or os.path.join(os.path.expanduser("~"), ".cache", "diffrig", "jax"))
    return {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1"}


class Stopped(Exception):
    """The rig process was stopped or died; kind and message say why."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class RigProcess:
    """A child process that rigs meshes one request at a time, stoppable from its Dask task."""

    def __init__(self, cache_dir: str | None):
        env = {**os.environ, **jax_cache_env(cache_dir)}
        self._log = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from diffrig.batch.child import main; main()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, env=env)
        self._buffer = b""
        self._answer(STARTUP_TIMEOUT_S, None,
                     f"the rig process did not start within {STARTUP_TIMEOUT_S:g} s (killed)")

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def request(self, request: dict, timeout_s: float | None, memory_limit: int | None) -> dict:
        """Send one mesh, wait for its answer (timeout_s counts from the request; the JAX compilation
        happened at the process's start). Raises Stopped (and kills the process) on timeout, memory
        over the limit, or the process dying."""
        try:
            self.proc.stdin.write((json.dumps(request) + "\n").encode())
            self.proc.stdin.flush()
        except OSError:
            raise self._died() from None
        return self._answer(timeout_s, memory_limit, f"stopped after {timeout_s:g} s (timeout; rig "
                                                     f"process {self.proc.pid} killed)")

    def _answer(self, timeout_s, memory_limit, timeout_message: str) -> dict:
        deadline = None if not timeout_s else time.monotonic() + timeout_s
        fd = self.proc.stdout.fileno()
        while b"\n" not in self._buffer:
            wait = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
            if wait <= 0:
                self.kill()
                raise Stopped(TIMEOUT, timeout_message)
            ready, _, _ = select.select([fd], [], [], wait)
            if ready:
                chunk = os.read(fd, 1 << 16)
                if not chunk:
                    raise self._died()
                self._buffer += chunk
            self._check_memory(memory_limit)
        line, self._buffer = self._buffer.split(b"\n", 1)
        return json.loads(line)

    def _check_memory(self, limit: int | None) -> None:
        if not limit:
            return
        rss = _rss(self.proc.pid)
        if rss is not None and rss > limit:
            self.kill()
            raise Stopped(OUT_OF_MEMORY, f"rig process used {rss / 2**20:.0f} MiB, over the memory "
                                         f"limit of {limit / 2**20:.0f} MiB (killed)")

    def _died(self) -> Stopped:
        code = self.proc.wait()
        why = f"killed by signal {-code}" if code < 0 else f"exit status {code}"
        return Stopped(WORKER_CRASH, f"the rig process died ({why}){self._last_log_line()}")

    def _last_log_line(self) -> str:
        try:
            self._log.seek(0)
            lines = [ln for ln in self._log.read().decode(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return f": {lines[-1].strip()[:300]}" if lines else ""

    def kill(self) -> None:
        if self.alive:
            self.proc.kill()
        self.proc.wait()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.kill()


def _rss(pid: int) -> int | None:
    try:
        import psutil

        return psutil.Process(pid).memory_info().rss
    except Exception:  # noqa: BLE001 - no psutil, or the process just ended
        return None


_local = threading.local()  # one rig process per worker thread


def _rig_process(cache_dir: str | None) -> RigProcess:
    proc = getattr(_local, "proc", None)
    if proc is None or not proc.alive:
        proc = _local.proc = RigProcess(cache_dir)
    return proc


def _worker_info() -> tuple[str | None, int | None]:
    """(address, memory limit in bytes) of the Dask worker running this task (None outside one)."""
    try:
        from distributed import get_worker

        w = get_worker()
    except (ImportError, ValueError):
        return None, None
    limit = getattr(getattr(w, "memory_manager", None), "memory_limit", None)
    return w.address, limit


def rig_task(job: Job, outdir: str, settings: Settings) -> Outcome:
    """The Dask task: rig `job` in this worker's rig process; every failure becomes an Outcome."""
    if _hooked(settings.hooks, "crash", job.name):
        os._exit(1)
    start = time.perf_counter()
    worker, worker_limit = _worker_info()
    request = {"input": job.input, "name": job.name, "outdir": outdir, "method": settings.method,
               "hooks": [list(h) for h in settings.hooks], "clips": list(settings.clips),
               "fix_orientation": settings.fix_orientation}
    try:
        proc = _rig_process(settings.cache_dir)
        started = time.perf_counter() - start
        answer = proc.request(request, settings.timeout_s, settings.memory_limit or worker_limit)
    except Stopped as exc:
        started, answer = None, {"status": "failed", "error": str(exc), "kind": exc.kind}
    timings = dict(answer.get("timings_s", {}))
    if started is not None and started > 0.05:  # this task started the worker's rig process
        timings["rig_process_start"] = round(started, 4)
    return Outcome(status=answer["status"], error=answer.get("error"), kind=answer.get("kind"),
                   timings_s=timings, worker=worker, wall_s=round(time.perf_counter() - start, 4))
