"""Command line: `diffrig rig MESH -o OUTDIR`.

Heavy modules (jax, optimistix, trimesh, igl, scipy) are imported only once a command runs, so
`--help` and bad input answer fast. User mistakes get one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

EXIT_USER_ERROR = 2


def _enable_compilation_cache() -> None:
    """Persistent JAX compilation cache, so a second CLI run does not recompile the solvers."""
    cache = os.environ.get("DIFFRIG_JAX_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "diffrig", "jax")
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffrig", description="Differentiable automatic rigging of humanoid meshes.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("rig", help="embed a skeleton in a humanoid mesh and write OUTDIR/rig.json",
                       description="Embed the humanoid skeleton in MESH (OBJ, OFF, PLY, STL, glTF, GLB; "
                                   "+Y up, facing +Z) and write OUTDIR/rig.json in the mesh's coordinates.")
    r.add_argument("mesh", metavar="MESH")
    r.add_argument("-o", "--out", metavar="OUTDIR", required=True, help="output folder")
    r.add_argument("--template", metavar="JSON", help="custom skeleton template (Skeleton.to_dict format)")
    r.add_argument("--fix-orientation", action="store_true",
                   help="rotate a mesh that lies down or faces away to +Y up, facing +Z")
    r.add_argument("--no-refine", action="store_true", help="skip the continuous (JAX) refinement")
    r.add_argument("--json", action="store_true", help="print a machine-readable summary on stdout")
    return p


def _fail(message: str) -> int:
    print(f"diffrig: error: {message}", file=sys.stderr)
    return EXIT_USER_ERROR


def _progress():
    """A rich status line on a terminal; nothing otherwise."""
    if not sys.stderr.isatty():
        return None, None
    from rich.console import Console

    console = Console(stderr=True)
    status = console.status("starting")
    status.start()
    return (lambda stage: status.update(f"diffrig: {stage}…")), status


def cmd_rig(args) -> int:
    if not os.path.exists(args.mesh):
        return _fail(f"{args.mesh}: no such file")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        return _fail(f"{args.out}: output exists and is not a folder")
    _enable_compilation_cache()
    from .mesh import MeshError
    from .pipeline import RigError, rig, write_rig_json
    from .skeleton import Skeleton

    template = None
    if args.template:
        try:
            template = Skeleton.load(args.template)
        except KeyError as exc:
            return _fail(f"{args.template}: bad template (missing key {exc})")
        except (OSError, ValueError, TypeError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            return _fail(f"{args.template}: bad template ({first})")
    update, status = _progress()
    try:
        result = rig(args.mesh, template, fix_orientation=args.fix_orientation,
                     refine=not args.no_refine, progress=update)
    except (MeshError, RigError) as exc:
        return _fail(str(exc))
    finally:
        if status is not None:
            status.stop()
    path = write_rig_json(result, args.out)
    if args.json:
        summary = {"rig": path, "joints": len(result.skeleton), "timings_s": result.to_json()["timings_s"],
                   "repairs": list(result.mesh.report.repairs) if result.mesh.report else []}
        print(json.dumps(summary))
    else:
        print(f"wrote {path} ({len(result.skeleton)} joints, {result.timings_s['total']:.2f} s)")
    return 0


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USER_ERROR
    if args.command == "rig":
        return cmd_rig(args)
    return _fail(f"unknown command {args.command}")


if __name__ == "__main__":
    sys.exit(main())
