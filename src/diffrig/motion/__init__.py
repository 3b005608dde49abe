"""Motion: BVH clips in (read, write, select, resample), forward kinematics (JAX), joint name maps.

    >>> from diffrig import motion
    >>> clip = motion.read_bvh("walk.bvh")        # +Y up, metres; units and up axis detected
    >>> jm = motion.map_clip(clip)                # template joint -> clip joint
    >>> x, g = motion.forward_kinematics(clip.parents, clip.translations, clip.rotations)

`bvh`, `rotations`, `up_axis` and `names` are numpy only; the JAX part (`fk`) is imported on first use
of one of its names, so reading a clip does not start JAX.
"""

import importlib

from .bvh import BVHError, Motion, parse_bvh, read_bvh, resample, select_frames, write_bvh
from .names import CONVENTIONS, MAIN, JointMap, map_clip, map_joints, split_side
from .rotations import (euler_to_matrix, matrix_to_euler, matrix_to_quaternion, quaternion_to_matrix,
                        slerp)
from .rotations import forward_kinematics as forward_kinematics_np  # numpy, float64; the JAX one below
from .up_axis import UNIT_SCALES, BodyParts, Detection, body_parts, detect_up_and_units, to_project_frame

_FK = ("forward_kinematics", "bone_lengths", "quaternion_multiply", "axis_angle_to_matrix")

__all__ = ["UNIT_SCALES", "BodyParts", "BVHError", "Detection", "Motion", "body_parts",
           "detect_up_and_units", "euler_to_matrix", "forward_kinematics_np", "matrix_to_euler",
           "matrix_to_quaternion", "parse_bvh", "quaternion_to_matrix", "read_bvh", "resample",
           "select_frames", "slerp", "to_project_frame", "write_bvh", "CONVENTIONS", "MAIN",
           "JointMap", "map_clip", "map_joints", "split_side", *_FK]


def __getattr__(name):
    if name in _FK or name == "fk":
        fk = importlib.import_module(f"{__name__}.fk")
        return fk if name == "fk" else getattr(fk, name)
    raise AttributeError(f"module 'diffrig.motion' has no attribute '{name}'")
