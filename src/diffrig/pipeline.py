"""The one place that chains the stages: mesh → discretize → embed → refine → skin → export, with timings.

`rig(path)` is the main entry point of the library (also `diffrig rig` on the command line);
`skin_rig(path, skeleton)` skins a given skeleton (`diffrig skin`); `write_outputs` writes
OUTDIR/rig.json, weights.npz and character.glb.
"""

from __future__ import annotations

import functools
import json
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from . import discretize as disc_mod
from . import embed as embed_mod
from . import refine as refine_mod
from .humanoid_check import arm_score, toe_height
from .humanoid_check import doubts as humanoid_doubts
from .humanoid_check import refusal as humanoid_refusal
from .mesh import Mesh, MeshError, load_mesh
from .orientation import HEAD_DOUBT, orientation_rotation, settle_head, turned
from .skeleton import LANDMARKS, Skeleton, arms_raised, humanoid, read_rignet
from .tilt import level

RIG_FORMAT = "diffrig-rig/1"
STAGES = ("load", "discretize", "embed", "refine", "skin")
DEFAULT_SKIN = "auto"  # diffrig.skin.DEFAULT: the best measured on validation sources (bench_skin.py)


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
    timings_s: seconds per stage; diagnostics: what each stage found; weights: skin weights
    (`diffrig.skin.Weights`, welded-mesh vertex order) or None when not skinned.
    """

    skeleton: Skeleton
    normalised: np.ndarray
    mesh: Mesh
    timings_s: dict
    diagnostics: dict = field(default_factory=dict)
    weights: object = None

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
            "diagnostics": _jsonable(self.diagnostics),
        }


@contextmanager
def _timed(timings: dict, stage: str, progress=None):
    if progress is not None:
        progress(stage)
    t = time.perf_counter()
    yield
    timings[stage] = time.perf_counter() - t


def _one_blas_thread(fn):
    """Run fn with BLAS (numpy's and scipy's OpenBLAS) limited to one thread, restored afterwards:
    the stages' BLAS calls are small, and OpenBLAS's spinning workers would take the cores that
    libigl and XLA use."""

    @functools.wraps(fn)
    def limited(*args, **kwargs):
        import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS, so that the limit reaches it)
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1, user_api="blas"):
            return fn(*args, **kwargs)

    return limited


def embedded(mesh, template: Skeleton | None = None, *, fix_orientation: bool | None = None,
             resolution: int = 128, timings: dict | None = None, progress=None):
    """The stages before the refinement, as `rig` runs them: load and level the mesh, discretize,
    embed, settle the orientation, the second tries. Returns (mesh, discretization, embedding,
    the template embedded); `timings` (a dict) gets each stage's seconds; `progress` as `rig`'s.
    Raises MeshError / RigError with one-line messages."""
    template = humanoid() if template is None else template
    timings = {} if timings is None else timings
    with _timed(timings, "load", progress):
        m = mesh if isinstance(mesh, Mesh) else load_mesh(mesh, fix_orientation=fix_orientation)
        if fix_orientation is not False and m.report is not None:
            m = level(m)
    where = m.path or "<mesh>"
    with _timed(timings, "discretize", progress):
        try:
            d = disc_mod.discretize(m.vertices, m.faces, resolution=resolution)
        except ValueError as exc:
            raise RigError(where, str(exc)) from None
    with _timed(timings, "embed", progress):
        try:
            e = embed_mod.embed(d, template, m.vertices)
            if fix_orientation is not False:
                m, d, e = _settle_orientation(m, d, e, template, resolution)
            d, e, posed = _second_tries(m, d, e, template)
        except ValueError as exc:
            raise RigError(where, str(exc)) from None
    return m, d, e, posed


@_one_blas_thread
def rig(mesh, template: Skeleton | None = None, *, fix_orientation: bool | None = None,
        refine: bool = True, resolution: int = 128, skin: str | None = DEFAULT_SKIN,
        skin_prior="auto", progress=None, solver=None) -> Rig:
    """Embed a skeleton in a humanoid mesh and skin it.

    mesh: a path (OBJ/OFF/PLY/STL/glTF/GLB) or a `Mesh` from `load_mesh`; template: a `Skeleton`
    (default: `humanoid()`); fix_orientation: None (default) rotates a mesh that lies down, faces
    away or leans to one side (`tilt.level`) into +Y up, facing +Z where the tests are sure; True
    also where they are not; False never rotates; refine: run the JAX refinement after the A* search;
    skin: 'auto', 'learned', 'heat', 'fitted', 'nearest' or None (no weights; `skin.skin`'s
    methods); skin_prior: for 'learned' and 'fitted', the artist's conventions to start from
    (`skin.skin`'s `prior`: 'auto', None, a name, a path or a SkinPrior);
    progress: optional callable receiving each stage's name as it starts;
    solver: where the refinement's solve runs (`refine.refine`'s `solver`; the CLI passes a
    `prewarm.SolverProcess`); default: in this process.
    Raises MeshError / RigError with one-line messages for user mistakes.
    """
    template = humanoid() if template is None else template
    timings: dict = {}
    m, d, e, posed = embedded(mesh, template, fix_orientation=fix_orientation, resolution=resolution,
                              timings=timings, progress=progress)
    orient = m.report.orientation if m.report else None
    why = humanoid_refusal(m.vertices, d.inside, template.names, e.positions,
                           embedded=bool(e.spheres), spacing=d.spacing,
                           orientation_doubt=bool(orient is not None and orient.doubts))
    if why:
        raise RigError(m.path or "<mesh>", why)
    positions = e.positions
    diag = {
        "mesh": m.report.as_dict() if m.report else {},
        "discretization": {"grid_spacing": d.spacing, "medial_samples": int(len(d.medial)),
                           "spheres": int(len(d.centers)), "graph_edges": int(len(d.edges)),
                           "extremities": int(d.extremity.sum()), "bridge_gap": d.bridge_gap},
        "embedding": {"penalty": e.penalty, "expanded_states": e.expanded,
                      "threshold": e.threshold},
    }
    if e.threshold > 1.0:
        diag["embedding"]["warning"] = ("no embedding under Pinocchio's penalty bound 1; the best one "
                                        f"under {e.threshold:g} was used")
    diag["doubts"] = [*(orient.doubts if orient is not None else ()), *e.doubts,
                      *humanoid_doubts(m.vertices, template.names, e.positions)]
    ops = None  # bone heat's skeleton-free part, made while the refinement solves
    if refine:
        with _timed(timings, "refine", progress):
            job = refine_mod.start(d, posed, positions, m.vertices, m.faces, solver=solver)
            if skin not in (None, "nearest"):  # the solve waits without the GIL meanwhile; this
                from .skin.heat import heat_operators  # time counts here, not in "skin"

                ops = heat_operators(m.vertices, m.faces)
            r = job.result()
            positions = refine_mod.calibrate(r.positions, posed, m.vertices, m.faces,
                                             d.grid.depth_at)
        diag["refinement"] = {"energy_before": r.energy_before, "energy_after": r.energy_after,
                              "steps": r.steps, "converged": r.success}
    sk = template.with_positions(m.to_input(positions))
    weights = _skin(m, sk, positions, skin, timings, diag, progress, disc=d, prior=skin_prior,
                    operators=ops)
    timings["total"] = sum(timings.values())
    return Rig(skeleton=sk, normalised=positions, mesh=m, timings_s=timings, diagnostics=diag,
               weights=weights)


APART_GAP = 0.05  # normalised units: how far apart the pieces of a limb may be, where the limbs
# were not found with discretize.BRIDGE_GAP (tuning: forearms split off by up to this are found)
FLOOR_TOE = 0.05  # feet found: a toe tip this close to the floor (fraction of the height; tuning ≤ 0.01)


def _quality(names, e, vertices) -> tuple:
    """How well an embedding stands for a humanoid, for comparison: (embedded, no doubt, hands and
    feet found, the arms' score)."""
    arms = arm_score(names, e.positions, float(np.ptp(vertices[:, 1])))
    toes = toe_height(names, e.positions, vertices)
    found = (arms is None or arms >= 1) and (toes is None or toes <= FLOOR_TOE)
    return (bool(e.spheres), not e.doubts, found, arms or 0.0)


def _second_tries(m: Mesh, d, e, template: Skeleton):
    """Where the embedding found no arms or legs, two more tries, each kept if its embedding is
    better (`_quality`): limbs built of pieces that stand apart (a robot's segments) joined to the
    body up to APART_GAP; then the template with its arms level (`skeleton.arms_raised`), for arms
    held out that the A-pose template passes over. Returns (discretization, embedding, the
    template embedded)."""
    best = (d, e, template, _quality(template.names, e, m.vertices))
    if best[3][:3] == (True, True, True):
        return d, e, template
    d2 = disc_mod.rebridged(d, APART_GAP)
    if d2 is not None:
        e2 = embed_mod.embed(d2, template, m.vertices)
        q = _quality(template.names, e2, m.vertices)
        best = (d2, e2, template, q) if q > best[3] else best
    posed = arms_raised(template)
    if posed is not None and not best[3][2]:
        e3 = embed_mod.embed(best[0], posed, m.vertices)
        q = _quality(template.names, e3, m.vertices)
        best = (best[0], e3, posed, q) if q > best[3] else best
    return best[:3]


def _settle_orientation(m: Mesh, d, e, template: Skeleton, resolution: int):
    """Where the orientation test left the head end in question, let the embedding settle it
    (`embed.upside_down`): a mesh standing on its head is turned over; one lying down that the
    test kept in the file's frame is tried in the frame it guessed. Returns (mesh, its
    discretization, its embedding), unchanged where the embedding cannot tell either."""
    o = m.report.orientation if m.report else None
    if o is None:
        return m, d, e
    if not m.reoriented and not o.ok and o.up[0] != 1:  # lying, kept: try the frame guessed
        guess = turned(m, orientation_rotation(o), f"{o.message.split(' (')[0]}, settled by "
                                                   "the embedding")
        d2 = disc_mod.discretize(guess.vertices, guess.faces, resolution=resolution)
        e2 = embed_mod.embed(d2, template, guess.vertices)
        flip, turn = embed_mod.upside_down(d2, template, guess.vertices, e2)
        if flip is None:
            return m, d, e
        m, d, e = guess, d2, e2
    elif o.head_in_question(m.reoriented):
        flip, turn = embed_mod.upside_down(d, template, m.vertices, e)
        if flip is None or (flip is False and HEAD_DOUBT not in o.doubts):
            return m, d, e
    else:
        return m, d, e
    m = settle_head(m, turn)
    if flip:
        d = disc_mod.discretize(m.vertices, m.faces, resolution=resolution)
        e = embed_mod.embed(d, template, m.vertices)
    return m, d, e


def _skin(m: Mesh, sk: Skeleton, positions, method, timings, diag, progress, disc=None, prior="auto",
          operators=None):
    if method is None:
        return None
    from . import skin as skin_mod  # scipy's solvers: loaded where a rig is skinned

    with _timed(timings, "skin", progress):  # (reading disc.grid may wait for its far field)
        w = skin_mod.skin(m, sk, method, positions=positions, grid=None if disc is None else disc.grid,
                          prior=prior, operators=operators)
    diag["skin"] = w.diagnostics
    return w


@_one_blas_thread
def skin_rig(mesh, skeleton: Skeleton, *, method: str = DEFAULT_SKIN, fix_orientation: bool | None = None,
             prior="auto", progress=None) -> Rig:
    """Skin a GIVEN skeleton (positions in the mesh file's coordinates) without embedding one.

    mesh: a path or a `Mesh`; skeleton: e.g. from `load_skeleton` (a RigNet rig, a diffrig rig.json);
    prior: for methods 'learned' and 'fitted', as `skin.skin`'s.
    """
    timings: dict = {}
    with _timed(timings, "load", progress):
        m = mesh if isinstance(mesh, Mesh) else load_mesh(mesh, fix_orientation=fix_orientation)
    diag = {"mesh": m.report.as_dict() if m.report else {}}
    positions = m.from_input(skeleton.positions)
    weights = _skin(m, skeleton, positions, method, timings, diag, progress, prior=prior)
    timings["total"] = sum(timings.values())
    return Rig(skeleton=skeleton, normalised=positions, mesh=m, timings_s=timings, diagnostics=diag,
               weights=weights)


def load_skeleton(path) -> Skeleton:
    """A skeleton from a RigNet rig (`*_rig.txt`: joints, root, hier lines), a diffrig rig.json, or a
    template JSON (`Skeleton.to_dict` format). Raises ValueError with a one-line message."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    with open(path, "rb") as fh:
        head = fh.read(4096).lstrip()
    if head[:1] == b"{":
        try:
            with open(path) as fh:
                d = json.load(fh)
            return Skeleton.from_dict(d)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: not valid JSON ({exc.__class__.__name__})") from None
        except KeyError as exc:
            raise ValueError(f"{path}: skeleton JSON is missing key {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: bad skeleton ({str(exc).splitlines()[0]})") from None
    try:
        return read_rignet(path)[0]
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text rig file") from None
    except ValueError as exc:
        msg = str(exc).splitlines()[0]
        raise ValueError(msg if msg.startswith(path) else f"{path}: {msg}") from None


def _atomic(path: str, write) -> str:
    """Call write(tmp) for a temporary name beside `path`, then rename it over `path`."""
    tmp = os.path.join(os.path.dirname(path), f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def write_rig_json(r: Rig, outdir) -> str:
    """Write OUTDIR/rig.json atomically (temporary name, then rename). Returns the path."""
    os.makedirs(outdir, exist_ok=True)

    def write(tmp):
        with open(tmp, "w") as fh:
            json.dump(r.to_json(), fh, indent=1)

    return _atomic(os.path.join(outdir, "rig.json"), write)


def write_weights(r: Rig, outdir) -> str:
    """OUTDIR/weights.npz: sparse skin weights in the INPUT file's vertex order.

    Arrays: vertex (int32), joint (int32, into joint_names), weight (float32; ≤ 4 per vertex, each
    vertex summing to 1: the same influences as character.glb), joint_names, method."""
    w = r.weights
    idx, val = w.top(4, w.for_input(r.mesh))
    keep = val > 0
    rows = np.nonzero(keep)[0].astype(np.int32)

    def write(tmp):
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, vertex=rows, joint=idx[keep].astype(np.int32),
                                weight=val[keep].astype(np.float32), joint_names=np.array(w.names),
                                method=np.array(w.method))

    os.makedirs(outdir, exist_ok=True)
    return _atomic(os.path.join(outdir, "weights.npz"), write)


def write_glb(r: Rig, outdir, animations=()) -> str:
    """OUTDIR/character.glb: the welded mesh in bind pose (input coordinates), the skeleton as a
    node hierarchy, ≤ 4 influences per vertex, and the given `diffrig.export.Animation` clips."""
    from .export import write_glb as _write  # pygltflib: loaded where a glb is written

    w = r.weights
    idx, val = w.top(4)
    sk = r.skeleton
    extras = {"timings_s": {k: round(v, 4) for k, v in r.timings_s.items()},
              "diagnostics": r.diagnostics, "skin_method": w.method, "mesh": r.mesh.path}
    if r.mesh.reoriented:  # rigged with fix_orientation: animate needs the rotation
        extras["upright_rotation"] = np.asarray(r.mesh.rotation).tolist()
    os.makedirs(outdir, exist_ok=True)
    path = os.path.join(outdir, "character.glb")
    return _write(path, r.mesh.to_input(r.mesh.vertices), r.mesh.faces, sk.names, sk.parents,
                  sk.positions, idx, val, animations=animations, extras=_jsonable(extras))


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def animate(outdir, clips, *, user_map=None, in_place: bool = False, frames=None, fps=None,
            bvh_out=None, method: str = "full", units="auto", up: str = "auto", progress=None) -> list[dict]:
    """Retarget BVH clips onto the character in OUTDIR/character.glb and add one glTF animation per
    clip to it (atomically; a clip of the same name is replaced).

    clips: BVH paths; user_map: {template joint: clip joint} or a JSON file of it; in_place: lock
    the hips' horizontal position; frames: (start, stop) frame range of each clip; fps: resample to
    this rate; bvh_out: a folder to also write each retargeted clip as BVH on the character's
    skeleton (`<clip>.bvh`, in the character's units); method: 'full', 'rotation' or 'naive';
    units / up: the clips' units ('m', 'cm', 'in', ... or metres per unit) and up axis ('y', 'z', ...),
    detected by default.
    Raises ValueError (BVHError, a bad map, no character) with one-line messages. Returns, per
    clip, what was done (frames, fps, mapping, timings)."""
    # the motion stage's modules, loaded where clips are retargeted (not by `rig`)
    from .export import add_animations, read_glb
    from .motion import read_bvh, resample, select_frames, write_bvh
    from .motion.retarget import Target, retarget

    glb = os.path.join(outdir, "character.glb")
    if not os.path.isfile(glb):
        raise ValueError(f"{glb}: no such file (run `diffrig rig` or `diffrig skin` into {outdir} first)")
    try:
        target = Target.from_glb(read_glb(glb))
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"{glb}: not a diffrig character ({str(exc).splitlines()[0][:120]})") from None
    anims, report, names = [], [], set()
    for path in clips:
        if progress is not None:
            progress(f"retarget {os.path.basename(path)}")
        t0 = time.perf_counter()
        motion = read_bvh(path, up=up, units=units)
        if frames is not None:
            start, stop = frames
            if not (0 <= start < motion.n_frames) or (stop is not None and stop <= start):
                raise ValueError(f"{path}: frame range {start}:{stop} is outside its {motion.n_frames} frames")
            motion = select_frames(motion, start, stop)
        if fps is not None:
            motion = resample(motion, fps)
        name = os.path.splitext(os.path.basename(path))[0]
        while name in names:
            name += "_"
        names.add(name)
        res = retarget(target, motion, name=name, user_map=user_map, in_place=in_place, method=method)
        anims.append(res.to_animation(target.upright))
        if bvh_out is not None:
            os.makedirs(bvh_out, exist_ok=True)
            write_bvh(os.path.join(bvh_out, name + ".bvh"), res.to_motion(target))
        report.append({"clip": path, "animation": name, "frames": motion.n_frames, "fps": motion.fps,
                       "seconds": round(time.perf_counter() - t0, 3),
                       **{k: v for k, v in res.info.items() if k != "ignored"}})
    add_animations(glb, anims)
    return report


def write_outputs(r: Rig, outdir, animations=()) -> dict:
    """rig.json, and with weights also weights.npz and character.glb, all atomic. Returns the paths."""
    out = {"rig": write_rig_json(r, outdir)}
    if r.weights is not None:
        out["weights"] = write_weights(r, outdir)
        out["glb"] = write_glb(r, outdir, animations)
    return out


__all__ = ["Rig", "RigError", "MeshError", "rig", "skin_rig", "load_skeleton", "write_outputs", "animate",
           "write_rig_json", "write_weights", "write_glb", "LANDMARKS", "STAGES", "DEFAULT_SKIN"]
