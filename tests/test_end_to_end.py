"""The whole pipeline on real meshes: accuracy against a ground-truth rig, and the Rig object's contract."""

from __future__ import annotations

import json

import numpy as np
import pytest

import diffrig

from conftest import input_vertices, shared_file

GT_MESH = "meshes/makehuman/mh_female_child/mh_female_child.obj"
GT_RIG = "meshes/makehuman/mh_female_child/mh_female_child_cmu_mb_rig.txt"
# Landmark mean error, % of the mesh height. Measured 1.19 % with the cross-section calibration
# (1.40 % at 499a889, 2.43 % at d4c2258, 4.18 % at 987bef3; Pinocchio: 1.92 % on this mesh);
# bound = 1.3 x the measurement, capped at 6 %. Tighten as it improves.
MEASURED_MEAN_ERROR_PCT = 1.19
MEAN_ERROR_BOUND_PCT = min(6.0, round(1.3 * MEASURED_MEAN_ERROR_PCT, 1))


def landmark_errors(rig: "diffrig.Rig", gt_skeleton, convention: dict, height: float) -> dict:
    """Distance of each landmark joint to its ground-truth joint, as % of the mesh height."""
    return {lm: 100.0 * float(np.linalg.norm(rig.joint(lm) - gt_skeleton.positions[gt_skeleton.index(g)]))
            / height for lm, g in convention.items()}


@pytest.fixture(scope="module")
def ground_truth_rig():
    return diffrig.rig(shared_file(GT_MESH))


def test_landmark_error_against_ground_truth(shared_data, ground_truth_rig):
    conventions = json.loads((shared_data / "landmarks.json").read_text())
    convention = conventions["conventions"]["cmu_mb"]
    assert set(convention) == set(diffrig.LANDMARKS) == set(conventions["landmarks"])
    gt, _ = diffrig.read_rignet(shared_file(GT_RIG))
    height = float(np.ptp(input_vertices(shared_file(GT_MESH))[:, 1]))  # Y extent of the input mesh
    errors = landmark_errors(ground_truth_rig, gt, convention, height)
    mean = float(np.mean(list(errors.values())))
    print(f"\nmh_female_child landmark mean error: {mean:.2f} % of height (bound {MEAN_ERROR_BOUND_PCT} %); "
          + ", ".join(f"{k} {v:.1f}" for k, v in errors.items()))
    assert mean < MEAN_ERROR_BOUND_PCT, errors
    # no single landmark far off (a swapped or misplaced limb shows here)
    assert max(errors.values()) < 15.0, errors


def test_ground_truth_rig_left_right(ground_truth_rig):
    r = ground_truth_rig
    for n in ("hip", "knee", "ankle", "shoulder", "elbow", "hand_end"):
        assert r.joint("left_" + n)[0] > r.joint("right_" + n)[0], n


def test_rig_contract(small_rig, small_mesh_path):
    r = small_rig
    sk = r.skeleton
    assert sk.names == diffrig.humanoid().names
    assert r.positions.shape == (26, 3) and np.isfinite(r.positions).all()
    # positions are in input coordinates; `normalised` is the same in the mesh's normalised frame
    np.testing.assert_allclose(r.positions, r.mesh.to_input(r.normalised), atol=1e-9)
    np.testing.assert_allclose(r.joint("left_knee"), r.positions[sk.index("left_knee")])
    v = input_vertices(small_mesh_path)
    slack = 1e-6 * np.ptp(v, axis=0).max()
    assert (r.positions >= v.min(0) - slack).all() and (r.positions <= v.max(0) + slack).all()
    for stage in ("load", "discretize", "embed", "refine", "skin"):
        assert r.timings_s[stage] >= 0
    assert r.timings_s["total"] == pytest.approx(sum(r.timings_s[s] for s in
                                                     ("load", "discretize", "embed", "refine", "skin")))
    assert r.weights is not None and r.weights.matrix.shape == (len(r.mesh.vertices), len(sk))
    d = r.to_json()
    assert d["format"] == "diffrig-rig/1"
    assert json.loads(json.dumps(d)) == d  # plain JSON types only
    assert [j["name"] for j in d["joints"]] == list(sk.names)
    np.testing.assert_allclose([j["position"] for j in d["joints"]], r.positions, atol=1e-6)
    emb = r.diagnostics["embedding"]
    assert np.isfinite(emb["penalty"])


def test_write_rig_json_reads_back_as_the_rig(small_rig, tmp_path):
    """rig.json as a reader sees it: every parent named before its child, the rig's joints in input
    coordinates, and `load_skeleton` (what `diffrig skin --skeleton` reads) gives the skeleton back."""
    from diffrig.pipeline import load_skeleton

    r = small_rig
    path = diffrig.write_rig_json(r, tmp_path / "out")
    joints = json.loads(open(path).read())["joints"]
    names = [j["name"] for j in joints]
    assert names == list(r.skeleton.names)
    for k, j in enumerate(joints):
        assert (j["parent"] is None) == (k == 0) and (k == 0 or j["parent"] in names[:k])
    np.testing.assert_allclose([j["position"] for j in joints], r.positions, atol=1e-6)
    back = load_skeleton(path)
    assert back.names == r.skeleton.names and tuple(back.parents) == tuple(r.skeleton.parents)
    np.testing.assert_allclose(back.positions, r.positions, atol=1e-6)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["rig.json"]


def test_progress_reports_each_stage(small_rig):
    stages = []
    diffrig.rig(small_rig.mesh, progress=stages.append, refine=False)
    assert stages == ["load", "discretize", "embed", "skin"]
    stages.clear()
    diffrig.rig(small_rig.mesh, progress=stages.append, refine=False, skin=None)
    assert stages == ["load", "discretize", "embed"]


def test_rig_runs_blas_on_one_thread_and_restores_it(small_mesh_path, monkeypatch):
    """While rig works, numpy's and scipy's OpenBLAS run one thread (see pipeline._one_blas_thread);
    afterwards the caller's setting is back."""
    import scipy.linalg  # noqa: F401  (both OpenBLAS libraries loaded)
    from threadpoolctl import threadpool_info, threadpool_limits

    import diffrig.embed as embed_mod

    blas = lambda: sorted(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")
    seen = []
    real = embed_mod.embed

    def spy(*args, **kwargs):
        seen.append(blas())
        return real(*args, **kwargs)

    monkeypatch.setattr(embed_mod, "embed", spy)
    with threadpool_limits(2, user_api="blas"):  # the caller's own setting
        before = blas()
        diffrig.rig(small_mesh_path, skin=None)
        after = blas()
    assert len(before) >= 2 and before == [2] * len(before)  # numpy's and scipy's libraries
    assert seen and all(s == [1] * len(before) for s in seen)  # (more than one call where the
    # upright embedding is checked against a head-down one)
    assert after == before
