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
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    sv, sf = disc_mod.outer_shell(v, f, 0.9 / 128)
    def area(v, f):
        return np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()

    assert 0.3 * area(v, f) < area(sv, sf) < 0.95 * area(v, f)  # the faces inside the solid dropped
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
    ("meshes/robot/q_cyberpunk_enemy_2legs/q_cyberpunk_enemy_2legs.obj", "no legs reach the ground"),
    ("meshes/robot/q_mech_finn_frog/q_mech_finn_frog.obj", "no arms were found"),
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
    "scale", "holes", "remesh",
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


@pytest.mark.parametrize("relative", ["meshes/makehuman/mh_female_young/mh_female_young.obj",
                                      "meshes/cartoon/m2m_big_buck_bunny/m2m_big_buck_bunny.obj",
                                      "meshes/scan/armadillo.obj"])
def test_holes_leave_the_calibrated_joints_in_place(relative):
    """2 % of the faces punched out: the calibrated joints stay within 3 % of the height of the
    original's (the plane sections the calibration centres joints in fell apart at the holes: the
    hips moved 4.7 % of the height, the bunny's neck 9.7 %, with the same embedding; on the
    scanned Armadillo, a section left open by a hole turned 0.76 of the way round its neck and
    took it 15 % of the height aside)."""
    from diffrig.mesh import mesh_from_arrays, read_arrays

    v, f = read_arrays(str(shared_file(relative)))
    base = diffrig.rig(mesh_from_arrays(v, f, path="base.obj"), skin=None)
    keep = np.random.default_rng(0).random(len(f)) > 0.02
    r = diffrig.rig(mesh_from_arrays(v, f[keep], path="holes.obj"), skin=None)
    gap = np.linalg.norm(r.positions - base.positions, axis=1) / base.mesh.input_height
    assert gap.max() < 0.03, dict(zip(r.skeleton.names, gap.round(3)))


def _reach(r, side, joint="hand_end"):
    """A joint's sideways distance from the chest, as a fraction of the mesh's width."""
    m = r.mesh
    hand, chest = (m.from_input(_joint(r, n)[None])[0] for n in (f"{side}_{joint}", "chest"))
    return abs(hand[0] - chest[0]) / float(np.ptp(m.vertices[:, 0]))


def test_arms_of_pieces_standing_apart_are_found():
    """A mech whose arms are segments a gap apart (wider than the bridge): the pieces are joined
    on a second try and the hands end in the arms' far segments, not inside the torso."""
    from diffrig import pipeline

    path = shared_file("meshes/robot/q_mech_george/q_mech_george.obj")
    r = diffrig.rig(path, skin=None)
    assert r.diagnostics["discretization"]["bridge_gap"] == pipeline.APART_GAP
    for side in ("left", "right"):
        assert _reach(r, side) > 0.25, side
    _sides_ok(r)


def test_a_head_on_a_rod_through_a_box_torso_is_found():
    """A Kenney robot of boxes whose neck rod pokes through the torso's big top face: the head's
    part joins the sphere graph, so the head lies above the torso box and the neck near its top
    (both had sat inside it at the hips, with the head's tip alone in the head)."""
    import trimesh

    m = diffrig.load_mesh(shared_file("meshes/multipart_rigid/kenney_platformer_character/"
                                      "kenney_platformer_character.obj"))
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    label = trimesh.graph.connected_component_labels(tm.face_adjacency, len(tm.faces))
    boxes = [m.vertices[np.unique(m.faces[label == k])] for k in np.unique(label)]
    torso = max(boxes, key=lambda p: np.prod(np.ptp(p, axis=0)))
    r = diffrig.rig(m, skin=None)
    neck, head = (m.from_input(_joint(r, n)[None])[0][1] for n in ("neck", "head"))
    top = torso[:, 1].max()
    assert head > top and neck > top - 0.1 * m.height, (neck, head, top)


def test_thick_legs_under_a_narrow_pelvis_are_legs():
    """A robot whose hips sit in a narrow pelvis between legs thicker than it: its legs are still
    thinner than its torso, so no doubt says a foot ends no leg (judged against the hips' sphere,
    they were 1.1 × as thick and the rig carried that false doubt)."""
    r = diffrig.rig(shared_file("meshes/robot/godot_platformer_robot/godot_platformer_robot.obj"),
                    skin=None)
    assert not [d for d in r.diagnostics["doubts"] if "ends no leg" in d], r.diagnostics["doubts"]
    assert _joint(r, "hips")[1] > _joint(r, "left_knee")[1] > _joint(r, "left_ankle")[1]
    _sides_ok(r)


def test_level_arms_are_found_with_the_arms_raised_template(monkeypatch):
    """A robot holding its arms level, which the A-pose template passes over (its hands go into
    the shoulders): the T-posed template's second try puts the wrists well out along the arms."""
    from diffrig import pipeline

    path = shared_file("meshes/robot/q_mech_mike/q_mech_mike.obj")
    r = diffrig.rig(path, skin=None)
    _sides_ok(r)
    monkeypatch.setattr(pipeline, "arms_raised", lambda sk: None)
    without = diffrig.rig(path, skin=None)
    for side in ("left", "right"):
        assert _reach(r, side, "wrist") > 1.2 * _reach(without, side, "wrist"), side


def test_arms_raised_levels_the_arms_and_keeps_the_bones():
    from diffrig.skeleton import arms_raised

    sk = diffrig.humanoid()
    up = arms_raised(sk)
    for side, sign in (("left", 1), ("right", -1)):
        d = up.positions[sk.index(f"{side}_hand_end")] - up.positions[sk.index(f"{side}_shoulder")]
        assert abs(d[1]) < 1e-6 * np.linalg.norm(d) and np.sign(d[0]) == sign
    bones = lambda s: np.linalg.norm(s.positions[1:] - s.positions[list(s.parents[1:])], axis=1)
    assert np.allclose(bones(up), bones(sk))
    legs = [sk.index(n) for n in sk.names if "hip" in n or "knee" in n or "toe" in n]
    assert np.allclose(up.positions[legs], sk.positions[legs])


def test_big_head_with_ears_keeps_the_head_on_the_midline():
    """A chibi whose ears reach higher than the top of its head: the head joint stays on the
    mirror plane (not in an ear) and no limb crosses over."""
    r = diffrig.rig(shared_file("meshes/cartoon/q_platformer_character/q_platformer_character.obj"),
                    skin=None)
    m = r.mesh
    head = m.from_input(_joint(r, "head_end")[None])[0]
    mid = 0.5 * (m.vertices[:, 0].min() + m.vertices[:, 0].max())
    assert abs(head[0] - mid) < 0.1 * m.height
    _sides_ok(r)


def test_forearms_split_apart_are_found():
    """Augmentation 'parts split apart': a tuning character's forearms cut off at the elbows and
    moved 3 % of the height outwards. The hands are still found at the moved forearms' tips."""
    import trimesh

    from diffrig.mesh import mesh_from_arrays

    tm = trimesh.load(str(shared_file(T_POSE)), process=False, force="mesh")
    v, f = np.asarray(tm.vertices, float), np.asarray(tm.faces)
    base = diffrig.rig(mesh_from_arrays(v, f, path="base.obj"), skin=None)
    height = float(np.ptp(v[:, 1]))
    elbow = abs(base.mesh.from_input(_joint(base, "left_elbow")[None])[0][0] - np.median(v[:, 0]))
    x = v[:, 0] - np.median(v[:, 0])
    out = np.abs(x) > elbow
    f = f[out[f].all(1) | ~out[f].any(1)]  # faces across the cut go
    v = v.copy()
    v[out, 0] += np.sign(x[out]) * 0.03 * height
    r = diffrig.rig(mesh_from_arrays(v, f, path="split.obj"), skin=None)
    for side in ("left", "right"):
        moved = base.mesh.from_input(_joint(base, f"{side}_hand_end")[None])[0]
        moved[0] += (1 if side == "left" else -1) * 0.03 * height
        tip = r.mesh.from_input(_joint(r, f"{side}_hand_end")[None])[0]
        assert np.linalg.norm(tip - moved) < 0.05 * height, side
    _sides_ok(r)


@pytest.mark.parametrize("relative", [T_POSE, "meshes/cesium/CesiumMan.obj", MULTIPART])
@pytest.mark.parametrize("axis,degrees", [(2, 10.0), (2, -7.0), (0, 10.0), (0, -10.0)])
def test_character_leaning_rigs_like_the_upright_one(relative, axis, degrees):
    """Augmentation 'small tilts': the character rolled about the forward axis (Z) or pitched
    forward or back about X. It is levelled (by its mirror plane, by its floor), rigged, and the
    joints come back in the file's (tilted) frame, within 3 % of the height of the upright rig's
    joints tilted the same way."""
    from diffrig.mesh import mesh_from_arrays, read_arrays
    from diffrig.motion.rotations import axis_rotation

    v, f = read_arrays(str(shared_file(relative)))
    base = diffrig.rig(mesh_from_arrays(v, f, path="upright.obj"), skin=None)
    turn = axis_rotation(axis, np.radians(degrees))
    centre = v.mean(axis=0)
    r = diffrig.rig(mesh_from_arrays((v - centre) @ turn.T + centre, f, path="tilted.obj"), skin=None)
    expected = (base.positions - centre) @ turn.T + centre
    gap = np.linalg.norm(r.positions - expected, axis=1) / base.mesh.height
    assert gap.max() < 0.03, dict(zip(r.skeleton.names, gap.round(3)))
    cue = "mirror plane" if axis == 2 else "floor"
    assert any("levelled" in x and cue in x for x in r.diagnostics["mesh"]["repairs"])


def test_upright_characters_are_not_levelled():
    """Neither cue turns a character standing upright, the MakeHuman ones whose heeled shoes give
    their floor a slope of up to 5° included."""
    from diffrig import tilt

    heeled = ("meshes/dress_hair/mh_female_dress_longhair/mh_female_dress_longhair.obj",
              "meshes/makehuman/mh_female_child/mh_female_child.obj")
    for relative in (T_POSE, MULTIPART, DRESS, *heeled):
        m = diffrig.load_mesh(shared_file(relative))
        assert tilt.level(m) is m, relative


def test_pitch_reads_the_floor_and_the_body_axis():
    """`tilt.pitch` of a mesh turned by θ about X: the floor's slope −θ, the body's lean +θ."""
    from diffrig import tilt
    from diffrig.motion.rotations import axis_rotation

    v = np.asarray(diffrig.load_mesh(shared_file(T_POSE)).vertices)
    for degrees in (12.0, -9.0):
        floor, body, area = tilt.pitch(v @ axis_rotation(0, np.radians(degrees)).T)
        assert floor == pytest.approx(-degrees, abs=1.0) and body == pytest.approx(degrees, abs=3.0)
        assert area > tilt.FLOOR_AREA


def test_a_hair_of_rotation_keeps_the_head_on_the_head():
    """Turned by 0.15°, a MakeHuman shape packs its spheres a little differently; the arms' paths
    then share the upper chest's sphere with the head's path, which must not pull the head's tip
    down to the neck (it did: the head 13 % of the height off, at the chin, until the head's tip
    was moved past the neck)."""
    from diffrig.mesh import mesh_from_arrays, read_arrays
    from diffrig.motion.rotations import axis_rotation

    v, f = read_arrays(str(shared_file("meshes/makehuman/mh_female_young/mh_female_young.obj")))
    base = diffrig.rig(mesh_from_arrays(v, f, path="upright.obj"), skin=None)
    turn = axis_rotation(0, np.radians(0.15))
    r = diffrig.rig(mesh_from_arrays(v @ turn.T, f, path="turned.obj"), skin=None)
    gap = np.linalg.norm(r.positions @ turn - base.positions, axis=1) / base.mesh.input_height
    for name in ("neck", "head", "head_end"):
        assert gap[base.skeleton.index(name)] < 0.03, (name, gap.round(3))


def test_a_witch_hat_does_not_take_the_head():
    """A pointed hat with a wide brim put on a MakeHuman shape: its crown lies past the head and is
    as thick, but no neck parts them, so the head's tip stays the head's (without that condition
    the neck went 5.8 % of the height up into the hat)."""
    import trimesh

    from diffrig.mesh import mesh_from_arrays, read_arrays

    v, f = read_arrays(str(shared_file("meshes/makehuman/mh_base/mh_base.obj")))
    base = diffrig.rig(mesh_from_arrays(v, f, path="bare.obj"), skin=None)
    height, top, head = np.ptp(v[:, 1]), v[:, 1].max(), base.joint("head")
    radius = 0.5 * np.ptp(v[v[:, 1] > top - 0.05 * height, 0])
    upright = trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])
    parts = [trimesh.creation.cone(radius=1.2 * radius, height=0.3 * height, sections=32),
             trimesh.creation.cylinder(radius=2.2 * radius, height=0.01 * height, sections=32)]
    for part in parts:
        part.apply_transform(upright)
        part.apply_translation([head[0], top - 0.04 * height, head[2]])
    hat = trimesh.util.concatenate(parts)
    r = diffrig.rig(mesh_from_arrays(np.concatenate([v, hat.vertices]),
                                     np.concatenate([f, hat.faces + len(v)]), path="hat.obj"), skin=None)
    for name in ("neck", "head"):
        assert np.linalg.norm(r.joint(name) - base.joint(name)) < 0.03 * height, name


@pytest.mark.xfail(strict=True, reason=(
    "measured shortfall: under a head bigger than its neighbourhood of surface samples, the head "
    "joint's cross-section slab holds none, its 'centre' is the samples' mean, and the centring "
    "term pulls it down the chain, folding the spine into the chest; dropping that pull where the "
    "slab is empty orders the torso but worsens the tuning characters where it acts (CesiumMan, "
    "Big Buck Bunny, the zombie)"))
@pytest.mark.parametrize("name", ["kaykit_mannequin_medium", "q_platformer_character"])
def test_a_big_head_keeps_the_torso_in_order(name):
    """Two validation cartoons whose heads are about half their height get hips, spine, chest and
    neck up their bodies at least 2 % of the height apart, as every tuning character does (at 4.5 %
    or more); both had their spine and chest at one height."""
    r = diffrig.rig(str(shared_file(f"meshes/cartoon/{name}/{name}.obj")), skin=None)
    y = np.array([r.joint(n)[1] for n in ("hips", "spine", "chest", "neck")])
    assert np.all(np.diff(y) > 0.02 * r.mesh.input_height), np.round(np.diff(y) / r.mesh.input_height, 3)
