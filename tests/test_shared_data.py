"""Where test data comes from: the in-repository corpus (tests/data/) first, then ../shared/data, whose
absence skips the tests that need it locally and fails them in CI (unless the run expects no shared data)."""

from __future__ import annotations

import hashlib
import json
import re

import pytest

import conftest

# The corpus may hold a few small files, not a copy of the shared data.
CORPUS_LIMIT_BYTES = 4 << 20
# Licenses that allow the copies in tests/data/ (the README names each file's).
ALLOWED_LICENSES = {"CC0-1.0", "CC-BY-4.0", "MIT", "CMU mocap"}


def _corpus_files() -> list[str]:
    return sorted(p.relative_to(conftest.TEST_DATA).as_posix() for p in conftest.TEST_DATA.rglob("*")
                  if p.is_file() and p.name != "README.md")


def _readme_table() -> dict[str, dict]:
    """{file: {"what", "license", "source"}} from the table in tests/data/README.md."""
    rows = {}
    for line in (conftest.TEST_DATA / "README.md").read_text().splitlines():
        m = re.fullmatch(r"\|\s*`([^`]+)`\s*\|(.*)\|(.*)\|(.*)\|", line.strip())
        if m:
            rows[m.group(1)] = {"what": m.group(2).strip(), "license": m.group(3).strip(),
                                "source": m.group(4).strip()}
    return rows


def _sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- the shared folder ------------------------------------------------------------------------------------

def test_shared_data_is_relative_to_the_repository():
    assert conftest.SHARED_DATA == conftest.REPO_ROOT / ".." / "shared" / "data"
    assert conftest.TEST_DATA == conftest.REPO_ROOT / "tests" / "data"
    assert (conftest.REPO_ROOT / "pyproject.toml").is_file()


@pytest.fixture
def no_shared(monkeypatch, tmp_path):
    """The shared folder made to be missing, and no run-wide settings from outside."""
    monkeypatch.setattr(conftest, "SHARED_DATA", tmp_path / "nowhere")
    monkeypatch.delenv("DIFFRIG_NO_SHARED_DATA", raising=False)
    return monkeypatch


@pytest.mark.parametrize("ci", ["", "false", "0"])
def test_missing_data_skips_outside_ci(no_shared, ci):
    no_shared.setenv("CI", ci)
    with pytest.raises(pytest.skip.Exception, match=r"\.\./shared/data not found"):
        conftest.shared_data_dir()
    with pytest.raises(pytest.skip.Exception, match=r"\.\./shared/data not found"):
        conftest.shared_file("meshes/makehuman/mh_base/mh_base.obj")


@pytest.mark.parametrize("ci", ["true", "True", "1"])
def test_missing_data_fails_in_ci(no_shared, ci):
    no_shared.setenv("CI", ci)
    with pytest.raises(pytest.fail.Exception, match=r"CI=true and \.\./shared/data not found"):
        conftest.shared_data_dir()
    with pytest.raises(pytest.fail.Exception, match=r"CI=true and \.\./shared/data not found"):
        conftest.shared_file("meshes/makehuman/mh_base/mh_base.obj")


def test_missing_data_skips_in_ci_when_none_is_expected(no_shared):
    no_shared.setenv("CI", "true")
    no_shared.setenv("DIFFRIG_NO_SHARED_DATA", "1")
    with pytest.raises(pytest.skip.Exception, match=r"\.\./shared/data not found"):
        conftest.shared_data_dir()
    with pytest.raises(pytest.skip.Exception, match=r"\.\./shared/data not found"):
        conftest.shared_file("bvh/cmu_01_01.bvh")


def test_missing_file_in_present_data_fails_in_ci(monkeypatch, tmp_path):
    """A shared folder that is there but lacks the file: skipped locally, failed in CI (built here, so
    the test does not depend on whether ../shared/data exists)."""
    shared = tmp_path / "shared" / "data"
    (shared / "meshes").mkdir(parents=True)
    (shared / "README.md").write_text("# Test data\n")
    (shared / "meshes" / "there.obj").write_text("v 0 0 0\n")
    monkeypatch.setattr(conftest, "SHARED_DATA", shared)
    monkeypatch.delenv("DIFFRIG_NO_SHARED_DATA", raising=False)
    monkeypatch.setenv("CI", "true")
    assert conftest.shared_data_dir() == shared
    assert conftest.shared_file("meshes/there.obj") == shared / "meshes" / "there.obj"
    with pytest.raises(pytest.fail.Exception, match="no_such_mesh.obj is missing"):
        conftest.shared_file("meshes/no_such_mesh.obj")
    monkeypatch.setenv("CI", "")
    with pytest.raises(pytest.skip.Exception, match="no_such_mesh.obj is missing"):
        conftest.shared_file("meshes/no_such_mesh.obj")


# -- the in-repository corpus ---------------------------------------------------------------------------------

def test_corpus_files_are_found_without_shared_data(no_shared):
    no_shared.setenv("CI", "true")
    for relative in _corpus_files():
        path = conftest.shared_file(relative)
        assert path == conftest.TEST_DATA / relative and path.is_file()
    assert conftest.shared_file(conftest.SMALL_MESH).is_relative_to(conftest.TEST_DATA)


def test_corpus_lookup_stays_inside_the_corpus(tmp_path):
    assert conftest.corpus_file("meshes/lowpoly/human_male.obj") == conftest.TEST_DATA / "meshes/lowpoly/human_male.obj"
    assert conftest.corpus_file("meshes/lowpoly/no_such.obj") is None
    assert conftest.corpus_file("meshes/lowpoly") is None  # a folder is no file
    assert conftest.corpus_file("../data/meshes/lowpoly/human_male.obj") is None
    assert conftest.corpus_file("../../pyproject.toml") is None
    assert conftest.corpus_file(str(conftest.TEST_DATA / "meshes/lowpoly/human_male.obj")) is None
    assert conftest.corpus_file("") is None


def test_corpus_covers_what_a_clone_needs():
    """The files the clone-path tests use: a mesh to rig, a skinned glb with a clip to view, a given rig
    to skin, clips to retarget, an open mesh to refuse."""
    files = set(_corpus_files())
    assert conftest.SMALL_MESH in files
    assert {"meshes/cesium/CesiumMan.glb", "meshes/cesium/CesiumMan.obj", "meshes/cesium/CesiumMan_rig.txt",
            "bvh/cmu_jumping_jacks.bvh", "bvh/fair_dab.bvh", "meshes/open/human_half_male.obj"} <= files


def test_corpus_is_small_and_every_file_has_its_license_note():
    files = _corpus_files()
    total = sum((conftest.TEST_DATA / f).stat().st_size for f in files)
    assert total < CORPUS_LIMIT_BYTES, f"tests/data holds {total / 2**20:.1f} MiB"
    table = _readme_table()
    assert sorted(table) == files, "tests/data/README.md must list exactly the files in tests/data/"
    for name, row in table.items():
        assert row["license"] in ALLOWED_LICENSES, (name, row["license"])
        assert row["source"] and row["what"], name
    readme = (conftest.TEST_DATA / "README.md").read_text()
    if any(row["license"] == "MIT" for row in table.values()):
        assert "Permission is hereby granted" in readme  # the MIT notice goes with the copies
    if any(row["license"] == "CMU mocap" for row in table.values()):
        assert "obtained from mocap.cs.cmu.edu" in readme


def test_corpus_matches_the_shared_data_and_its_manifest():
    """Each copy is byte for byte its source in ../shared/data, and the README gives the manifest's
    license and attribution (skipped without the shared folder; failed in CI)."""
    shared = conftest.shared_data_dir()
    manifest = json.loads((shared / "manifest.json").read_text())
    entries = {entry[key]: entry for entry in manifest["meshes"] + manifest["clips"]
               for key in ("path", "rig") if entry.get(key)}
    table = _readme_table()
    for relative in _corpus_files():
        source = shared / relative
        assert source.is_file(), f"{relative} has no source in ../shared/data"
        assert _sha256(conftest.TEST_DATA / relative) == _sha256(source), f"{relative} differs from its source"
        # a file the manifest does not name is the original of the mesh beside it (CesiumMan.glb)
        entry = entries.get(relative) or entries.get(relative.rsplit(".", 1)[0] + ".obj")
        assert entry is not None, f"{relative} is not in the shared manifest"
        row = table[relative]
        license_text = entry["license"]
        if license_text.startswith("CMU"):
            assert row["license"] == "CMU mocap"
        else:
            assert license_text.split()[0] == row["license"], (relative, license_text, row["license"])
        if entry.get("attribution"):
            assert entry["attribution"] in row["source"], (relative, entry["attribution"])
