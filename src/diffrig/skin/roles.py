"""Anatomical roles of a skeleton's joints, whatever their names: what skin conventions are keyed by.

A role is a joint of diffrig's template without its side (`hips`, `spine`, `chest`, `neck`, `head`,
`clavicle`, `shoulder`, `elbow`, `wrist`, `hip`, `knee`, `ankle`, `toe` and the ends `head_end`,
`hand_end`, `toe_end`): a diffrig skeleton's joint names, and for any other skeleton what
`motion.names.map_joints` finds (by names where a naming convention matches, else by the tree's
geometry). A joint the map leaves out (a finger, a twist bone, a face
bone, a second spine joint) takes the role of its nearest mapped ancestor with a `+` (`wrist+` is a
finger, `head+` a jaw or an eye); a joint with no mapped ancestor, or every joint of a skeleton the
map cannot read (no pelvis: a walker without arms), is `other`.
"""

from __future__ import annotations

import numpy as np

from ..motion.names import map_joints
from ..skeleton import humanoid

BASE = ("hips", "spine", "chest", "neck", "head", "clavicle", "shoulder", "elbow", "wrist", "hip", "knee",
        "ankle", "toe")
ENDS = ("head_end", "hand_end", "toe_end")
ROLES = BASE + ENDS + tuple(r + "+" for r in BASE + ENDS) + ("other",)


def _role_of(template_name: str) -> str:
    for side in ("left_", "right_"):
        if template_name.startswith(side):
            return template_name[len(side):]
    return template_name


def joint_roles(names, parents, positions) -> tuple[str, ...]:
    """The role (one of `ROLES`) of every joint of a tree at `positions` (+Y up, facing +Z: the
    mesh's normalised frame)."""
    parents = np.asarray(parents, np.int64)
    pos = np.asarray(positions, np.float64)
    offsets = pos - np.where(parents[:, None] >= 0, pos[np.maximum(parents, 0)], 0.0)
    direct: dict[int, str] = {}
    template = set(humanoid().names)
    if set(map(str, names)) <= template:  # diffrig's own skeleton: its names are the roles
        jm = None
        direct = {j: _role_of(str(n)) for j, n in enumerate(names)}
    else:
        try:
            jm = map_joints([str(n) for n in names], parents, offsets, positions=pos)
        except Exception:  # no pelvis or a tree the map cannot read: no roles, never a failed skin
            jm = None
    if jm is not None:
        index = {str(n): i for i, n in enumerate(names)}
        for t, s in zip(jm.template, jm.source):
            if s is not None:
                direct[index[s]] = _role_of(t)
    roles = []
    for j in range(len(parents)):
        if j in direct:
            roles.append(direct[j])
            continue
        a = int(parents[j])
        while a >= 0 and a not in direct:
            a = int(parents[a])
        roles.append(direct[a] + "+" if a >= 0 else "other")
    return tuple(roles)


def role_indices(roles) -> np.ndarray:
    """(J,) int: each role's index in `ROLES`."""
    return np.array([ROLES.index(r) for r in roles], np.int64)
