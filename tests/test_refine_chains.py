"""The refinement keeps every chain of the skeleton at a length of its own: the proportion terms
are scale-free, so without the length floor a chain can shrink to a point (the spine into the hips)."""

from __future__ import annotations

import numpy as np

import diffrig
from diffrig import discretize, embed, refine
from diffrig.refine_solve import LENGTH_FLOOR

from conftest import shared_file


def _stretch(sk, x, chain) -> float:
    """A chain's length ÷ the template's at the skeleton's scale (its total bone length ÷ the
    template's), the quantity the length floor bounds."""
    bones = [(q, j) for j, q in enumerate(sk.parents) if q >= 0]
    length = lambda p, pairs: sum(np.linalg.norm(p[j] - p[q]) for q, j in pairs)
    along = list(zip(chain[:-1], chain[1:]))
    scale = length(x, bones) / length(sk.positions, bones)
    return length(x, along) / (scale * length(sk.positions, along))


def test_the_torso_is_not_squeezed_into_the_hips(monkeypatch):
    """A MakeHuman shape turned by 0.15°, whose A* embedding (as it comes, before the head's tip is
    moved past the neck) puts the chest low: without the length floor the refinement shrinks
    hips → spine → chest to a point; with it the chain keeps LENGTH_FLOOR of the template's length."""
    from diffrig.mesh import mesh_from_arrays, read_arrays
    from diffrig.motion.rotations import axis_rotation

    v, f = read_arrays(str(shared_file("meshes/makehuman/mh_female_young/mh_female_young.obj")))
    m = mesh_from_arrays(v @ axis_rotation(0, np.radians(0.15)).T, f, path="turned.obj")
    sk = diffrig.humanoid()
    d = discretize.discretize(m.vertices, m.faces)
    monkeypatch.setattr(embed, "_fat_leaves_to_tips", lambda prob, placed: placed)
    start = embed.embed(d, sk, m.vertices).positions
    torso = [sk.index(n) for n in ("hips", "spine", "chest")]
    out = {}
    for w in (refine.DEFAULT_WEIGHTS["w_length"], 0.0):
        r = refine.refine(d, sk, start, m.vertices, m.faces, params=refine.default_params(sk, w_length=w))
        out[w] = _stretch(sk, np.asarray(r.positions), torso)
    print(f"\ntorso stretch by w_length (start {_stretch(sk, start, torso):.3f}): {out}")
    with_floor, without = out.values()
    assert with_floor > 0.95 * LENGTH_FLOOR
    assert without < 0.5 * LENGTH_FLOOR  # the case really collapses, and only the floor lifts it
