"""Skin-weight priors (diffrig.skin.prior): blending, learning from an example, matching, files, CLI."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import shared_file
from test_skin import _ground_truth, bar_skeleton, tube

from diffrig.mesh import mesh_from_arrays
from diffrig.skeleton import humanoid, read_rignet
from diffrig.skin import metrics as MT
from diffrig.skin import Weights, skin
from diffrig.skin.learn import learn_prior
from diffrig.skin.prior import SkinPrior, load_prior, resolve, shipped

MH = "meshes/makehuman"


def test_neutral_prior_is_heat_and_rows_stay_on_the_simplex():
    rng = np.random.default_rng(0)
    H = rng.uniform(size=(50, 4)) * (rng.uniform(size=(50, 4)) > 0.4)
    H[0] = 0.0  # a vertex without heat keeps no weight
    H = H / np.maximum(H.sum(1, keepdims=True), 1e-12)
    names = ("a", "b", "c", "d")
    neutral = SkinPrior("n", 1.0, dict.fromkeys(names, 0.0)).apply(H, names)
    np.testing.assert_allclose(neutral, H, atol=1e-6)
    W = SkinPrior("p", 2.0, {"a": 1.5, "b": -2.0, "c": 0.0, "d": 0.3}).apply(H, names)
    np.testing.assert_allclose(W[1:].sum(1), 1.0, atol=1e-5)
    assert (W[H == 0] == 0).all() and (W >= 0).all() and (W[0] == 0).all()
    # a bias scales a joint's weight against the others' by exp(bias) wherever both have heat
    W1 = SkinPrior("q", 1.0, {"a": 1.5, "b": -2.0, "c": 0.0, "d": 0.3}).apply(H, names)
    both = (H[:, 0] > 0) & (H[:, 1] > 0)
    np.testing.assert_allclose(W1[both, 0] / W1[both, 1], np.exp(3.5) * H[both, 0] / H[both, 1], rtol=1e-4)


@pytest.fixture(scope="module")
def bent_bar():
    """A two-bone bar whose 'artist' gives the middle joint's region a rigid start 0.3 beyond the
    joint (heat blends around the joint instead)."""
    v, f = tube()
    m = mesh_from_arrays(v, f, path="<bar>", repair=False)
    sk = bar_skeleton()
    x = m.to_input(m.vertices)[m.input_to_vertex][:, 0]
    G = np.zeros((len(x), 3))
    G[:, 1] = 1.0 / (1.0 + np.exp(-(x - 1.3) / 0.03))
    G[:, 0] = 1.0 - G[:, 1]
    return m, sk, G


def _error(m, sk, W_welded, G, seed=0):
    v = m.to_input(m.vertices)[m.input_to_vertex]
    T = MT.random_poses(sk.parents, sk.positions, 10, 40.0, seed=seed)
    return MT.deformation_error(v, Weights(W_welded, sk.names, "test").for_input(m), G, T, 1.0)["mean_pct"]


def test_learning_recovers_a_convention_heat_misses(bent_bar, tmp_path):
    m, sk, G = bent_bar
    heat = skin(m, sk, "heat").matrix
    prior = learn_prior(m, sk, G, name="bar", max_steps=200)
    W = prior.apply(heat, sk.names)
    e_heat, e_prior = _error(m, sk, heat, G), _error(m, sk, W, G)
    assert e_prior < 0.5 * e_heat, (e_prior, e_heat)
    assert prior.biases["root"] > prior.biases["mid"]  # the root's region grows past the joint
    assert prior.source["loss_after_pct"] < prior.source["loss_before_pct"]
    # a file round trip keeps it; a prior of other joint names does not apply
    path = tmp_path / "bar.json"
    prior.save(path)
    again = load_prior(path)
    assert again == prior and not list(tmp_path.glob("*.tmp*"))
    assert resolve(again, sk.names)[0] == again
    with pytest.raises(ValueError, match="no bias for joint"):
        resolve(again, ("root", "mid", "elsewhere"))


def test_fitted_starts_from_the_prior_asked_for(bent_bar, tmp_path):
    m, sk, G = bent_bar
    prior = learn_prior(m, sk, G, name="bar", max_steps=200)
    plain = skin(m, sk, "fitted", prior=None)
    with_prior = skin(m, sk, "fitted", prior=prior)
    assert plain.diagnostics["conventions"]["name"] is None
    assert with_prior.diagnostics["conventions"]["name"] == "bar"
    assert _error(m, sk, with_prior.matrix, G) < 0.6 * _error(m, sk, plain.matrix, G)
    # no shipped name prior names root/mid/tip_end: the role conventions apply
    assert skin(m, sk, "learned").diagnostics["conventions"]["name"] == "roles"
    np.testing.assert_allclose(with_prior.matrix.sum(1), 1.0, atol=1e-5)
    assert ((with_prior.matrix > 0).sum(1) <= 4).all()


def test_auto_picks_a_shipped_prior_only_where_it_names_every_joint():
    assert "mh_base" in shipped()
    cmu, _ = read_rignet(shared_file(f"{MH}/mh_female_child/mh_female_child_cmu_mb_rig.txt"))
    chosen, why = resolve("auto", cmu.names)
    assert chosen is not None and chosen.name == "mh_base" and "every joint" in why
    assert resolve("auto", humanoid().names)[0] is None
    assert resolve("none", cmu.names)[0] is None
    renamed = tuple(n.lower() for n in cmu.names)  # names match case-blind
    assert resolve("mh_base", renamed)[0].name == "mh_base"


def test_auto_reads_a_shipped_prior_once_and_again_when_it_changes(tmp_path, monkeypatch):
    from diffrig.skin import prior as P

    shutil.copy(P.PRIORS_DIR / "mh_base.json", tmp_path / "mh_base.json")
    monkeypatch.setattr(P, "PRIORS_DIR", tmp_path)
    monkeypatch.setattr(P, "_SHIPPED", {})
    names = tuple(load_prior(tmp_path / "mh_base.json").biases)
    reads = []
    monkeypatch.setattr(P, "load_prior", lambda p: reads.append(p) or load_prior(p))
    first = resolve("auto", names)[0]
    first.biases[names[0]] = 99.0  # a caller's edit stays its own
    second = resolve("auto", names)[0]
    assert len(reads) == 1 and second.biases[names[0]] != 99.0
    d = json.loads((tmp_path / "mh_base.json").read_text())
    d["sharpness"] = 2.5
    (tmp_path / "mh_base.json").write_text(json.dumps(d))
    assert resolve("auto", names)[0].sharpness == 2.5 and len(reads) == 2


@pytest.mark.parametrize("content, problem", [("{", "not a JSON"), ('{"format": "x"}', "not a skin prior"),
                                              ('{"format": "diffrig-skin-prior/1", "sharpness": -1, '
                                               '"biases": {}}', "non-positive")])
def test_bad_prior_files_are_refused(tmp_path, content, problem):
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(ValueError, match=problem):
        load_prior(p)
    with pytest.raises(ValueError, match="cannot read"):
        load_prior(tmp_path / "missing.json")


def test_cli_refuses_a_bad_prior_before_any_work(tmp_path, small_mesh_path):
    rig = tmp_path / "bar.json"
    rig.write_text(json.dumps(SkinPrior("bar", 1.0, {"root": 0.0}).to_dict()))
    cases = [(["--method", "fitted", "--prior", str(tmp_path / "nope.json")], "cannot read"),
             (["--method", "heat", "--prior", str(rig)], "only applies to --method learned or fitted"),
             (["--method", "fitted", "--prior", str(rig)], "no bias for joint")]
    for extra, problem in cases:
        out = tmp_path / "out"
        r = subprocess.run([sys.executable, "-m", "diffrig.cli", "rig", str(small_mesh_path), "-o", str(out),
                            *extra], capture_output=True, text=True)
        assert r.returncode == 2, r.stderr
        assert problem in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert not out.exists()


def test_shipped_prior_on_held_out_makehuman_shapes():
    """The shipped prior (learned on mh_base) on the child: fitted weights deform ≤ 0.7× as far from
    the artist's as bone heat's (measured 0.31×); relearning it from mh_base reproduces it; and
    mh_base's thumb tips are tails, not weighted leaves."""
    base, sk_b, G_b, _, _ = _ground_truth(f"{MH}/mh_base/mh_base.obj", f"{MH}/mh_base/mh_base_cmu_mb_rig.txt")
    heat_b = skin(base, sk_b, "heat")
    assert heat_b.diagnostics["leaf_extensions"] == []
    relearned = learn_prior(base, sk_b, G_b, name="mh_base", heat_w=heat_b.matrix)
    name = "mh_female_child"
    m, sk, G, vin, height = _ground_truth(f"{MH}/{name}/{name}.obj", f"{MH}/{name}/{name}_cmu_mb_rig.txt")
    T = MT.random_poses(sk.parents, sk.positions, 8, 40.0, seed=0)
    err = lambda W: MT.deformation_error(vin, W, G, T, height)["mean_pct"]
    heat = skin(m, sk, "heat")
    fitted = skin(m, sk, "fitted")
    assert fitted.diagnostics["conventions"]["name"] == "mh_base"
    e_heat, e_fit = err(heat.for_input(m)), err(fitted.for_input(m))
    assert e_fit <= 0.7 * e_heat, (e_fit, e_heat)
    shipped_w = load_prior("mh_base").apply(heat.matrix, sk.names)
    relearned_w = relearned.apply(heat.matrix, sk.names)
    e_ship, e_re = (err(Weights(w, sk.names, "prior").for_input(m)) for w in (shipped_w, relearned_w))
    assert abs(e_re - e_ship) <= 0.1 * e_ship, (e_re, e_ship)
