"""NamedTuples of the layer as JAX pytrees: their arrays are leaves, their index structure static."""

from __future__ import annotations

import jax


def register_static_tail(cls, n_static: int) -> None:
    """Register the NamedTuple `cls` as a pytree whose last `n_static` fields are static (hashable
    aux data) and whose other fields are leaves; a second registration (a module reload) is left be."""
    n_leaves = len(cls._fields) - n_static

    def flatten(t):
        return tuple(t[:n_leaves]), tuple(t[n_leaves:])

    def unflatten(aux, leaves):
        return cls(*leaves, *aux)

    try:
        jax.tree_util.register_pytree_node(cls, flatten, unflatten)
    except ValueError:
        pass
