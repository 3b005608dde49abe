"""Test-only fault injection: $DIFFRIG_BATCH_TEST_HOOK names the meshes whose task or rig process fails
on purpose, read once by the client and carried to every task in Settings.hooks."""

from __future__ import annotations

import os

HOOK_ENV = "DIFFRIG_BATCH_TEST_HOOK"  # test-only fault injection, see `_hooks`


def _hooks() -> tuple:
    """Test-only faults from $DIFFRIG_BATCH_TEST_HOOK: 'ACTION:NAME[,ACTION:NAME...]' with ACTION
    'crash' (the Dask worker process exits: os._exit(1)), 'die' (the rig process exits) or 'hang'
    (the rig process spins forever); NAME is a mesh's output name."""
    spec = os.environ.get(HOOK_ENV, "")
    pairs = [item.split(":", 1) for item in spec.split(",") if ":" in item]
    return tuple((a.strip(), n.strip()) for a, n in pairs)


def _hooked(settings_hooks, action: str, name: str) -> bool:
    return (action, name) in tuple(tuple(h) for h in settings_hooks)
