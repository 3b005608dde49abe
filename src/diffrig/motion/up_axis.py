"""A BVH clip's up axis and units, told from how its body stands, and the turn into diffrig's frame.

`detect_up_and_units` finds the body's parts from the joint tree (`body_parts`), lets the rest pose
and frames spread over the clip vote for the up axis, and picks the units whose height is most
like an adult's; `to_project_frame` rotates and scales a clip once so that it is +Y up, in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .rotations import AXES, forward_kinematics

if TYPE_CHECKING:
    from .bvh import Motion

# metres per file unit. "cmu" is the unit of the CMU cgspeed conversions: the ASF length unit, which is
# 1/0.45 inch (CMU's ASF files scale inches by 0.45).
UNIT_SCALES = {"m": 1.0, "dm": 0.1, "cmu": 0.0254 / 0.45, "in": 0.0254, "cm": 0.01, "mm": 0.001,
               "ft": 0.3048}
# The units the detector chooses between, and the height it aims for: the ankle-to-head-top extent of
# an adult's joints, about 0.9 of a standing height of 1.7 m.
DETECTED_UNITS = ("m", "dm", "cmu", "in", "cm", "mm")
TYPICAL_HEIGHT_M = 1.5

# Rotations taking a source up axis to +Y while keeping +X (the character's left) where possible.
UP_ROTATIONS = {
    "y": np.eye(3),
    "-y": np.diag([1.0, -1.0, -1.0]),
    "z": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),   # (x, y, z) -> (x, z, -y)
    "-z": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # (x, y, z) -> (x, -z, y)
    "x": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),   # (x, y, z) -> (-y, x, z)
    "-x": np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]),  # (x, y, z) -> (y, -x, z)
}


@dataclass(frozen=True)
class Detection:
    """What `detect_up_and_units` found: source up axis, units name, metres per unit, the reference
    pose's height in source units, the reference pose (-1: rest pose, else a frame index), and a
    one-line doubt when the up axis could not be told (then +Y was taken)."""

    up: str
    units: str
    scale: float
    source_height: float
    reference_frame: int
    doubt: str = ""            # why the up axis is uncertain ("" when the cues agree)


def _subtree_sizes(parents) -> np.ndarray:
    """Per joint, the number of joints with children in its subtree (itself included): the bones a
    subtree holds, so that a single helper bone ending in a leaf (an IK target, a pole target, a
    weapon socket, each with its End Site) counts as one, not two."""
    n = len(parents)
    inner = np.zeros(n, np.int64)
    for j in range(1, n):
        inner[parents[j]] = 1
    size = inner.copy()
    for j in range(n - 1, 0, -1):
        size[parents[j]] += size[j]
    return size


class BodyParts(NamedTuple):
    """The coarse parts of a humanoid joint tree (joint indices): see `body_parts`."""

    pelvis: int
    chest: int                 # -1 when the upper body has no three-way branch
    upper: tuple[int, ...]
    legs: tuple[tuple[int, ...], tuple[int, ...]]


def _branch_points(parents, size, children, bones: int):
    """Joints with at least three child subtrees of `bones` or more bones each."""
    return [j for j in range(len(parents)) if sum(size[c] >= bones for c in children[j]) >= 3]


def body_parts(parents) -> BodyParts | None:
    """The pelvis, chest, upper body and legs of a humanoid joint tree, from its topology alone.

    A subtree's size is the number of its bones (joints with children, see `_subtree_sizes`), so
    single helper bones (IK and pole targets beside the body, props) do not count as limbs.
    pelvis: the shallowest joint with at least three child subtrees of two or more bones (where the
    legs, thigh and shin at least, meet the spine; of one bone or more if no joint has that); upper:
    its largest child subtree (spine, arms, head); legs: its next two largest child subtrees; chest:
    the shallowest joint inside the upper body with at least three child subtrees of a bone or more
    (where the arms and the neck, or a head of one bone, leave the spine). None when the tree has no
    pelvis.
    """
    size = _subtree_sizes(parents)
    depth = np.zeros(len(parents), np.int64)
    children: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            depth[j] = depth[p] + 1
            children[p].append(j)
    cands = _branch_points(parents, size, children, 2) or _branch_points(parents, size, children, 1)
    if not cands:
        return None
    pelvis = min(cands, key=lambda j: (depth[j], j))
    kids = sorted(children[pelvis], key=lambda c: (-size[c], c))

    def subtree(c):
        out, stack = [], [c]
        while stack:
            k = stack.pop()
            out.append(k)
            stack.extend(children[k])
        return tuple(sorted(out))

    upper = subtree(kids[0])
    inside = set(upper)
    inner = [j for j in _branch_points(parents, size, children, 1) if j in inside]
    chest = min(inner, key=lambda j: (depth[j], j)) if inner else -1
    return BodyParts(pelvis, chest, upper, (subtree(kids[1]), subtree(kids[2])))


def _uprightness(positions, parts: BodyParts):
    """(cosine between the trunk and the legs as seen from the pelvis, up vector) of a pose.

    The trunk is the pelvis-to-chest vector (the upper body's centroid without a chest), so the
    arms' pose does not matter; the legs are their joints' centroid, so a bent knee in front and a
    foot behind balance; the up vector is unit trunk minus unit legs.
    """
    base = positions[parts.pelvis]
    top = positions[parts.chest] if parts.chest >= 0 else positions[list(parts.upper)].mean(0)
    a = top - base
    b = positions[list(parts.legs[0] + parts.legs[1])].mean(0) - base
    na, nb = max(np.linalg.norm(a), 1e-12), max(np.linalg.norm(b), 1e-12)
    return float(a @ b / (na * nb)), a / na - b / nb


def _axis_name(v) -> str:
    k = int(np.argmax(np.abs(v)))
    return ("" if v[k] > 0 else "-") + AXES[k].lower()


def _axis_vector(name: str) -> np.ndarray:
    v = np.zeros(3)
    v[AXES.index(name[-1].upper())] = -1.0 if name.startswith("-") else 1.0
    return v


# Up detection (see `detect_up_and_units`). Poses stand when their feet lie opposite the chest as seen
# from the pelvis, more than 120 degrees away (median cosine below UPRIGHT_COS; a right angle is a
# quadruped's or a sitting body's), and their up estimate is within AXIS_DEG of a coordinate axis (45
# would tie two axes). Both sit about halfway between the worst of the mocap clips (CMU, fair, Rokoko:
# the tuning sources) and the value that cannot decide.
UPRIGHT_COS = -0.5
AXIS_DEG = 30.0
DETECTION_FRAMES = 32  # frames spread over the clip that vote


def _leg_ends(parents, lengths, parts: BodyParts) -> list[int]:
    """Per leg, its joint farthest from the pelvis along the bones (the toe tip or the last joint)."""
    arc = np.zeros(len(parents))
    for j, p in enumerate(parents):
        if p >= 0:
            arc[j] = arc[p] + lengths[j]
    return [max(leg, key=lambda j: (arc[j], -j)) for leg in parts.legs]


class _Vote(NamedTuple):
    """The up axis that a set of poses supports: axis name, whether they stand along it (see
    UPRIGHT_COS / AXIS_DEG), the median trunk-to-feet cosine, and the estimate's angle to the axis."""

    axis: str
    upright: bool
    cos: float
    angle: float


def _vote(poses, parts: BodyParts, feet) -> tuple[_Vote, np.ndarray]:
    """The vote of poses (P, J, 3), and how well each pose stands on both feet (P, 3): its up vector
    weighted by the straightness of its worse foot (see below), to pick a reference pose by.

    Each pose gives its up vector (`_uprightness`), weighted by how straight it stands, (1 - c) / 2
    with c the cosine between the trunk and the feet (their mean) seen from the pelvis; the axis
    nearest the weighted mean wins."""
    cos, worst, ups = [], [], []
    for p in poses:
        base = p[parts.pelvis]
        top = p[parts.chest] if parts.chest >= 0 else p[list(parts.upper)].mean(0)
        a, b = top - base, p[feet] - base
        cos.append(float(a @ b.mean(0) / max(np.linalg.norm(a) * np.linalg.norm(b.mean(0)), 1e-24)))
        worst.append(float(max(b @ a / np.maximum(np.linalg.norm(a) * np.linalg.norm(b, axis=1), 1e-24))))
        v = _uprightness(p, parts)[1]
        ups.append(v / max(np.linalg.norm(v), 1e-12))
    cos, worst, ups = np.array(cos), np.array(worst), np.array(ups)
    total = (((1.0 - cos) / 2)[:, None] * ups).mean(0)
    axis = _axis_name(total)
    ax = _axis_vector(axis)
    angle = float(np.degrees(np.arccos(np.clip(total @ ax / max(np.linalg.norm(total), 1e-12), -1, 1))))
    med = float(np.median(cos))
    stands = ((1.0 - worst) / 2)[:, None] * ups
    return _Vote(axis, med <= UPRIGHT_COS and angle <= AXIS_DEG, med, angle), stands


def _decide(rest: _Vote | None, motion: _Vote | None) -> tuple[str, str]:
    """(up axis, doubt) from the rest pose's and the frames' votes: the motion's axis when it stands,
    else the rest pose's; +Y with a doubt when neither stands or they stand along different axes."""
    moving = motion is not None and motion.upright
    resting = rest is not None and rest.upright
    if moving and (not resting or rest.axis == motion.axis):
        return motion.axis, ""
    if resting and not moving:
        return rest.axis, ""
    if resting:
        return "y", (f"the rest pose stands along {_signed(rest.axis)} but the motion along "
                     f"{_signed(motion.axis)}: taken as +Y up")
    seen = [v for v in (motion, rest) if v is not None]
    if not seen:
        return "y", "no pose to measure: taken as +Y up"
    best = min(seen, key=lambda v: v.cos)
    apart = math.degrees(math.acos(min(max(best.cos, -1.0), 1.0)))
    return "y", (f"no pose stands upright (feet {apart:.0f}° from the chest, {best.angle:.0f}° off "
                 f"{_signed(best.axis)}; a quadruped or a lying body?): taken as +Y up")


def _signed(axis: str) -> str:
    return ("" if axis.startswith("-") else "+") + axis.upper()


def detect_up_and_units(motion: Motion, up: str = "auto", units="auto") -> Detection:
    """Find a clip's up axis and units from how its body stands.

    Topology first (`body_parts`): pelvis, chest, legs; the feet are each leg's joint farthest along
    the bones. Then two votes (`_vote`): the rest pose (all rotations zero; skipped when it collapses
    to a point, as when position channels carry every joint) and DETECTION_FRAMES frames spread over
    the clip. A vote's up vector is unit pelvis-to-chest minus unit pelvis-to-legs, so the head ends
    above the feet whatever the arms do (T-pose, A-pose, arms down), whichever joint is the root and
    whatever the units and frame rate. The motion's axis wins when it stands (a rest pose folded as
    Rokoko's, or defined in another frame, is outvoted); the rest pose's when only it stands (a clip
    lying or crawling throughout); when neither stands (a quadruped) or they disagree, +Y (the BVH
    convention) with `Detection.doubt` saying why. A skeleton with no pelvis keeps +Y, with a doubt.

    Reference pose: the rest pose unless only the motion stands along the chosen axis; then the
    sampled frame that stands best along it on both feet. units: from the reference pose's height h
    (extent along up of joints and End Sites, file units): the unit u of DETECTED_UNITS whose
    h * scale(u) is closest to 1.5 m in log scale (TYPICAL_HEIGHT_M). So h in [0.47, 4.7) is metres,
    [4.7, 20) decimetres, [20, 40) the CMU unit (1/0.45 in), [40, 94) inches, [94, 474) centimetres,
    and above that millimetres. One with no height is measured by its largest extent, and a single
    point is taken to be in metres.
    """
    parts = body_parts(motion.parents)
    ident = np.broadcast_to(np.eye(3), (motion.n_joints, 3, 3))
    rest_pos = forward_kinematics(motion.parents, motion.offsets, ident)[0]
    count = min(motion.n_frames, DETECTION_FRAMES)
    frames = np.unique(np.linspace(0, motion.n_frames - 1, count).astype(int)) if count else np.zeros(0, int)
    posed = motion.global_pose(frames)[0] if count else np.zeros((0, motion.n_joints, 3))
    span = float(np.ptp(posed, axis=1).max()) if count else 0.0
    rest_ok = float(np.ptp(rest_pos, axis=0).max()) > 1e-3 * span  # not collapsed to a point
    if up != "auto":
        up_name = up.lower().lstrip("+")
        if up_name not in UP_ROTATIONS:
            raise ValueError(f"unknown up axis '{up}' (use one of {', '.join(UP_ROTATIONS)})")
    doubt = ""
    ref, ref_pos = (-1, rest_pos) if rest_ok or not len(frames) else (int(frames[0]), posed[0])
    if parts is not None:
        lengths = np.linalg.norm(np.median(motion.translations, axis=0), axis=1) if motion.n_frames \
            else np.linalg.norm(motion.offsets, axis=1)
        feet = _leg_ends(motion.parents, lengths, parts)
        rest_vote = _vote(rest_pos[None], parts, feet)[0] if rest_ok else None
        motion_vote, ups = _vote(posed, parts, feet) if len(frames) else (None, None)
        if up == "auto":
            up_name, doubt = _decide(rest_vote, motion_vote)
        rest_stands = rest_vote is not None and rest_vote.upright and rest_vote.axis == up_name
        motion_stands = motion_vote is not None and motion_vote.upright and motion_vote.axis == up_name
        if len(frames) and not rest_stands and (motion_stands or not rest_ok):
            k = int(np.argmax(ups @ _axis_vector(up_name)))
            ref, ref_pos = int(frames[k]), posed[k]
    elif up == "auto":
        up_name, doubt = "y", "no pelvis (a joint with two legs and a spine): not a humanoid; taken as +Y up"
    axis = AXES.index(up_name[-1].upper())
    height = float(np.ptp(ref_pos[:, axis]))
    if isinstance(units, str) and units == "auto":
        size = height if height > 0 else float(np.ptp(ref_pos, axis=0).max())
        if size <= 0:  # a single point: nothing to measure
            return Detection(up_name, "m", 1.0, height, ref, doubt)
        height = size
        unit = min(DETECTED_UNITS, key=lambda u: abs(math.log(height * UNIT_SCALES[u] / TYPICAL_HEIGHT_M)))
        scale = UNIT_SCALES[unit]
    elif isinstance(units, str):
        if units not in UNIT_SCALES:
            raise ValueError(f"unknown units '{units}' (use one of {', '.join(UNIT_SCALES)} or a number)")
        unit, scale = units, UNIT_SCALES[units]
    else:
        unit, scale = "custom", float(units)
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"units scale must be a positive number, got {units}")
    return Detection(up_name, unit, scale, height, ref, doubt)


def to_project_frame(motion: Motion, det: Detection) -> Motion:
    """Rotate the clip so that det.up becomes +Y and scale it to metres (offsets, translations and the
    rotations conjugated, R' = C R C^T, so that FK of the result is C s FK of the input)."""
    c = UP_ROTATIONS[det.up]
    s = det.scale
    return replace(
        motion,
        offsets=s * motion.offsets @ c.T,
        translations=s * motion.translations @ c.T,
        rotations=c @ motion.rotations @ c.T,
        up=det.up, units=det.units, scale=s, height=det.source_height * s,
        reference_frame=det.reference_frame, up_doubt=det.doubt)
