"""Which way a humanoid mesh stands: its up and forward axes among the six signed coordinate axes.

`detect_orientation` reads them from the body's shape (lying down or not, the mirror-symmetric
left-right axis, the toes sticking forward, the feet wider than the head); `orientation_rotation`
turns the detected frame into diffrig's (+Y up, facing +Z, the character's left at +X); `turned`
and `settle_head` turn a loaded `Mesh` later, once the tilt or the embedding has decided.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .mesh import Mesh

HEAD_DOUBT = "the head may be at -Y"  # the doubt a +Y-up guess can keep (Orientation.head_in_question)


@dataclass(frozen=True)
class Orientation:
    """Detected axes of the character in the input frame (indices 0=X, 1=Y, 2=Z, with sign)."""

    up: tuple[int, int]  # (axis, sign)
    forward: tuple[int, int]
    ok: bool  # the file is already +Y up, facing +Z
    message: str
    sure: bool = True  # every cue agreed clearly (else `doubts` says which did not)
    doubts: tuple[str, ...] = ()
    head_evidence: float = 1.0  # `_up_sign` for the head at the detected up: > 0 agrees with it

    def as_dict(self) -> dict:
        names = "XYZ"
        fmt = lambda a: ("+" if a[1] > 0 else "-") + names[a[0]]
        return {"up": fmt(self.up), "forward": fmt(self.forward), "ok": self.ok, "sure": self.sure,
                "message": self.message, "doubts": list(self.doubts)}

    def head_in_question(self, reoriented: bool) -> bool:
        """Whether the head end is worth checking by embedding: the frame in use is thought
        upright (the file's, or the one applied) but the width cues are weak or against it."""
        upright = reoriented or self.ok or self.up == (1, 1)
        return upright and (HEAD_DOUBT in self.doubts or self.head_evidence < UP_SURE)


# Thresholds of the orientation test, fitted on the tuning sources of ../shared/data (their
# characters and their 24 axis-aligned rotations; benchmarks/corpus.py has the split).
LYING_RATIO = 0.6  # the Y extent below this fraction of the largest, and the smallest: lying down
MIRROR_SURE = 0.35  # lateral axis: its mirror gap below this fraction of the other candidate's
TOE_SURE = 0.05  # forward sign: feet reaching this fraction of the height further forward than back
UP_SURE = 0.3  # up sign: the width cues' evidence (see _up_sign) needed to turn a mesh over


def _mirror_gaps(p: np.ndarray, ext: np.ndarray) -> np.ndarray:
    """Mean gap between a sample of the points mirrored about each axis and the points (÷ extent)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    sample = p[rng.choice(len(p), size=min(len(p), 2000), replace=False)]
    mirrored = np.repeat(sample[None], 3, axis=0)
    for a in range(3):
        mirrored[a, :, a] *= -1
    # gaps are capped at 5 % of the extent: a larger one says "not the mirror axis" as well as its
    # exact value would, and the search for it is the slow part
    cap = 0.05 * ext.max()
    gap = cKDTree(p).query(mirrored.reshape(-1, 3), distance_upper_bound=cap, workers=-1)[0]
    return np.minimum(gap, cap).reshape(3, -1).mean(axis=1) / ext.max()


def _up_sign(p: np.ndarray, up: int, lr: int) -> float:
    """Evidence that the head is at +up (> 0) or at -up (< 0), in [-1, 1].

    Two cues of a standing humanoid: the feet at the bottom are spread wider than the head at the
    top, and the widest horizontal span (the arms, in T- or A-pose) lies above mid-height."""
    h = p[:, up]
    lo, hi = h.min(), h.max()
    t = (h - lo) / max(hi - lo, 1e-12)
    spread = lambda s: np.abs(p[s, lr]).mean() if s.any() else 0.0
    bottom, top = spread(t < 0.05), spread(t > 0.95)
    feet = (bottom - top) / max(bottom + top, 1e-12)
    bands = np.minimum((t * 20).astype(int), 19)
    width = np.zeros(20)
    np.maximum.at(width, bands, np.abs(p[:, lr]))
    arms = (np.argmax(width) + 0.5) / 20 - 0.5
    return float(np.clip(0.5 * feet + arms, -1, 1))


def detect_orientation(vertices: np.ndarray) -> Orientation:
    """Guess the up and forward axes of a standing humanoid, and whether the guess is sure.

    The file's +Y is taken as up unless the mesh is clearly lying down (its Y extent the smallest
    and well below the largest, or Y its mirror axis). The left-right axis is the horizontal one the body is most
    mirror-symmetric about; forward is the remaining one, its sign where the toes stick out of the
    lowest slab. Only a sure guess (`Orientation.sure`) is applied by default; anything else is
    reported as a doubt."""
    c = 0.5 * (vertices.min(0) + vertices.max(0))
    p = vertices - c
    ext = np.ptp(vertices, axis=0)
    gaps = _mirror_gaps(p, ext)
    doubts = []
    lying = ext[1] == ext.min() and ext[1] < LYING_RATIO * ext.max()
    on_side = gaps[1] < MIRROR_SURE * min(gaps[0], gaps[2])  # Y is the left-right axis
    if lying or on_side:
        others = [0, 2]
        if on_side:
            lr, up = 1, others[int(np.argmax(ext[others]))]  # the depth is the smallest extent
        else:
            lr = others[int(np.argmin(gaps[others]))]
            up = [a for a in others if a != lr][0]
        cue = _up_sign(p, up, lr)
        up_sign = 1 if cue >= 0 else -1
        evidence = abs(cue)
        if abs(cue) < UP_SURE:
            doubts.append("which end is the head is unclear")
    else:
        up, up_sign = 1, 1
        lr = 0 if gaps[0] <= gaps[2] else 2
        evidence = _up_sign(p, up, lr)
        if evidence < 0:  # head and feet look swapped: then the feet cue below is moot
            doubts.append(HEAD_DOUBT)
    fwd = 3 - up - lr
    if gaps[lr] > MIRROR_SURE * gaps[fwd]:
        doubts.append("the left-right axis is unclear (the body is not mirror-symmetric)")
    h = p[:, up] * up_sign
    foot = h < h.min() + 0.04 * ext[up]
    shin = (h > h.min() + 0.08 * ext[up]) & (h < h.min() + 0.2 * ext[up])
    z = p[:, fwd]
    shin_mid = np.median(z[shin]) if shin.any() else np.median(z)
    toe = ((z[foot].max() - shin_mid) - (shin_mid - z[foot].min())) / ext[up]
    fwd_sign = 1 if toe >= 0 else -1
    if abs(toe) < TOE_SURE:
        doubts.append("which way it faces is unclear")
    canonical = (up, up_sign) == (1, 1) and (fwd, fwd_sign) == (2, 1)
    names = "XYZ"
    fmt = lambda a, s: f"{'+-'[s < 0]}{names[a]}"
    msg = "upright, facing +Z" if canonical else (
        f"character appears to have up = {fmt(up, up_sign)} and forward = {fmt(fwd, fwd_sign)} "
        "(expected +Y up, facing +Z)")
    if canonical:  # the guess agrees with the file's frame: only a doubt about up remains
        doubts = [d for d in doubts if d == HEAD_DOUBT]
    return Orientation((up, up_sign), (fwd, fwd_sign), canonical, msg, sure=not doubts,
                       doubts=tuple(doubts), head_evidence=float(evidence))


def orientation_rotation(o: Orientation) -> np.ndarray:
    """Rotation R (rows = new axes) taking the detected frame to +Y up, +Z forward."""
    up = np.zeros(3)
    up[o.up[0]] = o.up[1]
    fw = np.zeros(3)
    fw[o.forward[0]] = o.forward[1]
    x = np.cross(up, fw)
    return np.stack([x, up, fw])


def turned(m: Mesh, turn: np.ndarray, why: str) -> Mesh:
    """`m` turned by `turn` (a rotation between signed axes) in its normalised frame, which keeps
    the box centred on the origin and its largest extent; then turned to face +Z where the
    orientation test is sure of that. `why` is recorded in the repairs."""
    head_up = detect_orientation(m.vertices @ turn.T)
    if not head_up.ok and head_up.sure and head_up.up == (1, 1):
        turn = orientation_rotation(head_up) @ turn
    doubts = tuple(d for d in head_up.doubts if d != HEAD_DOUBT)
    v = np.ascontiguousarray(m.vertices @ turn.T)
    v.flags.writeable = False
    o = replace(m.report.orientation, ok=False, doubts=doubts, sure=not doubts, message=why)
    report = replace(m.report, orientation=o, repairs=m.report.repairs + (f"re-oriented: {why}",))
    return replace(m, vertices=v, rotation=turn @ m.rotation, report=report)


def settle_head(m: Mesh, turn: np.ndarray | None) -> Mesh:
    """`m` with its doubt about which end is the head settled (by the embedding, see
    `embed.upside_down`): turned head up by `turn` (a half turn) if it was upside down, else
    (None) the doubt dropped."""
    if turn is not None:
        return turned(m, turn, "the character was upside down (its embedding fits far better "
                               "head down)")
    o = m.report.orientation
    doubts = tuple(d for d in o.doubts if d != HEAD_DOUBT)
    o = replace(o, doubts=doubts, sure=not doubts)
    return replace(m, report=replace(m.report, orientation=o))
