"""Inverse kinematics for retargeting: analytic two-bone IK for every frame at once (numpy), then a
batched Gauss–Newton polish of each leg in JAX.

1. `lower_root`: the smallest smooth drop of the root that lets both legs reach their ankle goals.
2. `two_bone`: for a limb root → middle → end chain, the middle joint bends so that the root → end
   distance is the goal's (law of cosines, in the limb's current bending plane), then the root
   joint swings the end onto the goal; optionally the end joint turns (minimal rotation) so that
   its child points at a second goal (the toe). All as rotation increments in each joint's local
   frame, so bone lengths stay exact.
3. `polish_legs`: per frame and leg, a least-squares problem (`leg_residuals`, a pure function of
   the increments and the frame's data) over hip, knee, ankle and toe increments from the analytic
   pose: ankle and toe at their goals, ankle, toe and toe end above the floor, small increments.
   It only has work where the analytic pose left something (a goal out of reach, a foot the floor
   and its goal pull apart), and only those leg-frames are solved, by a few damped Gauss–Newton
   steps written here rather than optimistix: the problem is tiny (12 unknowns), and the fixed-step
   loop traces and compiles in about a third of the time of optimistix's Levenberg–Marquardt on the
   same residuals, which a fresh `diffrig animate` pays.
"""

from __future__ import annotations

import os

import numpy as np

from .rotations import axis_angle, rotation_between

REACH = 0.999  # a limb reaches at most this fraction of its length (a straight knee has no plane)
GN_STEPS = 4
GN_DAMPING = 1e-4
CHUNK = 64  # frames × legs per compiled call (fixed, so no clip length compiles anew)
WEIGHTS = (10.0, 30.0, 0.3)  # goal, floor, increment size
FLOOR_MARGIN = 0.002  # the analytic toe turn keeps the toe end this × height above its clearance
POLISH_TOL = 1e-4  # leg-frames whose goals or floor the analytic pose misses by more (× height) are polished


def _local(G, R) -> np.ndarray:
    """The increment D in a joint's local frame equivalent to the global rotation R: G D = R G."""
    return np.swapaxes(G, -1, -2) @ R @ G


def _apply(R, pivot, x) -> np.ndarray:
    return pivot + np.einsum("fab,fb->fa", R, x - pivot)


# ------------------------------------------------------------------------------------ analytic
def lower_root(hips, goals, lengths, weights, frame_time: float, ramp_s: float) -> np.ndarray:
    """(F,) how far to lower the root so each leg (hip positions (F, 2, 3), ankle goals (F, 2, 3),
    chain lengths (2,)) reaches its goal, in proportion to its hold weight (F, 2) (a free foot
    may stay short of a goal that a stretching source skeleton put out of reach): per frame the
    largest need, spread by `envelope`."""
    r = REACH * np.asarray(lengths)[None, :]
    d = goals - hips
    horiz2 = d[..., 0] ** 2 + d[..., 2] ** 2
    vert = np.sqrt(np.maximum(r ** 2 - horiz2, 0.0))
    need = np.maximum(-d[..., 1] - vert, 0.0)  # hips above the goal by more than the leg allows
    return envelope((need * weights).max(axis=1), frame_time, ramp_s)


def envelope(need, frame_time: float, ramp_s: float) -> np.ndarray:
    """A smooth curve (F,) never below `need` (F,): a running maximum over ±ramp_s, then a running
    mean over ±ramp_s."""
    need = np.maximum(np.asarray(need, np.float64), 0.0)
    if not need.any():
        return need
    n = max(int(round(ramp_s / frame_time)), 1)
    pad = np.pad(need, n, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * n + 1)
    peak = np.pad(win.max(axis=1), n, mode="edge")
    return np.lib.stride_tricks.sliding_window_view(peak, 2 * n + 1).mean(axis=1)


def two_bone(x, G, goal, bend, aim=None, tip_floor=None):
    """Analytic IK of one limb for every frame.

    x: (F, 3, 4 or 5, 3) positions of root, middle, end (and the end's child, and its child, the
    tip); G: (F, 3 or 4, 3, 3) global rotations of root, middle, end (and the end's child); goal:
    (F, 3) for the end; bend: (3,) direction, in the middle joint's bind frame, the end moves to
    when the limb bends from straight; aim: (F, 3) goal for the end's child, or None; tip_floor:
    the height the tip must not go below (the end's child turns it up, keeping its heading), or
    None. Returns local increments (F, 4, 3, 3) for root, middle, end and the end's child."""
    F = len(x)
    P, K, A = x[:, 0], x[:, 1], x[:, 2]
    a = np.linalg.norm(K - P, axis=1)
    b = np.linalg.norm(A - K, axis=1)
    d = np.clip(np.linalg.norm(goal - P, axis=1), np.abs(a - b) + 1e-6 * (a + b), REACH * (a + b))
    u, v = P - K, A - K
    cur = np.arccos(np.clip(np.einsum("fi,fi->f", u, v) / np.maximum(a * b, 1e-12), -1, 1))
    want = np.arccos(np.clip((a * a + b * b - d * d) / np.maximum(2 * a * b, 1e-12), -1, 1))
    n = np.cross(u, v)
    nn = np.linalg.norm(n, axis=1)
    # a straight limb has no plane: bend towards `bend` (n = bend × v gives -n × v ∝ bend)
    fb = np.cross(np.einsum("fab,b->fa", G[:, 1], bend), v)
    straight = nn < 1e-6 * np.maximum(a * b, 1e-12)
    n = np.where(straight[:, None], fb, n)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    Rk = axis_angle(n, want - cur)
    A1 = _apply(Rk, K, A)
    Rh = rotation_between(A1 - P, goal - P)
    D = np.broadcast_to(np.eye(3), (F, 4, 3, 3)).copy()
    D[:, 0] = _local(G[:, 0], Rh)
    D[:, 1] = _local(G[:, 1], Rk)
    if aim is not None:
        A2 = _apply(Rh, P, A1)
        T2 = _apply(Rh, P, _apply(Rk, K, x[:, 3]))
        Ra = rotation_between(T2 - A2, aim - A2)
        Gm = Rh @ Rk @ G[:, 2]
        D[:, 2] = _local(Gm, Ra)
        if tip_floor is not None:
            T3 = _apply(Ra, A2, T2)
            E3 = _apply(Ra, A2, _apply(Rh, P, _apply(Rk, K, x[:, 4])))
            low = E3[:, 1] < tip_floor
            if low.any():
                v = E3[low] - T3[low]
                n = np.linalg.norm(v, axis=1)
                dy = np.clip(tip_floor - T3[low, 1], -n, n)
                hz = v[:, [0, 2]] / np.maximum(np.linalg.norm(v[:, [0, 2]], axis=1, keepdims=True), 1e-12)
                r = np.sqrt(np.maximum(n ** 2 - dy ** 2, 0.0))
                want_v = np.stack([hz[:, 0] * r, dy, hz[:, 1] * r], 1)
                Gt = Ra[low] @ Rh[low] @ Rk[low] @ G[low, 3]
                D[low, 3] = _local(Gt, rotation_between(v, want_v))
    return D


# ------------------------------------------------------------------------------------ JAX polish
def rotvec_matrix(w):
    """Rodrigues for rotation vectors (..., 3) in JAX, smooth at 0 (finite derivatives there)."""
    import jax.numpy as jnp

    th2 = jnp.sum(w * w, -1)[..., None, None]
    small = th2 < 1e-8
    safe = jnp.where(small, 1.0, th2)  # the branch not taken stays finite, and so do its derivatives
    th = jnp.sqrt(safe)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / safe)
    z = jnp.zeros_like(w[..., 0])
    K = jnp.stack([jnp.stack([z, -w[..., 2], w[..., 1]], -1), jnp.stack([w[..., 2], z, -w[..., 0]], -1),
                   jnp.stack([-w[..., 1], w[..., 0], z], -1)], -2)
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


def leg_positions(y, args):
    """(5, 3) hip, knee, ankle, toe and toe-end positions of one leg with increments y (4, 3).

    args: G0 (3, 3) the hip's global rotation, C (3, 3, 3) the relative rotations hip→knee,
    knee→ankle, ankle→toe, d (4, 3) each next joint's offset in its predecessor's frame, P (3,)."""
    import jax.numpy as jnp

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
    import jax.numpy as jnp

    x = leg_positions(y, args)
    w, h = args["w"], args["h"]
    goal = (w[0] * (x[2:4] - args["goal"]) / h).ravel()
    floor = w[1] * jnp.maximum(args["floor"] - x[2:5, 1], 0.0) / h
    return jnp.concatenate([goal, floor, w[2] * y.ravel()])


def _gauss_newton(fn, y0, args, steps: int):
    """`steps` damped Gauss–Newton steps on 0.5 |fn(y, args)|² from y0 (jittable, differentiable)."""
    import jax
    import jax.numpy as jnp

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
    import jax
    import jax.numpy as jnp

    def one(a):
        return _gauss_newton(leg_residuals, jnp.zeros((4, 3), a["P"].dtype), {**a, "w": args["w"], "h": args["h"]},
                             GN_STEPS)

    return jax.vmap(one)({k: v for k, v in args.items() if k not in ("w", "h")})


def _spec():
    import jax
    import jax.numpy as jnp

    shapes = {"G0": (CHUNK, 3, 3), "C": (CHUNK, 3, 3, 3), "d": (CHUNK, 4, 3), "P": (CHUNK, 3),
              "goal": (CHUNK, 2, 3), "floor": (CHUNK, 3), "w": (3,), "h": ()}
    return {k: jax.ShapeDtypeStruct(v, jnp.float32) for k, v in shapes.items()}


def _exported(folder: str):
    """The polish through a jax.export copy in `folder` (made there on first use): a fresh process
    then skips tracing it, and the persistent compilation cache skips compiling it. The copy is
    keyed by this file and the jax / jaxlib versions, and serves only the machine that made it."""
    import hashlib
    import re
    from pathlib import Path

    import jax
    import jaxlib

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


COMPILE_OPTIONS = {"xla_backend_optimization_level": 0}  # halves the compile; the run is as fast


def _polisher():
    """The compiled chunk solve: from the exported copy where AOT_ENV names a folder, else traced
    here; compiled with COMPILE_OPTIONS where the backend takes them."""
    if "fn" not in _POLISH:
        import jax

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


def rotvec_matrix_np(w) -> np.ndarray:
    """Numpy Rodrigues for rotation vectors (..., 3)."""
    th = np.linalg.norm(w, axis=-1)
    axis = w / np.maximum(th, 1e-12)[..., None]
    return axis_angle(axis, th)
