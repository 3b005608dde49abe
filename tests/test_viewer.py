"""The three.js viewer (viewer/) served by diffrig.server, driven in headless Chromium with Playwright.

The page's state is read from its test hook (``window.diffrigViewer``); what the user sees is checked on
screenshots (saved under test-artifacts/viewer/). Skipped when chromium, Playwright or the viewer's npm
packages are missing, except under CI=true, where that fails instead.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from conftest import REPO_ROOT, _in_ci, shared_file

CESIUM = "meshes/cesium/CesiumMan.glb"
VIEWER_DIR = REPO_ROOT / "viewer"
ARTIFACTS = REPO_ROOT / "test-artifacts" / "viewer"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run"]
SIZE = {"width": 640, "height": 480}
BACKGROUND = np.array([0x1E, 0x21, 0x27])  # the scene's clear colour (viewer.js BACKGROUND)
EXIT_USER_ERROR = 2


DOUBT = ("'left_toe_end' and its mirror are not separate limbs; and a doubt long enough that "
         "a table cell would cut it short")


def _missing(message: str):
    if _in_ci():
        pytest.fail(f"CI=true and {message}", pytrace=False)
    pytest.skip(message)


def _require_viewer_assets():
    if not (VIEWER_DIR / "node_modules" / "three" / "build" / "three.module.js").is_file():
        _missing(f"viewer npm packages missing: {VIEWER_DIR / 'node_modules'} (run `make setup`)")


# -- fixtures -------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cesium():
    return shared_file(CESIUM)


@pytest.fixture(scope="module")
def model_files(cesium, tmp_path_factory):
    """CesiumMan, a second model (CesiumMan twice as big, its clip renamed, diffrig extras) and garbage."""
    import pygltflib

    folder = tmp_path_factory.mktemp("viewer-models")
    g = pygltflib.GLTF2().load(str(cesium))
    m = np.array(g.nodes[g.scenes[0].nodes[0]].matrix, dtype=float).reshape(4, 4)
    m[:3, :3] *= 2.0
    g.nodes[g.scenes[0].nodes[0]].matrix = m.ravel().tolist()
    g.animations[0].name = "walk_big"
    g.scenes[0].extras = {"diffrig": {"timings_s": {"load": 0.123, "embed": 0.5, "total": 1.5},
                                      "diagnostics": {"mesh": {"repairs": ["welded 3 vertices"]},
                                                      "doubts": [DOUBT]}}}
    big = folder / "CesiumBig.glb"
    g.save(str(big))
    garbage = folder / "garbage.glb"
    garbage.write_bytes(np.random.default_rng(3).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    return {"cesium": cesium, "big": big, "garbage": garbage}


@pytest.fixture(scope="module")
def server(model_files):
    _require_viewer_assets()
    from diffrig.server import ViewerServer

    srv = ViewerServer().start()
    for path in model_files.values():
        srv.add_file(path)
    yield srv
    srv.close()


@pytest.fixture(scope="module")
def browser():
    exe = shutil.which("chromium")
    if exe is None:
        _missing("chromium not found on PATH (Debian: apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("playwright for Python is not installed (pip install -e '.[dev]')")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        yield b
        b.close()


class Page:
    """One viewer tab: the Playwright page, its console errors, the hook and screenshot helpers."""

    def __init__(self, page, name):
        self.page = page
        self.name = name
        self.console_errors: list[str] = []
        self.page_errors: list[str] = []
        page.on("console", lambda m: m.type == "error" and self.console_errors.append(m.text))
        page.on("pageerror", lambda e: self.page_errors.append(str(e)))

    def hook(self, expr: str):
        """Evaluate `window.diffrigViewer.<expr>` (awaiting a promise)."""
        return self.page.evaluate(f"async () => {{ const v = window.diffrigViewer; return await v.{expr}; }}")

    def wait(self, js: str, timeout: float = 10.0):
        """Wait until the JS expression (with `v` = the hook) is truthy."""
        self.page.wait_for_function(f"() => {{ const v = window.diffrigViewer; return v && ({js}); }}",
                                    timeout=timeout * 1000, polling=50)

    def shot(self, label: str) -> np.ndarray:
        from PIL import Image

        self.hook("nextFrame()")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        data = self.page.screenshot(path=str(ARTIFACTS / f"{self.name}-{label}.png"))
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.int16)

    def box(self, inner: float = 1.0):
        """The model's projected bounds in pixels (shrunk to the central `inner` fraction)."""
        b = self.hook("screenBox()")
        cx, cy = (b["x0"] + b["x1"]) / 2, (b["y0"] + b["y1"]) / 2
        hw, hh = (b["x1"] - b["x0"]) * inner / 2, (b["y1"] - b["y0"]) * inner / 2
        return (max(0, int(cy - hh)), min(SIZE["height"], int(cy + hh)),
                max(0, int(cx - hw)), min(SIZE["width"], int(cx + hw)))


@pytest.fixture
def open_viewer(browser, server, request):
    """open_viewer("a.glb", "b.glb", ...) → a Page showing those registered files (ready)."""
    contexts = []

    def _open(*names, wait_ready=True):
        context = browser.new_context(viewport=SIZE)
        contexts.append(context)
        page = Page(context.new_page(), re.sub(r"\W+", "_", request.node.name))
        page.page.goto(server.page_url(*(f"/files/{n}" for n in names)))
        if wait_ready:
            page.wait("v.isReady", timeout=30)
        return page

    yield _open
    for context in contexts:
        context.close()


def nonbackground(img: np.ndarray, region) -> float:
    """Fraction of the region's pixels that are clearly not the background colour."""
    y0, y1, x0, x1 = region
    patch = img[y0:y1, x0:x1]
    return float((np.abs(patch - BACKGROUND).sum(axis=2) > 40).mean())


def changed(a: np.ndarray, b: np.ndarray, region=None, threshold: int = 40) -> float:
    """Fraction of pixels (in the region) whose colour differs between two screenshots."""
    if region is not None:
        y0, y1, x0, x1 = region
        a, b = a[y0:y1, x0:x1], b[y0:y1, x0:x1]
    return float((np.abs(a - b).sum(axis=2) > threshold).mean())


def paused_at(v: Page, t: float, info: bool = False):
    """Pause the clip at time t (and hide the info overlay, which would cover the model)."""
    v.hook(f"set('showInfo', {json.dumps(info)})")
    v.hook("setPlaying(false)")
    v.hook(f"seek({t})")


def spread(points) -> np.ndarray:
    p = np.asarray(points)
    return p.max(axis=0) - p.min(axis=0)


# -- the page -------------------------------------------------------------------------------------------

def test_loads_and_renders(open_viewer):
    v = open_viewer("CesiumMan.glb")
    assert v.hook("errors") == []
    assert v.hook("models") == ["CesiumMan.glb"]
    assert v.hook("current") == "CesiumMan.glb"
    assert v.hook("clipNames") == ["animation_0"]
    assert len(v.hook("jointNames")) == 19
    assert v.hook("playing") is True
    assert v.page.locator("#errors").is_hidden()
    # No diffrig extras in this file: the info panel says so.
    assert "none" in v.page.locator("#info-timings").inner_text()
    assert "CesiumMan.glb" in v.page.locator("#info-summary").inner_text()

    paused_at(v, 0.5)
    img = v.shot("rendered")
    box = v.box()
    # The camera is framed on the model: its box is on screen and fills a good part of the view's height.
    assert 0 <= box[0] < box[1] <= SIZE["height"] and box[1] - box[0] > 0.5 * SIZE["height"]
    inside = nonbackground(img, v.box(inner=0.5))
    assert inside > 0.35, f"only {inside:.0%} of the model's screen area differs from the background"
    corner = nonbackground(img, (0, 40, 0, 120))  # top left: sky above the floor
    assert corner < 0.05
    assert v.console_errors == [] and v.page_errors == [], (v.console_errors, v.page_errors)


def test_clip_plays_pauses_and_seeks(open_viewer):
    v = open_viewer("CesiumMan.glb")
    assert v.hook("duration") == pytest.approx(2.0, abs=0.05)
    v.wait("v.time > 0.15")
    t0, p0 = v.hook("time"), v.hook("bonePositions()")
    v.wait(f"v.time > {t0} + 0.2 || v.time < {t0}")  # it plays on (or wrapped round)
    p1 = v.hook("bonePositions()")
    moved = max(np.abs(np.subtract(p0[k], p1[k])).max() for k in p0)
    assert moved > 1e-3, "no bone moved while the clip played"

    # Pause with the panel's button: time and pose stop.
    v.page.get_by_role("button", name="pause").click()
    v.wait("!v.playing")
    t1, m1 = v.hook("time"), v.hook("boneMatrices()")
    time.sleep(0.4)
    assert v.hook("time") == t1
    assert v.hook("boneMatrices()") == m1
    assert v.page.get_by_role("button", name="play").is_visible()

    # The scrubber sets the time, and a time gives one pose.
    v.hook("seek(1.25)")
    assert v.hook("time") == pytest.approx(1.25, abs=1e-6)
    assert v.hook("state()")["time"] == pytest.approx(1.25, abs=1e-6)
    m2 = v.hook("boneMatrices()")
    assert max(np.abs(np.subtract(m1[k], m2[k])).max() for k in m1) > 1e-3
    v.hook("seek(0.4)")
    v.hook("seek(1.25)")
    m3 = v.hook("boneMatrices()")
    assert max(np.abs(np.subtract(m2[k], m3[k])).max() for k in m2) < 1e-6

    # Play again (and at double speed it advances about twice as fast).
    v.hook("set('speed', 2)")
    v.hook("setPlaying(true)")
    v.wait("v.time > 1.45 || v.time < 1.2")
    assert v.hook("playing") is True
    assert v.console_errors == [] and v.page_errors == []


def test_hide_mesh(open_viewer):
    v = open_viewer("CesiumMan.glb")
    paused_at(v, 0.5)
    v.hook("set('showSkeleton', false)")
    region = v.box(inner=0.5)
    shown = v.shot("mesh-shown")
    v.page.get_by_role("checkbox", name="show mesh").click()  # the panel's own checkbox
    v.wait("!v.meshVisible()")
    hidden = v.shot("mesh-hidden")
    assert nonbackground(shown, region) > 0.35
    assert nonbackground(hidden, region) < 0.12, "the character's pixels are still there"
    assert changed(shown, hidden, region) > 0.3
    v.page.get_by_role("checkbox", name="show mesh").click()
    v.wait("v.meshVisible()")
    again = v.shot("mesh-shown-again")
    assert changed(shown, again, region) < 0.01


def test_skeleton_toggle(open_viewer):
    v = open_viewer("CesiumMan.glb")
    paused_at(v, 0.5)
    v.hook("set('showMesh', false)")
    region = v.box()
    with_bones = v.shot("skeleton-on")
    assert v.hook("skeletonVisible()") is True
    v.hook("set('showSkeleton', false)")
    assert v.hook("skeletonVisible()") is False
    without = v.shot("skeleton-off")
    y0, y1, x0, x1 = region
    lines = int((np.abs(with_bones - without).sum(axis=2) > 40)[y0:y1, x0:x1].sum())
    assert lines > 150, f"the skeleton lines cover only {lines} pixels"
    v.hook("set('showSkeleton', true)")
    assert changed(with_bones, v.shot("skeleton-on-again"), region) < 0.002


def test_floor_slider(open_viewer):
    v = open_viewer("CesiumMan.glb")
    paused_at(v, 0.5)
    v.hook("set('showMesh', false)")
    v.hook("set('showSkeleton', false)")
    y0 = v.hook("floorY()")
    assert y0 == pytest.approx(v.hook("state()")["floorHeight"])
    assert abs(y0) < 0.05  # CesiumMan stands on y = 0
    before = v.shot("floor-0")
    v.hook("set('floorHeight', 0.6)")
    assert v.hook("floorY()") == pytest.approx(0.6)
    after = v.shot("floor-0.6")
    assert changed(before, after) > 0.01, "the floor did not move on screen"
    v.hook(f"set('floorHeight', {y0})")
    assert changed(before, v.shot("floor-back")) < 0.002


def test_lock_hips(open_viewer):
    v = open_viewer("CesiumMan.glb")

    v.hook("set('speed', 3)")

    def sample(n=8):
        """Root positions at n clip times ~0.2 s apart (most of a cycle), read in the page while it plays."""
        points, times = v.page.evaluate("""async (n) => {
            const v = window.diffrigViewer;
            const points = [], times = [];
            let last = v.time;
            for (let frames = 0; points.length < n && frames < 2000; frames += 1) {
                await v.nextFrame();
                if (Math.abs(v.time - last) > 0.2) {
                    last = v.time;
                    points.push(v.rootPosition());
                    times.push(v.time);
                }
            }
            return [points, times];
        }""", n)
        assert len(points) == n, "the clip stopped playing"
        return np.array(points), times

    free, free_times = sample()
    assert len(set(free_times)) > 5, "the clip is not playing"
    assert max(spread(free)[[0, 2]]) > 2e-3, "the root does not move horizontally (test cannot tell)"

    v.hook("set('lockHips', true)")
    locked, times = sample()
    assert len(set(times)) > 5 and v.hook("playing") is True
    assert max(spread(locked)[[0, 2]]) < 1e-5, f"horizontal drift {spread(locked)} while locked"
    assert spread(locked)[1] > 1e-3, "the hips lost their vertical motion"
    v.hook("set('lockHips', false)")
    unlocked, _ = sample()
    assert max(spread(unlocked)[[0, 2]]) > 2e-3


def test_weight_heat_map(open_viewer):
    v = open_viewer("CesiumMan.glb")
    paused_at(v, 0.5)
    region = v.box(inner=0.5)
    normal = v.shot("heat-off")
    joints = v.hook("jointNames")
    assert "leg_joint_L_2" in joints
    v.hook("set('heatJoint', 'leg_joint_L_2')")
    v.hook("set('heatmap', true)")
    heat = v.hook("heatmap()")
    assert heat["enabled"] and heat["joint"] == "leg_joint_L_2"
    assert heat["materials"] == ["MeshLambertMaterial"]
    assert heat["maxWeight"] > 0.5 and 0 < heat["influenced"] < 3273
    coloured = v.shot("heat-leg_joint_L_2")
    assert changed(normal, coloured, region) > 0.3
    y0, y1, x0, x1 = region
    patch = coloured[y0:y1, x0:x1].reshape(-1, 3)
    body = patch[np.abs(patch - BACKGROUND).sum(axis=1) > 40]
    assert (body[:, 2] > body[:, 0] + 20).mean() > 0.5, "most of the body should be blue (weight 0)"

    v.hook("set('heatJoint', 'Skeleton_neck_joint_2')")
    other = v.shot("heat-Skeleton_neck_joint_2")
    assert changed(coloured, other) > 0.005, "another joint gives the same colours"

    v.hook("set('heatmap', false)")
    assert v.hook("heatmap()")["materials"] == ["MeshStandardMaterial"]
    assert changed(normal, v.shot("heat-off-again"), region) < 0.01


def test_two_models_and_file_picker(open_viewer, model_files):
    v = open_viewer("CesiumMan.glb", "CesiumBig.glb")
    assert v.hook("models") == ["CesiumMan.glb", "CesiumBig.glb"]
    assert v.hook("current") == "CesiumMan.glb"
    small = v.hook("screenBox()")
    v.hook("setPlaying(false)")
    v.hook("seek(0)")
    root_small = v.hook("rootPosition()")
    v.page.get_by_role("combobox", name="model").select_option("CesiumBig.glb")  # the panel's dropdown
    v.wait("v.current === 'CesiumBig.glb'")
    assert v.hook("clipNames") == ["walk_big"] and v.hook("clip") == "walk_big"
    v.hook("setPlaying(false)")
    v.hook("seek(0)")
    root_big = v.hook("rootPosition()")
    assert root_big[1] > 1.6 * root_small[1], "the second model is not the one shown"
    # Reframed: the twice-as-big model takes about the same screen height.
    big = v.hook("screenBox()")
    assert (big["y1"] - big["y0"]) == pytest.approx(small["y1"] - small["y0"], rel=0.25)
    # Its diffrig extras appear in the info panel.
    assert v.hook("extras")["timings_s"]["load"] == 0.123
    timings = v.page.locator("#info-timings").inner_text()
    assert "load" in timings and "0.123 s" in timings and "none" not in timings
    assert "welded 3 vertices" in v.page.locator("#info-diagnostics").inner_text()
    assert v.page.locator("#info-doubts li").all_inner_texts() == [DOUBT]  # in full, not cut short
    v.shot("big")

    # A third through the file picker: it is added and shown.
    v.page.set_input_files("#file-input", str(model_files["cesium"]))
    v.wait("v.models.length === 3")
    assert v.hook("models")[2] == "CesiumMan.glb (2)"
    assert v.hook("current") == "CesiumMan.glb (2)"
    # A fourth by drag-and-drop onto the page.
    v.page.evaluate("""async () => {
        const blob = await (await fetch('/files/CesiumBig.glb')).blob();
        const dt = new DataTransfer();
        dt.items.add(new File([blob], 'dropped.glb'));
        window.dispatchEvent(new DragEvent('drop', { dataTransfer: dt, bubbles: true, cancelable: true }));
    }""")
    v.wait("v.models.length === 4")
    assert v.hook("current") == "dropped.glb" and v.hook("clipNames") == ["walk_big"]
    v.hook("selectModel('CesiumMan.glb')")
    assert v.hook("current") == "CesiumMan.glb" and v.hook("clipNames") == ["animation_0"]
    assert v.hook("errors") == [] and v.page_errors == []


def test_bad_files_show_errors(open_viewer):
    v = open_viewer("missing.glb", "garbage.glb", "CesiumMan.glb")
    errors = v.hook("errors")
    assert len(errors) == 2, errors
    assert errors[0].startswith("missing.glb:") and "404" in errors[0]
    assert errors[1].startswith("garbage.glb:")
    box = v.page.locator("#errors")
    assert box.is_visible()
    assert "missing.glb" in box.inner_text() and "garbage.glb" in box.inner_text()
    # No crash: the good file still loaded after the bad ones, and the page still works.
    assert v.hook("models") == ["CesiumMan.glb"] and v.hook("current") == "CesiumMan.glb"
    v.wait("v.time > 0.1")
    assert v.page_errors == []
    v.shot("errors")
    # A garbage file through the picker is reported the same way.
    v.page.set_input_files("#file-input", str(REPO_ROOT / "pyproject.toml"))
    v.wait("v.errors.length === 3")
    assert "pyproject.toml" in box.inner_text()
    v.page.locator("#errors-close").click()
    assert box.is_hidden()


def test_missing_three_shows_an_error(browser, server):
    """A broken install (three.js not served) still gives a message on the page, not a blank canvas."""
    context = browser.new_context(viewport=SIZE)
    try:
        page = context.new_page()
        page.route("**/three.module.js", lambda route: route.abort())
        page.goto(server.page_url("/files/CesiumMan.glb"))
        page.wait_for_selector("#errors:not([hidden])", timeout=10_000)
        assert "viewer failed to start" in page.locator("#errors").inner_text()
    finally:
        context.close()


# -- the server and `diffrig view` ------------------------------------------------------------------------

def _get(url, timeout=10):
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.headers.get("Content-Type", ""), r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("Content-Type", ""), e.read()


def test_server_routes(server, model_files):
    status, ctype, body = _get(f"{server.url}/api/models")
    assert status == 200 and ctype == "application/json"
    names = [m["name"] for m in json.loads(body)["models"]]
    assert names == ["CesiumMan.glb", "CesiumBig.glb", "garbage.glb"]
    status, ctype, body = _get(f"{server.url}/src/main.js")
    assert status == 200 and ctype.startswith("text/javascript")
    status, ctype, _ = _get(f"{server.url}/node_modules/three/build/three.module.js")
    assert status == 200 and ctype.startswith("text/javascript")
    for bad in ("/files/nothing.glb", "/../pyproject.toml", "/%2e%2e/pyproject.toml", "/src/../../pyproject.toml"):
        assert _get(server.url + bad)[0] == 404, bad
    req = urllib.request.Request(f"{server.url}/api/upload", data=b"x", method="POST")
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(req, timeout=10)
    assert err.value.code == 404


def test_server_needs_the_viewer_assets(tmp_path):
    from diffrig.server import ViewerError, ViewerServer

    with pytest.raises(ViewerError, match="viewer not found"):
        ViewerServer(viewer_dir=tmp_path)
    (tmp_path / "index.html").write_text("<!doctype html>")
    with pytest.raises(ViewerError, match="viewer packages missing") as err:
        ViewerServer(viewer_dir=tmp_path)
    assert "\n" not in str(err.value)


def test_server_finds_the_packaged_viewer_first(tmp_path, monkeypatch):
    """A wheel's copy (diffrig/viewer/) is used where there is one, else the checkout's viewer/."""
    from diffrig import server

    packaged, checkout = tmp_path / "package" / "viewer", tmp_path / "checkout" / "viewer"
    monkeypatch.setattr(server, "PACKAGED_VIEWER_DIR", packaged)
    monkeypatch.setattr(server, "CHECKOUT_VIEWER_DIR", checkout)
    assert server.default_viewer_dir() == checkout
    with pytest.raises(server.ViewerError, match="viewer not found") as err:
        server.check_viewer_assets()
    assert str(packaged / "index.html") in str(err.value) and str(checkout / "index.html") in str(err.value)
    for folder in (checkout, packaged):
        (folder / "node_modules" / "three" / "build").mkdir(parents=True)
        (folder / "index.html").write_text("<!doctype html>")
        (folder / "node_modules" / "three" / "build" / "three.module.js").write_text("")
    assert server.default_viewer_dir() == packaged and server.check_viewer_assets() == packaged
    (packaged / "index.html").unlink()
    assert server.check_viewer_assets() == checkout


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "diffrig.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO_ROOT, timeout=timeout)


def test_cli_view_serves_the_file(cesium):
    _require_viewer_assets()
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "diffrig.cli", "view", str(cesium), "--no-browser",
                             "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO_ROOT)
    try:
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout=30)
        assert line and line[0], f"no URL printed (rc={proc.poll()}, stderr={proc.stderr.read() if proc.poll() is not None else ''})"
        url = re.search(r"http://\S+", line[0]).group(0)
        assert url == f"http://127.0.0.1:{port}/?model=/files/CesiumMan.glb"
        status, _, page = _get(url)
        assert status == 200 and b"importmap" in page
        status, ctype, data = _get(f"http://127.0.0.1:{port}/files/CesiumMan.glb")
        assert status == 200 and ctype == "model/gltf-binary"
        assert data == cesium.read_bytes()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.parametrize("kind", ["missing", "not-glb", "port-in-use"])
def test_cli_view_user_errors(kind, tmp_path, cesium):
    path, expect = tmp_path / "nothing.glb", str(tmp_path / "nothing.glb")
    if kind == "not-glb":
        path = expect = tmp_path / "mesh.obj"
        path.write_text("v 0 0 0\n")
    with socket.socket() as busy:
        port = _free_port()
        if kind == "port-in-use":
            _require_viewer_assets()
            busy.bind(("127.0.0.1", 0))
            busy.listen()
            path, port, expect = cesium, busy.getsockname()[1], "cannot serve on"
        p = _run_cli("view", path, "--no-browser", "--port", port)
    assert p.returncode == EXIT_USER_ERROR
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("diffrig: error:") and str(expect) in lines[0], p.stderr
    assert p.stdout == ""


def test_plain_viewer_has_no_upload_controls(open_viewer, server):
    """`diffrig view` is no local app: /api/config says so and the page shows no upload controls."""
    status, ctype, body = _get(f"{server.url}/api/config")
    assert status == 200 and json.loads(body) == {"app": False}
    v = open_viewer("CesiumMan.glb")
    app = v.hook("app")
    assert app["enabled"] is False and app["jobs"] == []
    assert v.page.get_by_role("button", name="rig a mesh…").count() == 0
    assert v.page.get_by_role("button", name="open .glb…").is_visible()
    assert v.hook("serverId") is None
    assert v.console_errors == [] and v.page_errors == []
