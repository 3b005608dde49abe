"""The refinement's solve in this process (`solve_arrays`), through ahead-of-time copies of the
compiled solve (jax.export) where AOT_ENV names a folder, for short-lived processes.

A fresh process (the CLI, its solver process) that finds a copy skips tracing optimistix's solver,
and even importing optimistix (`refine_solve` is imported only to trace). The copies are keyed by the
jax/jaxlib versions, the sources of `refine.py`, `refine_solve.py` and `least_squares.py`, the solver libraries and the
argument shapes, and serve only the machine that made them (CPU custom calls such as LAPACK's are
exported without their cross-version guarantees). Without the variable, or if anything fails, the
solve takes its jitted path.
"""

from __future__ import annotations

import hashlib
import os
import re
from importlib.metadata import version
from pathlib import Path

import jax
import jaxlib
import numpy as np

from . import refine

AOT_ENV = "DIFFRIG_AOT_CACHE"
_AOT: dict = {}
_SOURCES = ("refine.py", "refine_solve.py", "least_squares.py")  # what the exported program is made from


def _aot_key(args, max_steps: int) -> str:
    h = hashlib.sha256()
    for name in _SOURCES:
        h.update((Path(__file__).parent / name).read_bytes())
    for pkg in ("optimistix", "equinox", "lineax"):
        h.update(f"{pkg}={version(pkg)};".encode())
    h.update(f"jax={jax.__version__};jaxlib={jaxlib.__version__};{jax.default_backend()};"
             f"steps={max_steps};".encode())
    for leaf in jax.tree_util.tree_leaves(args):
        h.update(f"{leaf.shape}{leaf.dtype};".encode())
    return h.hexdigest()[:24]


def _export(args, max_steps: int) -> bytes:
    """Serialised jax.export of the solve for these argument shapes (traces optimistix)."""
    from . import refine_solve  # optimistix: only to make a copy, which later processes read

    def flat(p, d, y0):
        return refine_solve._solve_with_energies(refine.RefineParams(*p), refine.RefineData(*d), y0, max_steps)

    fn = jax.jit(flat)
    targets = set(re.findall(r"custom_call @([A-Za-z0-9_.]+)", fn.lower(*args).as_text()))
    checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in sorted(targets)]
    return jax.export.export(fn, disabled_checks=checks)(*args).serialize()


def _aot_call(cache: Path, args, max_steps: int, key: str | None = None):
    """The solve for `args`' shapes (arrays or jax.ShapeDtypeStructs) from its exported copy in
    `cache`, made there on first use; kept in memory under `key` (`_aot_key`'s, computed if None)."""
    key = _aot_key(args, max_steps) if key is None else key
    call = _AOT.get(key)
    if call is None:
        path = cache / f"refine-{key}.jaxexport"
        if path.exists():
            blob = path.read_bytes()
        else:
            blob = _export(args, max_steps)
            cache.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.write_bytes(blob)
            os.replace(tmp, path)
        call = _AOT[key] = jax.jit(jax.export.deserialize(bytearray(blob)).call)
    return call


def solve(cache: Path, params, data, y0, max_steps: int):
    """`refine_solve.solve_with_energies` through an exported copy in `cache` (made there on first use), or None
    if that cannot be done (no flatbuffers, unwritable folder, an unexportable program...)."""
    try:
        return _aot_call(cache, (list(params), list(data), y0), max_steps)(list(params), list(data), y0)
    except Exception:  # noqa: BLE001 - any failure falls back to the ordinary jitted solve
        return None


def prepare_solve(spec: list, n_params: int, max_steps: int = 100) -> bool:
    """Load and compile, before any mesh is read, the exported solve for the argument shapes `spec`
    (`refine.arg_spec`; the first n_params leaves are RefineParams'), from the folder named by AOT_ENV. A
    later `refine` with those shapes runs it at once. False where that cannot be done."""
    aot = os.environ.get(AOT_ENV)
    if not aot:
        return False
    leaves = [jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype)) for shape, dtype in spec]
    args = (leaves[:n_params], leaves[n_params:-1], leaves[-1])
    try:
        key = _aot_key(args, max_steps)
        _AOT[key] = compiled = _aot_call(Path(aot), args, max_steps, key).lower(*args).compile()
        # one run on zeros (all weights 0: converged at the first step) sets up the program's
        # buffers and threads, which the first real solve would otherwise do
        zeros = [np.zeros(leaf.shape, leaf.dtype) for leaf in leaves]
        data = refine.RefineData(*zeros[n_params:-1])
        data = data._replace(spacing=np.float32(1.0), free_index=np.arange(len(data.free_index), dtype=np.int32))
        compiled(zeros[:n_params], list(data), zeros[-1])
    except Exception:  # noqa: BLE001 - the solve is then loaded when it is first called
        return False
    return True


def solve_arrays(params, data, y0, max_steps: int = 100) -> tuple:
    """`refine.refine`'s solve in this process, through the exported copy where AOT_ENV names a
    folder, else jitted: (x, steps, ok, energy before, energy after) as numpy arrays. The arrays go
    to the device in one `device_put` (`jnp.asarray` would run, and in a new process compile or
    read from the persistent cache, a small program per array)."""
    params, data, y0 = jax.device_put((params, refine.padded(data), y0))
    aot = os.environ.get(AOT_ENV)
    out = solve(Path(aot), params, data, y0, max_steps) if aot else None
    if out is None:
        from . import refine_solve  # optimistix: only where no exported copy serves

        out = refine_solve.solve_with_energies(params, data, y0, max_steps=max_steps)
    return tuple(np.asarray(o) for o in out)
