"""diffrig's persistent JAX compilation cache: one folder for the command line and for scripts, so
that a second run skips compiling the solvers. Standard library only (the CLI imports it at start)."""

from __future__ import annotations

import os


def set_environment() -> str:
    """Point JAX's persistent compilation cache at diffrig's folder ($DIFFRIG_JAX_CACHE, else
    ~/.cache/diffrig/jax) and have it keep every compile, through the environment, for a JAX not
    imported yet; settings already in the environment are kept. Returns diffrig's folder."""
    cache = os.environ.get("DIFFRIG_JAX_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "diffrig", "jax")
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
    return cache
