"""The installed package: a wheel built from this checkout, installed into a new venv outside it.

From that venv, with the checkout out of reach (another working folder, no PYTHONPATH), `diffrig rig`
rigs the small mesh, `diffrig view --no-browser` serves the page, its scripts and the three.js and
lil-gui modules (HTTP 200; in Chromium the page shows the model) and `diffrig serve` answers and rigs
an upload. The venv gets diffrig only from the wheel; its dependencies are the ones this test runs
with, linked in rather than downloaded, and `pip check` confirms that they satisfy the wheel's pins.

Building needs setuptools in this environment (the dev extra) and the viewer's npm packages (the
wheel carries a copy of what the page imports); without them the tests skip, and fail under CI=true.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import sysconfig
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import pytest

from conftest import REPO_ROOT, SMALL_MESH, _in_ci, shared_file, stop_process
from test_viewer import SIZE, Page
from test_viewer import browser  # noqa: F401  (a fixture shared with the viewer tests)

VIEWER_DIR = REPO_ROOT / "viewer"


def _missing(message: str):
    if _in_ci():
        pytest.fail(f"CI=true and {message}", pytrace=False)
    pytest.skip(message)


def _bundle():
    spec = importlib.util.spec_from_file_location("bundle", VIEWER_DIR / "scripts" / "bundle.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, timeout: float = 10):
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.headers.get("Content-Type", ""), r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("Content-Type", ""), e.read()


def _copy_sources(dest: Path) -> Path:
    """What a wheel is built from (pyproject.toml, setup.py, README, src/, the viewer), copied, so that
    the build writes no build/ or egg-info into the checkout; node_modules is linked, not copied."""
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc")
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy2(REPO_ROOT / name, dest / name)
    shutil.copytree(REPO_ROOT / "src", dest / "src", ignore=ignore)
    shutil.rmtree(dest / "src" / "diffrig" / "viewer", ignore_errors=True)
    shutil.copytree(VIEWER_DIR, dest / "viewer", ignore=shutil.ignore_patterns("node_modules", "__pycache__"))
    (dest / "viewer" / "node_modules").symlink_to(VIEWER_DIR / "node_modules", target_is_directory=True)
    return dest


def _link_dependencies(venv_python: Path, folder: Path) -> None:
    """Make this environment's installed packages, except diffrig itself, importable in the new venv:
    a folder of links to them, put on its path by a .pth file."""
    here = Path(sysconfig.get_paths()["purelib"])
    folder.mkdir()
    for entry in here.iterdir():
        name = entry.name.lower()
        if name.startswith(("diffrig", "__editable__", "_virtualenv")) or name.endswith(".pth") or name == "__pycache__":
            continue
        (folder / entry.name).symlink_to(entry, target_is_directory=entry.is_dir())
    site = subprocess.run([str(venv_python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    Path(site, "diffrig_test_dependencies.pth").write_text(f"{folder}\n")


class Venv:
    """The venv with the wheel installed, and a way to run its `diffrig` outside the checkout."""

    def __init__(self, root: Path):
        self.root = root
        self.python = root / "venv" / "bin" / "python"
        self.diffrig = root / "venv" / "bin" / "diffrig"
        self.cwd = root / "work"
        self.cwd.mkdir()
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
        env.update({"DIFFRIG_JAX_CACHE": str(root / "jax-cache"), "JAX_PLATFORMS": "cpu",
                    "PATH": f"{root / 'venv' / 'bin'}{os.pathsep}{env.get('PATH', '')}"})
        self.env = env

    def run(self, *args, timeout: float = 300) -> subprocess.CompletedProcess:
        return subprocess.run([str(self.diffrig), *map(str, args)], capture_output=True, text=True,
                              cwd=self.cwd, env=self.env, timeout=timeout)

    def start(self, *args, log: str) -> tuple[subprocess.Popen, str]:
        """Start a serving command; (process, the URL it printed)."""
        out, err = self.root / f"{log}.out", self.root / f"{log}.err"
        proc = subprocess.Popen([str(self.diffrig), *map(str, args)], stdout=out.open("w"), stderr=err.open("w"),
                                cwd=self.cwd, env=self.env)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            m = re.search(r"http://\S+", out.read_text())
            if m:
                return proc, m.group(0)
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        stop_process(proc)
        pytest.fail(f"diffrig {args[0]} from the wheel printed no URL (rc={proc.poll()}): {err.read_text()[-2000:]}")



# -- fixtures -------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    try:
        import setuptools
    except ImportError:
        _missing("setuptools is not installed here (pip install -e '.[dev]'): cannot build the wheel")
    if int(setuptools.__version__.split(".")[0]) < 77:
        _missing(f"setuptools {setuptools.__version__} is too old to build the wheel (the dev extra pins a newer one)")
    if not (VIEWER_DIR / "node_modules" / "three" / "build" / "three.module.js").is_file():
        _missing(f"viewer npm packages missing: {VIEWER_DIR / 'node_modules'} (run `make setup`)")
    root = tmp_path_factory.mktemp("wheel-build")
    sources = root / "sources"
    sources.mkdir()
    _copy_sources(sources)
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                        "-w", str(root / "dist"), str(sources)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, (p.stdout + p.stderr)[-4000:]
    (built,) = (root / "dist").glob("diffrig-*.whl")
    return built


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Venv:
    root = tmp_path_factory.mktemp("wheel-venv")
    assert not root.resolve().is_relative_to(REPO_ROOT.resolve())
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root / "venv")], check=True, timeout=120)
    v = Venv(root)
    _link_dependencies(v.python, root / "dependencies")
    pip = [sys.executable, "-m", "pip", "--python", str(v.python)]
    p = subprocess.run([*pip, "install", "--no-deps", "--no-index", str(wheel)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, (p.stdout + p.stderr)[-4000:]
    return v


@pytest.fixture(scope="module")
def rigged(venv) -> Path:
    """`diffrig rig` from the wheel on the small mesh: its output folder."""
    out = venv.cwd / "human_male"
    p = venv.run("rig", shared_file(SMALL_MESH), "-o", out)
    assert p.returncode == 0, p.stderr[-3000:]
    return out


# -- the wheel ------------------------------------------------------------------------------------------------

def test_wheel_carries_the_viewer_and_exact_pins(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        (metadata,) = [n for n in names if n.endswith(".dist-info/METADATA")]
        meta = z.read(metadata).decode()
    viewer = {n[len("diffrig/viewer/"):] for n in names if n.startswith("diffrig/viewer/")}
    # the page, its scripts, and from npm only three's and lil-gui's files (not whole packages)
    assert all(n == "index.html" or n.startswith(("src/", "node_modules/three/", "node_modules/lil-gui/"))
               for n in viewer), sorted(viewer)
    assert not any(n.startswith("node_modules/three/src/") or n.endswith(".d.ts") for n in viewer)
    assert {"src/" + p.name for p in (VIEWER_DIR / "src").glob("*.js")} <= viewer
    assert {"index.html", "src/main.js", "node_modules/three/build/three.module.js",
            "node_modules/three/build/three.core.js", "node_modules/three/examples/jsm/loaders/GLTFLoader.js",
            "node_modules/lil-gui/dist/lil-gui.esm.js", "node_modules/three/LICENSE"} <= viewer
    assert not any(n.startswith("diffrig/viewer/node_modules/gltf-validator") for n in names)  # a test tool
    assert {"diffrig/cli.py", "diffrig/server/__init__.py", "diffrig/data/default.obj"} <= names
    assert not any(n.startswith(("tests/", "viewer/")) or "__pycache__" in n for n in names)
    requires = [ln.split(":", 1)[1].strip() for ln in meta.splitlines() if ln.startswith("Requires-Dist:")]
    runtime = [r for r in requires if "extra ==" not in r]
    assert runtime and all(re.fullmatch(r"[A-Za-z0-9_.\-\[\]]+==[0-9][^ ;]*", r) for r in runtime), runtime
    assert not any(r.lower().startswith("jaxopt") for r in requires), requires


def test_bundle_follows_the_pages_imports(tmp_path):
    """viewer/scripts/bundle.py: the files the page imports, through the import map and relative
    imports (not commented-out ones), plus the npm packages' licenses; a missing one is an error."""
    bundle = _bundle()
    page = tmp_path / "viewer"
    files = {
        "index.html": '<script type="importmap">{"imports": {"lib": "./node_modules/lib/main.js", '
                      '"lib/addons/": "./node_modules/lib/addons/"}}</script><script type="module" src="./src/main.js">',
        "src/main.js": "import { a } from 'lib';\nimport {\n  b,\n} from './b.js';\n"
                       "// import { c } from 'lib/addons/commented.js';\nconst x = await import('lib/addons/late.js');\n",
        "src/b.js": "export const b = 1;\n",
        "src/style.css": "body {}\n",
        "node_modules/lib/main.js": "export * from './core.js';\n",
        "node_modules/lib/core.js": "export const a = 1;\n",
        "node_modules/lib/addons/late.js": "import '../core.js';\n",
        "node_modules/lib/addons/commented.js": "",
        "node_modules/lib/unused.js": "",
        "node_modules/lib/LICENSE": "MIT\n",
    }
    for rel, text in files.items():
        (page / rel).parent.mkdir(parents=True, exist_ok=True)
        (page / rel).write_text(text)
    assert bundle.needed_files(page) == sorted([
        "index.html", "node_modules/lib/LICENSE", "node_modules/lib/addons/late.js", "node_modules/lib/core.js",
        "node_modules/lib/main.js", "src/b.js", "src/main.js", "src/style.css"])
    copied = bundle.copy(tmp_path / "out", page)
    assert sorted(str(p.relative_to(tmp_path / "out")) for p in (tmp_path / "out").rglob("*") if p.is_file()) == copied
    (page / "node_modules/lib/core.js").unlink()
    with pytest.raises(bundle.BundleError, match=r"viewer file missing: .*core\.js \(run `npm ci"):
        bundle.needed_files(page)
    (page / "node_modules/lib/core.js").write_text("")
    (page / "src/b.js").write_text("import z from 'nowhere';\n")
    with pytest.raises(bundle.BundleError, match="cannot resolve import 'nowhere'"):
        bundle.needed_files(page)


def test_installed_package_comes_from_the_wheel(venv):
    p = subprocess.run([str(venv.python), "-c", "import json, diffrig, diffrig.server as s; "
                        "print(json.dumps([diffrig.__file__, str(s.default_viewer_dir())]))"],
                       capture_output=True, text=True, cwd=venv.cwd, env=venv.env, timeout=120)
    assert p.returncode == 0, p.stderr
    module, viewer = json.loads(p.stdout)
    site = venv.root / "venv" / "lib"
    assert Path(module).is_relative_to(site) and Path(viewer) == Path(module).parent / "viewer", (module, viewer)
    check = subprocess.run([sys.executable, "-m", "pip", "--python", str(venv.python), "check"],
                           capture_output=True, text=True, cwd=venv.cwd, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr  # every pinned dependency is there, at its pin


def test_rig_from_the_wheel(rigged):
    assert {"rig.json", "weights.npz", "character.glb"} <= {p.name for p in rigged.iterdir()}
    rig = json.loads((rigged / "rig.json").read_text())
    assert len(rig["joints"]) == 26


def _check_view(base: str, model_url: str, glb: Path) -> None:
    status, _, page = _get(base + "/")
    assert status == 200 and b"importmap" in page
    imports = json.loads(re.search(rb'<script type="importmap">(.*?)</script>', page, re.S).group(1))["imports"]
    for path in ("/src/main.js", "/src/viewer.js", "/src/viewer.css", "/" + imports["three"].lstrip("./"),
                 "/node_modules/three/build/three.core.js", "/" + imports["three/addons/"].lstrip("./")
                 + "loaders/GLTFLoader.js", "/" + imports["lil-gui"].lstrip("./")):
        status, ctype, body = _get(base + path)
        assert status == 200 and body, path
        assert ctype.startswith("text/css" if path.endswith(".css") else "text/javascript"), (path, ctype)
    status, ctype, data = _get(base + model_url)
    assert status == 200 and ctype == "model/gltf-binary" and data == glb.read_bytes()


@pytest.fixture(scope="module")
def viewing(venv, rigged):
    """`diffrig view OUT/character.glb --no-browser` from the wheel: (its URL, the port)."""
    port = _free_port()
    proc, url = venv.start("view", rigged / "character.glb", "--no-browser", "--port", port, log="view")
    yield url, port
    stop_process(proc)


def test_view_from_the_wheel_serves_the_page_scripts_and_three(viewing, rigged):
    url, port = viewing
    assert url == f"http://127.0.0.1:{port}/?model=/files/human_male.glb"
    _check_view(f"http://127.0.0.1:{port}", "/files/human_male.glb", rigged / "character.glb")


def test_view_from_the_wheel_runs_in_the_browser(viewing, browser):  # noqa: F811 (the browser fixture)
    """The packaged files are all the page needs: it starts and shows the model with its skeleton."""
    url, _ = viewing
    context = browser.new_context(viewport=SIZE)
    try:
        v = Page(context.new_page(), "wheel-view")
        v.page.goto(url)
        v.wait("v.isReady", timeout=30)
        assert v.hook("models") == ["human_male.glb"] and len(v.hook("jointNames")) == 26
        assert v.hook("errors") == [] and v.page_errors == [] and v.console_errors == [], \
            (v.hook("errors"), v.page_errors, v.console_errors)
    finally:
        context.close()


def test_serve_from_the_wheel(venv):
    port, workdir = _free_port(), venv.root / "serve-work"
    proc, url = venv.start("serve", "--no-browser", "--port", port, "--workdir", workdir, log="serve")
    base = f"http://127.0.0.1:{port}"
    try:
        assert url == base + "/"
        status, _, body = _get(base + "/api/config")
        assert status == 200 and json.loads(body)["app"] is True
        status, _, page = _get(url)
        assert status == 200 and b"importmap" in page
        assert _get(base + "/node_modules/three/build/three.module.js")[0] == 200
        # An upload is rigged by the installed package.
        mesh = shared_file(SMALL_MESH)
        req = urllib.request.Request(f"{base}/api/upload/mesh?name=human_male.obj", data=mesh.read_bytes(),
                                     method="POST")
        with urllib.request.urlopen(req, timeout=30) as r:
            job = json.loads(r.read())["job"]
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            state = json.loads(_get(f"{base}/api/jobs/{job['id']}")[2])
            if state["status"] in ("done", "error"):
                break
            time.sleep(0.25)
        assert state["status"] == "done", state
        (model,) = json.loads(_get(base + "/api/models")[2])["models"]
        assert model["name"] == "human_male"
        status, ctype, glb = _get(base + model["url"])
        assert status == 200 and glb[:4] == b"glTF"
        assert proc.poll() is None
        assert "Traceback" not in (venv.root / "serve.err").read_text()
    finally:
        stop_process(proc)
