"""Small tilts: a character leaning to one side, levelled by its mirror plane, or leaning forward
or back, levelled by the floor it stands on.

The axis-aligned orientation test (`orientation.detect_orientation`) settles which axis is up; a scan or
a posed export often also leans a few degrees to its side (a roll about the forward axis). Then the
left/right split of the embedding (`embed`) and the sagittal terms of the refinement use a tilted
plane, and the rig fails. The roll is read from the body's mirror symmetry: the plane through the
vertices' centroid, its normal turned by θ about Z from +X, that best reflects the vertex cloud onto
itself (mean nearest-neighbour distance of the reflected samples, a k-d tree query per angle).
A forward or backward lean (a pitch about X) has no such plane; it is read from the floor: the
largest flat group of the convex hull's downward faces (the soles, a hem), confirmed by the body's
own axis (feet to the top of the head) leaning the same way.
"""

from __future__ import annotations

import numpy as np

from .mesh import Mesh
from .orientation import turned

ROLL_MIN = 2.0  # degrees: a smaller roll is left alone (tuning humanoids, untilted: ≤ 0.8°)
ROLL_GAIN = 0.7  # levelled only if the tilted plane's asymmetry is below this × the upright one's
# (tuning humanoids tilted by 5°: ≤ 0.35; the upright ones' best plane: ≥ 0.87, but human_male 0.40 at 0.1°)
ROLL_SPAN = 30.0  # degrees searched each way
SAMPLES = 1500
PITCH_MIN = 7.0  # degrees: the floor's slope left alone below this (tuning humanoids, untilted:
# ≤ 5.0°, MakeHuman shoes with heels)
PITCH_SPAN = 25.0  # degrees: hull faces steeper than this are no floor
FLOOR_SLAB = 0.25  # the floor is sought among the vertices in this lowest fraction of the height
FLOOR_AREA = 0.02  # the floor's area / the box's footprint, below which it is no floor (points)


def _asymmetry(p: np.ndarray, centre: np.ndarray, tree, degrees: float) -> float:
    """Mean distance from the samples reflected across the plane of normal (cos θ, sin θ, 0)
    through `centre` to the nearest sample."""
    t = np.radians(degrees)
    n = np.array([np.cos(t), np.sin(t), 0.0])
    return float(tree.query(p - 2.0 * ((p - centre) @ n)[:, None] * n)[0].mean())


def roll(vertices: np.ndarray) -> tuple[float, float]:
    """(θ in degrees, asymmetry at θ ÷ asymmetry at 0): the sideways lean of the mirror plane
    about Z, searched coarse (2.5°) then fine (0.25°); (0, 1) where no tilted plane does better
    than the upright one within ±3°."""
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, np.float64)
    rng = np.random.default_rng(0)
    p = v[rng.choice(len(v), min(SAMPLES, len(v)), replace=False)]
    centre = p.mean(axis=0)
    tree = cKDTree(p)
    at = lambda d: _asymmetry(p, centre, tree, d)
    a0 = at(0.0)
    if a0 <= 1e-12 or a0 <= min(at(-3.0), at(3.0)):
        return 0.0, 1.0
    coarse = np.arange(-ROLL_SPAN, ROLL_SPAN + 1e-9, 2.5)
    best = coarse[int(np.argmin([at(d) for d in coarse]))]
    fine = np.arange(best - 2.5, best + 2.5 + 1e-9, 0.25)
    scores = [at(d) for d in fine]
    k = int(np.argmin(scores))
    return float(fine[k]), float(scores[k] / a0)


def pitch(vertices: np.ndarray) -> tuple[float, float, float]:
    """(the floor's slope about X in degrees, the body axis's lean about X in degrees, the floor's
    area ÷ the box's footprint): the floor is the largest group of faces of the lowest FLOOR_SLAB's
    convex hull facing down within PITCH_SPAN whose normals agree to 1°; the body axis runs from the
    centroid of the lowest tenth of the vertices to that of the highest. A mesh turned by θ about X
    reads (−θ, θ)."""
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, np.float64)
    y = v[:, 1]
    t = (y - y.min()) / max(float(np.ptp(y)), 1e-12)
    low = v[t < FLOOR_SLAB]  # the hull's underside is the lowest slab's
    try:
        hull = ConvexHull(low)
    except (QhullError, ValueError):  # a flat slab (a box's four corners): no floor to read
        return 0.0, 0.0, 0.0
    n = hull.equations[:, :3]
    tri = low[hull.simplices]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    down = np.flatnonzero(n[:, 1] < -np.cos(np.radians(PITCH_SPAN)))
    if not len(down):
        return 0.0, 0.0, 0.0
    groups = (n[down] @ n[down].T) > np.cos(np.radians(1.0))
    totals = groups @ area[down]
    best = int(np.argmax(totals))
    normal = (area[down] * groups[best])[:, None] * n[down]
    normal = normal.sum(0)
    axis = v[t > 0.9].mean(0) - v[t < 0.1].mean(0)
    footprint = max(float(np.ptp(v[:, 0]) * np.ptp(v[:, 2])), 1e-12)
    return (float(np.degrees(np.arctan2(normal[2], -normal[1]))),
            float(np.degrees(np.arctan2(axis[2], axis[1]))), float(totals[best] / footprint))


def _about(axis: int, degrees: float) -> np.ndarray:
    from .motion.rotations import axis_rotation  # a tilted mesh only: not on every rig's import

    return axis_rotation(axis, np.radians(degrees))


def level(m: Mesh) -> Mesh:
    """`m` turned upright about Z if it leans to one side by at least ROLL_MIN degrees and its
    mirror plane says so clearly (ROLL_GAIN), and about X if its floor slopes by at least PITCH_MIN
    degrees and its body leans the same way; else `m` itself. The turns are recorded like an
    orientation fix (`Mesh.rotation`, the repairs), so the rig comes back in the file's frame."""
    theta, gain = roll(m.vertices)
    if abs(theta) >= ROLL_MIN and gain <= ROLL_GAIN:
        m = turned(m, _about(2, -theta),
                   f"leaning {abs(theta):.1f}° to its {'left' if theta < 0 else 'right'}, levelled by "
                   "its mirror plane")
    floor, body, area = pitch(m.vertices)
    leans = body * floor < 0 and abs(body) >= 0.5 * abs(floor)  # the body leans as the floor says
    if abs(floor) >= PITCH_MIN and area >= FLOOR_AREA and leans:
        m = turned(m, _about(0, floor),
                   f"leaning {abs(floor):.1f}° {'forward' if body > 0 else 'back'}, levelled by the "
                   "floor it stands on")
    return m
