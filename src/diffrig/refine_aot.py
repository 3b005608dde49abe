"""Ahead-of-time copies of the refinement's compiled solve (jax.export), for short-lived processes.

A fresh process (the CLI, its solver process) that finds one skips tracing optimistix's solver, and
even importing optimistix. Set AOT_ENV to a folder to use it; the copies are keyed by the jax/jaxlib
versions, `refine.py`'s source, the solver libraries and the argument shapes, and serve only the
machine that made them (CPU custom calls such as LAPACK's are exported without their cross-version
guarantees). Without the variable, or if anything fails, `refine` takes its jitted path.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from . import refine

AOT_ENV = "DIFFRIG_AOT_CACHE"
_AOT: dict = {}


def _aot_key(args, max_steps: int) -> str:
    import jax
    import jaxlib
    from importlib.metadata import version

    h = hashlib.sha256()
    h.update(Path(refine.__file__).read_bytes())
    for pkg in ("optimistix", "equinox", "lineax"):
        h.update(f"{pkg}={version(pkg)};".encode())
    h.update(f"jax={jax.__version__};jaxlib={jaxlib.__version__};{jax.default_backend()};"
             f"steps={max_steps};".encode())
    for leaf in jax.tree_util.tree_leaves(args):
        h.update(f"{leaf.shape}{leaf.dtype};".encode())
    return h.hexdigest()[:24]


def _flat_solve(max_steps):
    def fn(p, d, y0):
        return refine._solve_with_energies(refine.RefineParams(*p), refine.RefineData(*d), y0, max_steps)
    return fn


def _export(args, max_steps: int) -> bytes:
    """Serialised jax.export of the solve for these argument shapes (traces optimistix)."""
    import re

    import jax

    fn = jax.jit(_flat_solve(max_steps))
    targets = set(re.findall(r"custom_call @([A-Za-z0-9_.]+)", fn.lower(*args).as_text()))
    checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in sorted(targets)]
    return jax.export.export(fn, disabled_checks=checks)(*args).serialize()


def _aot_call(cache: Path, args, max_steps: int, key: str | None = None):
    """The solve for `args`' shapes (arrays or jax.ShapeDtypeStructs) from its exported copy in
    `cache`, made there on first use; kept in memory under `key` (`_aot_key`'s, computed if None)."""
    import jax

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
    """`refine._solve_with_energies` through an exported copy in `cache` (made there on first use), or None
    if that cannot be done (no flatbuffers, unwritable folder, an unexportable program...)."""
    try:
        return _aot_call(cache, (list(params), list(data), y0), max_steps)(list(params), list(data), y0)
    except Exception:  # noqa: BLE001 - any failure falls back to the ordinary jitted solve
        return None


def prepare_solve(spec: list, n_params: int, max_steps: int = 100) -> bool:
    """Load and compile, before any mesh is read, the exported solve for the argument shapes `spec`
    (`refine.arg_spec`; the first n_params leaves are RefineParams'), from the folder named by AOT_ENV. A
    later `refine` with those shapes runs it at once. False where that cannot be done."""
    import jax

    aot = os.environ.get(AOT_ENV)
    if not aot:
        return False
    leaves = [jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype)) for shape, dtype in spec]
    args = (leaves[:n_params], leaves[n_params:-1], leaves[-1])
    try:
        key = _aot_key(args, max_steps)
        _AOT[key] = compiled = _aot_call(Path(aot), args, max_steps, key).lower(*args).compile()
        # one run on zeros (all weights 0: converged at the first step) sets up the program's
        # buffers and threads, ~0.05 s that the first real solve would otherwise spend
        zeros = [np.zeros(leaf.shape, leaf.dtype) for leaf in leaves]
        data = refine.RefineData(*zeros[n_params:-1])
        data = data._replace(spacing=np.float32(1.0), free_index=np.arange(len(data.free_index), dtype=np.int32))
        compiled(zeros[:n_params], list(data), zeros[-1])
    except Exception:  # noqa: BLE001 - the solve is then loaded when it is first called
        return False
    return True
