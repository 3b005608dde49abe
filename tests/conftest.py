"""Shared fixtures: where the shared test data lives, and rigs that are expensive enough to compute once.

The data is read from ``../shared/data`` relative to the repository root (never copied into the
project). Without it the data-driven tests are skipped, except under CI (``CI=true``), where a missing
data folder is a configuration error and fails the run instead of silently skipping most of it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO_ROOT / ".." / "shared" / "data"

# The small real mesh that the session-wide rig and most single-mesh tests use (~700 vertices).
SMALL_MESH = "meshes/lowpoly/human_male.obj"


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def shared_data_dir() -> Path:
    """The shared data folder; skips the calling test if it is missing (fails instead under CI=true)."""
    if not (SHARED_DATA / "README.md").is_file():
        message = (f"../shared/data not found: expected the shared test data at {SHARED_DATA.resolve()} "
                   "(relative to the repository root)")
        if _in_ci():
            pytest.fail(f"CI=true and {message}", pytrace=False)
        pytest.skip(message)
    return SHARED_DATA


def shared_file(relative: str) -> Path:
    """A file under the shared data folder; skips (or fails under CI) if it is missing."""
    path = shared_data_dir() / relative
    if not path.is_file():
        message = f"../shared/data not found: {relative} is missing from {SHARED_DATA.resolve()}"
        if _in_ci():
            pytest.fail(f"CI=true and {message}", pytrace=False)
        pytest.skip(message)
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
