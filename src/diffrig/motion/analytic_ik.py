"""Analytic inverse kinematics for retargeting, for every frame at once (numpy).

1. `lower_root`: the smallest smooth drop of the root that lets both legs reach their ankle goals.
2. `two_bone`: for a limb root → middle → end chain, the middle joint bends so that the root → end
   distance is the goal's (law of cosines, in the limb's current bending plane), then the root
   joint swings the end onto the goal; optionally the end joint turns (minimal rotation) so that
   its child points at a second goal (the toe). All as rotation increments in each joint's local
   frame, so bone lengths stay exact.

Leg-frames the analytic pose leaves off their goals or under the floor (by more than POLISH_TOL)
are then polished in JAX (`ik.polish_legs`).
"""

from __future__ import annotations

import numpy as np

from .rotations import axis_angle, rotation_between

REACH = 0.999  # a limb reaches at most this fraction of its length (a straight knee has no plane)
FLOOR_MARGIN = 0.002  # the analytic toe turn keeps the toe end this × height above its clearance
POLISH_TOL = 1e-4  # leg-frames whose goals or floor the analytic pose misses by more (× height) are polished


def _local(G, R) -> np.ndarray:
    """The increment D in a joint's local frame equivalent to the global rotation R: G D = R G."""
    return np.swapaxes(G, -1, -2) @ R @ G


def _apply(R, pivot, x) -> np.ndarray:
    return pivot + np.einsum("fab,fb->fa", R, x - pivot)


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
