"""The differentiable layer: pure JAX functions whose gradients are those of what diffrig returns.

- `joints`: joint positions from the template's parameters and the mesh's fields (the refinement's
  solve with its implicit adjoint, then the landmark calibration): what `diffrig.rig` returns;
- `heat`: bone-heat skin weights from the joint positions (a sparse solve whose VJP reuses its
  factor, `sparse`);
- `fit`: the fitted skin weights (`skin.fit`'s objective minimised on the simplex) from the joint
  positions, the heat weights and the terms' weights, through the minimum by an implicit adjoint;
- `retarget`: a clip's rotations and root path on a character from its joints, legs by IK with an
  implicit adjoint, and the foot sliding of the result;
- `check`: float64 finite-difference checks of all four.

The submodules import JAX when imported; this package itself does not (the pipeline imports
`diff.calibration`, numpy only).
"""

from __future__ import annotations

import os

from ..jax_cache import set_environment


def persistent_cache() -> None:
    """Use diffrig's persistent JAX compilation cache (the CLI's folder) in this process: call before
    JAX compiles anything, so that a second run of a script skips compiling the solvers."""
    set_environment()
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
