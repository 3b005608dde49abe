"""diffrig: differentiable automatic rigging of humanoid meshes.

    >>> import diffrig
    >>> r = diffrig.rig("character.obj")          # mesh → embedded, refined, skinned skeleton
    >>> r.joint("left_knee")                      # in the input mesh's coordinates
    >>> diffrig.write_outputs(r, "out/")          # rig.json, weights.npz, character.glb
    >>> diffrig.animate("out/", ["walk.bvh"])     # retarget clips into out/character.glb

Stages (one module or package each, data flows down): mesh → discretize → embed → refine → skin →
motion → export; `pipeline` chains them.
"""

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# name → the module that defines it; imported on first use (PEP 562), so that `import diffrig.cli`
# costs no numpy and the command line can start its solver process at once
_EXPORTS = {
    "Mesh": "mesh", "MeshError": "mesh", "load_mesh": "mesh",
    "Rig": "pipeline", "RigError": "pipeline", "animate": "pipeline", "load_skeleton": "pipeline",
    "rig": "pipeline", "skin_rig": "pipeline", "write_outputs": "pipeline", "write_rig_json": "pipeline",
    "LANDMARKS": "skeleton", "Skeleton": "skeleton", "humanoid": "skeleton", "read_rignet": "skeleton",
    "reduce": "skeleton",
}
__all__ = ["Mesh", "MeshError", "load_mesh", "Rig", "RigError", "rig", "skin_rig", "animate", "load_skeleton",
           "write_outputs", "write_rig_json", "Skeleton",
           "humanoid", "read_rignet", "reduce", "LANDMARKS", "__version__"]

if TYPE_CHECKING:
    from .mesh import Mesh, MeshError, load_mesh
    from .pipeline import Rig, RigError, animate, load_skeleton, rig, skin_rig, write_outputs, write_rig_json
    from .skeleton import LANDMARKS, Skeleton, humanoid, read_rignet, reduce


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'diffrig' has no attribute '{name}'")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
