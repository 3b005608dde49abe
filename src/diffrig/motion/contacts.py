"""Foot contacts: which source foot joints are planted, and where each target foot joint should be.

Every foot joint (ankle = heel, toe) has its own contacts, so a heel that lifts while the toe stays
down (heel-off) and a run's flight phase (no joint planted) come out as the actor's feet do them.
Thresholds are in seconds and in fractions of the actor's height, never in frames, and speed is
also measured over a fixed span of time, so a clip at 30 fps and the same at 120 fps give about the
same contacts.

The goal of a target foot joint is its free path (where the proportional character would put it)
plus an offset that holds it at its anchor (the mean of its free path over the contact, moved to
where the foot bone can also hold the foot's other joint) while planted; the offset is interpolated across the gaps between contacts and faded in and out with a
smoothstep over RAMP_S, so a contact starts and ends without a jump in position or speed.
"""

from __future__ import annotations

import numpy as np

CONTACT_SPEED = 0.05  # planted: slower than this × actor height per second ...
CONTACT_HEIGHT = 0.02  # ... and within this × actor height of the joint's low height
LOW_PERCENTILE = 2.0  # a joint's low height: this percentile of its height over the clip
GAP_S = 0.05  # gaps in a joint's contact shorter than this are closed (noise at high frame rates)
SPEED_SPAN_S = 1.0 / 15.0  # detection also measures speed over this span (two frames at 30 fps)
RAMP_S = 0.15  # the hold fades in before and out after a contact over this many seconds


def horizontal_speed(x: np.ndarray, frame_time: float, span_s: float | None = None) -> np.ndarray:
    """(F, ...) horizontal speed of points x (F, ..., 3) per second: central differences, one-sided
    at the ends; with span_s, over ±span_s / 2 (a whole number of frames, at least one), so that
    the speed of a noisy joint does not grow with the frame rate."""
    F = len(x)
    k = 1 if span_s is None else max(int(round(span_s / (2.0 * frame_time))), 1)
    if k > 1 and F > 2 * k:
        i = np.arange(F)
        lo, hi = np.maximum(i - k, 0), np.minimum(i + k, F - 1)
        d = np.linalg.norm(x[hi][..., [0, 2]] - x[lo][..., [0, 2]], axis=-1)
        return d / ((hi - lo) * frame_time).reshape((F,) + (1,) * (d.ndim - 1))
    if F < 2:
        return np.zeros(x.shape[:-1])
    d = np.linalg.norm(np.diff(x[..., [0, 2]], axis=0), axis=-1) / frame_time
    if F == 2:
        return np.concatenate([d, d])
    return np.concatenate([d[:1], 0.5 * (d[1:] + d[:-1]), d[-1:]])


def planted(x: np.ndarray, frame_time: float, height: float, span_s: float | None = None) -> np.ndarray:
    """(F, k) whether each of k joints (positions x (F, k, 3), +Y up) is planted: within
    CONTACT_HEIGHT × height of its low height and horizontally slower than CONTACT_SPEED × height/s
    (the speed between neighbouring frames, or over span_s: `horizontal_speed`)."""
    x = np.asarray(x, np.float64)
    low = np.percentile(x[..., 1], LOW_PERCENTILE, axis=0)
    slow = horizontal_speed(x, frame_time, span_s) < CONTACT_SPEED * height
    return (x[..., 1] <= low + CONTACT_HEIGHT * height) & slow


def detect(x: np.ndarray, frame_time: float, height: float) -> np.ndarray:
    """(F, k) the contacts the retargeting holds: `planted` between neighbouring frames (the
    measure's definition) or over SPEED_SPAN_S (the same at any frame rate), gaps up to GAP_S
    closed."""
    p = planted(x, frame_time, height) | planted(x, frame_time, height, SPEED_SPAN_S)
    return close_gaps(p, int(round(GAP_S / frame_time)))


def intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    """The runs [start, stop) where a boolean sequence is true."""
    m = np.r_[False, np.asarray(mask, bool), False]
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def close_gaps(mask: np.ndarray, frames: int) -> np.ndarray:
    """mask (F, k) with interior gaps of at most `frames` frames filled."""
    out = np.asarray(mask, bool).copy()
    if frames <= 0:
        return out
    for c in range(out.shape[1]):
        runs = intervals(out[:, c])
        for (_, e), (s, _) in zip(runs[:-1], runs[1:]):
            if s - e <= frames:
                out[e:s, c] = True
    return out


def hold_weights(mask: np.ndarray, frame_time: float) -> np.ndarray:
    """(F, k) in [0, 1]: 1 on planted frames, falling to 0 with a smoothstep over RAMP_S before each
    contact starts and after it ends."""
    mask = np.asarray(mask, bool)
    F, k = mask.shape
    n = max(RAMP_S / frame_time, 1.0)
    t = np.arange(F)
    out = np.zeros((F, k))
    for c in range(k):
        idx = np.flatnonzero(mask[:, c])
        if not len(idx):
            continue
        pos = np.searchsorted(idx, t)
        before = np.where(pos > 0, t - idx[np.maximum(pos - 1, 0)], np.inf)
        after = np.where(pos < len(idx), idx[np.minimum(pos, len(idx) - 1)] - t, np.inf)
        s = np.clip(1.0 - np.minimum(before, after) / n, 0.0, 1.0)
        out[:, c] = s * s * (3.0 - 2.0 * s)
    return out


def hold_offsets(free: np.ndarray, mask: np.ndarray, floor_min) -> np.ndarray:
    """(F, k, 3) offset from each joint's free path (F, k, 3) to its anchor: inside a contact the
    anchor (the free path's mean over the contact, raised to floor_min (k,)) minus the free path;
    across a gap, linear between the offsets at the gap's two ends; constant before the first and
    after the last contact; zero for a joint that is never planted."""
    F, k, _ = free.shape
    out = np.zeros((F, k, 3))
    t = np.arange(F, dtype=np.float64)
    for c in range(k):
        runs = intervals(mask[:, c])
        if not runs:
            continue
        known = np.zeros(F, bool)
        for s, e in runs:
            a = free[s:e, c].mean(axis=0)
            a[1] = max(a[1], floor_min[c])
            out[s:e, c] = a - free[s:e, c]
            known[s:e] = True
        idx = np.flatnonzero(known)
        for d in range(3):
            out[:, c, d] = np.interp(t, idx, out[idx, c, d])
    return out


def foot_offsets(free: np.ndarray, mask: np.ndarray, floor_min, length: float) -> np.ndarray:
    """`hold_offsets` for one foot's ankle and toe (free (F, 2, 3), mask (F, 2), floor_min (2,))
    with anchors the foot bone (of `length`) can hold at once: contacts are settled in the order
    they start, and one that starts while the other joint is held gets its anchor on the sphere of
    radius `length` around that joint's anchor."""
    F = len(free)
    runs = sorted((s, c, e) for c in range(2) for s, e in intervals(mask[:, c]))
    anchor = [np.full((F, 3), np.nan), np.full((F, 3), np.nan)]
    for s, c, e in runs:
        a = free[s:e, c].mean(axis=0)
        a[1] = max(a[1], floor_min[c])
        other = anchor[1 - c][s]
        if not np.isnan(other[0]):
            a = on_sphere(other[None], a[None], length, floor_min[c])[0]
        anchor[c][s:e] = a
    out = np.zeros((F, 2, 3))
    t = np.arange(F, dtype=np.float64)
    for c in range(2):
        known = ~np.isnan(anchor[c][:, 0])
        if not known.any():
            continue
        idx = np.flatnonzero(known)
        out[idx, c] = anchor[c][idx] - free[idx, c]
        for d in range(3):
            out[:, c, d] = np.interp(t, idx, out[idx, c, d])
    return out


def on_sphere(center, point, radius: float, floor: float) -> np.ndarray:
    """(F, 3) the points at `radius` from center (F, 3) in the direction of point (F, 3); one that
    would be below `floor` is raised to it on the sphere, keeping its horizontal heading."""
    d = point - center
    out = center + radius * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    low = out[:, 1] < floor
    if low.any():
        dy = np.clip(floor - center[low, 1], -radius, radius)
        hz = d[low][:, [0, 2]]
        hz = hz / np.maximum(np.linalg.norm(hz, axis=1, keepdims=True), 1e-12)
        r = np.sqrt(np.maximum(radius ** 2 - dy ** 2, 0.0))
        out[low] = center[low] + np.stack([hz[:, 0] * r, dy, hz[:, 1] * r], 1)
    return out


def foot_goals(free_ankle, free_toe, w_ankle, w_toe, off_ankle, off_toe, length: float,
               floor_ankle: float, floor_toe: float):
    """Goals (F, 3) for one foot's ankle and toe, consistent with the foot bone's length.

    free_*: the joints' free paths (F, 3); w_*: hold weights (F,); off_*: hold offsets (F, 3);
    length: the ankle → toe distance. The ankle goes to its held path; the toe to its own held path
    where planted, else it keeps the free foot's direction from the ankle; a planted toe pulls an
    ankle that is not planted onto the sphere of radius `length` around it, so the heel pivots
    about the toe (heel-off)."""
    ga = free_ankle + w_ankle[:, None] * off_ankle
    ga[:, 1] = np.maximum(ga[:, 1], floor_ankle)
    gt = ga + (free_toe - free_ankle)
    held = free_toe + off_toe
    gt += w_toe[:, None] * (held - gt)
    gt[:, 1] = np.maximum(gt[:, 1], floor_toe)
    d = ga - gt
    pivoted = gt + length * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    # how far the ankle goes onto the sphere: 1 while the toe is planted and the ankle is not fully,
    # 0 while the ankle is planted and the toe is not fully (each held joint keeps its anchor)
    den = 1.0 - w_ankle * w_toe
    pull = np.where(den > 1e-9, w_toe * (1.0 - w_ankle) / np.maximum(den, 1e-9), 1.0)
    ga = ga + pull[:, None] * (pivoted - ga)
    # the toe where the foot can put it: on the sphere around the ankle, and not below its floor
    toe = on_sphere(ga, gt, length, floor_toe)
    return ga, toe
