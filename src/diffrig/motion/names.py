"""Joint maps: which joint of a source skeleton (a BVH clip) plays each joint of a diffrig template.

A joint's rotation turns the bone leaving it, so a template joint maps to the SOURCE joint whose
outgoing bone is the same anatomical bone: template `left_shoulder` (head of the humerus) is
CMU-MotionBuilder / Mixamo `LeftArm` and CMU-3dsMax `LeftShoulder`; `left_clavicle` is MB/Mixamo
`LeftShoulder` and 3dsMax `LeftCollar`; `left_hip` (head of the femur) is MB `LeftUpLeg`, 3dsMax
`LeftHip`. Helpers that carry no bone of their own (CMU's `LHipJoint`, `LowerBack`, `lhand`, ...) and
extra joints (fingers, twist bones) are left out and listed in `JointMap.ignored`.

Two ways to find the limbs (`method`):

- names: side markers (`Left`/`Right` prefixes, `_L`/`.R` suffixes, `L `/`R ` words) are split off and
  the rest is looked up in one table per naming convention (`CONVENTIONS`); the table matching most
  joints wins. A `mixamorig:`-style namespace prefix is ignored.
- geometry (names unknown, or naming only part of the limbs): the topology, the rest lengths and an
  upright pose give the parts (`limb_chains`) and left and right (see `map_by_geometry`); helper
  bones beside the body (IK feet, pole targets) are not limbs, but an IK foot under the root is the
  foot of a glTF leg whose shin ends at the knee.

The trunk is found the same way for both, from the limbs, so that 1 to 4 source spine joints all map:

- hips: the joint named Hips/Pelvis if the legs hang from it, else where they meet (the pelvis of
  `body_parts` for the geometry);
- chest: the last common ancestor of the two clavicles (of the two shoulders without clavicles), i.e.
  the spine joint the arms hang from (MB `Spine1`, 3dsMax `Chest2`, Mixamo `Spine2`/`Spine3`);
- spine: of the source joints strictly between hips and chest that are not at their parent's
  position, the one whose arc length from the hips, as a fraction of the hips-to-chest arc length, is
  nearest the template's (0.57 for `humanoid()`); none (missing) when there is no such joint. So
  one spine joint (arms on it) leaves `spine` missing; CMU's LowerBack (zero length), Spine, Spine1
  gives Spine; Mixamo's Spine, Spine1, Spine2 and fair's Spine..Spine3 give Spine1;
- neck: the first joint after the chest on the way to the head that is not at the chest's position
  (CMU's zero-length `Neck`/`lowerneck` are skipped: their bone is the template's chest-to-neck bone);
- head: the joint named Head (on the head chain, for the geometry), else on the chest child that is
  not an arm and rises highest, the joint before its tip, or the tip itself when its End Site has no
  length (glTF rigs);
- head_end, hand_end, toe_end: the leaf farthest (along the bones) below head, wrist and toe (the
  head top, the middle finger tip or the hand's end joint, the toe tip).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..skeleton import humanoid
from .rotations import forward_kinematics
from .up_axis import BodyParts, body_parts, detect_up_and_units

SIDES = ("left", "right")
CENTRE = ("hips", "spine", "chest", "neck", "head", "head_end")
LIMB = ("clavicle", "shoulder", "elbow", "wrist", "hand_end", "hip", "knee", "ankle", "toe", "toe_end")
# The joints every usable clip must provide (the ends are nice to have).
MAIN = ("hips", "spine", "chest", "neck", "head") + tuple(
    f"{s}_{p}" for s in SIDES for p in ("clavicle", "shoulder", "elbow", "wrist", "hip", "knee",
                                         "ankle", "toe"))

# Per naming convention: base name (lower case, side marker and separators removed) -> limb part.
CONVENTIONS: dict[str, dict[str, str]] = {
    # CMU MotionBuilder-friendly and Mixamo (and Rokoko's Mixamo preset) share their limb names.
    "mixamo": {"shoulder": "clavicle", "arm": "shoulder", "forearm": "elbow", "hand": "wrist",
               "upleg": "hip", "leg": "knee", "foot": "ankle", "toebase": "toe"},
    "cmu-3dsmax": {"collar": "clavicle", "shoulder": "shoulder", "elbow": "elbow", "wrist": "wrist",
                   "hip": "hip", "knee": "knee", "ankle": "ankle", "toe": "toe"},
    "unity": {"shoulder": "clavicle", "upperarm": "shoulder", "lowerarm": "elbow", "hand": "wrist",
              "upperleg": "hip", "lowerleg": "knee", "foot": "ankle", "toes": "toe",
              "wrist": "wrist"},  # KayKit: wrist.l then hand.l; the first found wins
    "biovision": {"collar": "clavicle", "uparm": "shoulder", "lowarm": "elbow", "hand": "wrist",
                  "upleg": "hip", "lowleg": "knee", "foot": "ankle", "toe": "toe"},
    "unreal": {"clavicle": "clavicle", "upperarm": "shoulder", "lowerarm": "elbow", "hand": "wrist",
               "thigh": "hip", "calf": "knee", "foot": "ankle", "ball": "toe"},
}
HIPS_NAMES = ("hips", "pelvis", "hip")
HEAD_NAMES = ("head",)
CMU_MB_MARKERS = ("lhipjoint", "rhipjoint", "lowerback")
MIN_NAMED = 8  # limb parts (of 16) a convention must match to be used
# ... and each of these on both sides, else the geometry maps the limbs (a rig named in part, as
# Godot's robot with thigh/leg/foot but arm/forearm, or Quaternius' with Palm for the hand)
NAMED_LIMBS = ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")


@dataclass(frozen=True)
class JointMap:
    """template joint -> source joint.

    template: template joint names; source: per template joint, the mapped source joint name or
    None; missing: template joints with no source joint; ignored: source joints not used (fingers,
    helpers, ends), in source order; convention: the naming convention recognised ("mixamo",
    "cmu-motionbuilder", "cmu-3dsmax", "unity", "biovision", "unreal", "geometry"), with
    " (mixamorig:)" for a namespace prefix and "+user" when a user map was applied.
    """

    template: tuple[str, ...]
    source: tuple[str | None, ...]
    missing: tuple[str, ...]
    ignored: tuple[str, ...]
    convention: str

    def __getitem__(self, name: str) -> str | None:
        return self.source[self.template.index(name)]

    def as_dict(self) -> dict[str, str | None]:
        return dict(zip(self.template, self.source))

    def indices(self, source_names) -> tuple[int, ...]:
        """Per template joint, the index of its source joint in `source_names` (-1 for none)."""
        pos = {n: i for i, n in enumerate(source_names)}
        return tuple(pos[s] if s is not None else -1 for s in self.source)


# ------------------------------------------------------------------------------------- names
def strip_namespace(name: str) -> str:
    """'mixamorig:LeftArm' -> 'LeftArm', 'Armature|Hips' -> 'Hips'."""
    return re.split(r"[:|]", name)[-1]


def split_side(name: str) -> tuple[str | None, str]:
    """(side, base): side "left"/"right"/None and the base name, lower case without separators.

    Recognises LeftArm, left_arm, Arm_L, arm.r, L_Arm, "Bip01 L UpperArm"; CMU's glued prefixes
    (LHipJoint, lhand) are not sides (they are helpers, never mapped).
    """
    n = strip_namespace(name).strip().lower()
    sep = r"[\s_.\-]"
    side, base = None, n
    for pattern in (rf"^(left|right){sep}*(.+)$", rf"^(l|r){sep}+(.+)$", rf"^(.+?){sep}+(left|right|l|r)$",
                    rf"^.*?{sep}(l|r){sep}+(.+)$"):
        m = re.match(pattern, n)
        if m:
            a, b = m.groups()
            if a in ("left", "right", "l", "r"):
                side, base = a, b
            else:
                side, base = b, a
            break
    if side is not None:
        side = "left" if side.startswith("l") else "right"
    return side, re.sub(sep, "", base)


def _named_limbs(names, table):
    """{(side, part): source index} for the names that the table knows (first match wins)."""
    found = {}
    for i, n in enumerate(names):
        side, base = split_side(n)
        if side is not None and base in table:
            found.setdefault((side, table[base]), i)
    return found


def recognise(names) -> tuple[str, dict]:
    """(convention, {(side, part): index}) of the best-matching naming table."""
    best = max(CONVENTIONS, key=lambda c: len(_named_limbs(names, CONVENTIONS[c])))
    limbs = _named_limbs(names, CONVENTIONS[best])
    bases = {split_side(n)[1] for n in names}
    if best == "mixamo" and any(m in bases for m in CMU_MB_MARKERS):
        best = "cmu-motionbuilder"
    if any(":" in n and n.split(":")[0].lower().startswith("mixamorig") for n in names):
        best += " (mixamorig:)"
    return best, limbs


# -------------------------------------------------------------------------------- the tree
@dataclass(frozen=True)
class _Tree:
    parents: tuple[int, ...]
    children: tuple[tuple[int, ...], ...]
    length: np.ndarray   # (J,) rest length of the bone into each joint (|offset|)
    reach: np.ndarray    # (J,) arc length from the joint to its farthest leaf
    eps: float           # lengths below this are zero (coincident joints)

    @classmethod
    def build(cls, parents, offsets):
        n = len(parents)
        kids: list[list[int]] = [[] for _ in range(n)]
        for j, p in enumerate(parents):
            if p >= 0:
                kids[p].append(j)
        length = np.linalg.norm(np.asarray(offsets, np.float64), axis=1)
        length[0] = 0.0
        reach = np.zeros(n)
        for j in range(n - 1, 0, -1):
            reach[parents[j]] = max(reach[parents[j]], length[j] + reach[j])
        return cls(tuple(parents), tuple(map(tuple, kids)), length, reach, 1e-6 * max(length.sum(), 1e-12))

    def main_chain(self, j: int) -> list[int]:
        """j, then always the child leading to the farthest leaf, down to that leaf."""
        chain = [j]
        while self.children[chain[-1]]:
            chain.append(max(self.children[chain[-1]], key=lambda c: (self.length[c] + self.reach[c], -c)))
        return chain

    def farthest_leaf(self, j: int) -> int | None:
        chain = self.main_chain(j)
        return chain[-1] if len(chain) > 1 else None

    def path_up(self, j: int, stop: int) -> list[int]:
        """Joints from j up to (excluding) its ancestor `stop`, top first; [] if stop is not above."""
        out = []
        while j >= 0 and j != stop:
            out.append(j)
            j = self.parents[j]
        return out[::-1] if j == stop else []

    def ancestors(self, j: int) -> list[int]:
        out = []
        while j >= 0:
            out.append(j)
            j = self.parents[j]
        return out

    def common_ancestor(self, a: int, b: int) -> int:
        up = set(self.ancestors(a))
        return next(j for j in self.ancestors(b) if j in up)

    def distinct(self, chain) -> list[int]:
        """The chain without joints at their parent's position (a zero-length bone into them)."""
        return [j for k, j in enumerate(chain) if k == 0 or self.length[j] > self.eps]


# --------------------------------------------------------------------------------- trunk rules
def _template_spine_fraction(template) -> float:
    """Where the template's spine joint sits along hips -> chest (arc length fraction)."""
    names = list(template.names)
    try:
        h, s, c = (np.asarray(template.positions[names.index(n)], float) for n in ("hips", "spine", "chest"))
    except ValueError:
        return 0.5
    a, b = np.linalg.norm(s - h), np.linalg.norm(c - s)
    return float(a / (a + b)) if a + b > 0 else 0.5


def trunk(tree: _Tree, hips: int, chest: int, head: int | None, spine_fraction: float) -> dict:
    """spine, neck, head, head_end from hips, chest and (optionally) head: see the module docstring."""
    out: dict[str, int | None] = {"spine": None, "neck": None}
    path = tree.path_up(chest, hips)          # hips' child ... chest
    between = [j for j in path[:-1] if tree.length[j] > tree.eps]
    if between:
        arc = np.cumsum([tree.length[j] for j in path])
        frac = {j: arc[path.index(j)] / max(arc[-1], 1e-12) for j in between}
        out["spine"] = min(between, key=lambda j: abs(frac[j] - spine_fraction))
    if head is None:  # the head chain: the chest child subtree that is not an arm, shortest reach
        others = [c for c in tree.children[chest] if len(tree.main_chain(c)) >= 2]
        if others:
            chain = tree.main_chain(min(others, key=lambda c: tree.length[c] + tree.reach[c]))
            head = chain[-2] if len(chain) >= 2 else chain[0]
    if head is not None:
        neck_path = tree.path_up(head, chest)[:-1]
        real = [j for j in neck_path if tree.length[j] > tree.eps]
        out["neck"] = real[0] if real else (neck_path[0] if neck_path else None)
    out["head"] = head
    out["head_end"] = tree.farthest_leaf(head) if head is not None else None
    return out


# ---------------------------------------------------------------------------- geometry (no names)
def _long_bone_end(tree: _Tree, chain: list[int]) -> int:
    """Index in `chain` of the end of its last bone at least half as long as its longest bone."""
    seg = [tree.length[j] for j in chain[1:]]
    top = max(seg)
    return max(k for k, s in enumerate(seg) if s >= 0.5 * top) + 1


def _subtree(tree: _Tree, j: int) -> list[int]:
    out, stack = [], [j]
    while stack:
        k = stack.pop()
        out.append(k)
        stack.extend(tree.children[k])
    return out


def _leg(tree: _Tree, sub, positions, floor: float) -> dict | None:
    """One leg's joints (see `limb_chains`), or None when its chain is shorter than thigh and shin."""
    full = tree.main_chain(sub[0])
    chain = tree.distinct(full)
    if tree.length[chain[0]] <= tree.eps:
        chain = chain[1:]
    if full[-1] not in chain and not tree.children[full[-1]] and len(chain) >= 2:
        chain.append(full[-1])  # a toe's End Site of no length still ends the leg
    if len(chain) < 2:
        return None
    top = positions[chain[0], 1] - floor
    low = [k for k in range(2, len(chain)) if positions[chain[k], 1] - floor < top / 3
           and (tree.children[chain[k]] or tree.length[chain[k]] > tree.eps)]
    if not low:  # the shin ends at the knee (no bone to the foot): the foot is a joint elsewhere
        real = [j for j in chain if tree.children[j] or tree.length[j] > tree.eps]
        return {"hip": chain[0], "knee": real[-1] if len(real) >= 2 else None, "ankle": None,
                "toe": None, "toe_end": None}
    a = low[0]
    toe = chain[a + 1] if a + 1 < len(chain) and tree.children[chain[a + 1]] else None
    last = chain[-1]
    toe_end = last if a + 1 < len(chain) and (toe is not None or tree.length[last] > tree.eps) else None
    return {"hip": chain[0], "knee": _middle(tree, chain, 0, a), "ankle": chain[a], "toe": toe,
            "toe_end": toe_end}


def _middle(tree: _Tree, chain, a, b):
    """The joint of chain[a+1:b] nearest (by arc length) the middle between chain[a] and chain[b]."""
    inner = chain[a + 1:b]
    if not inner:
        return None
    arc = np.cumsum([tree.length[j] for j in chain[a + 1:b + 1]])
    return inner[int(np.argmin(np.abs(arc[:-1] - arc[-1] / 2)))]


def _detached_feet(tree: _Tree, parts: BodyParts, positions, legs) -> None:
    """Give each leg whose shin ends at the knee the joint outside the body (an IK foot beside it,
    under the root) that lies below its knee, nearest it across the floor: in glTF rigs such a foot
    bone carries the foot. At most one foot per leg, none taken twice."""
    body = set(_subtree(tree, parts.pelvis))
    above = set(tree.ancestors(parts.pelvis))
    cands = [j for j in range(len(tree.parents)) if j not in body and j not in above
             and (tree.children[j] or tree.length[j] > tree.eps)]
    taken = set()
    for leg in legs:
        knee = leg["knee"]
        if leg["ankle"] is not None or knee is None:
            continue
        thigh = float(np.linalg.norm(positions[knee] - positions[leg["hip"]]))
        ok = [(float(np.hypot(*(positions[c] - positions[knee])[[0, 2]])), c) for c in cands
              if c not in taken and positions[c, 1] < positions[knee, 1] - 0.25 * thigh]
        ok = [(d, c) for d, c in ok if d < thigh]
        if ok:
            leg["ankle"] = min(ok)[1]
            taken.add(leg["ankle"])


def limb_chains(tree: _Tree, parts: BodyParts, positions) -> dict:
    """Per leg and per arm (unsided), the joints of its parts, from topology, rest lengths and an
    upright pose (+Y up, `positions`).

    Leg: the main chain of a pelvis child subtree without joints at their parent's position; hip is
    its first joint away from the pelvis; ankle the first joint from the third on that is lower than a
    third of the hip's height above the floor (the pose's lowest joint): halfway between the mocap
    clips' knees (half of it or more) and ankles (a sixth or less), whatever the foot's length; knee the joint nearest the middle (by arc length)
    between hip and ankle; toe the next joint; toe_end the leaf. A leg whose chain ends at the knee
    (a glTF rig whose foot hangs from the root for IK) takes its foot from `_detached_feet`.
    Arm: the main chain of a chest child; clavicle its first joint (its bone is the collarbone even
    when it sits at the chest); wrist the end of the last long bone (at least half the longest); with
    three bones from the first joint to the wrist they are collarbone, upper arm and forearm, with two
    there is no clavicle; elbow the joint nearest the middle between shoulder and wrist; an arm of two
    joints is shoulder and elbow. The arms are the two chest children reaching farthest to the sides
    (across the hips, so a long neck or a head looking down is not taken for an arm).
    """
    floor = float(positions[:, 1].min())
    legs = [leg for sub in parts.legs if (leg := _leg(tree, sub, positions, floor)) is not None]
    _detached_feet(tree, parts, positions, legs)
    arms = []
    if parts.chest >= 0:
        kids = [c for c in tree.children[parts.chest] if tree.reach[c] > 0]
        if len(legs) == 2:
            side = positions[legs[0]["hip"]] - positions[legs[1]["hip"]]
            side[1] = 0.0
        else:
            side = np.zeros(3)
        if np.linalg.norm(side) > tree.eps:
            side = side / np.linalg.norm(side)
            spread = {c: float(np.abs((positions[_subtree(tree, c)] - positions[parts.chest]) @ side).max())
                      for c in kids}
            kids = sorted(kids, key=lambda c: (-spread[c], c))[:2]
        else:
            kids = sorted(kids, key=lambda c: -(tree.length[c] + tree.reach[c]))[:2]
        for c in kids:
            chain = tree.distinct(tree.main_chain(c))
            if len(chain) == 2:
                arms.append({"clavicle": None, "shoulder": chain[0], "elbow": chain[1], "wrist": None,
                             "hand_end": None})
            if len(chain) < 3:
                continue
            w = _long_bone_end(tree, chain)
            first = 1 if w >= 3 else 0
            arms.append({"clavicle": chain[0] if first else None, "shoulder": chain[first],
                         "elbow": _middle(tree, chain, first, w), "wrist": chain[w],
                         "hand_end": tree.farthest_leaf(chain[w])})
    head = _head_chain(tree, parts, positions, [a["shoulder"] for a in arms] + [a["clavicle"] for a in arms])
    return {"legs": legs, "arms": arms, "head": head}


def _head_chain(tree: _Tree, parts: BodyParts, positions, arm_joints) -> int | None:
    """The chest child that leads to the head: of those that are not arms, the one rising highest."""
    if parts.chest < 0:
        return None
    taken = {j for j in arm_joints if j is not None}
    others = [c for c in tree.children[parts.chest] if tree.children[c] or tree.length[c] > tree.eps]
    others = [c for c in others if not taken & set(_subtree(tree, c))]
    if not others:
        return None
    return max(others, key=lambda c: (float(positions[_subtree(tree, c), 1].max()), -c))


def head_of_chain(tree: _Tree, c: int) -> int:
    """The head on the chain from chest child c: the joint before the tip when the tip is a leaf (the
    head top: an End Site with a length), else the tip itself (the last joint with a bone into it,
    whose End Site has no length, as glTF rigs end their heads)."""
    chain = tree.main_chain(c)
    k = max(i for i, j in enumerate(chain) if i == 0 or tree.length[j] > tree.eps)
    if tree.children[chain[k]] or k == 0:
        return chain[k]
    return chain[k - 1]


def _left_axis(positions, legs) -> np.ndarray:
    """The character's left (+X once it faces +Z): up x forward, forward from the feet (ankle -> toe)."""
    fwd = np.zeros(3)
    for leg in legs:
        tip = leg["toe"] if leg["toe"] is not None else leg["toe_end"]
        if tip is not None and leg["ankle"] is not None:
            fwd += positions[tip] - positions[leg["ankle"]]
    fwd[1] = 0.0
    if np.linalg.norm(fwd) < 1e-9:
        fwd = np.array([0.0, 0.0, 1.0])
    return np.cross([0.0, 1.0, 0.0], fwd / np.linalg.norm(fwd))


def _sided(items, key, centre, positions, left):
    """Order two limbs (left, right) by the side of `key` joint relative to `centre` along `left`."""
    if len(items) != 2:
        return {}
    s = [float((positions[it[key]] - positions[centre]) @ left) for it in items]
    a, b = (0, 1) if s[0] >= s[1] else (1, 0)
    return {"left": items[a], "right": items[b]}


def map_by_geometry(tree: _Tree, parts: BodyParts, positions, names=None) -> dict:
    """{template name: source index or None} from topology, rest lengths and a +Y-up pose.

    names: the source's joint names, if any: a joint named Head on the head chain is the head (a
    helper bone above it, as Godot's robot has, is not); else `head_of_chain`."""
    chains = limb_chains(tree, parts, positions)
    left = _left_axis(positions, chains["legs"])
    out: dict[str, int | None] = {}
    for side, leg in _sided(chains["legs"], "hip", parts.pelvis, positions, left).items():
        out.update({f"{side}_{k}": v for k, v in leg.items()})
    for side, arm in _sided(chains["arms"], "shoulder", parts.chest, positions, left).items():
        out.update({f"{side}_{k}": v for k, v in arm.items()})
    out["hips"] = parts.pelvis
    out["chest"] = parts.chest if parts.chest >= 0 else None
    out["head"] = None
    if chains["head"] is not None:
        sub = sorted(_subtree(tree, chains["head"]))
        named = [j for j in sub if names is not None and split_side(names[j]) == (None, "head")]
        out["head"] = named[0] if named else head_of_chain(tree, chains["head"])
    return out


# ------------------------------------------------------------------------------------- the map
def _named(names, tree: _Tree, parts: BodyParts | None) -> tuple[str, dict]:
    convention, limbs = recognise(names)
    out: dict[str, int | None] = {f"{s}_{p}": i for (s, p), i in limbs.items()}
    centre = {split_side(n)[1]: i for i, n in reversed(list(enumerate(names))) if split_side(n)[0] is None}
    hips = next((centre[b] for b in HIPS_NAMES if b in centre), None)
    if "left_hip" in out and "right_hip" in out:
        legs = tree.common_ancestor(out["left_hip"], out["right_hip"])
        if hips is None or hips not in tree.ancestors(legs):  # Quaternius: the legs hang from Body
            hips = legs
    if hips is None and parts is not None:
        hips = parts.pelvis
    out["hips"] = hips
    out["head"] = next((centre[b] for b in HEAD_NAMES if b in centre), None)
    for side in SIDES:
        wrist, toe = out.get(f"{side}_wrist"), out.get(f"{side}_toe")
        out[f"{side}_hand_end"] = tree.farthest_leaf(wrist) if wrist is not None else None
        base = toe if toe is not None else out.get(f"{side}_ankle")
        out[f"{side}_toe_end"] = tree.farthest_leaf(base) if base is not None else None
    return convention, out


def _chest_of(tree: _Tree, found: dict, parts: BodyParts | None) -> int | None:
    for part in ("clavicle", "shoulder"):
        a, b = found.get(f"left_{part}"), found.get(f"right_{part}")
        if a is not None and b is not None:
            c = tree.common_ancestor(a, b)
            return tree.parents[c] if c in (a, b) else c
    return parts.chest if parts is not None and parts.chest >= 0 else None


def load_user_map(user_map) -> dict:
    """A user map as a dict: a Mapping, or the path of a JSON file {template name: source name}."""
    if user_map is None:
        return {}
    if isinstance(user_map, (str, Path)):
        try:
            with open(user_map) as fh:
                user_map = json.load(fh)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"joint map {user_map}: cannot read: {e}") from None
    if not isinstance(user_map, dict):
        raise ValueError("joint map: expected an object {template joint: source joint}")
    return dict(user_map)


def map_joints(source_names, source_parents, source_offsets, template=None, user_map=None,
               positions=None, method: str = "auto") -> JointMap:
    """Map a source skeleton onto a template (default `diffrig.humanoid()`).

    source_offsets: (J, 3) rest offsets (any units); positions: (J, 3) global positions of an upright
    pose, +Y up (e.g. `Motion.reference_positions()`; default the rest pose from the offsets), used
    by the geometric map to tell left (+X when facing +Z, found from the feet) from right.
    method: "names", "geometry", or "auto" (names when a convention matches at least 8 of the 16
    limb joints and all of NAMED_LIMBS on both sides, else geometry). user_map: {template name: source name or None} (or a JSON file of
    it) that overrides the result; a source joint it assigns is taken off any other template joint.
    Unknown names in it raise a one-line ValueError naming the name.
    """
    template = humanoid() if template is None else template
    names = [str(n) for n in source_names]
    parents = tuple(int(p) for p in source_parents)
    tree = _Tree.build(parents, source_offsets)
    parts = body_parts(parents)
    if positions is None:
        positions = forward_kinematics(parents, source_offsets,
                                          np.broadcast_to(np.eye(3), (len(names), 3, 3)))[0]
    positions = np.asarray(positions, np.float64)
    user = load_user_map(user_map)
    for k, v in user.items():
        if k not in template.names:
            raise ValueError(f"joint map: '{k}' is not a joint of the template")
        if v is not None and v not in names:
            raise ValueError(f"joint map: '{v}' (for '{k}') is not a joint of the source skeleton")
    if method not in ("auto", "names", "geometry"):
        raise ValueError(f"map_joints: method must be auto, names or geometry, got '{method}'")

    convention, found = _named(names, tree, parts)
    n_limbs = sum(found.get(f"{s}_{p}") is not None for s in SIDES
                  for p in ("clavicle", "shoulder", "elbow", "wrist", "hip", "knee", "ankle", "toe"))
    whole = all(found.get(f"{s}_{p}") is not None for s in SIDES for p in NAMED_LIMBS)
    named_ok = n_limbs >= MIN_NAMED and (whole or parts is None)
    if method == "geometry" or (method == "auto" and not named_ok):
        if parts is None:
            raise ValueError("map_joints: cannot find a pelvis (a joint with three limbs) in the source")
        convention, found = "geometry", map_by_geometry(tree, parts, positions, names)
    chest = _chest_of(tree, found, parts)
    if chest is not None and found.get("hips") is not None:
        found["chest"] = chest
        found.update(trunk(tree, found["hips"], chest, found.get("head"),
                           _template_spine_fraction(template)))

    result = {t: (names[found[t]] if found.get(t) is not None else None) for t in template.names}
    if user:
        for k, v in user.items():
            if v is not None:
                for t in result:
                    if result[t] == v:
                        result[t] = None
            result[k] = v
        convention += "+user"
    used = {v for v in result.values() if v is not None}
    return JointMap(tuple(template.names), tuple(result[t] for t in template.names),
                    tuple(t for t in template.names if result[t] is None),
                    tuple(n for n in names if n not in used), convention)


def map_clip(motion, template=None, user_map=None, method: str = "auto") -> JointMap:
    """`map_joints` for a `Motion`, with its reference pose (an upright pose, +Y up). A clip whose
    OFFSETs are all zero (position channels carry every joint) gives its bones' median lengths."""
    offsets, positions = motion.offsets, motion.reference_positions()
    if motion.n_frames:
        moved = np.median(motion.translations, axis=0)
        if np.linalg.norm(offsets[1:], axis=1).sum() <= 1e-3 * np.linalg.norm(moved[1:], axis=1).sum():
            bind = replace(motion, offsets=moved, reference_frame=-1)  # the pose with no rotations
            offsets = moved
            if detect_up_and_units(bind, up="y", units=1.0).reference_frame < 0:  # it stands
                positions = bind.rest_positions()
    return map_joints(motion.names, motion.parents, offsets, template=template,
                      user_map=user_map, positions=positions, method=method)
