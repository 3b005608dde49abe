"""The JAX polish of retargeting's inverse kinematics: per frame and leg, a least-squares problem
(`leg_residuals`, a pure function of the increments and the frame's data) over hip, knee, ankle and
toe increments from the analytic pose (`analytic_ik`): ankle and toe at their goals, ankle, toe and
toe end above the floor, small increments. Only the leg-frames the analytic pose leaves off (a goal
out of reach, a foot the floor and its goal pull apart) are solved, CHUNK at a time, batched.

Why damped Gauss–Newton steps (`_gauss_newton`) and not refine's Levenberg–Marquardt: each problem
is tiny (12 unknowns) and starts near its minimum, and a fixed-step loop compiles far faster.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

from . import rotations

GN_STEPS = 4
GN_DAMPING = 1e-4
CHUNK = 64  # frames × legs per compiled call (fixed, so no clip length compiles anew)
WEIGHTS = (10.0, 30.0, 0.3)  # goal, floor, increment size


def rotvec_matrix(w):
    """`rotations.rotvec_matrix` in JAX: rotations of rotation vectors (..., 3), smooth at 0."""
    return rotations.rotvec_matrix(w, xp=jnp)


def leg_positions(y, args):
    """(5, 3) hip, knee, ankle, toe and toe-end positions of one leg with increments y (4, 3).

    args: G0 (3, 3) the hip's global rotation, C (3, 3, 3) the relative rotations hip→knee,
    knee→ankle, ankle→toe, d (4, 3) each next joint's offset in its predecessor's frame, P (3,)."""
    R = rotvec_matrix(y)
    G = args["G0"] @ R[0]
    x = [args["P"]]
    for i in range(4):
        x.append(x[-1] + G @ args["d"][i])
        if i < 3:
            G = G @ args["C"][i] @ R[i + 1]
    return jnp.stack(x)


def leg_residuals(y, args):
    """Residuals of one leg in one frame (in units of args["h"], the target's height): ankle and
    toe at their goals (goal (2, 3)), ankle, toe and toe end above floor (3,), small increments.
    weights (3,): WEIGHTS."""
    x = leg_positions(y, args)
    w, h = args["w"], args["h"]
    goal = (w[0] * (x[2:4] - args["goal"]) / h).ravel()
    floor = w[1] * jnp.maximum(args["floor"] - x[2:5, 1], 0.0) / h
    return jnp.concatenate([goal, floor, w[2] * y.ravel()])


def _gauss_newton(fn, y0, args, steps: int):
    """`steps` damped Gauss–Newton steps on 0.5 |fn(y, args)|² from y0 (jittable, differentiable)."""
    shape = y0.shape

    def step(_, y):
        flat = lambda v: fn(v.reshape(shape), args)
        r = flat(y.ravel())
        Jm = jax.jacfwd(flat)(y.ravel())
        H = Jm.T @ Jm + GN_DAMPING * jnp.eye(Jm.shape[1], dtype=Jm.dtype)
        return y - jnp.linalg.solve(H, Jm.T @ r).reshape(shape)

    return jax.lax.fori_loop(0, steps, step, y0)


_POLISH: dict = {}
AOT_ENV = "DIFFRIG_AOT_CACHE"  # a folder for an exported copy of the polish (the CLI sets it)


def _solve_chunk(args):
    """`_gauss_newton` on `leg_residuals` for CHUNK leg-frames (vmapped), from zero increments."""
    def one(a):
        return _gauss_newton(leg_residuals, jnp.zeros((4, 3), a["P"].dtype), {**a, "w": args["w"], "h": args["h"]},
                             GN_STEPS)

    return jax.vmap(one)({k: v for k, v in args.items() if k not in ("w", "h")})


def _spec():
    shapes = {"G0": (CHUNK, 3, 3), "C": (CHUNK, 3, 3, 3), "d": (CHUNK, 4, 3), "P": (CHUNK, 3),
              "goal": (CHUNK, 2, 3), "floor": (CHUNK, 3), "w": (3,), "h": ()}
    return {k: jax.ShapeDtypeStruct(v, jnp.float32) for k, v in shapes.items()}


def _exported(folder: str):
    """The polish through a jax.export copy in `folder` (made there on first use): a fresh process
    then skips tracing it, and the persistent compilation cache skips compiling it. The copy is
    keyed by this file and the jax / jaxlib versions, and serves only the machine that made it."""
    h = hashlib.sha256(Path(__file__).read_bytes())
    h.update(f"jax={jax.__version__};jaxlib={jaxlib.__version__};{jax.default_backend()}".encode())
    path = Path(folder) / f"legpolish-{h.hexdigest()[:24]}.jaxexport"
    if path.exists():
        blob = path.read_bytes()
    else:
        fn = jax.jit(_solve_chunk)
        spec = _spec()
        targets = set(re.findall(r"custom_call @([A-Za-z0-9_.]+)", fn.lower(spec).as_text()))
        checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in sorted(targets)]
        blob = jax.export.export(fn, disabled_checks=checks)(spec).serialize()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(blob)
        os.replace(tmp, path)
    return jax.jit(jax.export.deserialize(bytearray(blob)).call)


COMPILE_OPTIONS = {"xla_backend_optimization_level": 0}  # a faster compile; the polish runs as fast


def _polisher():
    """The compiled chunk solve: from the exported copy where AOT_ENV names a folder, else traced
    here; compiled with COMPILE_OPTIONS where the backend takes them."""
    if "fn" not in _POLISH:
        fn = None
        if os.environ.get(AOT_ENV):
            try:
                fn = _exported(os.environ[AOT_ENV])
            except Exception:  # noqa: BLE001 - any failure falls back to the jitted solve
                fn = None
        fn = fn or jax.jit(_solve_chunk)
        lowered = fn.lower(_spec())
        try:
            _POLISH["fn"] = lowered.compile(COMPILE_OPTIONS)
        except Exception:  # noqa: BLE001 - an option this backend does not know
            _POLISH["fn"] = lowered.compile()
    return _POLISH["fn"]


def polish_legs(data: dict, height: float) -> np.ndarray:
    """(N, 4, 3) rotation vector increments for N leg-frames. data: numpy arrays with a leading N:
    G0, C, d, P, goal, floor (see `leg_residuals`). Solved CHUNK leg-frames per call."""
    N = len(data["P"])
    solve = _polisher()
    consts = {"w": np.asarray(WEIGHTS, np.float32), "h": np.float32(height)}
    out = np.empty((N, 4, 3))
    for s in range(0, N, CHUNK):
        e = min(s + CHUNK, N)
        chunk = {}
        for k, v in data.items():
            v = np.asarray(v[s:e], np.float32)
            if e - s < CHUNK:
                v = np.concatenate([v, np.repeat(v[-1:], CHUNK - (e - s), axis=0)])
            chunk[k] = v
        out[s:e] = np.asarray(solve({**chunk, **consts}))[: e - s]
    return out
