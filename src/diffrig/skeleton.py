"""Skeleton stage: the `Skeleton` type, the default humanoid template and the reduced skeleton.

A template gives joint names, parents and rest positions (any units: only proportions and directions
are used), plus the flags Pinocchio's embedding needs: symmetric pairs, feet, and "fat" joints (which
may only sit on the largest spheres). Names are anatomical snake_case and the character's LEFT is +X
(facing +Z, +Y up).

The reduced skeleton (Baran & Popović 2007, §3) keeps only the joints that do not have exactly two
neighbours (root and branch points keep, leaves keep): the A* search places those, and the dropped
joints go back along the graph paths at the template's bone-length fractions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np


def children_of(parents) -> list[list[int]]:
    """Each joint's children (indices), from the parent of each joint (-1 for the root)."""
    ch: list[list[int]] = [[] for _ in parents]
    for i, p in enumerate(parents):
        if p >= 0:
            ch[p].append(i)
    return ch


@dataclass(frozen=True)
class Skeleton:
    """A joint tree with rest positions.

    names: joint names; parents: index of each joint's parent (-1 for the root, which must be joint 0,
    and parents come before children); positions: (n, 3) rest positions; symmetric: pairs (left, right)
    of mirrored joints; feet: joints that should be lowest; fat: joints restricted to large spheres.
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    positions: np.ndarray
    symmetric: tuple[tuple[int, int], ...] = ()
    feet: tuple[int, ...] = ()
    fat: tuple[int, ...] = ()

    def __post_init__(self):
        n = len(self.names)
        if len(self.parents) != n or np.shape(self.positions) != (n, 3):
            raise ValueError("skeleton: names, parents and positions must have the same length")
        if n == 0 or self.parents[0] != -1:
            raise ValueError("skeleton: joint 0 must be the root (parent -1)")
        for i, p in enumerate(self.parents[1:], start=1):
            if not (0 <= p < i):
                raise ValueError(f"skeleton: parent of '{self.names[i]}' must come before it")
        if len(set(self.names)) != n:
            raise ValueError("skeleton: joint names must be unique")

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    @property
    def children(self) -> list[list[int]]:
        return children_of(self.parents)

    @property
    def bones(self) -> np.ndarray:
        """(n-1, 2) array of (parent, child) joint indices."""
        return np.array([(p, i) for i, p in enumerate(self.parents) if p >= 0], dtype=np.int64)

    def mirror_of(self) -> np.ndarray:
        """Index of each joint's mirror partner (itself if it has none)."""
        m = np.arange(len(self))
        for a, b in self.symmetric:
            m[a], m[b] = b, a
        return m

    def with_positions(self, positions) -> "Skeleton":
        return Skeleton(self.names, self.parents, np.asarray(positions, float), self.symmetric,
                        self.feet, self.fat)

    def to_dict(self) -> dict:
        return {
            "joints": [{"name": n, "parent": (self.names[p] if p >= 0 else None),
                        "position": [float(x) for x in self.positions[i]]}
                       for i, (n, p) in enumerate(zip(self.names, self.parents))],
            "symmetric": [[self.names[a], self.names[b]] for a, b in self.symmetric],
            "feet": [self.names[i] for i in self.feet],
            "fat": [self.names[i] for i in self.fat],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Skeleton":
        """Build from {"joints": [{"name", "parent", "position"}...], "symmetric", "feet", "fat"}.

        Joints may come in any order; they are sorted so that parents precede children. Without
        "symmetric", pairs are found by the left_/right_ name prefixes.
        """
        joints = d["joints"]
        by_name = {j["name"]: j for j in joints}
        roots = [j["name"] for j in joints if j.get("parent") is None]
        if len(roots) != 1:
            raise ValueError(f"skeleton: expected exactly one root joint, found {len(roots)}")
        kids: dict[str, list[str]] = {}
        for j in joints:
            if j.get("parent") is not None:
                if j["parent"] not in by_name:
                    raise ValueError(f"skeleton: parent '{j['parent']}' of '{j['name']}' is not a joint")
                kids.setdefault(j["parent"], []).append(j["name"])
        order: list[str] = []
        stack = [roots[0]]
        while stack:
            n = stack.pop(0)
            order.append(n)
            stack[0:0] = kids.get(n, [])
        if len(order) != len(joints):
            raise ValueError("skeleton: joints do not form one tree")
        idx = {n: i for i, n in enumerate(order)}
        parents = tuple(idx[by_name[n]["parent"]] if by_name[n].get("parent") else -1 for n in order)
        pos = np.array([by_name[n]["position"] for n in order], float)
        if "symmetric" in d:
            sym = tuple((idx[a], idx[b]) for a, b in d["symmetric"])
        else:
            sym = tuple((idx[n], idx["right_" + n[5:]]) for n in order
                        if n.startswith("left_") and "right_" + n[5:] in idx)
        feet = tuple(idx[n] for n in d.get("feet", []))
        fat = tuple(idx[n] for n in d.get("fat", []))
        return cls(tuple(order), parents, pos, sym, feet, fat)

    @classmethod
    def load(cls, path) -> "Skeleton":
        with open(path) as fh:
            return cls.from_dict(json.load(fh))


# ------------------------------------------------------------------------------- default template
# Rest positions in units of standing height (feet at y = 0, top of head at y = 1), A-pose. The layout is
# that of the MakeHuman base mesh's CMU-compatible rig (CC0, MakeHuman's own joint placement rules),
# rounded and made exactly symmetric: a template from one reference humanoid, as Pinocchio's was
# hand-made from one. Proportions agree with anthropometric tables (Drillis & Contini 1966: hip joint
# 0.53 H, knee 0.27-0.29 H, ankle 0.04 H, shoulder 0.81-0.82 H). The MakeHuman base mesh is therefore
# in-sample for the template; every other mesh is held out.

_HALF = [  # name, parent, (x, y, z) for the character's left side (+X); right side is mirrored
    ("clavicle", "chest", (0.016, 0.802, 0.033)),
    ("shoulder", "clavicle", (0.101, 0.805, 0.000)),
    ("elbow", "shoulder", (0.188, 0.700, -0.001)),
    ("wrist", "elbow", (0.259, 0.637, 0.097)),
    ("hand_end", "wrist", (0.272, 0.604, 0.163)),
    ("hip", "hips", (0.066, 0.519, -0.001)),
    ("knee", "hip", (0.095, 0.268, 0.011)),
    ("ankle", "knee", (0.132, 0.043, -0.009)),
    ("toe", "ankle", (0.139, 0.010, 0.073)),
    ("toe_end", "toe", (0.139, 0.010, 0.085)),
]
_CENTRE = [
    ("hips", None, (0.0, 0.534, 0.0)),
    ("spine", "hips", (0.0, 0.658, 0.007)),
    ("chest", "spine", (0.0, 0.750, -0.013)),
    ("neck", "chest", (0.0, 0.844, -0.005)),
    ("head", "neck", (0.0, 0.909, 0.001)),
    ("head_end", "head", (0.0, 0.995, -0.004)),
]


def humanoid() -> Skeleton:
    """The default humanoid template: 26 joints, enough to carry CMU / Mixamo motion.

    hips, spine, chest, neck, head, head_end; per side: clavicle, shoulder (humerus head), elbow, wrist,
    hand_end, hip (femur head), knee, ankle, toe, toe_end.
    """
    joints = [{"name": n, "parent": p, "position": list(x)} for n, p, x in _CENTRE]
    for side, sx in (("left_", 1.0), ("right_", -1.0)):
        for n, p, (x, y, z) in _HALF:
            parent = p if p in ("chest", "hips") else side + p
            joints.append({"name": side + n, "parent": parent, "position": [sx * x, y, z]})
    sk = Skeleton.from_dict({"joints": joints, "feet": ["left_toe_end", "right_toe_end"],
                             "fat": ["hips", "chest", "head_end"]})
    return sk


def arms_raised(sk: Skeleton) -> Skeleton | None:
    """The template with each arm (the subtree of `left_shoulder` / `right_shoulder`) turned about
    its shoulder until the shoulder → hand end line is level, pointing out along ±X: a T-pose, for
    characters whose level arms the A-pose template does not find. None without those joints."""
    from .motion.rotations import rotation_between  # a second try only: not on every rig's import

    pos = np.array(sk.positions, np.float64)
    kids = sk.children
    for side in ("left", "right"):
        names = (f"{side}_shoulder", f"{side}_hand_end")
        if not all(n in sk.names for n in names):
            return None
        s, h = (sk.index(n) for n in names)
        u = (pos[h] - pos[s]) / max(np.linalg.norm(pos[h] - pos[s]), 1e-12)
        rot = rotation_between(u, np.array([np.sign(u[0]) or 1.0, 0.0, u[2]]))
        todo, sub = list(kids[s]), []
        while todo:
            j = todo.pop()
            sub.append(j)
            todo.extend(kids[j])
        pos[sub] = pos[s] + (pos[sub] - pos[s]) @ rot.T
    return sk.with_positions(pos)


LANDMARKS = ("hips", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
             "left_shoulder", "right_shoulder", "left_elbow", "right_elbow")


@dataclass(frozen=True)
class Reduced:
    """The reduced skeleton: the kept joints of a template and the chains between them.

    joints: indices into the full skeleton of the kept joints, root first, parents before children;
    parents: index (into `joints`) of each kept joint's reduced parent, -1 for the root;
    chains: for each kept non-root joint, the full-skeleton joint indices from its reduced parent to it
    (inclusive at both ends).
    """

    joints: tuple[int, ...]
    parents: tuple[int, ...]
    chains: tuple[tuple[int, ...], ...] = field(default=())


def reduce(sk: Skeleton) -> Reduced:
    """Drop every joint with exactly two neighbours (Pinocchio's reduced skeleton)."""
    n = len(sk)
    deg = np.zeros(n, int)
    for i, p in enumerate(sk.parents):
        if p >= 0:
            deg[i] += 1
            deg[p] += 1
    keep = [i for i in range(n) if i == 0 or deg[i] != 2]
    kid = {j: k for k, j in enumerate(keep)}
    parents, chains = [], []
    for j in keep:
        if j == 0:
            parents.append(-1)
            chains.append((0,))
            continue
        chain = [j]
        p = sk.parents[j]
        while p not in kid:
            chain.append(p)
            p = sk.parents[p]
        chain.append(p)
        parents.append(kid[p])
        chains.append(tuple(reversed(chain)))
    return Reduced(tuple(keep), tuple(parents), tuple(chains))


def read_rignet(path) -> tuple[Skeleton, dict]:
    """Read a RigNet-format rig (`joints NAME x y z`, `root NAME`, `hier PARENT CHILD`, `skin VID J w ...`).

    Returns (skeleton with the rig's joint names, in the file's coordinates; skin as
    {vertex id: [(joint name, weight), ...]}).
    """
    pos, parent, root, skin = {}, {}, None, {}
    with open(path) as fh:
        for ln, line in enumerate(fh, 1):
            t = line.split()
            if not t:
                continue
            try:
                if t[0] == "joints":
                    if len(t) != 5:
                        raise ValueError
                    pos[t[1]] = [float(x) for x in t[2:5]]
                elif t[0] == "root":
                    root = t[1]
                elif t[0] == "hier":
                    parent[t[2]] = t[1]
                elif t[0] == "skin":
                    skin[int(t[1])] = [(t[i], float(t[i + 1])) for i in range(2, len(t) - 1, 2)]
            except (IndexError, ValueError):
                raise ValueError(f"{path}:{ln}: malformed rig line") from None
    if root is None or root not in pos:
        raise ValueError(f"{path}: rig has no root joint")
    joints = [{"name": n, "parent": (None if n == root else parent.get(n)), "position": p}
              for n, p in pos.items()]
    sym = []
    names = set(pos)
    for n in pos:  # CMU / Mixamo / Cesium left-right conventions
        for a, b in (("Left", "Right"), ("_L", "_R"), ("_l", "_r"), ("L", "R")):
            if a in n and n.replace(a, b, 1) in names and n.replace(a, b, 1) != n:
                sym.append([n, n.replace(a, b, 1)])
                break
    return Skeleton.from_dict({"joints": joints, "symmetric": sym}), skin


def rignet_weights(skin: dict, skeleton: Skeleton, n_vertices: int) -> np.ndarray:
    """The skin of `read_rignet` as a dense (n_vertices, joints) matrix, columns in skeleton order."""
    W = np.zeros((n_vertices, len(skeleton)))
    for vi, influences in skin.items():
        for name, w in influences:
            W[vi, skeleton.index(name)] = w
    return W
