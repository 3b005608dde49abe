"""Shared fixtures: where the test data lives, and rigs that are expensive enough to compute once.

Test data files are named by their path relative to ``../shared/data`` (the project's shared data,
beside the repository, never copied in whole). A compact corpus of small files whose licenses allow it
lives in ``tests/data/`` under the same paths (see its README.md): :func:`shared_file` takes a file from
there when the corpus holds it, so that a clone without ``../shared`` still tests every stage. Tests
that need anything else skip without the shared folder, except under CI (``CI=true``), where a missing
data folder is a configuration error and fails the run instead of silently skipping most of it; a run
that is known to have no shared data (``DIFFRIG_NO_SHARED_DATA=1``, the clone check in ``.ci/run``)
skips those tests under CI too.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO_ROOT / ".." / "shared" / "data"
TEST_DATA = REPO_ROOT / "tests" / "data"

# The small real mesh that the session-wide rig and most single-mesh tests use (~700 vertices; in the
# corpus, so these tests run on a clone too).
SMALL_MESH = "meshes/lowpoly/human_male.obj"


def _flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes")


def _in_ci() -> bool:
    return _flag("CI")


def _no_shared_data_expected() -> bool:
    """True where the run is set up without ../shared/data on purpose (DIFFRIG_NO_SHARED_DATA=1)."""
    return _flag("DIFFRIG_NO_SHARED_DATA")


def _missing_data(message: str):
    """Skip the calling test for missing shared data; fail it under CI unless that data is not expected."""
    if _in_ci() and not _no_shared_data_expected():
        pytest.fail(f"CI=true and {message}", pytrace=False)
    pytest.skip(message)


def shared_data_dir() -> Path:
    """The shared data folder; skips the calling test if it is missing (fails instead under CI=true)."""
    if not (SHARED_DATA / "README.md").is_file():
        _missing_data(f"../shared/data not found: expected the shared test data at {SHARED_DATA.resolve()} "
                      "(relative to the repository root)")
    return SHARED_DATA


def corpus_file(relative: str) -> Path | None:
    """The in-repository copy of a test data file (tests/data/RELATIVE), or None where there is none."""
    parts = Path(relative).parts
    if not parts or Path(relative).is_absolute() or ".." in parts:
        return None
    path = TEST_DATA / relative
    return path if path.is_file() else None


def shared_file(relative: str) -> Path:
    """A test data file by its path under ../shared/data: the corpus copy in tests/data/ when there is
    one (the same bytes), else the shared folder's; skips (or fails under CI) if neither has it."""
    local = corpus_file(relative)
    if local is not None:
        return local
    path = shared_data_dir() / relative
    if not path.is_file():
        _missing_data(f"../shared/data not found: {relative} is missing from {SHARED_DATA.resolve()}")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ``../shared/data`` (relative to the repository root)."""
    return shared_data_dir()


@pytest.fixture(scope="session")
def small_mesh_path() -> Path:
    return shared_file(SMALL_MESH)


@pytest.fixture(scope="session")
def small_rig(small_mesh_path):
    """The full pipeline (load, discretize, embed, refine) run once on the small lowpoly mesh."""
    import diffrig

    return diffrig.rig(small_mesh_path)


class Problem:
    """The intermediate stages on one mesh, for the stage tests: mesh, discretization, embedding."""

    def __init__(self, path: Path):
        import diffrig
        from diffrig import discretize, embed

        self.path = path
        self.skeleton = diffrig.humanoid()
        self.mesh = diffrig.load_mesh(path)
        self.disc = discretize.discretize(self.mesh.vertices, self.mesh.faces)
        self.embedding = embed.embed(self.disc, self.skeleton, self.mesh.vertices)


@pytest.fixture(scope="session")
def small_problem(small_mesh_path) -> Problem:
    """discretize + embed of the small lowpoly mesh (shared by the embed and refine tests)."""
    return Problem(small_mesh_path)


def input_vertices(path) -> np.ndarray:
    """The vertices of a mesh file exactly as written in it (no welding or normalisation): an OBJ's
    `v` lines in order (unreferenced ones included), other formats as trimesh reads them."""
    path = str(path)
    if path.lower().endswith(".obj"):
        with open(path) as fh:
            return np.array([ln.split()[1:4] for ln in fh if ln.startswith("v ")], dtype=np.float64)
    import trimesh

    return np.asarray(trimesh.load(path, process=False, force="mesh").vertices, dtype=np.float64)


def stop_process(proc) -> None:
    """Terminate a child process (a server under test), killing it if it does not exit in 10 s."""
    import subprocess

    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
