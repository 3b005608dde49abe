"""A solver process for the command line: JAX and the refinement's compiled solve, made ready on the
machine's other core while the main process reads the mesh, discretizes and embeds.

Importing JAX and loading the refinement's exported, compiled solve (`refine_aot.prepare_solve`)
takes about as long as reading the mesh and searching for the embedding, which needs no JAX.
`SolverProcess` starts a child Python process (`python -m diffrig.solver_child`) that does the first
while the parent does the second; the parent then sends `refine.build_arrays`' numpy arrays through
a pipe and gets the solve's outputs back. The parent never imports JAX, and this module imports
nothing but the standard library, so the child starts before the parent imports numpy. Anything that
goes wrong in the child (it cannot start, dies, answers garbage) makes the call return None, and
`refine.refine` then solves in this process.

Messages are pickles over the child's stdin / stdout, between two processes of the same program.
"""

from __future__ import annotations

import importlib
import os
import pickle
import select
import subprocess
import sys

ENV = "DIFFRIG_SOLVER_PROCESS"  # set to 0 to refine in the CLI's own process
TIMEOUT_S = 120.0  # a child that has not answered a solve by then is killed, and the parent solves


class SolverProcess:
    """A child process that imports JAX at once and, once told the skeleton template (`prepare`),
    loads the refinement's compiled solve for it; call it as `refine.refine`'s `solver`.
    meanwhile: modules to import while the child solves (what the stages after the refinement
    need); timeout: seconds to wait for a solve's answer (its compilation included, where no cached
    export serves) before the child is given up. Use as a context manager: leaving it ends the
    child."""

    def __init__(self, meanwhile=(), timeout: float = TIMEOUT_S):
        self.meanwhile = tuple(meanwhile)
        self.timeout = float(timeout)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the folder holding diffrig/
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])))
        self._proc = None
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "diffrig.solver_child"], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
        except OSError:
            self._proc = None

    def prepare(self, template, max_steps: int = 100) -> None:
        """Have the child compile the solve for this template's shapes (`refine.arg_spec`)."""
        if self._proc is None:
            return
        try:
            self._send(("prepare", template, max_steps))
        except (OSError, pickle.PicklingError):
            self.close()

    def _send(self, message) -> None:
        pickle.dump(message, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
        self._proc.stdin.flush()

    def __call__(self, params, data, y0, max_steps: int):
        """The solve's outputs (x, steps, ok, e0, e1) as numpy arrays, or None if the child failed."""
        if self._proc is None:
            return None
        try:
            self._send(("solve", tuple(params), tuple(data), y0, max_steps))
            for name in self.meanwhile:
                importlib.import_module(name)
            if not self._answers_within(self.timeout):
                self.close()
                return None
            status, out = pickle.load(self._proc.stdout)
        except (OSError, EOFError, pickle.UnpicklingError, ValueError):
            self.close()
            return None
        return out if status == "ok" else None

    def _answers_within(self, seconds: float) -> bool:
        """Whether the child's answer starts arriving (or its pipe closes) within `seconds`."""
        try:
            ready, _, _ = select.select([self._proc.stdout], [], [], max(seconds, 0.0))
        except (OSError, ValueError):  # a pipe select cannot wait on (not POSIX): wait for the answer
            return True
        return bool(ready)

    def close(self) -> None:
        """End the child now (it may still be importing: it is killed, not waited for)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        for stream in (proc.stdin, proc.stdout):
            try:
                stream.close()
            except OSError:
                pass
        if proc.poll() is None:
            proc.kill()
        proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def solver_process(meanwhile=()) -> SolverProcess | None:
    """A started `SolverProcess`, or None where ENV is 0."""
    if os.environ.get(ENV, "1") == "0":
        return None
    return SolverProcess(meanwhile)
