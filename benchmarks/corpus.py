"""The shared characters as one list, with the tuning / validation split by source.

Every constant, threshold or prior of the rigging core is tuned on the TUNING sources only and
reported on the VALIDATION sources (../shared/data/README.md: split by `source_repo`; all MakeHuman
shapes and compositions are one source). Benchmarks and tests read the split from here.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"

# Source of each character, from its manifest entry (older entries carry no `source_repo`).
_OLD_SOURCES = {"makehuman": "makehuman", "cesium": "cesium", "lowpoly": "opengameart",
                "open": "opengameart", "soma": "nvidia_soma", "scan": "stanford"}
_REPO_SOURCES = {"makehumancommunity": "makehuman", "Mesh2Motion": "mesh2motion",
                 "trebeljahr/quaternius-showcase": "quaternius", "godotengine": "godot",
                 "sketchpunklabs/kaykit_char": "kaykit", "KenneyNL": "kenney"}

TUNING_SOURCES = ("makehuman", "mesh2motion", "opengameart", "cesium")
VALIDATION_SOURCES = ("quaternius", "godot", "kaykit", "kenney", "nvidia_soma", "stanford")


@dataclass(frozen=True)
class Character:
    name: str
    category: str
    source: str
    path: Path
    rig: Path | None  # ground-truth rig (RigNet text): MakeHuman's rule rig or the artist's
    rule_rig: bool  # True for MakeHuman's rule rigs (landmarks), False for artists' rigs (CD-J2J)
    humanoid: bool  # False where the manifest expects a refusal (non-humanoids, armless walkers)
    expected: str

    @property
    def split(self) -> str:
        return "tuning" if self.source in TUNING_SOURCES else "validation"


def source_of(entry: dict) -> str:
    repo = entry.get("source_repo") or ""
    for key, source in _REPO_SOURCES.items():
        if key in repo:
            return source
    return _OLD_SOURCES.get(entry["category"], entry["category"])


def characters(data: Path = DATA) -> list[Character]:
    """Every mesh of the manifest, in its order."""
    manifest = json.loads((data / "manifest.json").read_text())
    out = []
    for e in manifest["meshes"]:
        rig = data / e["rig"] if e.get("rig") else None
        rule = e["category"] == "makehuman" or "cmu_mb" in str(e.get("rig") or "")
        out.append(Character(
            name=e["name"], category=e["category"], source=source_of(e), path=data / e["path"],
            rig=rig if rig is not None and rig.is_file() else None, rule_rig=rule,
            humanoid=not str(e["expected"]).startswith("refuse"), expected=str(e["expected"])))
    return out


def tuning(data: Path = DATA) -> list[Character]:
    return [c for c in characters(data) if c.split == "tuning"]


def validation(data: Path = DATA) -> list[Character]:
    return [c for c in characters(data) if c.split == "validation"]


def named(tuning_names, validation_names, need_rig: bool = False, data: Path = DATA):
    """(tuning characters, validation characters) of these names, each checked to be of its split;
    raises KeyError with the first name not in `data` (or, with need_rig, without its rig file)."""
    by_name = {c.name: c for c in characters(data)}
    for n in (*tuning_names, *validation_names):
        c = by_name.get(n)
        if c is None or not c.path.is_file() or (need_rig and c.rig is None):
            raise KeyError(n)
    out = []
    for names, split in ((tuning_names, "tuning"), (validation_names, "validation")):
        assert all(by_name[n].split == split for n in names), (split, names)
        out.append([by_name[n] for n in names])
    return tuple(out)


def named_or_none(tuning_names, validation_names, need_rig: bool = False, data: Path = DATA):
    """`named`, or None after a one-line message on stderr naming the character not in `data`."""
    try:
        return named(tuning_names, validation_names, need_rig, data)
    except KeyError as missing:
        print(f"{missing.args[0]}: not in ../shared/data", file=sys.stderr)
        return None
