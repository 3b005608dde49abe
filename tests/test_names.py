"""Joint maps: every shared clip maps the main template joints onto the right anatomy, by names and
by geometry alone; user maps; other naming conventions."""

from __future__ import annotations

import json
from functools import lru_cache

import numpy as np
import pytest

from diffrig import humanoid
from diffrig.motion.bvh import Motion, read_bvh
from diffrig.motion.names import MAIN, map_clip, map_joints, split_side

from conftest import shared_file

CLIPS = ("cmu_01_01", "cmu_131_01", "cmu_jumping_jacks", "fair_dab", "fair_zombie", "rokoko_jesse_dance")
# the naming convention of each clip, as the data README describes it
FAMILY = {"cmu_01_01": "cmu-motionbuilder", "cmu_131_01": "cmu-3dsmax", "cmu_jumping_jacks": "cmu-3dsmax",
          "fair_dab": "mixamo", "fair_zombie": "mixamo", "rokoko_jesse_dance": "mixamo"}
FINGER_WORDS = ("Index", "Middle", "Ring", "Pinky", "Thumb", "Fingers")


@lru_cache(maxsize=None)
def clip(name: str) -> Motion:
    return read_bvh(shared_file(f"bvh/{name}.bvh"))


def facing_z(positions, jm, names) -> np.ndarray:
    """The pose turned about +Y so that the feet (mean ankle -> toe) point to +Z, pelvis at origin."""
    p = {n: positions[i] for i, n in enumerate(names)}
    fwd = sum(p[jm[f"{s}_toe"]] - p[jm[f"{s}_ankle"]] for s in ("left", "right"))
    yaw = np.arctan2(fwd[0], fwd[2])
    c, s = np.cos(-yaw), np.sin(-yaw)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return (positions - p[jm["hips"]]) @ rot.T


@pytest.mark.parametrize("name", CLIPS)
def test_clip_maps_every_main_joint(name):
    m = clip(name)
    jm = map_clip(m)
    missing = [t for t in MAIN if jm[t] is None]
    assert not missing, f"{name}: main joints with no source joint: {missing}"
    assert jm.convention == FAMILY[name]
    mapped = [s for s in jm.source if s is not None]
    assert len(set(mapped)) == len(mapped), "one source joint for two template joints"
    assert set(mapped) | set(jm.ignored) == set(m.names) and not set(mapped) & set(jm.ignored)
    assert set(jm.missing) == {t for t in jm.template if jm[t] is None}
    tips = {jm["left_hand_end"], jm["right_hand_end"]}   # a finger tip may end the hand
    fingers = [n for n in m.names if any(w in n for w in FINGER_WORDS) and n not in tips]
    assert fingers and set(fingers) <= set(jm.ignored)


@pytest.mark.parametrize("name", CLIPS)
def test_mapped_joints_have_the_anatomy(name):
    """In the clip's reference pose (+Y up after detection, turned to face +Z by its feet)."""
    m = clip(name)
    jm = map_clip(m)
    x = facing_z(m.reference_positions(), jm, m.names)
    p = {t: x[m.index(jm[t])] for t in jm.template if jm[t] is not None}
    height = m.height
    for part in ("hip", "knee", "ankle", "toe", "shoulder", "elbow", "wrist"):
        assert p[f"left_{part}"][0] > p[f"right_{part}"][0] + 0.02 * height, f"{part}s swapped"
    assert p["left_clavicle"][0] >= p["right_clavicle"][0]  # CMU's sit together at the chest
    for s, sign in (("left", 1), ("right", -1)):
        assert sign * p[f"{s}_hip"][0] > 0.02 * height, f"{s}_hip on the wrong side of the pelvis"
        assert sign * (p[f"{s}_shoulder"] - p["chest"])[0] > 0.05 * height, f"{s}_shoulder on the wrong side"
        assert p[f"{s}_knee"][1] < p[f"{s}_hip"][1] - 0.15 * height
        assert p[f"{s}_ankle"][1] < p[f"{s}_knee"][1] - 0.15 * height
        assert p[f"{s}_shoulder"][1] > p["hips"][1] + 0.15 * height
        assert p[f"{s}_clavicle"][1] > p["hips"][1] + 0.15 * height
        assert p[f"{s}_toe"][2] > p[f"{s}_ankle"][2]
        # the leg bones are long and the foot is short
        thigh = np.linalg.norm(p[f"{s}_knee"] - p[f"{s}_hip"])
        foot = np.linalg.norm(p[f"{s}_toe"] - p[f"{s}_ankle"])
        assert thigh > 0.15 * height and foot < 0.6 * thigh
    chain = ["hips", "spine", "chest", "neck", "head"]
    ys = [p[t][1] for t in chain]
    assert all(a < b for a, b in zip(ys, ys[1:])), f"trunk not rising: {dict(zip(chain, ys))}"
    # the head top is above the neck and the shoulders (the dancer of the Rokoko clip looks down)
    assert p["head_end"][1] > max(p["neck"][1], p["left_shoulder"][1], p["right_shoulder"][1])


@pytest.mark.parametrize("name", [n for n in CLIPS if n != "rokoko_jesse_dance"])
def test_rest_pose_faces_z(name):
    """Clips whose rest pose is upright face +Z there after up-axis correction: toes in front."""
    m = clip(name)
    assert m.reference_frame == -1
    jm = map_clip(m)
    x = m.rest_positions()
    for s in ("left", "right"):
        assert x[m.index(jm[f"{s}_toe"])][2] > x[m.index(jm[f"{s}_ankle"])][2]
        assert (x[m.index(jm[f"{s}_hip"])][0] > x[m.index(jm["hips"])][0]) == (s == "left")


@pytest.mark.parametrize("name", CLIPS)
def test_geometry_recovers_the_named_map(name):
    """Joints renamed to random strings: topology and rest geometry alone give the same map."""
    m = clip(name)
    rng = np.random.default_rng(CLIPS.index(name))
    fake = [f"j{rng.integers(1 << 40):x}" for _ in m.names]
    by_name = map_clip(m)
    geo = map_joints(fake, m.parents, m.offsets, positions=m.reference_positions())
    assert geo.convention == "geometry"
    real = dict(zip(fake, m.names))
    got = {t: real.get(geo[t]) for t in geo.template}
    wrong = {t: (by_name[t], got[t]) for t in MAIN if got[t] != by_name[t]}
    assert not wrong, f"{name}: (named, geometric) differ: {wrong}"
    ends = ("head_end", "left_hand_end", "right_hand_end", "left_toe_end", "right_toe_end")
    assert {t: got[t] for t in ends} == {t: by_name[t] for t in ends}


def test_geometry_sides_follow_the_pose():
    """Mirroring the pose (x -> -x) swaps left and right in the geometric map, and only them."""
    m = clip("fair_dab")
    fake = [f"n{i}" for i in range(m.n_joints)]
    x = m.reference_positions()
    a = map_joints(fake, m.parents, m.offsets, positions=x, method="geometry")
    b = map_joints(fake, m.parents, m.offsets, positions=x * [-1, 1, 1], method="geometry")
    for t in a.template:
        twin = t.replace("left_", "right_") if t.startswith("left_") else t.replace("right_", "left_")
        assert b[twin] == a[t]


def test_user_map_overrides(tmp_path):
    m = clip("cmu_01_01")
    jm = map_clip(m, user_map={"neck": "Neck", "left_toe": None})
    assert jm["neck"] == "Neck" and "Neck1" in jm.ignored
    assert jm["left_toe"] is None and "left_toe" in jm.missing and "LeftToeBase" in jm.ignored
    assert jm.convention == "cmu-motionbuilder+user"
    # a source joint given to another template joint is taken off the first one
    jm = map_clip(m, user_map={"spine": "Spine1"})
    assert jm["spine"] == "Spine1" and jm["chest"] is None
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"head": "Neck1"}))
    assert map_clip(m, user_map=path)["head"] == "Neck1"


@pytest.mark.parametrize("user,word", [({"left_pinky": "LeftHand"}, "left_pinky"),
                                       ({"head": "Skull"}, "Skull")])
def test_user_map_unknown_names(user, word):
    m = clip("cmu_01_01")
    with pytest.raises(ValueError) as e:
        map_clip(m, user_map=user)
    assert f"'{word}'" in str(e.value) and "\n" not in str(e.value)


def _renamed(m: Motion, table: dict, root: str | None = None):
    """(names, parents, offsets) with names replaced per side; optionally a new root above."""
    names = []
    for n in m.names:
        side, base = split_side(n)
        key = (side, n[len(side):] if side and n.lower().startswith(side) else n)
        names.append(table.get(key, n) if side is None else table.get(key, n).format(S=side[0].upper()))
    parents, offsets = list(m.parents), m.offsets
    if root is not None:
        names = [root] + names
        parents = [-1] + [p + 1 for p in parents]
        offsets = np.vstack([np.zeros(3), offsets])
    return names, parents, offsets


UNITY = {("left", "Shoulder"): "Shoulder_{S}", ("left", "Arm"): "UpperArm_{S}", ("left", "ForeArm"): "LowerArm_{S}",
         ("left", "Hand"): "Hand_{S}", ("left", "UpLeg"): "UpperLeg_{S}", ("left", "Leg"): "LowerLeg_{S}",
         ("left", "Foot"): "Foot_{S}", ("left", "ToeBase"): "Toes_{S}"}
UNITY.update({("right", k[1]): v for k, v in UNITY.items()})


def test_unity_and_mixamorig_names_map_like_the_original():
    m = clip("fair_dab")
    base = map_clip(m)
    # Unity-style: Shoulder_L, UpperArm_L, ..., under an extra joint_Root
    names, parents, offsets = _renamed(m, UNITY, root="joint_Root")
    jm = map_joints(names, parents, offsets)
    assert jm.convention == "unity" and "joint_Root" in jm.ignored
    idx = {n: i for i, n in enumerate(names)}
    for t in base.template:
        assert (jm[t] is None) == (base[t] is None)
        if base[t] is not None:
            assert idx[jm[t]] - 1 == m.index(base[t]), t
    # Mixamo's own prefix
    pref = ["mixamorig:" + n for n in m.names]
    jm = map_joints(pref, m.parents, m.offsets)
    assert jm.convention == "mixamo (mixamorig:)"
    assert all(jm[t] == (None if base[t] is None else "mixamorig:" + base[t]) for t in base.template)


@pytest.mark.parametrize("name,want", [
    ("LeftUpLeg", ("left", "upleg")), ("mixamorig:RightHand", ("right", "hand")),
    ("UpperArm_L", ("left", "upperarm")), ("thigh.r", ("right", "thigh")), ("L_Foot", ("left", "foot")),
    ("Bip01 R Calf", ("right", "calf")), ("LowerBack", (None, "lowerback")), ("lhand", (None, "lhand")),
    ("Head", (None, "head")), ("Left Fore Arm", ("left", "forearm"))])
def test_split_side(name, want):
    assert split_side(name) == want


@pytest.mark.parametrize("n_spine", [0, 1, 2, 3])
def test_spine_rule_for_one_to_four_spine_joints(n_spine):
    """A skeleton with n spine joints between hips and chest: with none, `spine` is missing; else it
    is one of them, the one nearest the template's fraction of the way up."""
    sk = humanoid()
    pos = {n: sk.positions[i] for i, n in enumerate(sk.names)}
    hips, chest = pos["hips"], pos["chest"]
    names, parents, world = ["Hips"], [-1], [hips]
    for k in range(n_spine):
        names.append(f"Spine{k}")
        parents.append(len(names) - 2)
        world.append(hips + (chest - hips) * (k + 1) / (n_spine + 1))
    names.append("Chest")
    parents.append(len(names) - 2)
    world.append(chest)
    chest_i = len(names) - 1
    mapping = {"neck": "Neck", "head": "Head", "head_end": "HeadTop"}
    for t, src in mapping.items():
        names.append(src)
        parents.append(len(names) - 2 if t != "neck" else chest_i)
        world.append(pos[t])
    side_names = {"clavicle": "Shoulder", "shoulder": "Arm", "elbow": "ForeArm", "wrist": "Hand",
                  "hand_end": "HandEnd", "hip": "UpLeg", "knee": "Leg", "ankle": "Foot", "toe": "ToeBase",
                  "toe_end": "ToeEnd"}
    for s in ("left", "right"):
        for part, src in side_names.items():
            t = f"{s}_{part}"
            parent = sk.names[sk.parents[sk.index(t)]]
            names.append(s.capitalize() + src)
            if parent == "chest":
                parents.append(chest_i)
            elif parent == "hips":
                parents.append(0)
            else:
                parents.append(names.index(s.capitalize() + side_names[parent.split("_", 1)[1]]))
            world.append(pos[t])
    world = np.array(world)
    offsets = np.array([world[i] - (world[p] if p >= 0 else 0) for i, p in enumerate(parents)])
    jm = map_joints(names, parents, offsets)
    assert jm["chest"] == "Chest" and jm["neck"] == "Neck" and jm["head"] == "Head"
    assert jm["left_hip"] == "LeftUpLeg" and jm["right_shoulder"] == "RightArm"
    if n_spine == 0:
        assert jm["spine"] is None and "spine" in jm.missing
    else:
        frac = np.linalg.norm(pos["spine"] - hips) / (np.linalg.norm(pos["spine"] - hips)
                                                     + np.linalg.norm(chest - pos["spine"]))
        got = (names.index(jm["spine"])) / (n_spine + 1)
        others = [(k + 1) / (n_spine + 1) for k in range(n_spine)]
        assert jm["spine"].startswith("Spine")
        assert abs(got - frac) == pytest.approx(min(abs(o - frac) for o in others))


# The glTF-converted game clips, mapped as their joint names say (checked by eye against each rig's
# hierarchy). Quaternius' and RobotExpressive's shins end at the knee: the foot is the IK foot bone
# beside the body, under the root. Godot's robot is named from the viewer's side: its r-* bones sit on
# the character's left (+X as it faces +Z: its knee pole targets are in front, its run leans to +Z), so
# its limbs are checked as pairs.
KAYKIT = {"hips": "hips", "spine": "spine", "chest": "chest", "head": "head", "left_shoulder": "upperarm.l",
          "left_elbow": "lowerarm.l", "left_wrist": "wrist.l", "right_shoulder": "upperarm.r",
          "right_wrist": "wrist.r", "left_hip": "upperleg.l", "left_knee": "lowerleg.l", "left_ankle": "foot.l",
          "left_toe": "toes.l", "right_hip": "upperleg.r", "right_knee": "lowerleg.r", "right_ankle": "foot.r"}


def _quaternius(chest, wrist, spine="Abdomen"):
    out = {"hips": "Body", "spine": spine, "chest": chest, "neck": "Neck", "head": "Head"}
    for s in "LR":
        side = "left" if s == "L" else "right"
        out.update({f"{side}_clavicle": f"Shoulder.{s}", f"{side}_shoulder": f"UpperArm.{s}",
                    f"{side}_elbow": f"LowerArm.{s}", f"{side}_wrist": f"{wrist}.{s}",
                    f"{side}_hip": f"UpperLeg.{s}", f"{side}_knee": f"LowerLeg.{s}", f"{side}_ankle": f"Foot.{s}"})
    return out


GAME_MAPS = {
    **{n: KAYKIT for n in ("kaykit_walking_a", "kaykit_running_a", "kaykit_jump_full_long", "kaykit_sneaking")},
    "robotexpressive_walking": {k.replace(".", ""): v.replace(".", "") for k, v in _quaternius("Torso_1", "Palm3").items()},
    "quaternius_knight_walking": _quaternius("Torso", "Palm"),
    "quaternius_cyberpunk_run_left": _quaternius("Chest", "Hand", spine="Torso"),
    "quaternius_mech_george_walk": {**{k: v for k, v in _quaternius("Neck", "PalmR", spine="Chest").items()
                                       if k != "neck"}, "left_ankle": "FootBack.L", "right_ankle": "FootBack.R"},
}
GODOT_PAIRS = {"shoulder": {"r-arm", "l-arm"}, "elbow": {"r-forearm", "l-forearm"}, "hip": {"r-thigh", "l-thigh"},
               "knee": {"r-leg", "l-leg"}, "ankle": {"r-foot", "l-foot"}}


@pytest.mark.parametrize("method", ["auto", "geometry"])
@pytest.mark.parametrize("name", sorted(GAME_MAPS) + ["godot_robot_run"])
def test_game_clip_maps_head_spine_arms_and_legs(name, method):
    """The converted game rigs (game-engine bind poses, IK and pole-target bones under the root, glTF's
    End Sites of no length) map their trunk and limbs onto the joints their names give."""
    m = clip(name)
    jm = map_clip(m, method=method)
    if name == "godot_robot_run":
        want = {"hips": "hip", "spine": "waist", "chest": "chest", "neck": "neck", "head": "head"}
        for part, pair in GODOT_PAIRS.items():
            assert {jm[f"left_{part}"], jm[f"right_{part}"]} == pair, part
        # one side throughout: the left arm and the left leg are the same rig side
        assert jm["left_shoulder"][0] == jm["left_hip"][0] == jm["left_ankle"][0]
    else:
        want = GAME_MAPS[name]
    assert {t: jm[t] for t in want} == want
    # the head is above the chest and the ankles below the knees, in the reference pose
    x = m.reference_positions()
    y = {t: x[m.index(jm[t]), 1] for t in ("hips", "chest", "head", "left_knee", "left_ankle")}
    assert y["left_ankle"] < y["left_knee"] < y["hips"] < y["chest"] < y["head"]


@pytest.mark.parametrize("name", sorted(GAME_MAPS))
def test_game_clip_geometry_without_names(name):
    """Joints renamed to meaningless strings: topology and the bind pose alone give the same map."""
    m = clip(name)
    fake = [f"j{i}" for i in range(m.n_joints)]
    geo = map_joints(fake, m.parents, m.offsets, positions=m.reference_positions(), method="geometry")
    real = dict(zip(fake, m.names))
    want = map_clip(m, method="geometry")
    assert {t: real.get(geo[t]) for t in geo.template} == want.as_dict()
