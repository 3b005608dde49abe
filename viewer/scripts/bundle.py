"""The files a packaged viewer needs: the page, its scripts and styles, and the npm modules they import.

    python viewer/scripts/bundle.py            # list them (paths relative to viewer/)
    python viewer/scripts/bundle.py TARGET     # copy them into TARGET (what the wheel build does)

The npm modules are found by following the static imports of ``src/*.js`` through the page's import
map (``three``, ``three/addons/...``, ``lil-gui``) and on through the modules' own relative imports, so
the package carries exactly the three.js and lil-gui files the page loads, plus the licenses of the npm
packages they come from. Standard library only: ``setup.py`` loads this file while building a wheel.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path, PurePosixPath

VIEWER = Path(__file__).resolve().parents[1]

# Static imports and re-exports (`import x from '...'`, `export {a} from '...'`, `import '...'`) and
# dynamic imports with a literal specifier, at the start of a line (so not in comments).
_STATIC = re.compile(r"""^[ \t]*(?:import|export)\b[^;'"`]*?\bfrom[ \t]*['"]([^'"]+)['"]""", re.M)
_BARE = re.compile(r"""^[ \t]*import[ \t]*['"]([^'"]+)['"]""", re.M)
_DYNAMIC = re.compile(r"""\bimport\(\s*['"]([^'"]+)['"]\s*\)""")
_IMPORT_MAP = re.compile(r"""<script\s+type=["']importmap["']\s*>(.*?)</script>""", re.S)
_PAGE_REFS = re.compile(r"""<(?:script|link)\b[^>]*?\b(?:src|href)=["'](\./[^"']+)["']""")


class BundleError(RuntimeError):
    """The viewer cannot be packaged (a file it needs is missing); one-line message."""


def import_map(viewer: Path) -> dict[str, str]:
    """The ``imports`` of index.html's import map: specifier (or prefix ending in /) → ./path."""
    m = _IMPORT_MAP.search((viewer / "index.html").read_text())
    return json.loads(m.group(1))["imports"] if m else {}


def _resolve(specifier: str, importer: PurePosixPath, imports: dict[str, str]) -> PurePosixPath:
    """A module specifier as a path relative to the viewer folder (bare ones through the import map)."""
    if not specifier.startswith(("./", "../")):
        if specifier in imports:
            specifier = imports[specifier]
        else:
            prefixes = [k for k in imports if k.endswith("/") and specifier.startswith(k)]
            if not prefixes:
                raise BundleError(f"{importer}: cannot resolve import '{specifier}' (not in index.html's import map)")
            longest = max(prefixes, key=len)
            specifier = imports[longest] + specifier[len(longest):]
        importer = PurePosixPath("index.html")
    parts: list[str] = []
    for part in (importer.parent / specifier).parts:
        if part == "..":
            if not parts:
                raise BundleError(f"{importer}: import '{specifier}' leaves the viewer folder")
            parts.pop()
        elif part != ".":
            parts.append(part)
    return PurePosixPath(*parts)


def needed_files(viewer: Path = VIEWER) -> list[str]:
    """Every file the packaged viewer must hold, relative to ``viewer`` (sorted, POSIX separators)."""
    viewer = Path(viewer)
    if not (viewer / "index.html").is_file():
        raise BundleError(f"viewer not found: {viewer / 'index.html'} is missing")
    imports = import_map(viewer)
    found: set[PurePosixPath] = {PurePosixPath("index.html")}
    page = (viewer / "index.html").read_text()
    todo = [PurePosixPath(ref[2:]) for ref in _PAGE_REFS.findall(page)]
    todo += [PurePosixPath("src") / p.name for p in sorted((viewer / "src").iterdir())
             if p.suffix in (".js", ".css") and p.is_file()]
    while todo:
        rel = todo.pop()
        if rel in found:
            continue
        path = viewer / rel
        if not path.is_file():
            hint = " (run `npm ci --prefix viewer` or `make setup` first)" if rel.parts[0] == "node_modules" else ""
            raise BundleError(f"viewer file missing: {path}{hint}")
        found.add(rel)
        if rel.suffix in (".js", ".mjs"):
            text = path.read_text(encoding="utf-8")
            for spec in _STATIC.findall(text) + _BARE.findall(text) + _DYNAMIC.findall(text):
                todo.append(_resolve(spec, rel, imports))
    # The license of every npm package that files were taken from.
    for package in sorted({rel.parts[1] for rel in found if rel.parts[0] == "node_modules"}):
        licenses = sorted((viewer / "node_modules" / package).glob("LICENSE*"))
        if not licenses:
            raise BundleError(f"npm package {package} has no LICENSE file in {viewer / 'node_modules' / package}")
        found.update(PurePosixPath("node_modules", package, p.name) for p in licenses)
    return sorted(str(p) for p in found)


def copy(target: Path, viewer: Path = VIEWER) -> list[str]:
    """Replace ``target`` with a copy of the needed files (same relative paths); returns their list."""
    files = needed_files(viewer)
    target = Path(target)
    if target.exists():
        shutil.rmtree(target)
    for rel in files:
        dest = target / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(Path(viewer) / rel, dest)
    return files


def main(argv: list[str]) -> int:
    try:
        if argv:
            files = copy(Path(argv[0]))
            print(f"copied {len(files)} viewer files into {argv[0]}")
        else:
            print("\n".join(needed_files()))
    except BundleError as exc:
        print(f"bundle: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
