"""Command line: `python -m diffrig.cli rig MESH -o OUTDIR`, run as a subprocess like a user would."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from conftest import REPO_ROOT, input_vertices

EXIT_USER_ERROR = 2


@pytest.fixture(scope="session")
def cli_env(tmp_path_factory):
    """Environment for the subprocesses: a private JAX compilation cache (nothing written to ~)."""
    env = dict(os.environ)
    env["DIFFRIG_JAX_CACHE"] = str(tmp_path_factory.mktemp("jax-cache"))
    env["JAX_PLATFORMS"] = "cpu"
    return env


def run_cli(args, env, timeout=600):
    return subprocess.run([sys.executable, "-m", "diffrig.cli", *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=REPO_ROOT, timeout=timeout)


def test_help(cli_env):
    for args in (["--help"], ["rig", "--help"]):
        p = run_cli(args, cli_env, timeout=60)
        assert p.returncode == 0, p.stderr
        assert "usage" in p.stdout.lower()
    assert "OUTDIR" in run_cli(["rig", "--help"], cli_env, timeout=60).stdout


def test_no_command_is_a_usage_error(cli_env):
    p = run_cli([], cli_env, timeout=60)
    assert p.returncode == EXIT_USER_ERROR


def _write_bad(kind, folder):
    """Write one bad input of the given kind; return its path (which may not exist)."""
    if kind == "missing":
        return folder / "does_not_exist.obj"
    if kind == "garbage":
        path = folder / "garbage.obj"
        rng = np.random.default_rng(7)
        words = ["".join(chr(c) for c in rng.integers(33, 126, size=rng.integers(1, 12)))
                 for _ in range(300)]
        path.write_text(" ".join(words))
        return path
    if kind == "empty":
        path = folder / "empty.obj"
        path.write_bytes(b"")
        return path
    if kind == "nan":
        path = folder / "nan_vertices.obj"
        box = trimesh.creation.box((0.3, 1.0, 0.2))
        v = np.asarray(box.vertices, float)
        v[3] = np.nan
        lines = [f"v {a} {b} {c}" for a, b, c in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in box.faces]
        path.write_text("\n".join(lines) + "\n")
        return path
    if kind == "box":
        path = folder / "box.obj"
        trimesh.creation.box((0.35, 1.0, 0.25)).export(path)
        return path
    if kind == "sphere":
        path = folder / "sphere.obj"
        trimesh.creation.icosphere(subdivisions=2).export(path)
        return path
    if kind == "unsupported":
        path = folder / "mesh.fbx"
        path.write_text("Kaydara FBX Binary\n")
        return path
    if kind == "folder":
        path = folder / "folder.obj"
        path.mkdir()
        return path
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["missing", "garbage", "empty", "nan", "box", "sphere", "unsupported",
                                  "folder"])
def test_bad_input_one_line_exit_2(tmp_path, cli_env, kind):
    mesh = _write_bad(kind, tmp_path)
    out = tmp_path / "out"
    p = run_cli(["rig", mesh, "-o", out], cli_env, timeout=300)
    assert p.returncode == EXIT_USER_ERROR, (p.returncode, p.stderr[-2000:])
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert mesh.name in lines[0]
    assert lines[0].startswith("diffrig: error:")
    assert "Traceback" not in p.stderr
    assert p.stdout == ""
    assert not (out / "rig.json").exists()
    assert not out.exists() or not any(out.iterdir())  # nothing written, not even a temporary file


def test_non_humanoid_says_so(tmp_path, cli_env):
    mesh = _write_bad("box", tmp_path)
    p = run_cli(["rig", mesh, "-o", tmp_path / "out"], cli_env, timeout=300)
    assert p.returncode == EXIT_USER_ERROR
    assert "humanoid" in p.stderr


def test_output_is_a_file(tmp_path, cli_env, small_mesh_path):
    out = tmp_path / "taken"
    out.write_text("not a folder")
    p = run_cli(["rig", small_mesh_path, "-o", out], cli_env, timeout=60)
    assert p.returncode == EXIT_USER_ERROR
    assert len(p.stderr.strip().splitlines()) == 1 and "taken" in p.stderr
    assert out.read_text() == "not a folder"


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory, cli_env, small_mesh_path):
    out = tmp_path_factory.mktemp("cli") / "out"
    p = run_cli(["rig", small_mesh_path, "-o", out, "--json"], cli_env)
    return p, out


def test_rig_writes_rig_json(cli_run, small_mesh_path):
    import diffrig

    p, out = cli_run
    assert p.returncode == 0, p.stderr[-3000:]
    path = out / "rig.json"
    assert path.is_file()
    assert sorted(f.name for f in out.iterdir()) == ["character.glb", "rig.json", "weights.npz"]
    rig = json.loads(path.read_text())
    assert rig["format"] == "diffrig-rig/1"
    names = [j["name"] for j in rig["joints"]]
    assert names == list(diffrig.humanoid().names) and len(names) == 26
    by_name = {j["name"]: j for j in rig["joints"]}
    for j in rig["joints"]:
        assert j["parent"] is None or j["parent"] in by_name
    assert sum(j["parent"] is None for j in rig["joints"]) == 1
    # positions are in the input mesh's coordinates: inside its bounding box
    v = input_vertices(small_mesh_path)
    lo, hi = v.min(0), v.max(0)
    slack = 1e-6 * np.ptp(v, axis=0).max()
    pos = np.array([j["position"] for j in rig["joints"]])
    assert pos.shape == (26, 3) and np.isfinite(pos).all()
    assert (pos >= lo - slack).all() and (pos <= hi + slack).all()
    assert pos[names.index("head_end"), 1] > pos[names.index("hips"), 1] > pos[names.index("left_ankle"), 1]
    t = rig["timings_s"]
    for stage in ("load", "discretize", "embed", "refine", "skin", "total"):
        assert t[stage] >= 0
    assert t["total"] == pytest.approx(sum(t[s] for s in ("load", "discretize", "embed", "refine", "skin")),
                                       abs=3e-3)
    assert rig["diagnostics"]["skin"]["method"] == "learned"  # 'auto': diffrig.skin.DEFAULT
    assert rig["diagnostics"]["mesh"]["n_vertices"] == len(v)


def test_rig_json_summary_on_stdout(cli_run):
    p, out = cli_run
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout)  # stdout holds the JSON document and nothing else
    assert summary["joints"] == 26
    assert os.path.samefile(summary["rig"], out / "rig.json")
    assert summary["repairs"] == []
    assert set(summary["timings_s"]) >= {"load", "discretize", "embed", "refine", "total"}


def _check_outputs(out, n_input_vertices, names, positions):
    """weights.npz (input vertex order, ≤ 4 influences, rows sum to 1) and character.glb agree, the
    glb reads back with the skeleton, and passes the Khronos validator."""
    from diffrig.export import read_glb

    w = np.load(out / "weights.npz")
    assert list(w["joint_names"]) == list(names)
    W = np.zeros((n_input_vertices, len(names)))
    np.add.at(W, (w["vertex"], w["joint"]), w["weight"])
    assert np.allclose(W.sum(1), 1, atol=1e-5)
    assert np.bincount(w["vertex"], minlength=n_input_vertices).max() <= 4
    g = read_glb(out / "character.glb")
    assert list(g["names"]) == list(names)
    assert np.allclose(g["positions"], positions, atol=1e-5)
    eye = np.einsum("jab,jbc->jac", np.asarray(g["world_matrices"]), np.asarray(g["inverse_bind_matrices"]))
    assert np.abs(eye - np.eye(4)).max() < 1e-5
    Wg = np.zeros((len(g["vertices"]), len(names)))
    np.add.at(Wg, (np.repeat(np.arange(len(Wg)), 4), np.asarray(g["joints"]).ravel()), np.asarray(g["weights"]).ravel())
    assert np.allclose(Wg.sum(1), 1, atol=1e-5)
    return W, Wg, g


def test_rig_writes_weights_and_a_valid_glb(cli_run, small_mesh_path):
    p, out = cli_run
    assert p.returncode == 0, p.stderr[-3000:]
    rig = json.loads((out / "rig.json").read_text())
    names = [j["name"] for j in rig["joints"]]
    pos = np.array([j["position"] for j in rig["joints"]])
    v = input_vertices(small_mesh_path)
    W, Wg, g = _check_outputs(out, len(v), names, pos)
    # every input vertex's weights equal those of the glb vertex at the same place
    d = np.linalg.norm(v[:, None, :3] - np.asarray(g["vertices"])[None], axis=-1)
    assert np.abs(W - Wg[d.argmin(1)]).max() < 1e-5
    # the hand follows the arm, the foot the leg (anatomy of the weights)
    hand = v[:, 0].argmax()  # the character's left-most (+X) vertex: the left hand
    arm = {names.index(n) for n in ("left_elbow", "left_wrist", "left_hand_end")}
    assert arm & set(np.flatnonzero(W[hand] > 0.3))


def test_glb_passes_the_khronos_validator(cli_run):
    import shutil

    from conftest import _in_ci

    if shutil.which("node") is None or not (REPO_ROOT / "viewer/node_modules/gltf-validator").is_dir():
        msg = "node or viewer/node_modules/gltf-validator missing (run make setup)"
        pytest.fail(msg) if _in_ci() else pytest.skip(msg)
    from diffrig.export import validate

    p, out = cli_run
    report = validate(out / "character.glb")
    assert report["errors"] == 0, report["messages"]


def test_skin_a_given_rig(tmp_path, cli_env):
    from conftest import shared_file

    from diffrig.skeleton import read_rignet

    mesh = shared_file("meshes/cesium/CesiumMan.obj")
    rig = shared_file("meshes/cesium/CesiumMan_rig.txt")
    out = tmp_path / "out"
    p = run_cli(["skin", mesh, "--skeleton", rig, "-o", out, "--json"], cli_env, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout)
    assert summary["skin"] == "learned" and summary["joints"] == 19
    sk, _ = read_rignet(rig)
    W, _, _ = _check_outputs(out, len(input_vertices(mesh)), sk.names, sk.positions)
    assert json.loads((out / "rig.json").read_text())["diagnostics"]["skin"]["leaf_extensions"]
    p = run_cli(["skin", mesh, "--skeleton", rig, "-o", tmp_path / "near", "--method", "nearest"], cli_env)
    assert p.returncode == 0
    Wn, _, _ = _check_outputs(tmp_path / "near", len(W), sk.names, sk.positions)
    assert set(np.unique(Wn)) <= {0.0, 1.0} and not set(np.unique(W)) <= {0.0, 1.0}


def test_skin_default_uses_the_prior_that_names_the_skeleton(tmp_path, cli_env):
    """CesiumMan's rig (above) gets the conventions learned by joint role by default; a MakeHuman CMU
    rig gets the shipped mh_base prior, which names every one of its joints."""
    from conftest import shared_file

    mh = "meshes/makehuman/mh_female_young/mh_female_young"
    out = tmp_path / "out"
    p = run_cli(["skin", shared_file(mh + ".obj"), "--skeleton", shared_file(mh + "_cmu_mb_rig.txt"), "-o", out,
                 "--json"], cli_env, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(p.stdout)["skin"] == "learned"
    diag = json.loads((out / "rig.json").read_text())["diagnostics"]["skin"]
    assert diag["method"] == "learned" and diag["conventions"]["name"] == "mh_base"


@pytest.mark.parametrize("kind", ["missing", "garbage", "json"])
def test_skin_bad_skeleton_one_line_exit_2(tmp_path, cli_env, small_mesh_path, kind):
    rig = tmp_path / ("rig.json" if kind == "json" else "rig.txt")
    if kind == "garbage":
        rig.write_text("joints hips 0 0\nnonsense\n")
    elif kind == "json":
        rig.write_text('{"joints": [{"name": "a", "parent": "nobody", "position": [0, 0, 0]}]}')
    out = tmp_path / "out"
    p = run_cli(["skin", small_mesh_path, "--skeleton", rig, "-o", out], cli_env, timeout=120)
    assert p.returncode == EXIT_USER_ERROR, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and rig.name in lines[0] and "Traceback" not in p.stderr
    assert not out.exists() or not any(out.iterdir())


def test_rig_bad_template_one_line_exit_2(tmp_path, cli_env, small_mesh_path):
    template = tmp_path / "template.json"
    template.write_text('{"joints": 3}')
    out = tmp_path / "out"
    p = run_cli(["rig", small_mesh_path, "-o", out, "--template", template], cli_env, timeout=120)
    assert p.returncode == EXIT_USER_ERROR, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "template.json" in lines[0] and "Traceback" not in p.stderr
    assert not out.exists()
