"""The landmark calibration after the refinement, split into its discrete part and its smooth part.

`plan` (numpy) decides, at the refined joints, everything that is piecewise constant: which loop of
the mesh's plane section each calibrated joint uses (the mesh edges that loop crosses), which joints
move at all (a skirt, an arm against the torso, a section that does not enclose the joint), and how
far each move is shortened to stay inside the mesh. `apply` computes the calibrated joints from the
refined ones and that plan with one code path for numpy and jax.numpy: the section's centroid and
radius are smooth functions of the joint and the section's normal (each crossing point slides along
its edge), so under JAX the calibration is differentiable wherever the plan does not change (almost
everywhere, like the medial field's trilinear cells). `refine.calibrate` is `apply(plan(...))` in
numpy; `diffrig.diff.joints` is the same `apply` in JAX after the refinement's solve.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..geometry import plane_cut, surface_queries, winding, winds_around

# Where rig makers put limb joints, learned on mh_base ONLY (the dev mesh; the other MakeHuman shapes
# and CesiumMan are held out). Knees, elbows and ankles: the ground-truth joint relative to the
# centroid of the limb's cross-section through the refined joint (the plane perpendicular to the
# limb's chord, e.g. hip → ankle for the knee), in units of that section's radius, in the limb's frame
# (along the chord, forward, lateral; the character's left side, mirrored for the right). Elbows sit
# back and towards the shoulder, ankles behind the shin's centre. Shoulders (humerus heads, inside
# the torso, no limb section): a fixed offset from the refined joint in units of the mesh height.
# The root (hips) is centred in the pelvis's horizontal section, with no offset. The hip joints
# (thigh heads) were tried and every correction made the held-out error worse, so they are left alone.
SECTION_OFFSETS = {
    "knee": (("hip", "ankle"), (-0.098, 0.155, -0.043)),
    "elbow": (("shoulder", "wrist"), (-0.756, -0.543, -0.006)),
    "ankle": (("knee", "ankle"), (0.027, -0.343, 0.043)),
}
HEIGHT_OFFSETS = {"shoulder": (0.0028, 0.0253, -0.0012)}
LEVEL_CENTRED = ("hips", "neck")  # central joints moved to the centroid of their horizontal section
# The other central joints go onto the midline (the centred hips' x; the refinement only pulls them
# there softly), the spine also onto the chord from the hips to the chest: in a wide torso the medial
# surface is a sheet, and the refined spine wanders along it.
MIDLINE = ("chest", "head", "spine")  # the spine last: its chord ends at the corrected chest
ON_CHORD = {"spine": ("hips", "chest")}
SCALES = (1.0, 0.75, 0.5, 0.25)  # the inside step's tries (`_inside_scale`)
UP = (0.0, 1.0, 0.0)


@dataclass(frozen=True)
class Move:
    """One joint's move. kind: 'level' (to its horizontal section's centroid), 'limb' (to its
    section across the chord a → b plus offset × radius in the limb frame, mirrored by sx),
    'height' (offset × height, mirrored by sx) or 'midline' (x onto the hips' x, and onto the
    chord a → b where a ≥ 0); scale: the fraction of the step taken. ends: (m, 2, 2, 3) the corner
    coordinates of the mesh edges crossed by the section's m segments (level and limb moves)."""

    kind: str
    joint: int
    scale: float
    a: int = -1
    b: int = -1
    sx: float = 1.0
    offset: tuple = (0.0, 0.0, 0.0)
    ends: object = None


@dataclass(frozen=True)
class Calibration:
    """The calibration's plan for one refined skeleton: its moves in order, the mesh height and the
    hips' index (-1: no midline moves). A pytree under JAX (`diffrig.diff` registers it): the edge
    corners are its leaves, the rest is its static structure."""

    moves: tuple
    height: float
    hips: int = -1


# ------------------------------------------------------------------------------ the smooth part
def _unit(v, xp):
    return v / xp.sqrt((v * v).sum(-1, keepdims=True) + 1e-30)


def section(ends, point, normal, xp=np):
    """(centroid (3,), radius) of the loop whose segments cross the edges `ends` (m, 2, 2, 3), for
    the plane through `point` with `normal` (`mesh.plane_sections`' perimeter-weighted centroid and
    mean distance from it)."""
    n = _unit(normal, xp)
    s = ((ends - point) * n).sum(-1)  # (m, 2, 2) signed heights of the corners
    t = s[..., 0] / (s[..., 0] - s[..., 1])
    seg = ends[..., 0, :] + t[..., None] * (ends[..., 1, :] - ends[..., 0, :])  # (m, 2, 3)
    length = xp.sqrt(((seg[:, 1] - seg[:, 0]) ** 2).sum(-1) + 1e-30)
    mid = 0.5 * (seg[:, 0] + seg[:, 1])
    c = (mid * length[:, None]).sum(0) / length.sum()
    r = (xp.sqrt(((mid - c) ** 2).sum(-1) + 1e-30) * length).sum() / length.sum()
    return c, r


def limb_frame(chord, sx: float, xp=np):
    """Rows: along the chord, forward (+Z made perpendicular), lateral; x mirrored by sx."""
    t = _unit(chord * xp.asarray([sx, 1.0, 1.0]), xp)
    fwd = xp.asarray([0.0, 0.0, 1.0]) - t[2] * t
    fwd = fwd / xp.maximum(xp.sqrt((fwd * fwd).sum()), 1e-12)
    return xp.stack([t, fwd, xp.cross(t, fwd)])


def _put(x, j: int, value, xp):
    if xp is np:
        x = x.copy()
        x[j] = value
        return x
    return x.at[j].set(value)


def step_of(move: Move, x0, x, height: float, mid_x, xp=np, sec=None):
    """The full step (3,) of `move` from the refined joints x0 (level, limb, height moves) or the
    joints calibrated so far x (midline moves). sec: the move's `section` if already computed."""
    j = move.joint
    mirror = xp.asarray([move.sx, 1.0, 1.0])
    if move.kind == "level":
        c, _ = section(move.ends, x0[j], xp.asarray(UP), xp)
        return c - x0[j]
    if move.kind == "limb":
        chord = x0[move.b] - x0[move.a]
        c, r = section(move.ends, x0[j], chord, xp) if sec is None else sec
        return c - x0[j] + mirror * (limb_frame(chord, move.sx, xp).T @ (xp.asarray(move.offset) * r))
    if move.kind == "height":
        return mirror * xp.asarray(move.offset) * height
    target = x[j]
    if move.a >= 0:
        a, b = x[move.a], x[move.b]
        u = b - a
        target = a + xp.clip((x[j] - a) @ u / xp.maximum(u @ u, 1e-12), 0.0, 1.0) * u
    target = xp.concatenate([xp.reshape(mid_x, (1,)), target[1:]])
    return target - x[j]


def apply(x0, cal: Calibration, xp=np):
    """The calibrated joints (n, 3) from the refined ones x0 and the plan `cal`; numpy or jax.numpy
    (xp), the same arithmetic."""
    x = x0
    mid_x = None
    for move in cal.moves:
        if move.kind == "midline" and mid_x is None:
            mid_x = x[cal.hips, 0]
        base = x if move.kind == "midline" else x0
        if move.scale == 0.0:
            continue
        x = _put(x, move.joint, base[move.joint] + move.scale * step_of(move, x0, x, cal.height, mid_x, xp), xp)
    return x


# ------------------------------------------------------------------------------ the discrete part
def enclosing_edges(vertices, faces, point, normal):
    """The crossed edges' corners (m, 2, 2, 3) of the shortest loop of the plane section through
    `point` that winds around it (`geometry.enclosing_section`'s loop), or None."""
    point = np.asarray(point, np.float64)
    cut = plane_cut(vertices, faces, point, normal)
    if cut is None:
        return None
    edges, seg, label, basis = cut
    best, best_len = None, np.inf
    for loop in np.unique(label):
        p = seg[label == loop]
        length = np.linalg.norm(p[:, 1] - p[:, 0], axis=1).sum()
        if length <= 0.0 or length >= best_len:
            continue
        if winds_around(winding(p, point, basis)):
            best, best_len = edges[label == loop], length
    return None if best is None else np.asarray(vertices, np.float64)[best]


def _inside_scale(p, step, depth_at) -> float:
    """The largest of SCALES whose step keeps a quarter of p's depth, else 0."""
    depth = max(float(depth_at(p[None])[0]), 0.0)
    for scale in SCALES:
        if float(depth_at((p + scale * step)[None])[0]) >= 0.25 * depth:
            return scale
    return 0.0


def plan(positions, sk, vertices, faces, depth_at, sections: dict = SECTION_OFFSETS,
         heights: dict = HEIGHT_OFFSETS, level: tuple = LEVEL_CENTRED, midline: tuple = MIDLINE,
         chords: dict = ON_CHORD) -> Calibration:
    """The calibration of the refined joints `positions` (normalised frame) of skeleton `sk` in the
    mesh: the joints named `left_<key>` / `right_<key>` (default template names) go to where rig
    makers put them (see SECTION_OFFSETS). A limb joint whose section does not enclose it, whose
    section is also its mirror joint's (one loop around both legs: a skirt) or lies towards the
    body's midline (an arm against the torso), stays; a move that would bring a joint within a
    quarter of its depth of the surface is shortened. The hips and the neck go to the centroid of
    their horizontal section; last, the other central joints go onto the midline through the
    centred hips, the spine onto the chord from the hips to the chest, unless that would take them
    out of the mesh. Templates without such names are unchanged."""
    return planned(positions, sk, vertices, faces, depth_at, sections, heights, level, midline, chords)[0]


def planned(positions, sk, vertices, faces, depth_at, sections: dict = SECTION_OFFSETS,
            heights: dict = HEIGHT_OFFSETS, level: tuple = LEVEL_CENTRED, midline: tuple = MIDLINE,
            chords: dict = ON_CHORD) -> tuple:
    """(`plan`'s Calibration, the calibrated joints): the joints as `apply` computes them (the same
    steps in the same order, found while planning)."""
    x0 = np.asarray(positions, np.float64)
    height = float(np.ptp(np.asarray(vertices)[:, 1]))
    names = set(sk.names)
    moves: list[Move] = []
    x = x0

    def take(m: Move, p, step, base):
        nonlocal x
        m = _scaled(m, p, step, depth_at)
        moves.append(m)
        if m.scale != 0.0:
            x = _put(x, m.joint, base[m.joint] + m.scale * step, np)

    for key in level:
        if key in names:
            j = sk.index(key)
            ends = enclosing_edges(vertices, faces, x0[j], UP)
            if ends is not None:
                m = Move("level", j, 1.0, ends=ends)
                take(m, x0[j], step_of(m, x0, x0, height, None), x0)
    sides = (("left_", 1.0), ("right_", -1.0))
    mid = float(x0[sk.index("hips"), 0]) if "hips" in names else 0.0
    for key, ((a, b), off) in sections.items():
        found = []
        for side, sx in sides:
            if {side + key, side + a, side + b} <= names:
                j, ia, ib = sk.index(side + key), sk.index(side + a), sk.index(side + b)
                ends = enclosing_edges(vertices, faces, x0[j], x0[ib] - x0[ia])
                if ends is None:
                    continue
                c, r = section(ends, x0[j], x0[ib] - x0[ia])
                # a limb's section stays on the limb's side of the body; one whose centroid is near
                # the midline also holds the torso or the other limb (an arm resting on the hip)
                if abs(c[0] - mid) >= 0.5 * abs(x0[j, 0] - mid):
                    found.append((Move("limb", j, 1.0, ia, ib, sx, tuple(off), ends), c, r))
        if len(found) == 2:
            (_, cl, rl), (_, cr, rr) = found
            if np.linalg.norm(cl - cr) < 0.5 * min(rl, rr):
                continue  # one loop around both (legs in a skirt, knees together): no limb section
        for m, c, r in found:
            take(m, x0[m.joint], step_of(m, x0, x0, height, None, sec=(c, r)), x0)
    for side, sx in sides:
        for key, off in heights.items():
            if side + key in names:
                m = Move("height", sk.index(side + key), 1.0, sx=sx, offset=tuple(off))
                take(m, x0[m.joint], step_of(m, x0, x0, height, None), x0)
    hips = -1
    if "hips" in names:
        inside = lambda q: bool(surface_queries(vertices, faces).inside(q[None])[0])
        hips = sk.index("hips")
        mid_x = x[hips, 0]
        for key in midline:
            if key not in names:
                continue
            j = sk.index(key)
            a, b = (sk.index(n) for n in chords[key]) if key in chords and set(chords[key]) <= names else (-1, -1)
            m = Move("midline", j, 1.0, a, b)
            step = step_of(m, x0, x, height, mid_x)
            scaled = _scaled(m, x[j], step, depth_at)
            if scaled.scale and not (inside(x[j] + scaled.scale * step) or not inside(x[j])):
                m = Move("midline", j, 0.0, a, b)  # never out of the mesh (a head at a thin neck's back)
            else:
                m = scaled
            moves.append(m)
            if m.scale != 0.0:
                x = _put(x, j, x[j] + m.scale * step, np)
    return Calibration(tuple(moves), height, hips), x


def _scaled(move: Move, p, step, depth_at) -> Move:
    return replace(move, scale=_inside_scale(p, step, depth_at))
