"""The CLI's solver process (diffrig.prewarm): the shapes it prepares for are the ones the refinement
builds, its solve is the in-process one, a failed child falls back to solving in-process, and the
CLI's own process never imports JAX."""

from __future__ import annotations

import os
import runpy
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO_ROOT
from diffrig import embed, prewarm, refine, refine_aot
from diffrig.skeleton import Skeleton


def _leaf_spec(params, data, y0):
    return [(tuple(a.shape), np.asarray(a).dtype.str) for a in (*params, *refine.padded(data), y0)]


def _simple18() -> Skeleton:
    """The example's custom 18-joint template (no spine, head, clavicles, wrists or toes)."""
    return Skeleton.from_dict(runpy.run_path(str(REPO_ROOT / "examples" / "custom_template.py"))["simple18"]())


@pytest.mark.parametrize("template", ["humanoid", "simple18"])
def test_arg_spec_is_what_build_makes(small_problem, template):
    """The shapes a solver is compiled for before the mesh is read are those of the real arrays."""
    p = small_problem
    sk = p.skeleton if template == "humanoid" else _simple18()
    initial = p.embedding.positions if template == "humanoid" else embed.embed(p.disc, sk, p.mesh.vertices).positions
    params, data = refine.build_arrays(p.disc, sk, initial, p.mesh.vertices, p.mesh.faces)
    assert refine.arg_spec(sk) == _leaf_spec(params, data, refine._f32(initial))
    assert data.depth.shape == p.disc.grid.depth.shape  # sent unpadded, padded where it is solved
    assert refine.padded(data).depth.shape == (refine.FIELD_SIDE,) * 3


@pytest.fixture()
def aot_env(tmp_path, monkeypatch):
    """A private folder for the exported solve (the child inherits the environment)."""
    monkeypatch.setenv(refine_aot.AOT_ENV, str(tmp_path / "aot"))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    return tmp_path


def test_solver_process_gives_the_in_process_result(small_problem, aot_env):
    p = small_problem
    args = (p.disc, p.skeleton, p.embedding.positions, p.mesh.vertices, p.mesh.faces)
    here = refine.refine(*args)
    with prewarm.solver_process(meanwhile=("json",)) as solver:
        solver.prepare(p.skeleton)
        calls = []
        spy = lambda *a: calls.append(solver(*a)) or calls[-1]
        there = refine.refine(*args, solver=spy)
        assert calls and calls[0] is not None, "the child did not answer"
        child = solver._proc
        assert child.poll() is None  # still serving until closed
    assert child.returncode is not None
    np.testing.assert_allclose(there.positions, here.positions, atol=1e-6)
    assert there.steps == here.steps and there.success == here.success
    assert there.energy_after == pytest.approx(here.energy_after, rel=1e-6)
    # the child prepared the compiled solve in the shared folder
    assert list((aot_env / "aot").glob("refine-*.jaxexport"))


def test_a_dead_child_falls_back_to_solving_here(small_problem, aot_env):
    p = small_problem
    args = (p.disc, p.skeleton, p.embedding.positions, p.mesh.vertices, p.mesh.faces)
    solver = prewarm.solver_process()
    solver.prepare(p.skeleton)
    solver._proc.kill()
    solver._proc.wait()
    answers = []
    out = refine.refine(*args, solver=lambda *a: answers.append(solver(*a)) or answers[-1])
    assert answers == [None]
    np.testing.assert_allclose(out.positions, refine.refine(*args).positions, atol=1e-6)
    solver.close()


def test_a_hung_child_is_given_up_after_the_timeout(small_problem, aot_env):
    """A child that never answers (stuck, say) is killed after `timeout`, and the refinement is
    solved in-process as with a dead one."""
    p = small_problem
    args = (p.disc, p.skeleton, p.embedding.positions, p.mesh.vertices, p.mesh.faces)
    solver = prewarm.SolverProcess(timeout=0.5)
    solver.close()
    stuck = ("import sys, threading, time; "
             "threading.Thread(target=sys.stdin.buffer.read, daemon=True).start(); time.sleep(20)")
    hung = subprocess.Popen([sys.executable, "-c", stuck], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    solver._proc = hung  # takes the request, answers nothing, and exits only 20 s later
    answers = []
    t = time.perf_counter()
    out = refine.refine(*args, solver=lambda *a: answers.append(solver(*a)) or answers[-1])
    assert answers == [None] and hung.returncode is not None and solver._proc is None
    assert time.perf_counter() - t < 10  # not the 20 s until the child's end
    np.testing.assert_allclose(out.positions, refine.refine(*args).positions, atol=1e-6)


def test_close_does_not_wait_for_a_child_still_importing(aot_env):
    solver = prewarm.solver_process()
    child = solver._proc
    t = time.perf_counter()
    solver.close()
    assert time.perf_counter() - t < 1.0 and child.returncode is not None


def test_switched_off_by_the_environment(monkeypatch):
    monkeypatch.setenv(prewarm.ENV, "0")
    assert prewarm.solver_process() is None


def test_the_cli_process_never_imports_jax(tmp_path, small_mesh_path):
    """`diffrig rig` refines through its child: the CLI's process itself has no JAX loaded."""
    code = ("import sys\nfrom diffrig.cli import main\nrc = main(sys.argv[1:])\n"
            "print('JAX' if 'jax' in sys.modules else 'NO JAX', rc)")
    env = dict(os.environ, DIFFRIG_JAX_CACHE=str(tmp_path / "cache"), JAX_PLATFORMS="cpu")
    run = subprocess.run([sys.executable, "-c", code, "rig", str(small_mesh_path), "-o", str(tmp_path / "out")],
                         capture_output=True, text=True, env=env, cwd=REPO_ROOT, timeout=600)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split()[-3:] == ["NO", "JAX", "0"], run.stdout
    assert (tmp_path / "out" / "rig.json").is_file()
