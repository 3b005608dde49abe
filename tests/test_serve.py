"""`diffrig serve`, the local app, end to end: a real server process, headless Chromium driving its page.

One server (on a free port, a temporary --workdir, --max-upload-mb 1) and one page serve the whole
module, in order: a mesh uploaded through the page's file input is rigged (progress shown, model listed
and drawn), a BVH clip uploaded the same way is retargeted onto it and plays; bad files give errors in
the page while the server keeps serving; oversized uploads get 413; upload names cannot escape the work
folder; a clip sent at once after a mesh goes onto that new model once it is rigged. Screenshots go to
test-artifacts/serve/. The meshes and clips are in the in-repository corpus (tests/data/). Skipped
(failing under CI=true) when chromium, Playwright or the viewer's npm packages are missing.
"""

from __future__ import annotations

import http.client
import io
import json
import os
import re
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO_ROOT, shared_file, stop_process
from test_viewer import EXIT_USER_ERROR, SIZE, Page, _require_viewer_assets, nonbackground
from test_viewer import browser  # noqa: F401  (a fixture shared with the viewer tests)

ARTIFACTS = REPO_ROOT / "test-artifacts" / "serve"
MESH = "meshes/lowpoly/human_male.obj"
CLIP = "bvh/cmu_jumping_jacks.bvh"
MESH2 = "meshes/lowpoly/human_female.obj"
RIG_STEPS = ("load", "discretize", "embed", "refine", "skin", "write")
LIMIT_MB = 1


class AppPage(Page):
    def shot(self, label: str) -> np.ndarray:
        from PIL import Image

        self.hook("nextFrame()")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        data = self.page.screenshot(path=str(ARTIFACTS / f"{label}.png"))
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.int16)

    def errors_after(self, n: int, timeout: float = 60.0) -> list[str]:
        """Wait until the page lists more than n errors; the new ones."""
        self.wait(f"v.errors.length > {n}", timeout=timeout)
        return self.hook("errors")[n:]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _request(url, data=None, method=None, timeout=30):
    req = urllib.request.Request(url, data=data, method=method or ("POST" if data is not None else "GET"))
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def _json(url, data=None):
    status, body = _request(url, data)
    return status, json.loads(body)


def _read_all(sock) -> bytes:
    """Everything the server sends until it closes the connection."""
    data = b""
    while chunk := sock.recv(65536):
        data += chunk
    return data


def _start_serve(tmp: Path, *args):
    """`diffrig serve --no-browser ...` with stdout/stderr in files; (process, url, stdout, stderr)."""
    out, err = tmp / "serve.out", tmp / "serve.err"
    proc = subprocess.Popen([sys.executable, "-m", "diffrig.cli", "serve", "--no-browser", *map(str, args)],
                            stdout=out.open("w"), stderr=err.open("w"), cwd=REPO_ROOT)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        m = re.search(r"http://\S+", out.read_text())
        if m:
            return proc, m.group(0), out, err
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.kill()
    proc.wait(timeout=10)
    pytest.fail(f"diffrig serve printed no URL (rc={proc.poll()}): {err.read_text()[-2000:]}")



# -- fixtures -------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def inputs():
    return {"mesh": shared_file(MESH), "clip": shared_file(CLIP), "mesh2": shared_file(MESH2)}


@pytest.fixture(scope="module")
def app(inputs, tmp_path_factory):
    """The server process: {proc, url, base, port, workdir, root, out, err}."""
    _require_viewer_assets()
    root = tmp_path_factory.mktemp("serve")
    workdir = root / "work"
    port = _free_port()
    proc, url, out, err = _start_serve(root, "--port", port, "--workdir", workdir, "--max-upload-mb", LIMIT_MB)
    yield {"proc": proc, "url": url, "base": f"http://127.0.0.1:{port}", "port": port, "workdir": workdir,
           "root": root, "out": out, "err": err}
    stop_process(proc)


@pytest.fixture(scope="module")
def page(browser, app):
    """One tab on the app, shared by the tests below in order (the model rigged first is used later)."""
    context = browser.new_context(viewport=SIZE)
    v = AppPage(context.new_page(), "serve")
    v.page.goto(app["url"])
    v.wait("v.isReady", timeout=30)
    yield v
    context.close()


# -- the app --------------------------------------------------------------------------------------------------

def test_serve_prints_where_and_serves_the_app(app, page):
    out = app["out"].read_text()
    assert f"work folder {app['workdir'].resolve()}" in out
    assert app["url"] == f"http://127.0.0.1:{app['port']}/"
    status, body = _request(app["url"])
    assert status == 200 and b"importmap" in body
    status, config = _json(app["base"] + "/api/config")
    assert status == 200 and config["app"] is True and config["max_upload_bytes"] == LIMIT_MB << 20
    assert page.hook("app")["enabled"] is True
    assert page.hook("models") == [] and page.hook("errors") == []
    # The panel's upload buttons are there (the file inputs they open are used below).
    for name in ("rig a mesh…", "add BVH clip…"):
        assert page.page.get_by_role("button", name=name).is_visible()


def test_upload_mesh_is_rigged_and_shown(app, page, inputs):
    v = page
    # Record every text the job box shows while the job runs.
    v.page.evaluate("""() => {
        window.__jobTexts = [];
        const box = document.getElementById('jobs');
        new MutationObserver(() => window.__jobTexts.push(box.hidden ? '' : box.innerText))
            .observe(box, { subtree: true, childList: true, characterData: true, attributes: true });
    }""")
    t0 = time.monotonic()
    v.page.set_input_files("#mesh-input", str(inputs["mesh"]))
    v.wait("!document.getElementById('jobs').hidden && "
           "document.getElementById('jobs').innerText.includes('rigging human_male.obj: ')")
    v.shot("1-rigging")
    v.wait("v.models.length === 1", timeout=120)
    print(f"rigged through the page in {time.monotonic() - t0:.1f} s")

    job = v.hook("app")["jobs"][0]
    assert job["kind"] == "rig" and job["status"] == "done" and job["file"] == "human_male.obj", job
    assert job["stagesSeen"] and set(job["stagesSeen"]) <= set(RIG_STEPS), job
    texts = v.page.evaluate("() => window.__jobTexts")
    stages = {m.group(1) for t in texts for m in re.finditer(r"rigging human_male\.obj: (\w+) \((\d)/6\)", t)}
    assert stages and stages <= set(RIG_STEPS), texts
    assert any("human_male.obj rigged" in t for t in texts), texts

    # Listed (also in the panel's dropdown and by the server) and shown.
    assert v.hook("models") == ["human_male"] and v.hook("current") == "human_male"
    model_id = v.hook("serverId")
    assert re.fullmatch(r"human_male-[0-9a-f]{6}", model_id)
    assert v.page.get_by_role("combobox", name="model").input_value() == "human_male"
    assert len(v.hook("jointNames")) == 26 and "left_knee" in v.hook("jointNames")
    assert set(v.hook("extras")["timings_s"]) >= {"load", "discretize", "embed", "refine", "skin"}
    status, listed = _json(app["base"] + "/api/models")
    assert [(m["id"], m["name"], m["clips"]) for m in listed["models"]] == [(model_id, "human_male", [])]
    folder = app["workdir"] / "models" / model_id
    assert {"character.glb", "rig.json", "weights.npz"} <= {p.name for p in folder.iterdir()}
    status, glb = _request(f"{app['base']}/models/{model_id}/character.glb")
    assert status == 200 and glb[:4] == b"glTF"

    v.hook("set('showInfo', false)")
    img = v.shot("2-rigged")
    inside = nonbackground(img, v.box(inner=0.5))
    assert inside > 0.25, f"only {inside:.0%} of the model's screen area is drawn"
    assert nonbackground(img, (60, 120, 0, 60)) < 0.05  # left, below the job box: background
    assert v.hook("errors") == [] and v.page_errors == [], (v.hook("errors"), v.page_errors)


def test_upload_clip_is_retargeted_and_plays(app, page, inputs):
    v = page
    assert v.hook("current") == "human_male", "needs the model rigged by the previous test"
    t0 = time.monotonic()
    v.page.set_input_files("#clip-input", str(inputs["clip"]))
    # the box shows the job while it runs (the box may still show the end of the rig job for a
    # moment); a retarget can end before a poll sees it, then the clip is there already
    v.wait("(!document.getElementById('jobs').hidden && "
           "document.getElementById('jobs').innerText.includes('retargeting cmu_jumping_jacks.bvh: '))"
           " || v.clipNames.includes('cmu_jumping_jacks')")
    v.wait("v.clipNames.includes('cmu_jumping_jacks')", timeout=150)
    print(f"retargeted through the page in {time.monotonic() - t0:.1f} s")
    job = v.hook("app")["jobs"][-1]
    assert job["kind"] == "clip" and job["status"] == "done" and job["clips"] == ["cmu_jumping_jacks"], job

    # The same model, reloaded in place with the clip, which is selected and playing.
    assert v.hook("models") == ["human_male"] and v.hook("current") == "human_male"
    assert v.hook("clip") == "cmu_jumping_jacks" and v.hook("playing") is True
    assert v.hook("duration") == pytest.approx(125 / 30, abs=0.1)
    v.wait("v.time > 0.1")
    t1, m1 = v.hook("time"), v.hook("boneMatrices()")
    v.wait(f"v.time > {t1} + 0.3 || v.time < {t1}")
    m2 = v.hook("boneMatrices()")
    assert max(np.abs(np.subtract(m1[k], m2[k])).max() for k in m1) > 1e-3, "no bone moved while playing"
    # Mid-clip (arms up in a jumping jack): a pose of its own, drawn.
    v.hook("setPlaying(false)")
    v.hook("seek(0)")
    rest = v.hook("bonePositions()")
    v.hook("seek(1.0)")
    mid = v.hook("bonePositions()")
    assert max(np.abs(np.subtract(rest[k], mid[k])).max() for k in rest) > 1e-2
    assert nonbackground(v.shot("3-clip"), v.box(inner=0.5)) > 0.15
    status, listed = _json(app["base"] + "/api/models")
    assert listed["models"][0]["clips"] == ["cmu_jumping_jacks"] and listed["models"][0]["version"] == 2
    v.hook("setPlaying(true)")
    assert v.hook("errors") == [] and v.page_errors == []


def test_bad_files_show_errors_and_the_server_keeps_serving(app, page, tmp_path):
    v = page
    n = len(v.hook("errors"))
    garbage = tmp_path / "garbage.obj"
    garbage.write_bytes(np.random.default_rng(5).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    v.page.set_input_files("#mesh-input", str(garbage))
    (err,) = v.errors_after(n)
    assert err == "garbage.obj: not a text OBJ file (binary data)"
    box = v.page.locator("#errors")
    assert box.is_visible() and "garbage.obj" in box.inner_text()
    v.shot("4-garbage-error")

    # A second request works: the server answers, the model is still there and still loads.
    status, listed = _json(app["base"] + "/api/models")
    assert status == 200 and [m["name"] for m in listed["models"]] == ["human_male"]
    again = listed["models"][0]
    assert v.hook(f"loadURL({json.dumps(again['url'])})") == again["id"]  # named after its folder
    v.hook("selectModel('human_male')")

    # Text that is no mesh, a shape that is no humanoid, a broken BVH: failed jobs, one line each.
    cases = {
        "words.obj": (b"hello\nthis is not a mesh\n", "#mesh-input", "words.obj: mesh has no vertices"),
        "box.obj": (None, "#mesh-input", "box.obj: "),
        "broken.bvh": (b"HIERARCHY\nROOT Hips\n{\n", "#clip-input", "broken.bvh: "),
        "notes.txt": (b"notes", "#mesh-input", "notes.txt: unsupported file type"),
    }
    import trimesh

    for name, (data, selector, expect) in cases.items():
        path = tmp_path / name
        if data is None:
            trimesh.creation.box(extents=(0.4, 1.8, 0.3)).export(str(path))
        else:
            path.write_bytes(data)
        n = len(v.hook("errors"))
        v.page.set_input_files(selector, str(path))
        (err,) = v.errors_after(n)
        assert err.startswith(expect) and "\n" not in err and str(app["workdir"]) not in err, err
    assert v.hook("models") == ["human_male", again["id"]]
    assert app["proc"].poll() is None
    assert _request(app["url"])[0] == 200
    v.page.locator("#errors-close").click()
    assert box.is_hidden()
    assert v.page_errors == []


def test_oversized_upload_is_refused_with_413(app, page, tmp_path):
    limit = LIMIT_MB << 20
    uploads = app["workdir"] / "uploads"
    before = sorted(p.name for p in uploads.iterdir())
    conn = http.client.HTTPConnection("127.0.0.1", app["port"], timeout=30)
    conn.putrequest("POST", "/api/upload/mesh?name=huge.obj")
    conn.putheader("Content-Length", str(50 * limit))  # announced, never sent in full
    conn.endheaders()
    conn.send(b"v 0 0 0\n" * 8192)
    response = conn.getresponse()
    body = json.loads(response.read())
    assert response.status == 413
    assert body["error"] == "huge.obj: 50 MB is over the upload limit of 1 MB (diffrig serve --max-upload-mb)"
    assert response.getheader("Connection") == "close"
    conn.close()
    assert sorted(p.name for p in uploads.iterdir()) == before  # nothing stored, not even a partial file

    # Chunked (no length): refused too.
    with socket.create_connection(("127.0.0.1", app["port"]), timeout=30) as s:
        s.sendall(b"POST /api/upload/mesh?name=a.obj HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n")
        answer = _read_all(s)
        assert answer.startswith(b"HTTP/1.1 411") and b"Content-Length" in answer.split(b"\r\n\r\n", 1)[1]

    # A body cut short (the client stops sending): 400, and the partial file is removed.
    with socket.create_connection(("127.0.0.1", app["port"]), timeout=30) as s:
        s.sendall(b"POST /api/upload/mesh?name=cut.obj HTTP/1.1\r\nHost: x\r\nContent-Length: 5000\r\n\r\n"
                  + b"v 0 0 0\n" * 10)
        s.shutdown(socket.SHUT_WR)
        answer = _read_all(s)
        assert answer.startswith(b"HTTP/1.1 400") and b"upload incomplete (80 of 5000 bytes)" in answer, answer
    assert sorted(p.name for p in uploads.iterdir()) == before

    # The browser, sending a body over the limit anyway, reads the 413 (not a reset connection).
    status, text = page.page.evaluate("""async () => {
        const body = new Blob([new Uint8Array(3 << 20).fill(65)]);
        const r = await fetch('api/upload/mesh?name=big.obj', { method: 'POST', body });
        return [r.status, await r.text()];
    }""")
    assert status == 413 and "3 MB is over the upload limit of 1 MB" in json.loads(text)["error"]
    assert sorted(p.name for p in uploads.iterdir()) == before

    # In the page, a file over the limit is refused before it is sent.
    big = tmp_path / "big.obj"
    big.write_bytes(b"v 0 0 0\n" * (limit // 8 + 1000))
    n = len(page.hook("errors"))
    page.page.set_input_files("#mesh-input", str(big))
    (err,) = page.errors_after(n)
    assert err.startswith("big.obj: 1.01 MB is over the upload limit of 1 MB"), err
    assert sorted(p.name for p in uploads.iterdir()) == before
    assert _json(app["base"] + "/api/config")[0] == 200


def test_upload_names_cannot_escape_the_work_folder(app, page):
    base, workdir = app["base"], app["workdir"].resolve()
    outside = [workdir.parent / "escape.obj", workdir.parent.parent / "escape.obj", Path("/tmp/escape3.obj")]
    existed = {p for p in outside if p.exists()}
    names = ["../../escape.obj", "..\\..\\escape.obj", "/tmp/escape3.obj", "%2e%2e%2fescape.obj",
             "....//escape.obj", "../models/escape.obj", "\x00../escape.obj"]
    jobs = []
    for name in names:
        query = urllib.parse.urlencode({"name": name})
        status, answer = _json(f"{base}/api/upload/mesh?{query}", b"v 0 0 0\nv 1 0 0\n")
        assert status == 202, answer
        job = answer["job"]
        assert "/" not in job["file"] and "\\" not in job["file"] and ".." not in job["file"], job
        assert job["file"].endswith(".obj")
        jobs.append(job)
    for job in jobs:  # each fails fast (2 vertices, no faces) and names the file as stored
        for _ in range(300):
            state = _json(f"{base}/api/jobs/{job['id']}")[1]
            if state["status"] in ("done", "error"):
                break
            time.sleep(0.1)
        assert state["status"] == "error" and state["error"].startswith(job["file"] + ": "), state
        assert str(workdir) not in state["error"]
    # Other ways in: model ids and file names in URLs.
    status, answer = _json(f"{base}/api/upload/bvh?name=x.bvh&model=..%2F..%2Fx", b"HIERARCHY\n")
    assert status == 404 and "no such model" in answer["error"]
    for bad in ("/models/../rig.json", "/models/%2e%2e/uploads", "/models/x/../../serve.out",
                "/api/jobs/../../serve.out", "/files/../serve.out", "/..%2fserve.out"):
        assert _request(base + bad)[0] == 404, bad
    # Nothing was written outside the work folder, and inside it only under server-chosen names.
    assert {p for p in outside if p.exists()} == existed
    assert sorted(p.name for p in app["root"].iterdir()) == ["serve.err", "serve.out", "work"]
    assert sorted(p.name for p in workdir.iterdir()) == ["models", "uploads"]
    for path in workdir.rglob("*"):
        assert path.resolve().is_relative_to(workdir)
        assert "escape" not in path.name, path
    assert page.hook("models")[0] == "human_male"


def test_a_work_folder_used_again_lists_its_models(app, tmp_path):
    """A second server on the same work folder lists the model rigged above, with its clip, and serves it."""
    port = _free_port()
    proc, url, out, err = _start_serve(tmp_path, "--port", port, "--workdir", app["workdir"])
    try:
        status, listed = _json(f"http://127.0.0.1:{port}/api/models")
        (entry,) = listed["models"]
        assert entry["name"] == "human_male" and entry["clips"] == ["cmu_jumping_jacks"]
        status, glb = _request(f"http://127.0.0.1:{port}{entry['url']}")
        assert status == 200 and glb == (app["workdir"] / "models" / entry["id"] / "character.glb").read_bytes()
    finally:
        stop_process(proc)


def _wait_job(base: str, job_id: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = _json(f"{base}/api/jobs/{job_id}")[1]
        if state["status"] in ("done", "error"):
            return state
        time.sleep(0.1)
    pytest.fail(f"job {job_id} did not end in {timeout} s: {state}")


def test_a_clip_sent_while_its_mesh_is_rigged_plays_on_the_new_model(app, page, inputs):
    """The impatient user: a mesh, and at once a clip. The clip waits for the new model (not the one on
    screen), is retargeted onto it once it is rigged, and plays there; the panel says where it went."""
    v = page
    assert v.hook("current") == "human_male", "needs the model rigged and animated above"
    if v.page.locator("#errors").is_visible():
        v.page.locator("#errors-close").click()  # the errors of earlier tests
    assert v.hook("errors") == []
    male_version = {m["name"]: m for m in _json(app["base"] + "/api/models")[1]["models"]}["human_male"]["version"]
    # Record what the panel's clip log and the job box show while it happens.
    v.page.evaluate("""() => {
        window.__clipTexts = [];
        const log = document.getElementById('clip-log'), box = document.getElementById('jobs');
        const note = () => window.__clipTexts.push([log.innerText, box.hidden ? '' : box.innerText]);
        for (const el of [log, box]) {
            new MutationObserver(note).observe(el, { subtree: true, childList: true, characterData: true, attributes: true });
        }
    }""")
    v.page.set_input_files("#mesh-input", str(inputs["mesh2"]))
    v.page.set_input_files("#clip-input", str(inputs["clip"]))  # the clip human_male has: a second copy
    v.wait("v.app.jobs.some((j) => j.kind === 'clip' && (j.status === 'queued' || j.status === 'running'))", timeout=30)
    v.shot("5-clip-waits-for-its-model")
    v.wait("v.current === 'human_female' && v.clipNames.includes('cmu_jumping_jacks')", timeout=240)
    assert v.hook("clip") == "cmu_jumping_jacks" and v.hook("playing") is True
    models = v.hook("models")
    assert len(models) == 3 and models[0] == "human_male" and models[-1] == "human_female", models
    v.wait("v.time > 0.1")
    t1, m1 = v.hook("time"), v.hook("boneMatrices()")
    v.wait(f"v.time > {t1} + 0.3 || v.time < {t1}")
    m2 = v.hook("boneMatrices()")
    assert max(np.abs(np.subtract(m1[k], m2[k])).max() for k in m1) > 1e-3, "no bone moved while playing"
    # The clip went onto the new model only; the model that was on screen kept its clips.
    jobs = v.hook("app")["jobs"]
    rig = next(j for j in jobs if j["kind"] == "rig" and j["file"] == "human_female.obj")
    clip = jobs[-1]
    assert clip["kind"] == "clip" and clip["status"] == "done", clip
    (target,) = clip["targets"]
    assert target["name"] == "human_female" and target["after"] == rig["id"], clip
    assert [m["name"] for m in clip["models"]] == ["human_female"]
    listed = {m["name"]: m for m in _json(app["base"] + "/api/models")[1]["models"]}
    assert listed["human_female"]["clips"] == ["cmu_jumping_jacks"] and listed["human_female"]["id"] == target["id"]
    assert listed["human_male"]["clips"] == ["cmu_jumping_jacks"] and listed["human_male"]["version"] == male_version
    # While the mesh was rigged, the page said the clip waits for it; then where it went.
    texts = v.page.evaluate("() => window.__clipTexts")
    waiting = "cmu_jumping_jacks.bvh → human_female: waiting for human_female.obj"
    assert any(log.strip().splitlines()[-1:] == [waiting] for log, _ in texts), texts
    assert any("retargeting cmu_jumping_jacks.bvh onto human_female: waiting for human_female.obj" in box
               for _, box in texts), texts
    v.wait("v.app.clipLog.at(-1) === 'cmu_jumping_jacks → human_female'")
    shown_log = v.page.locator("#clip-log").inner_text().strip().splitlines()
    assert shown_log[0] == "cmu_jumping_jacks → human_male", shown_log  # the clip added above, and where
    assert shown_log[-1] == "cmu_jumping_jacks → human_female", shown_log
    v.hook("set('showInfo', false)")
    assert nonbackground(v.shot("6-clip-on-the-new-model"), v.box(inner=0.5)) > 0.15
    assert v.hook("errors") == [] and v.page.locator("#errors").is_hidden() and v.page_errors == []


def test_a_clip_for_a_model_being_rigged_fails_with_its_rig(tmp_path, inputs):
    """In order: a clip bound to a rig job (model=job:ID) waits for it; when that rig fails, the clip
    job fails saying so (never put onto another model, never dropped silently)."""
    import threading

    from diffrig.server import App, Job, safe_stem

    app = App(tmp_path / "work")
    gate = threading.Event()
    blocker = Job("clip", "first.bvh", ["read"], None)  # holds the worker until the jobs below are queued
    blocker.run = lambda job: gate.wait(30)
    app._submit(blocker)

    def upload(name: str, data: bytes):
        tmp, fh = app.incoming()
        with fh:
            fh.write(data)
        return (tmp, *safe_stem(name))

    try:
        rig = app.submit_rig(*upload("flat.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"))
        (model_id,) = app.resolve_models(f"job:{rig['id']}")
        assert model_id.startswith("flat-") and app.model_dir(model_id) is None  # not rigged yet
        assert app.resolve_models("all") == [model_id]  # a model being rigged counts for "all models"
        with pytest.raises(LookupError, match="no such rig job"):
            app.resolve_models("job:0123456789ab")
        clip = app.submit_clip(*upload("jacks.bvh", inputs["clip"].read_bytes()), [model_id])
        assert clip["targets"] == [{"id": model_id, "name": "flat", "after": rig["id"]}]
        assert clip["steps"] == ["read", "retarget onto flat"] and clip["status"] == "queued"
        gate.set()
        for _ in range(600):
            if app.job(clip["id"])["status"] in ("done", "error"):
                break
            time.sleep(0.1)
        assert app.job(rig["id"])["status"] == "error"
        state = app.job(clip["id"])
        assert state["status"] == "error" and state["error"] == "jacks.bvh: not added: flat.obj could not be rigged"
        assert state["models"] == [] and app.models() == []
        with pytest.raises(LookupError, match="flat.obj could not be rigged"):
            app.resolve_models(f"job:{rig['id']}")
    finally:
        gate.set()
        app.close()


def test_clip_upload_for_a_failed_or_unknown_rig_job_is_refused(app):
    base = app["base"]
    status, answer = _json(f"{base}/api/upload/bvh?name=x.bvh&model=job:0123456789ab", b"HIERARCHY\n")
    assert status == 404 and "no such rig job" in answer["error"]
    status, answer = _json(f"{base}/api/upload/mesh?name=two.obj", b"v 0 0 0\nv 1 0 0\n")
    assert status == 202
    assert _wait_job(base, answer["job"]["id"])["status"] == "error"
    status, answer = _json(f"{base}/api/upload/bvh?name=x.bvh&model=job:{answer['job']['id']}", b"HIERARCHY\n")
    assert status == 409 and answer["error"] == "two.obj could not be rigged, so there is no model for the clip"


def test_sniff_and_safe_names(tmp_path, inputs):
    """The cheap content checks accept real files of each type and refuse impostors; names are sanitised."""
    import trimesh

    from diffrig.server import safe_stem, sniff

    box = trimesh.creation.box()
    for ext in (".ply", ".stl", ".off", ".obj", ".glb"):
        box.export(str(tmp_path / f"box{ext}"))
        assert sniff(tmp_path / f"box{ext}", ext) is None, ext
    assert sniff(inputs["mesh"], ".obj") is None and sniff(inputs["clip"], ".bvh") is None
    glb = (tmp_path / "box.glb").read_bytes()
    (tmp_path / "cut.glb").write_bytes(glb[:-8])
    assert "truncated" in sniff(tmp_path / "cut.glb", ".glb")
    noise = np.random.default_rng(1).integers(0, 256, 3000, dtype=np.uint8).tobytes()
    expect = {".obj": "not a text OBJ", ".bvh": "not a text BVH", ".ply": "not a PLY", ".stl": "not an STL",
              ".off": "not a text OFF", ".glb": "not a binary glTF"}
    for ext, message in expect.items():
        (tmp_path / f"noise{ext}").write_bytes(noise)
        assert sniff(tmp_path / f"noise{ext}", ext).startswith(message), ext
    (tmp_path / "mesh.bvh").write_bytes(inputs["mesh"].read_bytes())
    assert "HIERARCHY" in sniff(tmp_path / "mesh.bvh", ".bvh")
    assert safe_stem("../../x y.OBJ") == ("x_y", ".obj")
    assert safe_stem("..\\..\\evil.bvh") == ("evil", ".bvh")
    assert safe_stem("/etc/passwd") == ("passwd", "")
    assert safe_stem("..") == ("upload", "") and safe_stem("") == ("upload", "")
    assert safe_stem("a" * 300 + ".obj") == ("a" * 48, ".obj")


def test_server_never_crashed(app):
    assert app["proc"].poll() is None, "the server exited"
    assert "Traceback" not in app["err"].read_text(), app["err"].read_text()[-3000:]
    assert _request(app["base"] + "/api/jobs")[0] == 200


# -- the command line -------------------------------------------------------------------------------------------

def _run_cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "diffrig.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO_ROOT, timeout=timeout)


@pytest.mark.parametrize("kind", ["limit", "workdir-is-a-file", "port-in-use", "bad-port"])
def test_cli_serve_user_errors(kind, tmp_path):
    args = ["--no-browser", "--workdir", tmp_path / "w"]
    expect = {"limit": "--max-upload-mb 0: must be", "workdir-is-a-file": "is not a folder",
              "port-in-use": "cannot serve on", "bad-port": "--port 70000"}[kind]
    with socket.socket() as busy:
        if kind == "limit":
            args += ["--max-upload-mb", "0"]
        elif kind == "workdir-is-a-file":
            (tmp_path / "file").write_text("x")
            args = ["--no-browser", "--workdir", tmp_path / "file"]
        elif kind == "port-in-use":
            _require_viewer_assets()
            busy.bind(("127.0.0.1", 0))
            busy.listen()
            args += ["--port", busy.getsockname()[1]]
        else:
            args += ["--port", 70000]
        p = _run_cli("serve", *args)
    assert p.returncode == EXIT_USER_ERROR, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("diffrig: error:") and expect in lines[0], p.stderr


def test_cli_serve_warns_when_not_loopback_only(tmp_path):
    _require_viewer_assets()
    port = _free_port()
    proc, url, out, err = _start_serve(tmp_path, "--host", "0.0.0.0", "--port", port, "--workdir", tmp_path / "w")
    try:
        assert url == f"http://127.0.0.1:{port}/"
        assert _request(url)[0] == 200
        warning = err.read_text().strip().splitlines()
        assert len(warning) == 1 and warning[0].startswith("diffrig: warning: listening on 0.0.0.0"), warning
    finally:
        stop_process(proc)


def test_cli_serve_default_workdir_is_a_new_temp_folder(tmp_path):
    _require_viewer_assets()
    env_tmp = tmp_path / "tmp"
    env_tmp.mkdir()
    port = _free_port()
    out, err = tmp_path / "o", tmp_path / "e"
    proc = subprocess.Popen([sys.executable, "-m", "diffrig.cli", "serve", "--no-browser", "--port", str(port)],
                            stdout=out.open("w"), stderr=err.open("w"), cwd=REPO_ROOT,
                            env={**os.environ, "TMPDIR": str(env_tmp)})
    try:
        for _ in range(600):
            if "serving" in out.read_text() or proc.poll() is not None:
                break
            time.sleep(0.05)
        m = re.search(r"work folder (\S+)", out.read_text())
        assert m, (out.read_text(), err.read_text())
        workdir = Path(m.group(1))
        assert workdir.parent == env_tmp.resolve() and workdir.name.startswith("diffrig-serve-")
        assert (workdir / "models").is_dir()
        assert err.read_text() == ""  # loopback: no warning
    finally:
        stop_process(proc)


def test_a_running_job_is_never_reported_as_queued(tmp_path):
    """Between a job's start and its first stage report (the rig's imports take a moment) the job
    is at its first step, not still 'queued': the viewer records the stages of running jobs."""
    import threading

    from diffrig.server import App, Job

    app = App(tmp_path)
    release, started = threading.Event(), threading.Event()

    def run(job):
        started.set()
        release.wait(10)

    job = Job("rig", "x.obj", ["load", "discretize"], None)
    t = threading.Thread(target=app._guarded, args=(job, run, tmp_path / "x.obj", "x.obj"))
    t.start()
    try:
        assert started.wait(10)
        state = job.to_json()
        assert state["status"] == "running" and state["stage"] == "load" and state["step"] == 1, state
    finally:
        release.set()
        t.join(10)
        app.close()
    assert job.to_json()["status"] == "done"
