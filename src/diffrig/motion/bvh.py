"""BVH motion files: read, write, select frames and resample (numpy only, no JAX).

The Biovision Hierarchy format (Meredith & Maddock, "Motion Capture File Formats Explained", 2001): a
HIERARCHY of joints, each with an OFFSET from its parent (in the parent's frame, at rest) and a list
of CHANNELS, then a MOTION section with one row of channel values per frame, in hierarchy order.

Conventions used here (and in the `Motion` this module returns):

- Rotation channels are in degrees and compose in the order they are listed, as column-vector
  matrices: `Zrotation Yrotation Xrotation` means R = Rz(z) @ Ry(y) @ Rx(x), and a joint's global
  frame is G = G_parent @ R. Any order, and 0-3 rotation channels, on any joint.
- Position channels give the joint's local translation: each axis present replaces that axis of the
  OFFSET (the OFFSET stays the rest pose). Any joint may have them, not only the root.
- An `End Site` becomes an extra leaf joint named `<parent>_end` (a digit is appended if that name is
  taken), flagged in `Motion.is_end`, with no channels and identity rotation.
- Everything is converted to diffrig's frame, +Y up and metres: the clip's up axis and units are
  detected (or given) and the skeleton and motion are rotated and scaled once, at load time
  (see `detect_up_and_units`). The file's own values are recoverable from `Motion.up`/`Motion.scale`.
- More frame rows than `Frames:` declares are tolerated (the declared count is used); fewer is an
  error.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

# metres per file unit. "cmu" is the unit of the CMU cgspeed conversions: the ASF length unit, which is
# 1/0.45 inch (CMU's ASF files scale inches by 0.45).
UNIT_SCALES = {"m": 1.0, "dm": 0.1, "cmu": 0.0254 / 0.45, "in": 0.0254, "cm": 0.01, "mm": 0.001,
               "ft": 0.3048}
# The units the detector chooses between, and the height it aims for: the ankle-to-head-top extent of
# an adult's joints, about 0.9 of a standing height of 1.7 m.
DETECTED_UNITS = ("m", "dm", "cmu", "in", "cm", "mm")
TYPICAL_HEIGHT_M = 1.5

AXES = "XYZ"
CHANNEL_NAMES = tuple(a + k for k in ("position", "rotation") for a in AXES)
_CANONICAL = {c.lower(): c for c in CHANNEL_NAMES}

# Rotations taking a source up axis to +Y while keeping +X (the character's left) where possible.
UP_ROTATIONS = {
    "y": np.eye(3),
    "-y": np.diag([1.0, -1.0, -1.0]),
    "z": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),   # (x, y, z) -> (x, z, -y)
    "-z": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # (x, y, z) -> (x, -z, y)
    "x": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),   # (x, y, z) -> (-y, x, z)
    "-x": np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]),  # (x, y, z) -> (y, -x, z)
}


class BVHError(ValueError):
    """A malformed BVH file: one line, `"{path}: {problem}"`."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


# ------------------------------------------------------------------------------ rotations (numpy)
def axis_rotation(axis: int, angle) -> np.ndarray:
    """(..., 3, 3) rotation matrices about coordinate axis 0/1/2 by `angle` radians (right-handed)."""
    angle = np.asarray(angle, np.float64)
    c, s = np.cos(angle), np.sin(angle)
    m = np.zeros(angle.shape + (3, 3))
    i, j = (axis + 1) % 3, (axis + 2) % 3
    m[..., axis, axis] = 1.0
    m[..., i, i] = c
    m[..., j, j] = c
    m[..., i, j] = -s
    m[..., j, i] = s
    return m


def euler_to_matrix(angles, order: str) -> np.ndarray:
    """R = R_order[0](a0) @ R_order[1](a1) @ ... for angles (..., len(order)) in radians.

    `order` is a string of distinct axes, e.g. "ZYX" (the BVH channel order as listed).
    """
    angles = np.asarray(angles, np.float64)
    r = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    for n, axis in enumerate(order.upper()):
        r = r @ axis_rotation(AXES.index(axis), angles[..., n])
    return r


def matrix_to_euler(r, order: str) -> np.ndarray:
    """Angles (..., 3) in radians with euler_to_matrix(angles, order) == r, for a Tait-Bryan order.

    With axes (i, j, k) = order and parity s (+1 for a cyclic order such as XYZ, -1 otherwise),
    R[i, k] = s sin(b), and the outer angles come from the i-th row and k-th column (Shoemake,
    "Euler Angle Conversion", Graphics Gems IV, 1994). At gimbal lock (cos b = 0) the last angle is 0.
    """
    i, j, k = (AXES.index(a) for a in order.upper())
    if len({i, j, k}) != 3:
        raise ValueError(f"rotation order must have three distinct axes, got '{order}'")
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    r = np.asarray(r, np.float64)
    sb = np.clip(s * r[..., i, k], -1.0, 1.0)
    b = np.arcsin(sb)
    a = np.arctan2(-s * r[..., j, k], r[..., k, k])
    c = np.arctan2(-s * r[..., i, j], r[..., i, i])
    lock = np.abs(sb) > 1.0 - 1e-12
    a = np.where(lock, np.arctan2(s * r[..., k, j], r[..., j, j]), a)
    c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], axis=-1)


def matrix_to_quaternion(r) -> np.ndarray:
    """Unit quaternions (..., 4) in (x, y, z, w) order (as glTF) with w >= 0, from rotation matrices.

    Shepperd's method ("Quaternion from rotation matrix", J. Guidance and Control, 1978): use the
    largest of w, x, y, z to divide, for stability.
    """
    r = np.asarray(r, np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    cand = np.stack([
        np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1],
                  1 + m00 + m11 + m22], -1),
        np.stack([1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0],
                  r[..., 2, 1] - r[..., 1, 2]], -1),
        np.stack([r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1],
                  r[..., 0, 2] - r[..., 2, 0]], -1),
        np.stack([r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22,
                  r[..., 1, 0] - r[..., 0, 1]], -1),
    ], -2)  # (..., 4 candidates, 4); candidate n has its largest entry at w, x, y, z respectively
    pick = np.argmax(np.stack([m00 + m11 + m22, m00, m11, m22], -1), axis=-1)
    q = np.take_along_axis(cand, pick[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0, -q, q)


def quaternion_to_matrix(q) -> np.ndarray:
    """(..., 3, 3) rotation matrices from quaternions (..., 4) in (x, y, z, w) order (normalised)."""
    q = np.asarray(q, np.float64)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def slerp(q0, q1, t) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (Shoemake, SIGGRAPH 1985), shortest arc.

    q0, q1: (..., 4); t: broadcastable to (...,), 0 gives q0 and 1 gives q1.
    """
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    t = np.asarray(t, np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-6
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def forward_kinematics_np(parents, offsets, rotations, root_translation=None):
    """Numpy forward kinematics: global positions (..., J, 3) and rotations (..., J, 3, 3).

    parents: (J,) with -1 for the root and parents before children; offsets: (J, 3) or (..., J, 3)
    local translations; rotations: (..., J, 3, 3) local rotations; root_translation: (..., 3) that
    replaces offsets[0] (the root's position), or None. G_j = G_p R_j, x_j = x_p + G_p t_j.
    """
    rotations = np.asarray(rotations, np.float64)
    batch = rotations.shape[:-3]
    n = len(parents)
    t = np.broadcast_to(np.asarray(offsets, np.float64), batch + (n, 3)).copy()
    if root_translation is not None:
        t[..., 0, :] = root_translation
    g = np.empty(batch + (n, 3, 3))
    x = np.empty(batch + (n, 3))
    for j, p in enumerate(parents):
        if p < 0:
            g[..., j, :, :] = rotations[..., j, :, :]
            x[..., j, :] = t[..., j, :]
        else:
            g[..., j, :, :] = g[..., p, :, :] @ rotations[..., j, :, :]
            x[..., j, :] = x[..., p, :] + np.einsum("...ab,...b->...a", g[..., p, :, :], t[..., j, :])
    return x, g


# ---------------------------------------------------------------------------------------- the clip
@dataclass(frozen=True)
class Motion:
    """A BVH clip in diffrig's frame: +Y up, metres, rotations as matrices.

    names: joint names (End Sites as `<parent>_end`); parents: parent index per joint (-1 for the
    root, joint 0; parents come before children, in the file's depth-first order);
    offsets: (J, 3) rest translation of each joint from its parent, metres, in the parent's frame;
    channels: per joint, the file's channel names (canonical spelling, e.g. "Zrotation"; () for none);
    is_end: per joint, whether it was an End Site;
    rotations: (F, J, 3, 3) float64 local rotation of each joint per frame (identity where no
    rotation channels); translations: (F, J, 3) float64 local translation of each joint per frame,
    metres (the offset, with position channels substituted where present);
    frame_time: seconds per frame;
    up: the source's up axis that was rotated to +Y ("y", "z", "-z", ...);
    units: the source's units ("m", "dm", "cmu", "in", "cm", "mm", "ft", or "custom");
    scale: metres per source unit (applied); height: the reference pose's height (extent along the
    up axis, joints and End Sites), metres; reference_frame: the pose the detection measured, -1 for
    the rest pose (all rotations zero) or a frame index when the rest pose is not upright;
    source: the file path ("" when built in memory); up_doubt: why the detected up axis is uncertain
    ("" when it is not, or when the axis was given), see `detect_up_and_units`.
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    is_end: tuple[bool, ...]
    rotations: np.ndarray
    translations: np.ndarray
    frame_time: float
    up: str = "y"
    units: str = "m"
    scale: float = 1.0
    height: float = float("nan")
    reference_frame: int = -1
    source: str = ""
    up_doubt: str = ""

    def __post_init__(self):
        n = len(self.names)
        f = self.rotations.shape[0] if np.ndim(self.rotations) == 4 else -1
        if (len(self.parents) != n or np.shape(self.offsets) != (n, 3) or len(self.channels) != n
                or len(self.is_end) != n or np.shape(self.rotations) != (f, n, 3, 3)
                or np.shape(self.translations) != (f, n, 3)):
            raise ValueError("motion: names, parents, offsets, channels, is_end, rotations (F, J, 3, 3) "
                             "and translations (F, J, 3) must agree in size")
        if n == 0 or self.parents[0] != -1 or any(not 0 <= p < i for i, p in enumerate(self.parents)
                                                  if i > 0):
            raise ValueError("motion: joint 0 must be the only root and parents must precede children")
        if not self.frame_time > 0:
            raise ValueError("motion: frame_time must be positive")

    @property
    def n_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def fps(self) -> float:
        """Frames per second; 1/frame_time, rounded to an integer when within 0.1 % of one."""
        rate = 1.0 / self.frame_time
        return float(round(rate)) if abs(rate - round(rate)) <= 1e-3 * rate else rate

    @property
    def duration(self) -> float:
        """Seconds from the first frame to the last."""
        return max(self.n_frames - 1, 0) * self.frame_time

    @property
    def root_translation(self) -> np.ndarray:
        """(F, 3) root trajectory in metres."""
        return self.translations[:, 0]

    @property
    def quaternions(self) -> np.ndarray:
        """(F, J, 4) local rotations as unit quaternions (x, y, z, w)."""
        return matrix_to_quaternion(self.rotations)

    def rotation_order(self, joint: int) -> str:
        """The joint's rotation channel axes in file order, e.g. "ZYX" ("" for none)."""
        return "".join(c[0] for c in self.channels[joint] if c.endswith("rotation"))

    def index(self, name: str) -> int:
        return self.names.index(name)

    @property
    def children(self) -> list[list[int]]:
        from ..skeleton import children_of

        return children_of(self.parents)

    def global_pose(self, frames=None):
        """Global positions (F', J, 3) and rotations (F', J, 3, 3) of the given frames (numpy FK)."""
        sel = slice(None) if frames is None else frames
        return forward_kinematics_np(self.parents, self.translations[sel], self.rotations[sel])

    def rest_positions(self) -> np.ndarray:
        """(J, 3) global rest positions (all rotations zero, the root at its offset), metres."""
        return forward_kinematics_np(self.parents, self.offsets, np.broadcast_to(
            np.eye(3), (self.n_joints, 3, 3)))[0]

    def reference_positions(self) -> np.ndarray:
        """(J, 3) positions of the pose the up/units detection used (see `reference_frame`)."""
        if self.reference_frame < 0:
            return self.rest_positions()
        return self.global_pose([self.reference_frame])[0][0]


# ----------------------------------------------------------------------------------------- reading
def _tokens(lines, stop: int):
    """(token, line number) for the hierarchy lines; braces are tokens of their own."""
    out = []
    for no, line in enumerate(lines[:stop], start=1):
        for tok in line.replace("{", " { ").replace("}", " } ").split():
            out.append((tok, no))
    return out


def _number(path, tok: str, no: int) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise BVHError(path, f"line {no}: non-numeric value '{tok}'") from None
    if not math.isfinite(v):
        raise BVHError(path, f"line {no}: non-finite value '{tok}'")
    return v


def _parse_hierarchy(path, toks):
    """Joints (name, parent, offset, channels, is_end) from the hierarchy tokens."""
    names, parents, offsets, channels, ends = [], [], [], [], []
    stack: list[int] = []          # open joint blocks
    pending = None                 # a header waiting for its '{'
    if not toks or toks[0][0].upper() != "HIERARCHY":
        raise BVHError(path, f"line {toks[0][1] if toks else 1}: expected HIERARCHY")
    i = 1

    while i < len(toks):
        tok, no = toks[i]
        key = tok.upper()
        if pending is not None and tok != "{":
            raise BVHError(path, f"line {no}: expected '{{' after {pending[1]}, found '{tok}'")
        if key in ("ROOT", "JOINT"):
            if key == "ROOT" and names:
                raise BVHError(path, f"line {no}: several ROOT joints (only one skeleton is supported)")
            if key == "JOINT" and (not stack or ends[stack[-1]]):
                raise BVHError(path, f"line {no}: JOINT outside a joint block")
            words = []
            i += 1
            while i < len(toks) and toks[i][1] == no and toks[i][0] not in ("{", "}"):
                words.append(toks[i][0])
                i += 1
            if not words:
                raise BVHError(path, f"line {no}: {key} without a name")
            name = " ".join(words)
            if name in names:
                raise BVHError(path, f"line {no}: duplicate joint name '{name}'")
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append(None)
            channels.append(())
            ends.append(False)
            pending = (len(names) - 1, f"{key} {name}")
            continue
        if key == "END":
            if i + 1 >= len(toks) or toks[i + 1][0].upper() != "SITE":
                raise BVHError(path, f"line {no}: expected 'End Site'")
            if not stack or ends[stack[-1]]:
                raise BVHError(path, f"line {no}: End Site outside a joint block")
            i += 2
            while i < len(toks) and toks[i][1] == no and toks[i][0] not in ("{", "}"):
                i += 1  # some exporters name their End Sites; the name is not kept
            parent = stack[-1]
            base = f"{names[parent]}_end"
            name, k = base, 1
            while name in names:
                name, k = f"{base}{k}", k + 1
            names.append(name)
            parents.append(parent)
            offsets.append(None)
            channels.append(())
            ends.append(True)
            pending = (len(names) - 1, "End Site")
            continue
        if tok == "{":
            if pending is None:
                raise BVHError(path, f"line {no}: '{{' without a ROOT, JOINT or End Site")
            stack.append(pending[0])
            pending = None
            i += 1
            continue
        if tok == "}":
            if not stack:
                raise BVHError(path, f"line {no}: unbalanced braces: '}}' without a matching '{{'")
            j = stack.pop()
            if offsets[j] is None:
                raise BVHError(path, f"line {no}: joint '{names[j]}' has no OFFSET")
            i += 1
            continue
        if not stack:
            raise BVHError(path, f"line {no}: unexpected '{tok}' outside a joint block")
        j = stack[-1]
        if key == "OFFSET":
            if offsets[j] is not None:
                raise BVHError(path, f"line {no}: second OFFSET for '{names[j]}'")
            vals = toks[i + 1:i + 4]
            if len(vals) < 3 or any(v[1] != no for v in vals) or any(v[0] in ("{", "}") for v in vals):
                raise BVHError(path, f"line {no}: OFFSET needs 3 numbers")
            offsets[j] = [_number(path, v, n) for v, n in vals]
            i += 4
            continue
        if key == "CHANNELS":
            if ends[j]:
                raise BVHError(path, f"line {no}: End Site cannot have CHANNELS")
            if channels[j]:
                raise BVHError(path, f"line {no}: second CHANNELS for '{names[j]}'")
            if i + 1 >= len(toks):
                raise BVHError(path, f"line {no}: CHANNELS without a count")
            count_tok = toks[i + 1][0]
            if not count_tok.isdigit():
                raise BVHError(path, f"line {no}: bad channel count '{count_tok}'")
            count = int(count_tok)
            words = []
            k = i + 2
            while k < len(toks) and toks[k][1] == no and toks[k][0] not in ("{", "}"):
                words.append(toks[k][0])
                k += 1
            if len(words) != count:
                raise BVHError(path, f"line {no}: CHANNELS {count} lists {len(words)} channel names")
            chans = []
            for w in words:
                c = _CANONICAL.get(w.lower())
                if c is None:
                    raise BVHError(path, f"line {no}: unknown channel '{w}'")
                if c in chans:
                    raise BVHError(path, f"line {no}: channel '{c}' repeated")
                chans.append(c)
            channels[j] = tuple(chans)
            i = k
            continue
        raise BVHError(path, f"line {no}: unexpected '{tok}'")
    if pending is not None:
        raise BVHError(path, f"line {toks[-1][1]}: {pending[1]} has no '{{' block")
    if stack:
        raise BVHError(path, f"unbalanced braces: {len(stack)} joint block(s) not closed before MOTION")
    if not names:
        raise BVHError(path, "no ROOT joint")
    return names, parents, np.array(offsets, np.float64), channels, ends


def _header_value(path, lines, k: int, pattern: str, what: str):
    """The value of the 'Frames:' / 'Frame Time:' line at or after index k (skipping blank lines)."""
    while k < len(lines) and not lines[k].strip():
        k += 1
    m = re.match(pattern, lines[k].strip(), re.IGNORECASE) if k < len(lines) else None
    if m is None:
        raise BVHError(path, f"line {k + 1}: expected '{what}'")
    return m.group(1), k + 1


def _parse_motion(path, lines, start: int, n_channels: int):
    """(frame count, frame time, (F, C) values) from the lines after MOTION."""
    tok, k = _header_value(path, lines, start, r"^Frames\s*:\s*(\S+)$", "Frames: N")
    if not tok.isdigit():
        raise BVHError(path, f"line {k}: bad frame count '{tok}'")
    n_frames = int(tok)
    tok, k = _header_value(path, lines, k, r"^Frame\s+Time\s*:\s*(\S+)$", "Frame Time: T")
    frame_time = _number(path, tok, k)
    if frame_time <= 0:
        raise BVHError(path, f"line {k}: Frame Time must be positive, got {tok}")
    rows, row_lines = [], []
    for no in range(k, len(lines)):
        if len(rows) == n_frames:
            break
        words = lines[no].split()
        if not words:
            continue
        if len(words) != n_channels:
            raise BVHError(path, f"line {no + 1}: frame row has {len(words)} values, "
                                 f"expected {n_channels} (the number of channels)")
        rows.append(words)
        row_lines.append(no + 1)
    if len(rows) < n_frames:
        raise BVHError(path, f"only {len(rows)} frame rows, but Frames: {n_frames}")
    try:
        values = np.array(rows, dtype=np.float64).reshape(n_frames, n_channels)
    except ValueError:
        for words, no in zip(rows, row_lines):
            for w in words:
                _number(path, w, no)
        raise  # pragma: no cover - every value parsed one by one
    bad = ~np.isfinite(values)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise BVHError(path, f"line {row_lines[r]}: non-finite value '{rows[r][c]}'")
    return frame_time, values


def _local_motion(offsets, channels, values):
    """(F, J, 3, 3) local rotations and (F, J, 3) local translations from the channel values."""
    n_frames, n = values.shape[0], len(channels)
    rot = np.broadcast_to(np.eye(3), (n_frames, n, 3, 3)).copy()
    trans = np.broadcast_to(offsets, (n_frames, n, 3)).copy()
    col = 0
    for j, chans in enumerate(channels):
        cols = values[:, col:col + len(chans)]
        col += len(chans)
        order = ""
        angles = []
        for c, v in zip(chans, cols.T):
            axis = AXES.index(c[0])
            if c.endswith("position"):
                trans[:, j, axis] = v
            else:
                order += c[0]
                angles.append(v)
        if order:
            rot[:, j] = euler_to_matrix(np.radians(np.stack(angles, -1)), order)
    return rot, trans


def read_bvh(path, up: str = "auto", units="auto") -> Motion:
    """Read a BVH file into a `Motion` in diffrig's frame (+Y up, metres).

    up: "auto" (detected, see `detect_up_and_units`) or the file's up axis, "y", "z", "x", "-y",...
    units: "auto", one of UNIT_SCALES ("m", "dm", "cm", "mm", "in", "ft", "cmu"), or metres per file
    unit as a number. A malformed file raises `BVHError` (a ValueError) naming the file and the line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise BVHError(path, f"cannot read: {e.strerror or e}") from None
    return parse_bvh(text, str(path), up=up, units=units)


def parse_bvh(text: str, path: str = "<string>", up: str = "auto", units="auto") -> Motion:
    """`read_bvh` on the text of a file (`path` only names it in errors and `Motion.source`)."""
    lines = text.splitlines()
    motion_at = next((k for k, line in enumerate(lines)
                      if line.split()[:1] and line.split()[0].upper() == "MOTION"), None)
    if motion_at is None:
        raise BVHError(path, "no MOTION section")
    names, parents, offsets, channels, ends = _parse_hierarchy(path, _tokens(lines, motion_at))
    n_channels = sum(len(c) for c in channels)
    frame_time, values = _parse_motion(path, lines, motion_at + 1, n_channels)
    rot, trans = _local_motion(offsets, channels, values)
    raw = Motion(tuple(names), tuple(parents), offsets, tuple(channels), tuple(ends), rot, trans,
                 frame_time, source=path)
    try:
        det = detect_up_and_units(raw, up=up, units=units)
    except ValueError as e:
        raise BVHError(path, str(e)) from None
    return to_project_frame(raw, det)


# ----------------------------------------------------------------------------- up and units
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
    rest_pos = forward_kinematics_np(motion.parents, motion.offsets, ident)[0]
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


# ----------------------------------------------------------------------------------------- writing
def write_bvh(path, motion: Motion, order: str | None = "ZYX", units="m", precision: int = 6) -> Path:
    """Write a clip as BVH, atomically (a temporary file in the same folder, then os.replace).

    order: rotation channel order for every joint that has rotation channels (any of the 6 Tait-Bryan
    orders), or None to keep each joint's own order (ZYX where it had fewer than three). Joints with
    position channels get all three ("Xposition Yposition Zposition"). The file is +Y up, in `units`
    (a UNIT_SCALES name or metres per unit); joints are written depth-first in index order.
    """
    scale = UNIT_SCALES[units] if isinstance(units, str) else float(units)
    if order is not None:
        order = order.upper()
        if sorted(order) != list(AXES):
            raise ValueError(f"rotation order must be a permutation of XYZ, got '{order}'")
    children = motion.children
    has_pos = [any(c.endswith("position") for c in ch) for ch in motion.channels]
    orders = []
    for j in range(motion.n_joints):
        own = motion.rotation_order(j)
        orders.append("" if not own else (order or (own if len(own) == 3 else "ZYX")))
    fmt = f"{{:.{precision}f}}"
    out = ["HIERARCHY"]
    columns = []

    def emit(j, depth):
        pad = "\t" * depth
        off = " ".join(fmt.format(v) for v in motion.offsets[j] / scale)
        if motion.is_end[j]:
            out.extend([f"{pad}End Site", f"{pad}{{", f"{pad}\tOFFSET {off}", f"{pad}}}"])
            return
        out.append(f"{pad}{'ROOT' if motion.parents[j] < 0 else 'JOINT'} {motion.names[j]}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET {off}")
        chans = (["Xposition", "Yposition", "Zposition"] if has_pos[j] else []) + \
                [a + "rotation" for a in orders[j]]
        out.append(f"{pad}\tCHANNELS {len(chans)}" + "".join(" " + c for c in chans))
        if has_pos[j]:
            columns.append(motion.translations[:, j] / scale)
        if orders[j]:
            columns.append(np.degrees(matrix_to_euler(motion.rotations[:, j], orders[j])))
        for c in children[j]:
            emit(c, depth + 1)
        out.append(f"{pad}}}")

    emit(0, 0)
    out += ["MOTION", f"Frames: {motion.n_frames}", f"Frame Time: {motion.frame_time:.10g}"]
    data = np.concatenate(columns, axis=1) if columns else np.zeros((motion.n_frames, 0))
    data = np.where(np.abs(data) < 0.5 * 10.0 ** -precision, 0.0, data)  # no "-0.000000"
    row_fmt = " ".join([fmt] * data.shape[1])
    out += [row_fmt.format(*row) for row in data]
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="\n") as fh:
            fh.write("\n".join(out) + "\n")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; a written clip is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


# ----------------------------------------------------------------------------- frames and timing
def select_frames(motion: Motion, start: int = 0, stop: int | None = None, step: int = 1) -> Motion:
    """The frames start:stop:step (Python slice rules); frame_time becomes step * frame_time; a
    reference pose that was a frame is chosen again among the kept frames."""
    if step < 1:
        raise ValueError("select_frames: step must be a positive integer")
    sel = slice(start, stop, step)
    return _rereferenced(replace(motion, rotations=motion.rotations[sel], translations=motion.translations[sel],
                                 frame_time=motion.frame_time * step))


def _rereferenced(motion: Motion) -> Motion:
    """The clip with its reference pose chosen again among its (new) frames, when it was a frame."""
    if motion.reference_frame < 0:
        return motion
    ref = detect_up_and_units(motion, up="y", units=1.0).reference_frame
    return replace(motion, reference_frame=ref)


def resample(motion: Motion, fps: float) -> Motion:
    """The clip at another frame rate over the same duration: frames at t = k / fps for
    t <= duration, rotations by quaternion slerp between the two nearest source frames, translations
    linearly. Source frame i is at i / motion.fps (the nominal rate, so 120 -> 30 fps keeps exactly
    every 4th frame although files round their frame time, e.g. 0.0083333)."""
    if not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"resample: fps must be positive, got {fps}")
    n = motion.n_frames
    if n < 2:
        return replace(motion, frame_time=1.0 / fps)
    ratio = motion.fps / fps                       # source frames per target frame
    count = int(math.floor((n - 1) / ratio + 1e-9)) + 1
    u = np.arange(count) * ratio
    i0 = np.clip(np.floor(u).astype(np.int64), 0, n - 2)
    w = np.clip(u - i0, 0.0, 1.0)
    q = motion.quaternions
    rot = quaternion_to_matrix(slerp(q[i0], q[i0 + 1], w[:, None]))
    tr = motion.translations
    trans = (1 - w)[:, None, None] * tr[i0] + w[:, None, None] * tr[i0 + 1]
    return _rereferenced(replace(motion, rotations=rot, translations=trans, frame_time=1.0 / fps))
