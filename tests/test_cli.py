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
    assert [f.name for f in out.iterdir()] == ["rig.json"]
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
    for stage in ("load", "discretize", "embed", "refine", "total"):
        assert t[stage] >= 0
    assert t["total"] == pytest.approx(sum(t[s] for s in ("load", "discretize", "embed", "refine")),
                                       abs=2e-3)
    assert rig["diagnostics"]["mesh"]["n_vertices"] == len(v)


def test_rig_json_summary_on_stdout(cli_run):
    p, out = cli_run
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout)  # stdout holds the JSON document and nothing else
    assert summary["joints"] == 26
    assert os.path.samefile(summary["rig"], out / "rig.json")
    assert summary["repairs"] == []
    assert set(summary["timings_s"]) >= {"load", "discretize", "embed", "refine", "total"}
