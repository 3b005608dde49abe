"""The guard in conftest: a missing ../shared/data skips the data tests locally and fails them in CI."""

from __future__ import annotations

import pytest

import conftest


def test_shared_data_is_relative_to_the_repository():
    assert conftest.SHARED_DATA == conftest.REPO_ROOT / ".." / "shared" / "data"
    assert (conftest.REPO_ROOT / "pyproject.toml").is_file()


@pytest.mark.parametrize("ci", ["", "false", "0"])
def test_missing_data_skips_outside_ci(monkeypatch, tmp_path, ci):
    monkeypatch.setattr(conftest, "SHARED_DATA", tmp_path / "nowhere")
    monkeypatch.setenv("CI", ci)
    with pytest.raises(pytest.skip.Exception, match=r"\.\./shared/data not found"):
        conftest.shared_data_dir()
    with pytest.raises(pytest.skip.Exception, match=r"\.\./shared/data not found"):
        conftest.shared_file("meshes/lowpoly/human_male.obj")


@pytest.mark.parametrize("ci", ["true", "True", "1"])
def test_missing_data_fails_in_ci(monkeypatch, tmp_path, ci):
    monkeypatch.setattr(conftest, "SHARED_DATA", tmp_path / "nowhere")
    monkeypatch.setenv("CI", ci)
    with pytest.raises(pytest.fail.Exception, match=r"CI=true and \.\./shared/data not found"):
        conftest.shared_data_dir()


def test_missing_file_in_present_data_fails_in_ci(monkeypatch):
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="no_such_mesh.obj is missing"):
        conftest.shared_file("meshes/no_such_mesh.obj")
