"""Build hook: a wheel carries the viewer as package data, in diffrig/viewer/.

Everything else about the package is in pyproject.toml. Building a wheel copies the viewer's page, its
scripts and the three.js and lil-gui modules it imports (from viewer/node_modules, installed by
`npm ci --prefix viewer` or `make setup`; see viewer/scripts/bundle.py) into the build folder, never
into the source tree, so the installed package needs no npm. An editable install copies nothing: its
server uses the checkout's viewer/ folder.
"""

import importlib.util
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _bundle():
    spec = importlib.util.spec_from_file_location("diffrig_viewer_bundle", ROOT / "viewer" / "scripts" / "bundle.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class BuildPyWithViewer(build_py):
    """build_py, plus the viewer copied into the built package (except for editable installs)."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        bundle = _bundle()
        try:
            files = bundle.copy(Path(self.build_lib) / "diffrig" / "viewer", ROOT / "viewer")
        except bundle.BundleError as exc:
            raise SystemExit(f"error: cannot package the viewer: {exc}") from None
        print(f"packaged the viewer: {len(files)} files in diffrig/viewer/")


setup(cmdclass={"build_py": BuildPyWithViewer})
