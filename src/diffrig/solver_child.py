"""The child of `prewarm.SolverProcess` (`python -m diffrig.solver_child`): imports JAX at once,
loads the refinement's compiled solve once told the skeleton template, then answers solve requests
until the parent closes the pipe. Replies go to the original stdout; anything else printed (by JAX,
XLA) goes to stderr."""

from __future__ import annotations

import os
import pickle
import sys

import jax  # noqa: F401 - the slow import, done before the template arrives

from . import refine, refine_aot


def serve(stdin, stdout) -> None:
    """Answer ("prepare", template, max_steps) by loading the solve for the template's shapes, and
    ("solve", params, data, y0, max_steps) with ("ok", outputs) or ("error", message)."""
    while True:
        try:
            message = pickle.load(stdin)
        except EOFError:
            return
        if message[0] == "prepare":
            _, template, max_steps = message
            try:
                spec = refine.arg_spec(template)
            except Exception:  # noqa: BLE001 - a template the embedding will refuse with its own message
                continue
            refine_aot.prepare_solve(spec, len(refine.RefineParams._fields), max_steps)
            continue
        _, params, data, y0, max_steps = message
        try:
            out = refine_aot.solve_arrays(refine.RefineParams(*params), refine.RefineData(*data), y0, max_steps)
            reply = ("ok", out)
        except Exception as exc:  # noqa: BLE001 - reported to the parent, which solves itself
            reply = ("error", f"{type(exc).__name__}: {exc}")
        pickle.dump(reply, stdout, protocol=pickle.HIGHEST_PROTOCOL)
        stdout.flush()


if __name__ == "__main__":
    replies = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    serve(sys.stdin.buffer, replies)
