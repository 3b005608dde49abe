"""The rigging core on the shared characters of many sources: what must rig, what must be refused.

The characters come from ../shared/data (benchmarks/corpus.py gives each its source and split);
each test names the case it stands for (multi-part game models, long dresses, non-humanoids).
"""

from __future__ import annotations

import numpy as np
import pytest

import diffrig
from diffrig import discretize as disc_mod
from diffrig.pipeline import RigError

from conftest import shared_file

DRESS = "meshes/dress_hair/q_women_formal/q_women_formal.obj"
MULTIPART = "meshes/adult_tpose/q_men_beach/q_men_beach.obj"
T_POSE = "meshes/adult_tpose/m2m_quaternius_male/m2m_quaternius_male.obj"


def _joint(r, name):
    return r.positions[r.skeleton.index(name)]


def _sides_ok(r):
    """Every left joint at +X of its right mirror (input frame is upright, facing +Z here)."""
    for name in r.skeleton.names:
        if name.startswith("left_"):
            assert _joint(r, name)[0] > _joint(r, "right_" + name[5:])[0], name


def test_multipart_solid_joins_its_parts():
    """Legs pushed into shorts, eyes in a head: the faces inside the solid are not its boundary,
    so the sphere graph is one piece (it was six, and the legs were lost)."""
    m = diffrig.load_mesh(shared_file(MULTIPART))
    assert m.report.n_components > 10
    outer = disc_mod.outer_faces(np.asarray(m.vertices), np.asarray(m.faces), 0.9 / 128)
    assert 0 < len(outer) < len(m.faces)
    d = disc_mod.discretize(m.vertices, m.faces)
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    n = len(d.centers)
    a = sp.coo_matrix((np.ones(len(d.edges)), (d.edges[:, 0], d.edges[:, 1])), shape=(n, n))
    assert connected_components(a, directed=False)[0] == 1
    # and the graph reaches down to the feet
    assert d.centers[:, 1].min() < m.vertices[:, 1].min() + 0.1 * m.height


@pytest.mark.parametrize("relative", [MULTIPART, T_POSE])
def test_multipart_t_pose_characters_rig_upright_with_limbs_apart(relative):
    r = diffrig.rig(shared_file(relative), skin=None)
    assert not r.diagnostics["doubts"], r.diagnostics["doubts"]
    height = r.mesh.input_height
    assert _joint(r, "head")[1] > _joint(r, "chest")[1] > _joint(r, "hips")[1]
    assert _joint(r, "hips")[1] > _joint(r, "left_knee")[1] > _joint(r, "left_ankle")[1]
    _sides_ok(r)
    # T-pose: the hands reach out sideways, a third of the height or more
    assert _joint(r, "left_hand_end")[0] - _joint(r, "chest")[0] > 0.3 * height


def test_long_dress_rigs_with_the_legs_apart_and_down_to_the_floor():
    """Legs inside a dress open at the hem: the hem's hole joins inside and outside into one grid
    region, which `inside_mask` now labels point by point, so the legs inside are found."""
    r = diffrig.rig(shared_file(DRESS), skin=None)
    assert not r.diagnostics["doubts"], r.diagnostics["doubts"]
    _sides_ok(r)
    assert _joint(r, "head")[1] > _joint(r, "hips")[1] > _joint(r, "left_knee")[1] > _joint(r, "left_ankle")[1]
    m = r.mesh
    ankle = m.from_input(_joint(r, "left_ankle")[None])[0]
    assert ankle[1] < m.vertices[:, 1].min() + 0.12 * m.height


def test_box_fit_puts_the_template_on_the_mesh():
    """The fallback where no embedding exists: the template stretched onto the mesh's box, its
    arms out to the mesh's outermost points, sides kept."""
    from diffrig import embed as embed_mod

    m = diffrig.load_mesh(shared_file(DRESS))
    d = disc_mod.discretize(m.vertices, m.faces)
    sk = diffrig.humanoid()
    pos = embed_mod.box_fit(d, sk, np.asarray(m.vertices))
    at = lambda n: pos[sk.index(n)]
    assert at("head")[1] > at("chest")[1] > at("hips")[1] > at("left_knee")[1] > at("left_ankle")[1]
    assert at("left_hand_end")[0] == pytest.approx(m.vertices[:, 0].max(), abs=1e-9)
    assert at("right_hand_end")[0] == pytest.approx(m.vertices[:, 0].min(), abs=1e-9)
    for name in sk.names:
        if name.startswith("left_"):
            assert at(name)[0] > at("right_" + name[5:])[0], name


@pytest.mark.parametrize("relative,why", [
    ("meshes/nonhumanoid/m2m_fox/m2m_fox.obj", "separate supports"),
    ("meshes/nonhumanoid/q_chair/q_chair.obj", "separate supports"),
    ("meshes/robot/q_cyberpunk_enemy_2legs/q_cyberpunk_enemy_2legs.obj", "no arms"),
])
def test_non_humanoids_are_refused_saying_what_was_expected(relative, why):
    with pytest.raises(RigError) as info:
        diffrig.rig(shared_file(relative), skin=None)
    message = str(info.value)
    assert why in message and "two-legged characters with arms" in message
    assert "\n" not in message


def test_armless_walker_rigs_with_a_legs_only_template():
    """The refusal for missing arms holds for the default template only."""
    sk = diffrig.humanoid()
    keep = [i for i, n in enumerate(sk.names)
            if not any(k in n for k in ("clavicle", "shoulder", "elbow", "wrist", "hand"))]
    legs = diffrig.Skeleton.from_dict({
        "joints": [{"name": sk.names[i],
                    "parent": None if sk.parents[i] < 0 else sk.names[sk.parents[i]],
                    "position": sk.positions[i].tolist()} for i in keep]})
    r = diffrig.rig(shared_file("meshes/robot/q_cyberpunk_enemy_2legs/q_cyberpunk_enemy_2legs.obj"),
                    template=legs, skin=None)
    assert _joint(r, "left_ankle")[1] < _joint(r, "hips")[1]
    _sides_ok(r)


def test_rigid_parts_a_hair_apart_are_bridged():
    """A robot whose legs are separate pieces below its body: the pieces are joined to the body
    so the legs are found and reach the floor (without the bridge they were dropped)."""
    m = diffrig.load_mesh(shared_file("meshes/robot/q_mech_mike/q_mech_mike.obj"))
    r = diffrig.rig(m, skin=None)
    lowest = float(m.vertices[:, 1].min())
    for side in ("left", "right"):
        toe = m.from_input(_joint(r, f"{side}_toe_end")[None])[0]
        assert toe[1] < lowest + 0.3 * m.height, side
    _sides_ok(r)


def test_bridge_joins_near_parts_only():
    """Two spheres a small gap apart are joined; a third far away is not."""
    centers = np.array([[0.0, 0, 0], [0.1 + 0.5 * disc_mod.BRIDGE_GAP, 0, 0], [0.6, 0, 0]])
    radii = np.array([0.05, 0.05, 0.05])
    edges = disc_mod.bridge_parts(centers, radii, np.zeros((0, 2), int))
    assert edges.tolist() == [[0, 1]]


def _landmarks(r):
    names = ("hips", "chest", "head", "left_knee", "right_knee", "left_elbow", "right_elbow",
             "left_ankle", "right_ankle")
    return np.array([r.mesh.from_input(_joint(r, n)[None])[0] for n in names])


@pytest.mark.parametrize("augment", [
    "scale", "holes",
    pytest.param("remesh", marks=pytest.mark.xfail(strict=True, reason=(
        "measured shortfall: remeshed, the search places the chest on another sphere, 6 % of "
        "the height away"))),
])
def test_augmented_character_rigs_like_the_original(augment):
    """The same character scaled by 1000, remeshed (each triangle split in four) or with 2 % of
    its faces punched out: the joints land within 2 % of the height of the original's (in the
    normalised frame)."""
    import trimesh

    from diffrig.mesh import mesh_from_arrays

    tm = trimesh.load(str(shared_file(T_POSE)), process=False, force="mesh")
    v, f = np.asarray(tm.vertices, float), np.asarray(tm.faces)
    base = diffrig.rig(mesh_from_arrays(v, f, path="base.obj"), skin=None)
    if augment == "scale":
        v = v * 1000.0
    elif augment == "remesh":
        v, f = trimesh.remesh.subdivide(v, f)
    else:
        keep = np.random.default_rng(0).random(len(f)) > 0.02
        f = f[keep]
    r = diffrig.rig(mesh_from_arrays(v, f, path=f"{augment}.obj"), skin=None)
    gap = np.linalg.norm(_landmarks(r) - _landmarks(base), axis=1) / base.mesh.height
    assert gap.max() < 0.02, dict(zip(range(len(gap)), gap.round(4)))
    _sides_ok(r)
