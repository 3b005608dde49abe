"""`diffrig batch` on Dask: outputs, manifest, resume, --force, duplicates, failures of every kind.

The Dask tests run a local cluster of 2 single-threaded worker processes on a small batch: two real
low-poly meshes (human_male, human_female), a garbage .obj and a byte-identical copy of human_male
under another name. Faults are injected with $DIFFRIG_BATCH_TEST_HOOK (see `diffrig.batch._hooks`):
'crash' makes the task kill its Dask worker (os._exit), 'hang' makes the rig process spin forever,
'die' makes the rig process exit. A private JAX compilation cache keeps ~ untouched.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import time

import numpy as np
import pytest

from conftest import shared_file
from diffrig import batch
from diffrig.batch import Job, Record, Settings
from diffrig.report import decode_png, render_thumbnail

JOINTS = 26
MALE, FEMALE = "meshes/lowpoly/human_male.obj", "meshes/lowpoly/human_female.obj"


# ------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module", autouse=True)
def jax_cache(tmp_path_factory):
    """A private persistent JAX cache for every rig process of this module (and no fault hooks)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("DIFFRIG_JAX_CACHE", str(tmp_path_factory.mktemp("jax-cache")))
    mp.setenv("JAX_PLATFORMS", "cpu")
    mp.delenv(batch.HOOK_ENV, raising=False)
    yield
    mp.undo()


def _write_garbage(path):
    path.write_text("this is not\nan obj file\nv 1 2\nf 1 2 3\n")
    return path


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """bad.obj, human_female.obj, human_male.obj and human_male_copy.obj (same bytes as human_male)."""
    folder = tmp_path_factory.mktemp("meshes")
    shutil.copy(shared_file(MALE), folder / "human_male.obj")
    shutil.copy(shared_file(FEMALE), folder / "human_female.obj")
    shutil.copy(shared_file(MALE), folder / "human_male_copy.obj")
    _write_garbage(folder / "bad.obj")
    return folder


@pytest.fixture(scope="module")
def cluster():
    """A shared local cluster (2 worker processes) for the Python-API tests."""
    with batch.local_cluster(2, memory_limit="4GB") as client:
        yield client


@pytest.fixture(scope="module")
def first_run(inputs, tmp_path_factory):
    """`diffrig batch INPUT -o OUT --workers 2` through the CLI entry point: (exit code, OUT, seconds)."""
    from diffrig.cli import main

    out = tmp_path_factory.mktemp("batch-out") / "out"
    start = time.perf_counter()
    code = main(["batch", str(inputs), "-o", str(out), "--workers", "2", "--memory-limit", "4GB"])
    return code, out, time.perf_counter() - start


def manifest(out) -> list[dict]:
    with open(out / batch.MANIFEST) as fh:
        return [json.loads(line) for line in fh]


def latest(out) -> dict:
    return {r["name"]: r for r in manifest(out)}


def output_files(out) -> dict:
    """{relative path: mtime_ns} of every file in the mesh folders."""
    found = {}
    for entry in sorted(os.listdir(out)):
        folder = out / entry
        if folder.is_dir() and not entry.startswith("."):
            for f in sorted(os.listdir(folder)):
                found[f"{entry}/{f}"] = os.stat(folder / f).st_mtime_ns
    return found


def check_outputs(folder) -> None:
    """rig.json with the 26 humanoid joints, weights rows summing to 1, a readable skinned glb."""
    from diffrig.export import read_glb

    rig = json.loads((folder / "rig.json").read_text())
    names = [j["name"] for j in rig["joints"]]
    assert len(names) == JOINTS and names[0] == "hips" and "left_knee" in names
    assert np.isfinite([j["position"] for j in rig["joints"]]).all()
    with np.load(folder / "weights.npz") as w:
        sums = np.bincount(w["vertex"], weights=w["weight"])
        present = np.unique(w["vertex"])
        assert len(present) > 500
        np.testing.assert_allclose(sums[present], 1.0, atol=1e-5)
        assert list(w["joint_names"]) == names
    glb = read_glb(folder / "character.glb")
    assert list(glb["names"]) == names
    np.testing.assert_allclose(glb["weights"].sum(axis=1), 1.0, atol=1e-5)
    img = decode_png((folder / batch.THUMBNAIL).read_bytes())
    assert img.shape == (160, 160, 3) and (img != 255).any(axis=2).mean() > 0.05


# ------------------------------------------------------------------------------------ CLI run


def test_cli_batch_writes_outputs_and_records_the_bad_mesh(first_run):
    code, out, _ = first_run
    assert code == 1  # bad.obj failed
    for name in ("human_male", "human_female"):
        check_outputs(out / name)
    assert not (out / "bad").exists() and not (out / "human_male_copy").exists()
    assert not [e for e in os.listdir(out) if ".tmp-" in e]  # no half-written folder left
    rows = manifest(out)
    assert len(rows) == 4 and {r["name"] for r in rows} == {"bad", "human_female", "human_male",
                                                             "human_male_copy"}
    recs = latest(out)
    bad = recs["bad"]
    assert bad["status"] == "failed" and bad["kind"] == "bad file"
    assert "bad.obj" in bad["error"] and "\n" not in bad["error"]
    import diffrig

    for name in ("human_male", "human_female"):
        r = recs[name]
        assert r["status"] == "ok" and r["output"] == name and r["version"] == diffrig.__version__
        assert r["hash"] == batch.content_hash(r["input"]) and r["worker"].startswith("tcp://")
        assert set(r["timings_s"]) >= {"load", "discretize", "embed", "refine", "skin", "write"}
        assert r["wall_s"] >= r["timings_s"]["total"] > 0
    page = (out / batch.REPORT).read_text()
    assert page.count('src="human_male/thumbnail.png"') == 2  # the mesh and its duplicate
    assert "bad file" in page and "human_female/thumbnail.png" in page


def test_duplicate_content_is_rigged_once_and_recorded_twice(first_run):
    _, out, _ = first_run
    copy, original = latest(out)["human_male_copy"], latest(out)["human_male"]
    assert copy["status"] == "ok" and copy["duplicate_of"] == "human_male"
    assert copy["output"] == "human_male" and copy["hash"] == original["hash"]
    assert copy["worker"] is None and copy["wall_s"] == 0  # no task ran for it


def test_rerun_does_no_work(first_run, inputs, capsys):
    from diffrig.cli import main

    code, out, first_s = first_run
    before, lines = output_files(out), len(manifest(out))
    start = time.perf_counter()
    assert main(["batch", str(inputs), "-o", str(out), "--workers", "2"]) == 1  # bad.obj still bad
    took = time.perf_counter() - start
    assert took < 3.0 and took < first_s / 3  # no cluster was started
    assert output_files(out) == before  # nothing rewritten
    rerun = manifest(out)[lines:]
    assert {r["name"]: r["status"] for r in rerun} == {
        "bad": "failed", "human_female": "skipped", "human_male": "skipped", "human_male_copy": "skipped"}
    assert all(r["reused"] for r in rerun)
    assert "3 skipped" in capsys.readouterr().out


def test_user_mistakes_exit_2_with_one_line(tmp_path, capsys):
    from diffrig.cli import main

    (tmp_path / "empty").mkdir()
    (tmp_path / "file").write_text("x")
    cases = [[str(tmp_path / "missing"), "-o", str(tmp_path / "o")],
             [str(tmp_path / "empty"), "-o", str(tmp_path / "o")],
             [str(shared_file(MALE)), "-o", str(tmp_path / "file")],
             [str(shared_file(MALE)), "-o", str(tmp_path / "o"), "--memory-limit", "lots"],
             [str(shared_file(MALE)), "-o", str(tmp_path / "o"), "--workers", "0"]]
    for args in cases:
        assert main(["batch", *args]) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("diffrig: error: ") and err.count("\n") == 1, err


# ------------------------------------------------------------------------------------ Python API


def test_force_redoes_everything(first_run, cluster, inputs, tmp_path):
    _, out0, _ = first_run
    out = tmp_path / "out"
    shutil.copytree(out0, out)  # copy2: mtimes kept
    before = output_files(out)
    result = batch.run_batch(inputs, out, client=cluster, force=True, progress=False)
    assert result.exit_code == 1
    status = {r.name: (r.status, r.reused) for r in result.records}
    assert status == {"bad": ("failed", False), "human_female": ("ok", False),
                      "human_male": ("ok", False), "human_male_copy": ("ok", False)}
    after = output_files(out)
    assert set(after) == set(before)
    assert all(after[f] > before[f] for f in before)  # every file was written again
    for name in ("human_male", "human_female"):
        check_outputs(out / name)


def test_clips_are_retargeted_onto_every_mesh_and_part_of_resume(cluster, tmp_path):
    from diffrig.export import read_glb

    folder = tmp_path / "in"
    folder.mkdir()
    shutil.copy(shared_file(FEMALE), folder / "human_female.obj")
    clip = tmp_path / "jacks.bvh"
    shutil.copy(shared_file("bvh/cmu_jumping_jacks.bvh"), clip)
    out = tmp_path / "out"
    result = batch.run_batch(folder, out, client=cluster, clips=[clip], progress=False)
    assert result.exit_code == 0, [r.error for r in result.records]
    check_outputs(out / "human_female")
    anims = read_glb(out / "human_female" / "character.glb")["animations"]
    assert [a.name for a in anims] == ["jacks"] and anims[0].rotations.shape[0] == 125
    assert "animate" in result.records[0].timings_s
    again = batch.run_batch(folder, out, client=cluster, clips=[clip], progress=False)
    assert [r.reused for r in again.records] == [True]
    without = batch.run_batch(folder, out, client=cluster, progress=False)  # other clips: redo
    assert [r.reused for r in without.records] == [False]
    assert read_glb(out / "human_female" / "character.glb")["animations"] == ()
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT a\n{\n")
    with pytest.raises(batch.BatchError, match="bad.bvh"):
        batch.run_batch(folder, out, client=cluster, clips=[bad], progress=False)


def test_timeout_stops_runaway_work_and_the_batch_goes_on(cluster, inputs, tmp_path, monkeypatch):
    import psutil

    monkeypatch.setenv(batch.HOOK_ENV, "hang:human_male,die:human_female")
    paths = [inputs / "human_male.obj", inputs / "human_female.obj", inputs / "bad.obj"]
    start = time.perf_counter()
    result = batch.run_batch(paths, tmp_path / "out", client=cluster, timeout_s=2.0, progress=False)
    assert time.perf_counter() - start < 60
    recs = {r.name: r for r in result.records}
    assert (recs["human_male"].status, recs["human_male"].kind) == ("failed", "timeout")
    assert (recs["human_female"].status, recs["human_female"].kind) == ("failed", "worker crash")
    assert "rig process died" in recs["human_female"].error
    assert recs["bad"].kind == "bad file"
    pid = int(recs["human_male"].error.split("rig process ")[1].split()[0])
    assert not psutil.pid_exists(pid)  # the spinning process was killed, not left running
    # a tiny timeout on real work (rigging takes several tenths of a second at least)
    monkeypatch.delenv(batch.HOOK_ENV)
    quick = batch.run_batch([inputs / "human_female.obj"], tmp_path / "out2", client=cluster,
                            timeout_s=0.05, progress=False)
    assert [(r.status, r.kind) for r in quick.records] == [("failed", "timeout")]
    assert not (tmp_path / "out2" / "human_female").exists()


def test_rig_process_over_the_memory_limit_is_stopped(cluster, inputs, tmp_path):
    result = batch.run_batch([inputs / "human_female.obj"], tmp_path / "out", client=cluster,
                             memory_limit="120MB", progress=False)  # jax alone needs more
    [rec] = result.records
    assert (rec.status, rec.kind) == ("failed", "out of memory") and "120 MiB" not in rec.error
    assert "over the memory limit of 114 MiB" in rec.error


def test_worker_crash_is_recorded_and_the_batch_goes_on(cluster, inputs, tmp_path, monkeypatch):
    crasher = _write_garbage(tmp_path / "crasher.obj")
    monkeypatch.setenv(batch.HOOK_ENV, "crash:crasher")
    result = batch.run_batch([crasher, inputs / "human_female.obj"], tmp_path / "out", client=cluster,
                             progress=False)
    recs = {r.name: r for r in result.records}
    assert (recs["crasher"].status, recs["crasher"].kind) == ("failed", "worker crash")
    assert "died 2 time(s)" in recs["crasher"].error  # allowed-failures 1: one retry, then given up
    assert recs["human_female"].status == "ok"
    check_outputs(tmp_path / "out" / "human_female")
    assert result.exit_code == 1


def test_killing_a_worker_mid_batch_loses_no_finished_result(cluster, inputs, tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    for name, src in [("a_male", MALE), ("b_female", FEMALE), ("c_male", MALE), ("d_female", FEMALE)]:
        data = shared_file(src).read_bytes() + f"\n# {name}\n".encode()  # distinct content: no dedupe
        (folder / f"{name}.obj").write_bytes(data)
    out = tmp_path / "out"
    seen: dict = {}

    def kill_a_busy_worker(record: Record) -> None:
        if record.status != "ok" or seen:
            return
        seen["lines"] = (out / batch.MANIFEST).read_text()
        seen["files"] = {f: (out / f).read_bytes() for f in output_files(out)}
        busy = [w for w, keys in cluster.processing().items() if keys]
        victim = busy[0] if busy else next(iter(cluster.scheduler_info()["workers"]))
        pid = cluster.run(os.getpid, workers=[victim])[victim]
        os.kill(pid, signal.SIGKILL)
        seen["victim"] = victim

    result = batch.run_batch(folder, out, client=cluster, on_record=kill_a_busy_worker, progress=False)
    assert "victim" in seen
    text = (out / batch.MANIFEST).read_text()
    assert text.startswith(seen["lines"])  # the lines written before the kill are intact
    for f, data in seen["files"].items():  # so are the finished outputs
        assert (out / f).read_bytes() == data
    assert sorted(r.name for r in result.records) == ["a_male", "b_female", "c_male", "d_female"]
    assert all(r.status == "ok" for r in result.records)  # the lost task was retried
    for r in result.records:
        check_outputs(out / r.name)


# ------------------------------------------------------------------------------------ no cluster


def test_discovery_names_and_list_files(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / ".hidden").mkdir()
    (tmp_path / "out").mkdir()
    for rel in ("a/body.obj", "b/body.OBJ", "b/other.ply", "notes.txt", ".hidden/x.obj", "out/y.glb"):
        (tmp_path / rel).write_text("x")
    found = batch.discover(tmp_path, exclude=tmp_path / "out")
    assert [os.path.relpath(p, tmp_path) for p in found] == ["a/body.obj", "b/body.OBJ", "b/other.ply"]
    names = batch.assign_names(found)
    assert names[found[2]] == "other"
    assert names[found[0]] != names[found[1]] and all(names[p].startswith("body-") for p in found[:2])
    assert batch.assign_names(found) == names  # stable
    listing = tmp_path / "list.txt"
    listing.write_text("# meshes\na/body.obj\n\n" + str(tmp_path / "b" / "other.ply") + "\n")
    assert batch.discover(listing) == [str(tmp_path / "a" / "body.obj"), str(tmp_path / "b" / "other.ply")]
    (tmp_path / "empty").mkdir()
    with pytest.raises(batch.BatchError, match="no meshes"):
        batch.discover(tmp_path / "empty")
    with pytest.raises(batch.BatchError, match="no such file"):
        batch.discover(tmp_path / "missing")


def test_fix_orientation_rigs_a_lying_mesh_and_is_part_of_resume(cluster, tmp_path):
    import trimesh

    from diffrig.export import read_glb

    folder = tmp_path / "in"
    folder.mkdir()
    tm = trimesh.load(str(shared_file(FEMALE)), process=False, force="mesh")
    tm.vertices = np.asarray(tm.vertices)[:, [0, 2, 1]] * [1, -1, 1]  # lying on its back (+Z up)
    tm.export(folder / "lying.obj")
    out = tmp_path / "out"
    settled = batch.run_batch(folder, out, client=cluster, progress=False)  # by the embedding
    assert settled.exit_code == 0, settled.records[0].error
    g = read_glb(out / "lying" / "character.glb")
    assert np.allclose(np.abs(np.asarray(g["extras"]["upright_rotation"])),
                       [[1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=1e-9)
    fixed = batch.run_batch(folder, out, client=cluster, progress=False, fix_orientation=True)
    assert fixed.exit_code == 0 and fixed.records[0].fix_orientation, fixed.records[0].error
    check_outputs(out / "lying")
    g = read_glb(out / "lying" / "character.glb")
    assert np.allclose(np.abs(np.asarray(g["extras"]["upright_rotation"])),
                       [[1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=1e-9)
    again = batch.run_batch(folder, out, client=cluster, progress=False, fix_orientation=True)
    assert [r.reused for r in again.records] == [True]


def _prev(job: Job, out, **kw) -> Record:
    fields = dict(input=job.input, name=job.name, hash=job.hash, version=batch.__version__,
                  method=Settings().method, status="ok", output=job.name)
    fields.update(kw)
    return Record(**fields)


def test_plan_skips_only_complete_results_of_the_same_file_and_version(tmp_path):
    out = str(tmp_path)
    jobs = [Job(input=f"/m/{n}.obj", name=n, hash=f"sha256:{n}") for n in "abcdefgh"]
    for n in "abcdefg":
        (tmp_path / n).mkdir()
        for f in batch.OUTPUT_FILES:
            (tmp_path / n / f).write_text("x")
    os.remove(tmp_path / "b" / "weights.npz")
    prev = {"a": _prev(jobs[0], out),                                   # reusable
            "b": _prev(jobs[1], out),                                   # a file is missing
            "c": _prev(jobs[2], out, hash="sha256:changed"),            # the mesh changed
            "d": _prev(jobs[3], out, version="0.0.1"),                  # another diffrig
            "e": _prev(jobs[4], out, method="nearest"),                 # other weights
            "f": _prev(jobs[5], out, status="failed", kind="bad file", output=None, error="x: bad"),
            "g": _prev(jobs[6], out, status="failed", kind="timeout", output=None, error="slow")}
    settings = Settings()
    plan = batch.make_plan(jobs, out, settings, previous=prev)
    decided = {r.name: r.status for r in plan.decided}
    assert decided == {"a": "skipped", "f": "failed"}
    assert [j.name for j in plan.run] == ["b", "c", "d", "e", "g", "h"]
    assert batch.make_plan(jobs, out, settings, force=True, previous=prev).decided == ()
    dup = Job(input="/m/a2.obj", name="a2", hash="sha256:a", duplicate_of="a")
    plan = batch.make_plan([jobs[0], dup, jobs[7]], out, settings, previous=prev)
    assert [(r.name, r.status, r.output) for r in plan.decided] == [("a", "skipped", "a"),
                                                                     ("a2", "ok", "a")]
    plan = batch.make_plan([jobs[7], Job("/m/h2.obj", "h2", "sha256:h", "h")], out, settings)
    assert [j.name for j in plan.run] == ["h"] and [j.name for j in plan.followers["h"]] == ["h2"]


def test_make_jobs_finds_duplicates_by_content(tmp_path):
    (tmp_path / "x.obj").write_text("same")
    (tmp_path / "y.obj").write_text("same")
    (tmp_path / "z.obj").write_text("other")
    jobs = batch.make_jobs([str(tmp_path / n) for n in ("x.obj", "y.obj", "z.obj", "gone.obj")])
    assert [(j.name, j.duplicate_of) for j in jobs] == [("x", None), ("y", "x"), ("z", None),
                                                        ("gone", None)]
    assert jobs[0].hash == jobs[1].hash != jobs[2].hash and jobs[3].hash is None
    plan = batch.make_plan(jobs[3:], str(tmp_path), Settings())
    assert [(r.status, r.kind) for r in plan.decided] == [("failed", "bad file")]


def test_classify_error_kinds():
    from diffrig import MeshError, RigError

    assert batch.classify(MeshError("m.obj", "cannot read mesh"), "load") == "bad file"
    assert batch.classify(RigError("m.obj", "does not look humanoid"), "embed") == "not humanoid"
    assert batch.classify(FloatingPointError("nan"), "refine") == "solver failure"
    assert batch.classify(RuntimeError("boom"), "skin") == "solver failure"
    assert batch.classify(MemoryError(), "discretize") == "out of memory"
    assert batch.classify(RuntimeError("boom"), "discretize") == "other"


def test_manifest_survives_a_truncated_line(tmp_path):
    path = tmp_path / batch.MANIFEST
    rec = Record(input="/m/a.obj", name="a", hash="sha256:a", version="1", method="heat", status="ok")
    path.write_text(json.dumps(rec.to_json()) + "\n" + '{"input": "/m/b.obj", "na')
    w = batch.ManifestWriter(str(path))
    w.write(Record(input="/m/b.obj", name="b", hash="sha256:b", version="1", method="heat",
                   status="failed", kind="timeout"))
    w.close()
    got = batch.read_manifest(path)
    assert sorted(got) == ["a", "b"] and got["a"] == rec and got["b"].kind == "timeout"


def test_thumbnail_shows_the_silhouette_and_the_skeleton():
    import trimesh

    box = trimesh.creation.box(extents=(0.3, 1.0, 0.2))
    joints = np.array([[0.0, -0.4, 0.0], [0.0, 0.4, 0.0], [0.1, 0.4, 0.0]])
    img = render_thumbnail(box.vertices, box.faces, joints, [-1, 0, 1], ["hips", "head", "left_x"])
    assert img.shape == (160, 160, 3)
    body = (img != 255).any(axis=2)
    rows, cols = np.nonzero(body)
    height, width = rows.max() - rows.min() + 1, cols.max() - cols.min() + 1
    assert 130 <= height <= 155 and 0.25 < width / height < 0.36  # the box's 0.3 x 1.0 front
    red = (img[..., 0] > 150) & (img[..., 1] < 80)
    blue = (img[..., 2] > 150) & (img[..., 0] < 80)
    assert red[:, 75:85].sum() > 100 and blue.sum() > 5  # the spine bone, the left bone
    from diffrig.report import encode_png

    assert (decode_png(encode_png(img)) == img).all()


def test_summary_text_counts_and_kinds():
    recs = (Record("/a.obj", "a", "h", "1", "heat", "ok", timings_s={"refine": 1.0}, wall_s=2.0),
            Record("/b.obj", "b", "h", "1", "heat", "failed", error="b: bad", kind="bad file"),
            Record("/c.obj", "c", "h", "1", "heat", "skipped", reused=True, timings_s={"refine": 9.0}))
    result = batch.BatchResult(outdir="/o", records=recs, wall_s=3.0, manifest="/o/m", report=None)
    assert result.counts() == {"ok": 1, "failed": 1, "skipped": 1} and result.exit_code == 1
    assert result.mean_timings() == {"refine": 1.0, "wall": 2.0}  # reused results are not averaged
    buf = io.StringIO()
    batch.print_summary(result, file=buf)
    text = buf.getvalue()
    assert "1 ok, 1 failed, 1 skipped" in text and "1 bad file" in text and "b: bad" in text


def test_plan_redoes_a_result_rigged_with_another_orientation_setting(tmp_path):
    job = Job(input="/m/a.obj", name="a", hash="sha256:a")
    (tmp_path / "a").mkdir()
    for f in batch.OUTPUT_FILES:
        (tmp_path / "a" / f).write_text("x")
    prev = {"a": _prev(job, str(tmp_path), fix_orientation=True)}
    assert [j.name for j in batch.make_plan([job], str(tmp_path), Settings(), previous=prev).run] == ["a"]
    same = batch.make_plan([job], str(tmp_path), Settings(fix_orientation=True), previous=prev)
    assert [r.status for r in same.decided] == ["skipped"] and same.run == ()
    # manifests written before the setting existed read as rigged without it
    old = Record.from_json({k: v for k, v in prev["a"].to_json().items() if k != "fix_orientation"})
    assert old.fix_orientation is None
