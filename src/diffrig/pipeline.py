"""The one place that chains the stages: mesh → discretize → embed → refine, with timings.

`rig(path)` is the main entry point of the library (also `diffrig rig` on the command line).
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from .mesh import Mesh, MeshError, load_mesh
from .skeleton import LANDMARKS, Skeleton, humanoid

RIG_FORMAT = "diffrig-rig/1"
STAGES = ("load", "discretize", "embed", "refine")


class RigError(ValueError):
    """The mesh was read but cannot be rigged (not humanoid, no interior...). One line, names the file."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


@dataclass(frozen=True)
class Rig:
    """A rigged mesh.

    skeleton: the template with rest positions replaced by the embedded joints, in the INPUT mesh's
    coordinates; normalised: the same joints in the mesh's normalised frame; mesh: the welded mesh;
    timings_s: seconds per stage; diagnostics: what each stage found.
    """

    skeleton: Skeleton
    normalised: np.ndarray
    mesh: Mesh
    timings_s: dict
    diagnostics: dict = field(default_factory=dict)

    @property
    def positions(self) -> np.ndarray:
        return self.skeleton.positions

    def joint(self, name: str) -> np.ndarray:
        return self.skeleton.positions[self.skeleton.index(name)]

    def to_json(self) -> dict:
        sk = self.skeleton
        return {
            "format": RIG_FORMAT,
            "mesh": self.mesh.path,
            "joints": [{"name": n, "parent": (sk.names[p] if p >= 0 else None),
                        "position": [round(float(c), 7) for c in sk.positions[i]]}
                       for i, (n, p) in enumerate(zip(sk.names, sk.parents))],
            "timings_s": {k: round(v, 4) for k, v in self.timings_s.items()},
            "diagnostics": self.diagnostics,
        }


@contextmanager
def _timed(timings: dict, stage: str, progress=None):
    if progress is not None:
        progress(stage)
    t = time.perf_counter()
    yield
    timings[stage] = time.perf_counter() - t


def rig(mesh, template: Skeleton | None = None, *, fix_orientation: bool = False,
        refine: bool = True, resolution: int = 128, progress=None) -> Rig:
    """Embed a skeleton in a humanoid mesh.

    mesh: a path (OBJ/OFF/PLY/STL/glTF/GLB) or a `Mesh` from `load_mesh`; template: a `Skeleton`
    (default: `humanoid()`); fix_orientation: rotate a mesh that lies down or faces away into +Y up,
    facing +Z (otherwise such a mesh is refused); refine: run the JAX refinement after the A* search;
    progress: optional callable receiving each stage's name as it starts.
    Raises MeshError / RigError with one-line messages for user mistakes.
    """
    from . import discretize as disc_mod
    from . import embed as embed_mod

    template = humanoid() if template is None else template
    timings: dict = {}
    with _timed(timings, "load", progress):
        m = mesh if isinstance(mesh, Mesh) else load_mesh(mesh, fix_orientation=fix_orientation)
    where = m.path or "<mesh>"
    orient = m.report.orientation if m.report else None
    if orient is not None and not orient.ok and not fix_orientation:
        raise RigError(where, orient.message + "; rerun with --fix-orientation to rotate it")
    with _timed(timings, "discretize", progress):
        try:
            d = disc_mod.discretize(m.vertices, m.faces, resolution=resolution)
        except ValueError as exc:
            raise RigError(where, str(exc)) from None
    with _timed(timings, "embed", progress):
        try:
            e = embed_mod.embed(d, template, m.vertices)
        except ValueError as exc:
            raise RigError(where, str(exc)) from None
    positions = e.positions
    diag = {
        "mesh": m.report.as_dict() if m.report else {},
        "discretization": {"grid_spacing": d.grid.spacing, "medial_samples": int(len(d.medial)),
                           "spheres": int(len(d.centers)), "graph_edges": int(len(d.edges)),
                           "extremities": int(d.extremity.sum())},
        "embedding": {"penalty": e.penalty, "expanded_states": e.expanded,
                      "threshold": e.threshold},
    }
    if e.threshold > 1.0:
        diag["embedding"]["warning"] = ("no embedding under Pinocchio's penalty bound 1; the best one "
                                        f"under {e.threshold:g} was used")
    if refine:
        from . import refine as refine_mod

        with _timed(timings, "refine", progress):
            r = refine_mod.refine(d, template, positions, m.vertices, m.faces)
        positions = r.positions
        diag["refinement"] = {"energy_before": r.energy_before, "energy_after": r.energy_after,
                              "steps": r.steps, "converged": r.success}
    timings["total"] = sum(timings.values())
    sk = template.with_positions(m.to_input(positions))
    return Rig(skeleton=sk, normalised=positions, mesh=m, timings_s=timings, diagnostics=diag)


def write_rig_json(r: Rig, outdir) -> str:
    """Write OUTDIR/rig.json atomically (temporary name, then rename). Returns the path."""
    import json

    os.makedirs(outdir, exist_ok=True)
    path = os.path.join(outdir, "rig.json")
    tmp = path + f".tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(r.to_json(), fh, indent=1)
    os.replace(tmp, path)
    return path


__all__ = ["Rig", "RigError", "MeshError", "rig", "write_rig_json", "LANDMARKS", "STAGES"]
