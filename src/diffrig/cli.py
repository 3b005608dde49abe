"""Command line: `diffrig rig MESH -o OUTDIR`, `diffrig skin MESH --skeleton RIG -o OUTDIR`.

This is where the command line's start is arranged: each command imports the library (numpy, scipy,
trimesh, JAX...) only once it runs, so `--help` and bad input answer fast, and `diffrig rig` starts
its solver process (`prewarm`, standard library only) before it imports numpy. User mistakes get one
line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys

from .jax_cache import set_environment

EXIT_USER_ERROR = 2


def _enable_compilation_cache() -> None:
    """Persistent JAX compilation cache, so a second CLI run does not recompile the solvers."""
    cache = set_environment()
    # and ahead-of-time copies of the refinement's solve (see refine_aot.AOT_ENV): no tracing at start
    os.environ.setdefault("DIFFRIG_AOT_CACHE", cache.rstrip(os.sep) + "-aot")


def _fix_orientation_argument(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--fix-orientation", dest="fix_orientation", action="store_const", const=True,
                   default=None, help="rotate a mesh that seems to lie down or face away to +Y up, "
                                      "facing +Z even when the orientation test is unsure (by "
                                      "default only a sure finding is applied)")
    g.add_argument("--keep-orientation", dest="fix_orientation", action="store_const", const=False,
                   help="use the file's own frame as +Y up, facing +Z, whatever the test finds")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffrig", description="Differentiable automatic rigging of humanoid meshes.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("rig", help="embed a skeleton in a humanoid mesh, skin it, write rig.json, weights.npz, character.glb",
                       description="Embed the humanoid skeleton in MESH (OBJ, OFF, PLY, STL, glTF, GLB; "
                                   "+Y up, facing +Z), compute skin weights, and write OUTDIR/rig.json, "
                                   "OUTDIR/weights.npz and OUTDIR/character.glb in the mesh's coordinates.")
    r.add_argument("mesh", metavar="MESH")
    r.add_argument("-o", "--out", metavar="OUTDIR", required=True, help="output folder")
    r.add_argument("--template", metavar="JSON", help="custom skeleton template (Skeleton.to_dict format, "
                                                        "or a rig.json / RigNet rig)")
    _fix_orientation_argument(r)
    r.add_argument("--no-refine", action="store_true", help="skip the continuous (JAX) refinement")
    _skin_arguments(r)
    s = sub.add_parser("skin", help="skin a given skeleton (no embedding) and write the same outputs as rig",
                       description="Compute skin weights of the skeleton RIG (a RigNet *_rig.txt, a diffrig "
                                   "rig.json or a template JSON, in MESH's coordinates) and write "
                                   "OUTDIR/rig.json, weights.npz and character.glb.")
    s.add_argument("mesh", metavar="MESH")
    s.add_argument("--skeleton", metavar="RIG", required=True, help="the skeleton to skin")
    s.add_argument("-o", "--out", metavar="OUTDIR", required=True, help="output folder")
    _fix_orientation_argument(s)
    _skin_arguments(s)
    a = sub.add_parser("animate", help="retarget BVH clips onto OUTDIR/character.glb (one animation each)",
                       description="Retarget each BVH clip (any naming convention, units and up axis) onto "
                                   "the character in OUTDIR/character.glb, with its proportions and planted "
                                   "feet, and add one glTF animation per clip to that file.")
    a.add_argument("outdir", metavar="OUTDIR")
    a.add_argument("clips", metavar="CLIP.bvh", nargs="+")
    a.add_argument("--map", metavar="MAP.json", help="joint map {template joint: clip joint} overriding the built-in one")
    a.add_argument("--in-place", action="store_true", help="lock the hips' horizontal position (in-place playback)")
    a.add_argument("--frames", metavar="START:STOP", help="frame range of each clip (STOP exclusive, may be empty)")
    a.add_argument("--fps", type=float, help="resample each clip to this frame rate")
    a.add_argument("--units", default="auto",
                   help="the clips' units: m, dm, cm, mm, in, ft, cmu (CMU's 1/0.45 in) or metres per unit "
                        "(default: detected from the actor's height)")
    a.add_argument("--up", default="auto", choices=("auto", "y", "z", "x", "-y", "-z", "-x"),
                   help="the clips' up axis (default: detected)")
    a.add_argument("--method", choices=("full", "rotation", "naive"), default="full",
                   help="full (rest alignment + IK, default), rotation (rest-aligned copy) or naive (copy by name)")
    a.add_argument("--bvh-out", metavar="DIR", nargs="?", const="", default=None,
                   help="also write each retargeted clip as BVH on the character's skeleton (default DIR: OUTDIR)")
    a.add_argument("--json", action="store_true", help="print a machine-readable summary on stdout")
    v = sub.add_parser("view", help="show a .glb in the local three.js viewer",
                       description="Serve the viewer with FILE.glb (on 127.0.0.1 by default) and open it in a browser.")
    v.add_argument("glb", metavar="FILE.glb")
    v.add_argument("--port", type=int, default=0, help="port to listen on (default: a free one)")
    v.add_argument("--host", default="127.0.0.1", help="address to bind (default: 127.0.0.1)")
    v.add_argument("--no-browser", action="store_true", help="only print the URL, do not open a browser")
    sv = sub.add_parser("serve", help="the local app: upload meshes to rig, BVH clips to animate them, in the viewer",
                        description="Serve the viewer as a local app (on 127.0.0.1 by default): upload a mesh "
                                    "to rig and skin it, upload BVH clips to retarget them onto the rigged "
                                    "models; outputs go to WORKDIR/models/<id>/.")
    sv.add_argument("--port", type=int, default=0, help="port to listen on (default: a free one)")
    sv.add_argument("--host", default="127.0.0.1",
                    help="address to bind (default: 127.0.0.1, this machine only; others print a warning)")
    sv.add_argument("--workdir", metavar="DIR", help="folder for uploads and rigged models (default: a new temp folder)")
    sv.add_argument("--max-upload-mb", type=float, default=50, metavar="MB", help="largest accepted upload (default 50)")
    sv.add_argument("--no-browser", action="store_true", help="only print the URL, do not open a browser")
    b = sub.add_parser("batch", help="rig many meshes on Dask (local cluster or a scheduler), resumable",
                       description="Rig every mesh of INPUT (a folder, searched recursively for .obj .off "
                                   ".ply .stl .glb .gltf, or a text file listing one path a line) as one "
                                   "Dask task each; write OUTDIR/<name>/, OUTDIR/manifest.jsonl and "
                                   "OUTDIR/report.html. A rerun skips meshes already done. Exit status 1 "
                                   "if any mesh failed.")
    b.add_argument("input", metavar="INPUT")
    b.add_argument("-o", "--out", metavar="OUTDIR", required=True, help="output folder")
    b.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: one per core)")
    b.add_argument("--scheduler", metavar="ADDRESS", help="use a running Dask scheduler, e.g. tcp://host:8786")
    b.add_argument("--method", choices=("nearest", "heat", "learned", "fitted", "auto"), default="auto",
                   help="skin weights, as for rig (default: auto)")
    _fix_orientation_argument(b)
    b.add_argument("--force", action="store_true", help="redo meshes that are already done")
    b.add_argument("--timeout", type=float, metavar="SECONDS",
                   help="stop a mesh after this long (default 600; 0: no limit)")
    b.add_argument("--memory-limit", metavar="SIZE", help="memory per worker, e.g. 2GB (default: shared equally)")
    b.add_argument("--clip", metavar="CLIP.bvh", action="append", nargs="+",
                   help="BVH clip(s) retargeted onto every mesh (one animation each in character.glb)")
    return p


def _skin_arguments(p) -> None:
    p.add_argument("--method", choices=("nearest", "heat", "learned", "fitted"), default=None,
                   help="skin weights: nearest (rigid, the seed app's), heat (bone heat), learned (heat with "
                        "skin conventions learned across artists by joint role, or a shipped prior's) or fitted "
                        "(learned, refined over sampled poses); default: 'auto', diffrig.skin.DEFAULT, the best "
                        "measured on artists the conventions never saw")
    p.add_argument("--prior", metavar="NAME|PATH", default="auto",
                   help="learned and fitted only: the skin-weight conventions to start from, learned from an example rig "
                        "(a prior JSON, a shipped prior's name, 'none', or 'auto': a shipped prior that names "
                        "every joint, e.g. mh_base for MakeHuman's CMU rig; the default)")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary on stdout")


def _fail(message: str) -> int:
    print(f"diffrig: error: {message}", file=sys.stderr)
    return EXIT_USER_ERROR


@contextlib.contextmanager
def _progress():
    """Yields a callable taking each stage's name: a rich status line on a terminal, None otherwise."""
    if not sys.stderr.isatty():
        yield None
        return
    from rich.console import Console

    status = Console(stderr=True).status("starting")
    status.start()
    try:
        yield lambda stage: status.update(f"diffrig: {stage}…")
    finally:
        status.stop()


def _check_paths(args) -> str | None:
    if not os.path.exists(args.mesh):
        return f"{args.mesh}: no such file"
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        return f"{args.out}: output exists and is not a folder"
    return None


def _report(result, paths: dict, as_json: bool) -> None:
    if as_json:
        summary = {**paths, "joints": len(result.skeleton), "timings_s": result.to_json()["timings_s"],
                   "skin": result.weights.method if result.weights is not None else None,
                   "repairs": list(result.mesh.report.repairs) if result.mesh.report else []}
        print(json.dumps(summary))
    else:
        print(f"wrote {', '.join(paths.values())} ({len(result.skeleton)} joints, "
              f"{result.timings_s['total']:.2f} s)")


def cmd_rig(args) -> int:
    problem = _check_paths(args)
    if problem:
        return _fail(problem)
    _enable_compilation_cache()
    # a child process imports JAX and loads the compiled refinement while this one reads the mesh
    # and embeds (see prewarm); while the child solves, this one imports what skinning and export need
    solver = None
    if not args.no_refine:
        from .prewarm import solver_process  # subprocess, pickle: not for every command

        solver = solver_process(meanwhile=("diffrig.skin", "diffrig.export"))
    with solver or contextlib.nullcontext():
        return _rig_with(args, solver)


def _rig_with(args, solver) -> int:
    from .mesh import MeshError
    from .pipeline import RigError, load_skeleton, rig
    from .skeleton import humanoid

    try:
        template = load_skeleton(args.template) if args.template else humanoid()
    except ValueError as exc:
        return _fail(str(exc))
    prior, problem = _prior_argument(args, template.names)
    if problem:
        return _fail(problem)
    if solver is not None:
        solver.prepare(template)
    try:
        with _progress() as update:
            result = rig(args.mesh, template, fix_orientation=args.fix_orientation, refine=not args.no_refine,
                         skin=args.method, skin_prior=prior, progress=update, solver=solver)
    except (MeshError, RigError) as exc:
        return _fail(str(exc))
    if solver is not None:
        solver.close()  # before writing: the child's memory is not needed any more
    return _write(result, args)


def _prior_argument(args, names):
    """(the --prior to pass on, a one-line problem or None), checked before any work is done; also
    settles the default --method: 'auto' (`diffrig.skin.DEFAULT`), fitted with a prior file, heat
    with --prior none."""
    if args.method is None:
        args.method = {"auto": "auto", "none": "heat"}.get(args.prior, "fitted")
    if args.prior in ("auto", "none"):
        return (None if args.prior == "none" else "auto"), None
    if args.method not in ("learned", "fitted"):
        return None, f"--prior {args.prior}: a prior only applies to --method learned or fitted"
    from .skin.prior import load_prior, resolve

    try:
        return resolve(load_prior(args.prior), names)[0], None
    except ValueError as exc:
        msg = str(exc)
        return None, msg if msg.startswith(args.prior) else f"{args.prior}: {msg}"


def cmd_skin(args) -> int:
    problem = _check_paths(args)
    if problem:
        return _fail(problem)
    if not os.path.isfile(args.skeleton):
        return _fail(f"{args.skeleton}: no such file")
    _enable_compilation_cache()
    from .mesh import MeshError
    from .pipeline import load_skeleton, skin_rig

    try:
        skeleton = load_skeleton(args.skeleton)
    except ValueError as exc:
        return _fail(str(exc))
    prior, problem = _prior_argument(args, skeleton.names)
    if problem:
        return _fail(problem)
    try:
        with _progress() as update:
            result = skin_rig(args.mesh, skeleton, method=args.method, fix_orientation=args.fix_orientation,
                              prior=prior, progress=update)
    except MeshError as exc:
        return _fail(str(exc))
    return _write(result, args)


def _write(result, args) -> int:
    """Write the outputs (atomically) and report them; what cannot be written is a one-line error."""
    from .pipeline import write_outputs

    try:
        written = write_outputs(result, args.out)
    except OSError as exc:
        return _fail(f"{args.out}: cannot write the outputs ({exc.strerror or exc})")
    except ValueError as exc:
        return _fail(f"{args.out}: cannot write the outputs ({exc})")
    _report(result, written, args.json)
    return 0


def _run_server(args, start) -> int:
    """Call start() (which serves until Ctrl-C); its user mistakes become one-line errors."""
    from .server import ViewerError

    try:
        start()
    except ViewerError as exc:
        return _fail(str(exc))
    except OSError as exc:
        return _fail(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}")
    return 0


def cmd_view(args) -> int:
    from .server import view

    return _run_server(args, lambda: view(args.glb, port=args.port, host=args.host,
                                          open_browser=not args.no_browser))


def cmd_serve(args) -> int:
    if not 0 <= args.port <= 65535:
        return _fail(f"--port {args.port}: must be 0-65535")
    _enable_compilation_cache()
    from .server import serve

    return _run_server(args, lambda: serve(args.workdir, port=args.port, host=args.host,
                                           max_upload_mb=args.max_upload_mb,
                                           open_browser=not args.no_browser))


def cmd_batch(args) -> int:
    from .batch import BatchError, run_cli

    try:
        return run_cli(args)
    except BatchError as exc:
        return _fail(str(exc))


def _frame_range(text: str):
    start, sep, stop = text.partition(":")
    try:
        a = int(start) if start else 0
        b = int(stop) if stop else None
    except ValueError:
        return None
    return (a, b) if sep and a >= 0 else None


def _units(text: str):
    """A unit name as it is, or a number of metres per unit as a float."""
    try:
        return float(text)
    except ValueError:
        return text


def cmd_animate(args) -> int:
    glb = os.path.join(args.outdir, "character.glb")
    if not os.path.isfile(glb):
        return _fail(f"{glb}: no such file (run `diffrig rig MESH -o {args.outdir}` first)")
    for clip in args.clips:
        if not os.path.isfile(clip):
            return _fail(f"{clip}: no such file")
    if args.map and not os.path.isfile(args.map):
        return _fail(f"{args.map}: no such file")
    frames = None
    if args.frames is not None:
        frames = _frame_range(args.frames)
        if frames is None:
            return _fail(f"--frames {args.frames}: expected START:STOP (e.g. 0:240)")
    if args.fps is not None and not args.fps > 0:
        return _fail(f"--fps {args.fps:g}: must be positive")
    _enable_compilation_cache()
    from .pipeline import animate

    try:
        with _progress() as update:
            report = animate(args.outdir, args.clips, user_map=args.map, in_place=args.in_place,
                             frames=frames, fps=args.fps, method=args.method, progress=update,
                             units=_units(args.units), up=args.up,
                             bvh_out=(args.outdir if args.bvh_out == "" else args.bvh_out))
    except ValueError as exc:
        return _fail(str(exc).splitlines()[0])
    if args.json:
        print(json.dumps({"glb": glb, "clips": report}, default=str))
    else:
        for r in report:
            missing = f"; not in the clip: {', '.join(r['missing'])}" if r["missing"] else ""
            print(f"added '{r['animation']}' to {glb} ({r['frames']} frames at {r['fps']:g} fps, "
                  f"{r['mapped']} joints mapped{missing}, {r['seconds']:.1f} s)")
    return 0


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USER_ERROR
    if args.command == "rig":
        return cmd_rig(args)
    if args.command == "skin":
        return cmd_skin(args)
    if args.command == "animate":
        return cmd_animate(args)
    if args.command == "view":
        return cmd_view(args)
    if args.command == "serve":
        return cmd_serve(args)
    if args.command == "batch":
        return cmd_batch(args)
    return _fail(f"unknown command {args.command}")


if __name__ == "__main__":
    sys.exit(main())
