"""Skin conventions learned across artists by joint role (diffrig.skin.roles, diffrig.skin.conventions):
the role map on artists' rigs, the shipped conventions on sources they were never learned from, and
that the roles matter (the same numbers on shuffled roles do worse)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import shared_file

import diffrig
from diffrig.skeleton import read_rignet, rignet_weights
from diffrig.skin import metrics as MT
from diffrig.skin import skin
from diffrig.skin.conventions import Conventions, load_conventions, roles_of
from diffrig.skin.learn import blend
from diffrig.skin.roles import ROLES

# validation characters (sources the shipped conventions never saw) and their folders
HELD_OUT = {"kaykit_mannequin_medium": ("kaykit", "meshes/cartoon/kaykit_mannequin_medium"),
            "q_men_spacesuit": ("quaternius", "meshes/helmet_armour/q_men_spacesuit"),
            "godot_gdquest_mannequiny": ("godot", "meshes/adult_tpose/godot_gdquest_mannequiny")}


def _artist(folder: str, name: str | None = None):
    """A shared character with its artist's rig: mesh, skeleton, weights (input order), vertices."""
    name = name or folder.rsplit("/", 1)[1]
    m = diffrig.load_mesh(shared_file(f"{folder}/{name}.obj"))
    sk, sw = read_rignet(shared_file(f"{folder}/{name}_rig.txt"))
    G = rignet_weights(sw, sk, len(m.input_to_vertex))
    vin = m.to_input(m.vertices)[m.input_to_vertex]
    return m, sk, G, vin


def test_roles_of_an_artist_rig_by_anatomy_not_names():
    m, sk, _, _ = _artist("meshes/adult_tpose/q_men_beach")
    roles = dict(zip(sk.names, roles_of(sk, m.from_input(sk.positions))))
    want = {"Hips": "hips", "Shoulder.L": "clavicle", "UpperArm.R": "shoulder", "LowerArm.L": "elbow",
            "Hand.R": "wrist", "Index3.L": "wrist+", "UpperLeg.L": "hip", "LowerLeg.R": "knee", "Foot.L": "ankle",
            "Head": "head", "Root": "other"}
    assert {k: roles[k] for k in want} == want
    # CesiumMan's names carry no convention: its legs are found by the tree's geometry
    m, sk, _, _ = _artist("meshes/cesium", "CesiumMan")
    roles = dict(zip(sk.names, roles_of(sk, m.from_input(sk.positions))))
    assert [roles[f"leg_joint_{s}_{k}"] for s in "LR" for k in (1, 2, 3)] == ["hip", "knee", "ankle"] * 2


def test_roles_of_diffrigs_own_skeleton_are_its_names():
    from diffrig.skeleton import humanoid

    sk = humanoid()
    roles = roles_of(sk, sk.positions)
    assert roles == tuple(n.removeprefix("left_").removeprefix("right_") for n in sk.names)


def test_blend_is_heat_without_conventions_and_stays_on_the_simplex():
    rng = np.random.default_rng(0)
    H = rng.uniform(size=(40, 3)) * (rng.uniform(size=(40, 3)) > 0.3)
    H[0] = 0
    H /= np.maximum(H.sum(1, keepdims=True), 1e-12)
    roles = ("elbow", "wrist", "other")
    np.testing.assert_allclose(Conventions({}, {}).apply(H, roles), H, atol=1e-6)
    W = Conventions({"elbow": 1.0}, {"wrist": 2.0}).apply(H, roles)
    assert (W[0] == 0).all() and np.allclose(W[1:].sum(1), 1, atol=1e-5) and (W[H == 0] == 0).all()
    both = (H[:, 0] > 0) & (H[:, 1] > 0)
    np.testing.assert_allclose(W[both, 0] / W[both, 1], np.e * H[both, 0] / H[both, 1] ** 2, rtol=1e-4)


def test_shipped_conventions_learned_on_tuning_sources_only():
    conv = load_conventions()
    assert set(conv.source["sources"]).isdisjoint({src for src, _ in HELD_OUT.values()})
    assert set(conv.biases) <= set(ROLES) and all(p > 0 for p in conv.sharpness.values())
    assert conv.source["loss_after_pct"] < conv.source["loss_before_pct"]


@pytest.mark.parametrize("name", list(HELD_OUT))
def test_learned_conventions_transfer_to_a_source_never_seen(name):
    """On a source the conventions never saw, heat with them deforms closer to the artist's skinning
    than heat without; the same numbers given to shuffled roles do worse than on the right roles."""
    m, sk, G, vin = _artist(HELD_OUT[name][1])
    T = MT.random_poses(sk.parents, sk.positions, 20, 40.0, seed=0)
    height = float(np.ptp(vin[:, 1]))
    err = lambda W: MT.deformation_error(vin, W[m.input_to_vertex], G, T, height)["mean_pct"]
    heat = skin(m, sk, "heat").matrix
    roles = roles_of(sk, m.from_input(sk.positions))
    conv = load_conventions()
    learned = skin(m, sk, "learned")
    assert learned.diagnostics["conventions"]["name"] == "roles"
    e_heat, e_learned = err(heat), err(learned.matrix)
    assert e_learned < 0.95 * e_heat, (e_learned, e_heat)
    shuffled = tuple(np.random.default_rng(1).permutation(roles))
    assert err(conv.apply(heat, shuffled)) > e_learned


def test_bad_conventions_files_are_refused(tmp_path):
    cases = {"{": "not a JSON", '{"format": "x"}': "not skin conventions",
             json.dumps({"format": "diffrig-skin-conventions/1", "biases": {}, "sharpness": {"elbow": 0}}):
                 "non-positive"}
    for content, problem in cases.items():
        p = tmp_path / "c.json"
        p.write_text(content)
        with pytest.raises(ValueError, match=problem):
            load_conventions(p)
    with pytest.raises(ValueError, match="cannot read"):
        load_conventions(tmp_path / "missing.json")


def test_applied_conventions_are_the_learning_objectives_blend():
    import jax.numpy as jnp

    rng = np.random.default_rng(2)
    H = rng.uniform(size=(30, 3)) * (rng.uniform(size=(30, 3)) > 0.3)
    conv = Conventions({"elbow": 0.7, "other": -0.4}, {"elbow": 1.3, "wrist": 0.8})
    roles = ("elbow", "wrist", "other")
    b, lp = conv.vectors(roles)
    np.testing.assert_allclose(conv.apply(H, roles), np.asarray(blend(jnp.asarray(b), jnp.asarray(lp), jnp.asarray(H, jnp.float32))),
                               atol=1e-5)


def test_blend_gradient_is_finite_where_heat_vanishes():
    import jax
    import jax.numpy as jnp

    H = jnp.asarray([[0.7, 0.3, 0.0], [0.0, 0.0, 0.0]], jnp.float32)
    g = jax.grad(lambda b: blend(b, jnp.zeros(3), H)[0, 0])(jnp.zeros(3))
    assert np.isfinite(np.asarray(g)).all() and float(g[0]) > 0
