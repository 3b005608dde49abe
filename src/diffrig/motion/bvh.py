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

import numpy as np

from ..skeleton import children_of
from .rotations import (AXES, euler_to_matrix, forward_kinematics, matrix_to_euler, matrix_to_quaternion,
                        quaternion_to_matrix, slerp)
from .up_axis import UNIT_SCALES, detect_up_and_units, to_project_frame

# also importable from here: rotation maths from `rotations`, up-axis and units detection from `up_axis`
from .rotations import axis_rotation  # noqa: F401
from .up_axis import (DETECTED_UNITS, TYPICAL_HEIGHT_M, UP_ROTATIONS, BodyParts, Detection,  # noqa: F401
                      body_parts)

CHANNEL_NAMES = tuple(a + k for k in ("position", "rotation") for a in AXES)
_CANONICAL = {c.lower(): c for c in CHANNEL_NAMES}


class BVHError(ValueError):
    """A malformed BVH file: one line, `"{path}: {problem}"`."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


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
        return children_of(self.parents)

    def global_pose(self, frames=None):
        """Global positions (F', J, 3) and rotations (F', J, 3, 3) of the given frames (numpy FK)."""
        sel = slice(None) if frames is None else frames
        return forward_kinematics(self.parents, self.translations[sel], self.rotations[sel])

    def rest_positions(self) -> np.ndarray:
        """(J, 3) global rest positions (all rotations zero, the root at its offset), metres."""
        return forward_kinematics(self.parents, self.offsets, np.broadcast_to(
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
