"""Skeleton stage: the humanoid template, the reduced skeleton, (de)serialisation, validation and the
RigNet reader."""

from __future__ import annotations

import json

import numpy as np
import pytest

import diffrig
from diffrig import LANDMARKS, Skeleton, humanoid, read_rignet, reduce

from conftest import shared_file

CENTRE = ["hips", "spine", "chest", "neck", "head", "head_end"]
SIDE = ["clavicle", "shoulder", "elbow", "wrist", "hand_end", "hip", "knee", "ankle", "toe", "toe_end"]


def test_humanoid_joint_names():
    sk = humanoid()
    assert len(sk) == 26
    assert set(sk.names) == set(CENTRE) | {s + n for s in ("left_", "right_") for n in SIDE}
    assert sk.names[0] == "hips" and sk.parents[0] == -1
    assert LANDMARKS == ("hips", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
                         "right_ankle", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow")
    assert len(set(LANDMARKS)) == 11
    assert set(LANDMARKS) <= set(sk.names)
    assert diffrig.LANDMARKS is LANDMARKS


def test_humanoid_left_is_plus_x_and_proportions():
    sk = humanoid()
    pos = sk.positions
    for i, n in enumerate(sk.names):
        if n.startswith("left_"):
            assert pos[i, 0] > 0, n
        elif n.startswith("right_"):
            assert pos[i, 0] < 0, n
        else:
            assert pos[i, 0] == 0, n
    y = dict(zip(sk.names, pos[:, 1]))
    assert max(y.values()) == y["head_end"]
    assert 0.9 < y["head_end"] <= 1.05  # template units: standing height
    assert min(y.values()) >= -0.05
    assert y["left_toe_end"] < y["left_ankle"] < y["left_knee"] < y["left_hip"] < y["hips"]
    assert y["hips"] < y["chest"] < y["left_shoulder"] < y["head"]
    # toes point forward (+Z)
    assert pos[sk.index("left_toe_end"), 2] > pos[sk.index("left_ankle"), 2]


def test_humanoid_symmetric_pairs_consistent():
    sk = humanoid()
    mirror = sk.mirror_of()
    assert len(sk.symmetric) == len(SIDE)
    for a, b in sk.symmetric:
        na, nb = sk.names[a], sk.names[b]
        assert na.startswith("left_") and nb == "right_" + na[5:]
        np.testing.assert_allclose(sk.positions[a] * [-1, 1, 1], sk.positions[b])
        # parents mirror too (a centre joint is its own mirror)
        assert mirror[sk.parents[a]] == sk.parents[b]
    assert (mirror[mirror] == np.arange(len(sk))).all()
    for i, n in enumerate(sk.names):
        if n in CENTRE:
            assert mirror[i] == i
    assert sorted(sk.names[i] for i in sk.feet) == ["left_toe_end", "right_toe_end"]
    assert sorted(sk.names[i] for i in sk.fat) == ["chest", "head_end", "hips"]


def test_humanoid_tree_structure():
    sk = humanoid()
    for i, p in enumerate(sk.parents[1:], start=1):
        assert 0 <= p < i
    assert len(sk.bones) == 25
    kids = sk.children
    leaves = sorted(sk.names[i] for i in range(len(sk)) if not kids[i])
    assert leaves == ["head_end", "left_hand_end", "left_toe_end", "right_hand_end", "right_toe_end"]


def test_reduce_keeps_seven_joints_and_chains_cover_all():
    sk = humanoid()
    red = reduce(sk)
    kept = [sk.names[j] for j in red.joints]
    assert kept[0] == "hips"
    assert sorted(kept) == sorted(["hips", "chest", "head_end", "left_hand_end", "right_hand_end",
                                   "left_toe_end", "right_toe_end"])
    assert len(red.parents) == len(red.chains) == 7
    assert red.parents[0] == -1
    covered = set()
    for k, (j, chain) in enumerate(zip(red.joints, red.chains)):
        covered.update(chain)
        if k == 0:
            assert chain == (j,)
            continue
        p = red.parents[k]
        assert 0 <= p < k  # parents before children
        assert chain[0] == red.joints[p] and chain[-1] == j
        for parent, child in zip(chain[:-1], chain[1:]):
            assert sk.parents[child] == parent
        # interior joints of a chain were dropped: exactly one child each
        for inner in chain[1:-1]:
            assert inner not in red.joints
            assert len(sk.children[inner]) == 1
    assert covered == set(range(len(sk)))
    # every dropped joint is in exactly one chain's interior
    interiors = [i for chain in red.chains[1:] for i in chain[1:-1]]
    assert len(interiors) == len(set(interiors)) == len(sk) - 7


def test_to_dict_from_dict_round_trip():
    sk = humanoid()
    d = sk.to_dict()
    d2 = json.loads(json.dumps(d))  # JSON-serialisable
    back = Skeleton.from_dict(d2)
    assert back.names == sk.names
    assert back.parents == sk.parents
    np.testing.assert_array_equal(back.positions, sk.positions)
    assert back.symmetric == sk.symmetric
    assert back.feet == sk.feet and back.fat == sk.fat


def test_from_dict_sorts_parents_first_and_infers_pairs():
    joints = [
        {"name": "left_hand", "parent": "left_arm", "position": [2, 1, 0]},
        {"name": "right_arm", "parent": "root", "position": [-1, 1, 0]},
        {"name": "left_arm", "parent": "root", "position": [1, 1, 0]},
        {"name": "root", "parent": None, "position": [0, 0, 0]},
        {"name": "right_hand", "parent": "right_arm", "position": [-2, 1, 0]},
    ]
    sk = Skeleton.from_dict({"joints": joints})
    assert sk.names[0] == "root"
    for i, p in enumerate(sk.parents[1:], start=1):
        assert 0 <= p < i
    assert sk.parents[sk.index("left_hand")] == sk.index("left_arm")
    pairs = {(sk.names[a], sk.names[b]) for a, b in sk.symmetric}
    assert pairs == {("left_hand", "right_hand"), ("left_arm", "right_arm")}
    np.testing.assert_array_equal(sk.positions[sk.index("right_hand")], [-2, 1, 0])


def _joint(name, parent, pos=(0.0, 0.0, 0.0)):
    return {"name": name, "parent": parent, "position": list(pos)}


@pytest.mark.parametrize("joints", [
    pytest.param([_joint("a", None), _joint("b", None), _joint("c", "a")], id="two-roots"),
    pytest.param([], id="no-joints"),
    pytest.param([_joint("a", None), _joint("b", "nobody")], id="unknown-parent"),
    pytest.param([_joint("r", None), _joint("a", "b"), _joint("b", "a")], id="cycle"),
    pytest.param([_joint("r", None), _joint("a", "a")], id="own-parent"),
])
def test_bad_templates_raise_value_error(joints):
    with pytest.raises(ValueError):
        Skeleton.from_dict({"joints": joints})


def test_bad_skeleton_construction_raises_value_error():
    pos = np.zeros((3, 3))
    with pytest.raises(ValueError):
        Skeleton(("a", "b", "c"), (-1, 0), pos)  # lengths differ
    with pytest.raises(ValueError):
        Skeleton(("a", "b", "c"), (0, -1, 1), pos)  # root not first
    with pytest.raises(ValueError):
        Skeleton(("a", "b", "c"), (-1, 2, 0), pos)  # child before parent
    with pytest.raises(ValueError):
        Skeleton(("a", "b", "b"), (-1, 0, 0), pos)  # duplicate name


def test_load_template_file(tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(humanoid().to_dict()))
    assert Skeleton.load(path).names == humanoid().names


RIGS = ["meshes/makehuman/mh_female_child/mh_female_child_cmu_mb_rig.txt",
        "meshes/makehuman/mh_base/mh_base_mixamo_rig.txt",
        "meshes/makehuman/mh_base/mh_base_game_engine_rig.txt",
        "meshes/cesium/CesiumMan_rig.txt"]


def _records(path):
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    joints = {r[1]: [float(x) for x in r[2:5]] for r in rows if r[0] == "joints"}
    roots = [r[1] for r in rows if r[0] == "root"]
    hier = {r[2]: r[1] for r in rows if r[0] == "hier"}
    skin = [r for r in rows if r[0] == "skin"]
    return joints, roots, hier, skin


@pytest.mark.parametrize("relative", RIGS)
def test_read_rignet(relative):
    path = shared_file(relative)
    joints, roots, hier, skin = _records(path)
    sk, weights = read_rignet(path)
    assert len(sk) == len(joints)  # counted from the file's `joints` lines
    assert set(sk.names) == set(joints)
    assert sk.names[0] == roots[0] and sk.parents[0] == -1
    for i, n in enumerate(sk.names):
        np.testing.assert_allclose(sk.positions[i], joints[n])
        if i:
            assert sk.names[sk.parents[i]] == hier[n]
    assert len(weights) == len(skin)
    for vid, w in list(weights.items())[:200]:
        assert sum(x for _, x in w) == pytest.approx(1.0, abs=1e-3)
        assert all(j in joints for j, _ in w)


def test_read_rignet_expected_counts():
    assert len(read_rignet(shared_file(RIGS[0]))[0]) == 38
    assert len(read_rignet(shared_file(RIGS[3]))[0]) == 19


@pytest.mark.parametrize("relative", [
    RIGS[0], RIGS[1],
    RIGS[2],
])
def test_read_rignet_finds_mirror_pairs(relative):
    sk, _ = read_rignet(shared_file(relative))
    height = np.ptp(sk.positions[:, 1])
    x = sk.positions[:, 0]
    one_sided = [i for i in range(len(sk)) if abs(x[i]) > 0.02 * height]
    assert len(sk.symmetric) >= len(one_sided) // 2 > 0
    for a, b in sk.symmetric:
        # MakeHuman's rule-based rigs are symmetric up to ~1 % of the height (mixamo shoulders)
        np.testing.assert_allclose(sk.positions[a] * [-1, 1, 1], sk.positions[b], atol=0.02 * height)


@pytest.mark.parametrize("text", [
    pytest.param("joints A 0 0 0\njoints B 0 x 1\nroot A\nhier A B\n", id="not-a-number"),
    pytest.param("joints A 0 0 0\njoints B 0 1\nroot A\nhier A B\n", id="two-coordinates"),
])
def test_read_rignet_malformed(tmp_path, text):
    path = tmp_path / "bad_rig.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match="malformed rig line"):
        read_rignet(path)


def test_read_rignet_without_root(tmp_path):
    path = tmp_path / "no_root_rig.txt"
    path.write_text("joints A 0 0 0\njoints B 0 1 0\nhier A B\n")
    with pytest.raises(ValueError, match="root"):
        read_rignet(path)
