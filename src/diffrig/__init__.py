"""diffrig: differentiable automatic rigging of humanoid meshes.

    >>> import diffrig
    >>> r = diffrig.rig("character.obj")          # mesh → embedded, refined skeleton
    >>> r.joint("left_knee")                      # in the input mesh's coordinates

Stages (one module each, data flows down): mesh → discretize → embed → refine; `pipeline` chains them.
"""

from .mesh import Mesh, MeshError, load_mesh
from .pipeline import Rig, RigError, rig, write_rig_json
from .skeleton import LANDMARKS, Skeleton, humanoid, read_rignet, reduce

__version__ = "0.1.0"
__all__ = ["Mesh", "MeshError", "load_mesh", "Rig", "RigError", "rig", "write_rig_json", "Skeleton",
           "humanoid", "read_rignet", "reduce", "LANDMARKS", "__version__"]
