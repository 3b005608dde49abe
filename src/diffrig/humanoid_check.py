"""Is it a humanoid? Only what clearly is not one is refused; everything else is rigged.

Three plain measurements of the upright mesh and its embedding, each with a threshold fitted on the
tuning sources of ../shared/data (benchmarks/corpus.py) and set well clear of every tuning humanoid:

- supports: separate pieces of the solid in the lowest slab (two feet, or one hem; a chair or a
  quadruped stands on four);
- length: extent front to back against height (a quadruped is longer than tall);
- arms: how far the embedded hands reach sideways from the chest, against the height and against
  the feet's spread (an armless walker has none to reach with), refused only where the mesh shows
  none either (its upper half no wider than its lower half: arms too thin to embed still widen it).
  Only for templates with the default arm joints: a custom template without arms (legs only) is
  not asked for them;
- legs: the embedded toe tips' height above the floor (a walker whose legs stand apart from its
  body has its toes put inside the body, far above the ground); with the default arm joints only;
- a head, where no embedding was found: the top of the mesh narrower than its widest part (a box
  or a ball has none);
- solidity: the solid's volume against its convex hull's (a box or a ball fills its hull; a body
  with limbs does not).
"""

from __future__ import annotations

import numpy as np

SUPPORT_SLAB = 0.08  # the lowest slab: this fraction of the solid's height
SUPPORT_MIN = 0.05  # a support: at least this fraction of the slab's largest piece
MAX_SUPPORTS = 2  # tuning humanoids: 2 (feet) or 1 (a hem); the tuning quadruped: 4
MAX_LENGTH = 1.2  # depth / height; tuning humanoids ≤ 0.50, the tuning quadruped 2.1
MIN_REACH = 0.08  # hand's sideways reach / height; tuning humanoids ≥ 0.20 (0.4× that)
MIN_HAND_TOE = 0.2  # hand tip to toe tip / height; tuning humanoids ≥ 0.4 (hands above the hips)
MIN_HAND_SPAN = 0.6  # hand tip's sideways reach / the farther toe tip's; tuning humanoids ≥ 1.68,
# the tuning quadruped 0.25 (a walker's "hands" put on its body between wide-set legs)
MIN_SPREAD = 1.2  # upper half's width / lower half's, below which a mesh shows no arms; tuning
# humanoids with their arms out ≥ 1.8 (with them down, their hands reach ≥ 0.20 anyway)
MAX_TOE_HEIGHT = 0.3  # the lower toe tip's height above the floor / height; tuning humanoids ≤ 0.01,
# the template's knees at 0.26: toes above them stand on no leg
HEAD_SLAB = 0.12  # the top slab, as a fraction of the height
MAX_HEAD_WIDTH = 0.5  # its width / the widest slab's; tuning humanoids ≤ 0.3, a box 1
MAX_SOLIDITY = 0.8  # solid volume / convex hull volume; a box or a ball ≈ 1


def supports(inside: np.ndarray) -> int:
    """Separate pieces (seen from above) of the lowest SUPPORT_SLAB of a voxel solid (x, y, z)."""
    import scipy.ndimage as ndi

    rows = np.flatnonzero(inside.any(axis=(0, 2)))
    if not len(rows):
        return 0
    depth = max(1, int(round(SUPPORT_SLAB * len(rows))))
    slab = inside[:, rows[0]:rows[0] + depth, :].any(axis=1)
    labels, n = ndi.label(slab)
    if not n:
        return 0
    sizes = np.bincount(labels.ravel())[1:]
    return int((sizes >= SUPPORT_MIN * sizes.max()).sum())


def arm_score(names, positions: np.ndarray, height: float) -> float | None:
    """How well the embedded hands stand for arms: the smallest, over both sides, of the hand tip's
    sideways distance from the chest ÷ (MIN_REACH × height) and ÷ (MIN_HAND_SPAN × the farther toe
    tip's), and its distance from the toe tip of its side ÷ (MIN_HAND_TOE × height) (a hand put on
    a leg, or inside the span of the legs, is no arm); below 1, no arms were found. None without
    the default template's arm and leg joints."""
    need = ("chest", "left_hand_end", "right_hand_end", "left_toe_end", "right_toe_end")
    if not all(n in names for n in need):
        return None
    p = {n: positions[list(names).index(n)] for n in need}
    toes = max(abs(p[f"{s}_toe_end"][0] - p["chest"][0]) for s in ("left", "right"))
    scores = []
    for side in ("left", "right"):
        hand = p[f"{side}_hand_end"]
        reach = abs(hand[0] - p["chest"][0])
        scores.append(min(reach / (MIN_REACH * height), reach / max(MIN_HAND_SPAN * toes, 1e-12),
                          np.linalg.norm(hand - p[f"{side}_toe_end"]) / (MIN_HAND_TOE * height)))
    return float(min(scores))


def toe_height(names, positions: np.ndarray, vertices: np.ndarray) -> float | None:
    """The lower embedded toe tip's height above the mesh's lowest point ÷ the mesh's height; None
    without the default template's toe joints."""
    toes = [list(names).index(n) for n in ("left_toe_end", "right_toe_end") if n in names]
    if len(toes) < 2:
        return None
    y = vertices[:, 1]
    return float((positions[toes, 1].min() - y.min()) / max(float(np.ptp(y)), 1e-12))


def spread(vertices: np.ndarray) -> float:
    """Width (along X) of the mesh's upper half ÷ the width of its lower half."""
    y = vertices[:, 1]
    upper = y > y.min() + 0.5 * np.ptp(y)
    return float(np.ptp(vertices[upper, 0]) / max(np.ptp(vertices[~upper, 0]), 1e-12))


def head_width(vertices: np.ndarray) -> float:
    """Width (along X) of the top HEAD_SLAB of the mesh ÷ the width of its widest such slab."""
    y = vertices[:, 1]
    t = (y - y.min()) / max(np.ptp(y), 1e-12)
    bands = np.minimum((t / HEAD_SLAB).astype(int), int(np.ceil(1 / HEAD_SLAB)) - 1)
    lo = np.full(bands.max() + 1, np.inf)
    hi = np.full(bands.max() + 1, -np.inf)
    np.minimum.at(lo, bands, vertices[:, 0])
    np.maximum.at(hi, bands, vertices[:, 0])
    width = np.where(hi >= lo, hi - lo, 0.0)
    return float(width[-1] / max(width.max(), 1e-12))


def solidity(vertices: np.ndarray, inside: np.ndarray, spacing: float) -> float:
    """Volume of the voxel solid ÷ volume of the vertices' convex hull."""
    from scipy.spatial import ConvexHull

    try:
        hull = ConvexHull(vertices).volume
    except Exception:  # flat or degenerate point sets have no hull volume
        return 0.0
    return float(inside.sum() * spacing**3 / max(hull, 1e-12))


def refusal(vertices: np.ndarray, inside: np.ndarray, names, positions: np.ndarray,
            embedded: bool = True, spacing: float | None = None,
            orientation_doubt: bool = False) -> str | None:
    """Why this upright mesh (normalised frame) is clearly not a humanoid, or None; embedded:
    whether the search found an embedding (else the template was only fitted to the box);
    spacing: the voxel size of `inside`; orientation_doubt: the file's frame was kept unsure."""
    why = _refusal(vertices, inside, names, positions, embedded, spacing)
    if why and orientation_doubt:
        why += " (if it is a humanoid lying down or upside down, rerun with --fix-orientation)"
    return why


def _refusal(vertices, inside, names, positions, embedded, spacing) -> str | None:
    ext = np.ptp(vertices, axis=0)
    height = max(float(ext[1]), 1e-12)
    expected = "diffrig rigs two-legged characters with arms, standing upright"
    n = supports(inside)
    if n > MAX_SUPPORTS:
        return (f"not a humanoid: it stands on {n} separate supports (a four-legged animal or "
                f"furniture?); {expected}")
    if ext[2] > MAX_LENGTH * height:
        return (f"not a humanoid: it is {ext[2] / height:.1f}× longer front to back than tall "
                f"(a four-legged animal?); {expected}")
    if spacing is not None and solidity(vertices, inside, spacing) > MAX_SOLIDITY:
        return f"not a humanoid: it is a convex blob (no limbs stand out of it); {expected}"
    if not embedded and head_width(vertices) > MAX_HEAD_WIDTH:
        return (f"not a humanoid: no skeleton embedding was found and nothing on top is narrower "
                f"than the body (no head); {expected}")
    toes = toe_height(names, positions, vertices) if embedded else None
    arms = arm_score(names, positions, height)
    if toes is not None and toes > MAX_TOE_HEIGHT and arms is not None:
        return (f"not a humanoid: no legs reach the ground (the feet found are {toes:.0%} of the "
                f"height above it; legs missing or apart from the body?); {expected}, or give a "
                f"template that fits it (--template)")
    if arms is not None and arms < 1 and spread(vertices) < MIN_SPREAD:
        return (f"not a humanoid: no arms were found (no hands away from the chest and the legs); "
                f"{expected}, or give a template without arms (--template)")
    return None


def doubts(vertices: np.ndarray, names, positions: np.ndarray) -> list[str]:
    """What looks wrong in a rig that was not refused."""
    out = []
    arms = arm_score(names, positions, max(float(np.ptp(vertices[:, 1])), 1e-12))
    if arms is not None and arms < 1:
        out.append("the hands were not found outside the torso (arms too thin or apart from the body?)")
    toes = toe_height(names, positions, vertices)
    if toes is not None and toes > MAX_TOE_HEIGHT:
        out.append(f"the feet were not found near the ground ({toes:.0%} of the height above it; "
                   "legs apart from the body?)")
    return out
