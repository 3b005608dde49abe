"""Small tilts: a character leaning to one side, levelled by its mirror plane.

The axis-aligned orientation test (`orientation.detect_orientation`) settles which axis is up; a scan or
a posed export often also leans a few degrees to its side (a roll about the forward axis). Then the
left/right split of the embedding (`embed`) and the sagittal terms of the refinement use a tilted
plane, and the rig fails. The roll is read from the body's mirror symmetry: the plane through the
vertices' centroid, its normal turned by θ about Z from +X, that best reflects the vertex cloud onto
itself (mean nearest-neighbour distance of the reflected samples, a k-d tree query per angle).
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


def level(m: Mesh) -> Mesh:
    """`m` turned upright about Z if it leans to one side by at least ROLL_MIN degrees and its
    mirror plane says so clearly (ROLL_GAIN); else `m` itself. The turn is recorded like an
    orientation fix (`Mesh.rotation`, the repairs), so the rig comes back in the file's frame."""
    theta, gain = roll(m.vertices)
    if abs(theta) < ROLL_MIN or gain > ROLL_GAIN:
        return m
    from .motion.rotations import axis_rotation  # a tilted mesh only: not on every rig's import

    return turned(m, axis_rotation(2, np.radians(-theta)),
                  f"leaning {abs(theta):.1f}° to its {'left' if theta < 0 else 'right'}, levelled by its "
                  "mirror plane")
