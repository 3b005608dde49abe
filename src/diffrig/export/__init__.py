"""Export stage: the rigged mesh as a skinned, animated glTF 2.0 binary (.glb).

    >>> from diffrig.export import Animation, write_glb, read_glb, add_animations, validate
    >>> write_glb("rig.glb", vertices, faces, names, parents, positions, joints, weights)
    >>> validate("rig.glb")["errors"]                # Khronos glTF validator (needs node + viewer/node_modules)
    0

See `diffrig.export.gltf` (the writer) for the conventions (node hierarchy, bind pose, quaternion order);
`diffrig.export.gltf_read` reads a file back, adds clips and validates.
"""

from .gltf import Animation, write_glb
from .gltf_read import add_animations, read_glb, validate

__all__ = ["Animation", "write_glb", "read_glb", "add_animations", "validate"]
