"""A skinned (and animated) glTF 2.0 binary: the clips and the writer (`gltf_read` reads one back,
adds clips and runs the validator).

What a diffrig .glb holds (quoted names are sections of the Khronos glTF 2.0 specification):

- **Coordinates.** The mesh's own coordinates, unchanged: no unit or axis conversion. glTF is +Y up,
  right handed, metres ("Coordinate System and Units"); a diffrig humanoid stands +Y up facing +Z,
  which is glTF's own frame.
- **Nodes** ("Nodes and Hierarchy"). Node ``i`` is joint ``i`` for ``i < J``, named exactly as the
  joint; node ``J`` is the mesh node, named ``"mesh"``, with the mesh and the skin and no transform of
  its own. The scene's roots are the mesh node and the root joint (node 0): a skinned mesh node's
  transform and its parents' transforms do not move the skin ("Skins"), so it has none.
- **Bind pose.** Each joint node's translation is its rest position minus its parent's rest position
  (the root's: its rest position); its rotation is the identity (left out, the default) and its scale
  1. So a joint's world matrix in the bind pose is the translation by its rest position, and its
  inverse bind matrix is the translation by minus its rest position ("Skins", "Joint Hierarchy").
  Vertices are stored in the bind pose, and with identity bind rotations an animation's LOCAL rotation
  relative to the bind pose is the node rotation itself.
- **Skin.** ``skins[0]``: ``joints`` = nodes ``0 .. J-1`` in skeleton order, ``skeleton`` = node 0.
- **Attributes** ("Meshes", "Skinned Mesh Attributes"). ``POSITION`` (float32 VEC3, with min/max),
  ``NORMAL`` (float32, unit length), ``TEXCOORD_0`` (float32 VEC2, optional), ``JOINTS_0``
  (UNSIGNED_BYTE for at most 256 joints, else UNSIGNED_SHORT), ``WEIGHTS_0`` (float32, each vertex
  summing to 1, strongest influence first, unused slots weight 0 and joint 0); the triangle indices
  are UNSIGNED_SHORT for at most 65535 vertices, else UNSIGNED_INT (65535 itself would be a primitive
  restart value).
- **Animations** ("Animations"). One glTF animation per `Animation`: one input accessor (its key
  times, with min/max) shared by all its samplers, a LINEAR rotation channel on every joint (unit
  quaternions, signs chosen so that consecutive keys lie in the same hemisphere and the slerp takes
  the short way) and a LINEAR translation channel on the root joint.
- **Binary layout** ("Binary Data Storage", "Data Alignment", "GLB File Format Specification"). One
  buffer (the GLB's BIN chunk) and one buffer view per accessor, each starting on a 4-byte boundary.
  Vertex attribute views have ``target`` ARRAY_BUFFER and ``byteStride`` = the element size; the index
  view ELEMENT_ARRAY_BUFFER and no stride; inverse bind matrix and animation views neither (the spec
  forbids a stride there). All floats are float32.
- **Extras.** ``scenes[0].extras["diffrig"]`` is the caller's ``extras`` dict as JSON, verbatim (the
  viewer reads rig timings and diagnostics from there). ``asset.generator`` is ``"diffrig"``.

Files are written atomically: the whole file is built in memory first (bad input raises before anything
touches the disk), written to a temporary name in the same folder, then renamed over the target.
"""

from __future__ import annotations

import json
import os
import struct
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pygltflib as gl

GENERATOR = "diffrig"
MESH_NAME = "mesh"
SKIN_NAME = "skeleton"

_COMPONENT_TYPE = {np.dtype("<f4"): gl.FLOAT, np.dtype("u1"): gl.UNSIGNED_BYTE,
                   np.dtype("<u2"): gl.UNSIGNED_SHORT, np.dtype("<u4"): gl.UNSIGNED_INT}


# ----------------------------------------------------------------------------------------- clips

def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Animation:
    """One animation clip of the skeleton, sampled at key times and interpolated linearly between them.

    name: the clip's name (unique within a file). times: (F,) key times in seconds, >= 0 and strictly
    increasing ("Animations"). rotations: (F, J, 4) every joint's LOCAL rotation as a quaternion in
    glTF's order (x, y, z, w), relative to the bind pose: all identity (0, 0, 0, 1) is the bind pose.
    With diffrig's convention (bind rotations are the identity) it is the joint node's rotation itself;
    it need not be unit length or hemisphere-consistent (the writer normalises it and flips signs
    between keys).
    root_translation: (F, 3) the root joint's position in mesh coordinates, i.e. its node translation
    (its rest position in the bind pose). Arrays are stored as read-only float64 copies; clips compare
    by identity (compare their arrays to compare contents).
    """

    name: str
    times: np.ndarray
    rotations: np.ndarray
    root_translation: np.ndarray

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("animation: the name must be a non-empty string")
        times, rot, root = _frozen(self.times), _frozen(self.rotations), _frozen(self.root_translation)
        what = f"animation '{self.name}'"
        if times.ndim != 1 or len(times) == 0:
            raise ValueError(f"{what}: times must be a non-empty 1-D array, got shape {times.shape}")
        n = len(times)
        if rot.ndim != 3 or rot.shape[0] != n or rot.shape[2] != 4 or rot.shape[1] == 0:
            raise ValueError(f"{what}: rotations must be (F={n}, J, 4) quaternions (x, y, z, w), "
                             f"got {rot.shape}")
        if root.shape != (n, 3):
            raise ValueError(f"{what}: root_translation must be (F={n}, 3), got {root.shape}")
        if not (np.isfinite(times).all() and np.isfinite(rot).all() and np.isfinite(root).all()):
            raise ValueError(f"{what}: times, rotations and root_translation must be finite")
        if times[0] < 0 or np.any(np.diff(times) <= 0):
            raise ValueError(f"{what}: times must be >= 0 and strictly increasing")
        if np.any(np.linalg.norm(rot, axis=-1) < 1e-12):
            raise ValueError(f"{what}: a rotation quaternion has zero length")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "rotations", rot)
        object.__setattr__(self, "root_translation", root)

    @property
    def n_joints(self) -> int:
        return self.rotations.shape[1]

    @property
    def duration(self) -> float:
        """The last key time, in seconds."""
        return float(self.times[-1])


def quaternion_keys(rotations) -> np.ndarray:
    """(F, J, 4) quaternions (x, y, z, w) → unit float32 keys whose consecutive keys (per joint) have a
    non-negative dot product, so LINEAR (slerp) interpolation takes the short way
    ("Animations": "Interpolation")."""
    q = np.asarray(rotations, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    step = np.where(np.sum(q[1:] * q[:-1], axis=-1) < 0, -1.0, 1.0)          # (F-1, J) vs the previous key
    sign = np.concatenate([np.ones((1, q.shape[1])), np.cumprod(step, axis=0)])  # flips so far
    return (q * sign[..., None]).astype("<f4")


# ------------------------------------------------------------------------------------ validation

def _mesh_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"write_glb: vertices must be a non-empty (V, 3) array, got {v.shape}")
    if not np.isfinite(v.astype(np.float32)).all():
        raise ValueError("write_glb: vertices must be finite (and within float32 range)")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"write_glb: faces must be a non-empty (F, 3) array of triangles, got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"write_glb: faces must be integer vertex indices, got {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"write_glb: face indices must lie in [0, {len(v)})")
    return v, f.astype(np.int64)


def _skeleton_arrays(names, parents, positions) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    names = tuple(names)
    par = np.asarray(parents, dtype=np.int64).reshape(-1)
    pos = np.asarray(positions, dtype=np.float64)
    n = len(names)
    if n == 0 or len(par) != n or pos.shape != (n, 3):
        raise ValueError(f"write_glb: names ({n}), parents ({len(par)}) and positions {pos.shape} must "
                         "describe the same J >= 1 joints")
    if not all(isinstance(s, str) and s for s in names) or len(set(names)) != n:
        raise ValueError("write_glb: joint names must be unique non-empty strings")
    if par[0] != -1 or np.any(par[1:] < 0) or np.any(par[1:] >= np.arange(1, n)):
        raise ValueError("write_glb: joint 0 must be the only root (parent -1) and parents must come "
                         "before their children")
    if not np.isfinite(pos).all():
        raise ValueError("write_glb: joint positions must be finite")
    return names, par, pos


def _check_extras(extras) -> dict | None:
    if extras is None:
        return None
    if not isinstance(extras, dict):
        raise ValueError(f"write_glb: extras must be a dict, got {type(extras).__name__}")
    try:
        return json.loads(json.dumps(extras, allow_nan=False))
    except (TypeError, ValueError) as err:
        raise ValueError(f"write_glb: extras must be JSON-serialisable (no NaN): {err}") from None


def _unit_rows(n: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length; rows of (near) zero length become +Y."""
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 1e-20, n / np.maximum(length, 1e-300), np.array([0.0, 1.0, 0.0]))


def vertex_normals(vertices, faces) -> np.ndarray:
    """(V, 3) unit vertex normals: the sum of the adjacent faces' normals weighted by their areas
    (the un-normalised cross products), counter-clockwise faces facing out. Unused or degenerate
    vertices get +Y."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])   # length = 2 × area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], face_n)
    return _unit_rows(n)


def normalized_influences(joints, weights, n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """(V, 4) joint indices and weights → glTF JOINTS_0 / WEIGHTS_0 ("Skinned Mesh Attributes").

    A joint listed twice in a vertex is merged (weights added); slots are sorted strongest first; the
    weights are scaled to sum to 1 in float32 (the strongest slot absorbs the rounding, so the float32
    values sum to 1 within half an ulp); slots of weight 0 get joint 0. Joints come back as uint8 for at
    most 256 joints, else uint16. Raises ValueError for negative or non-finite weights, indices outside
    [0, n_joints) or a vertex with no weight.
    """
    j = np.asarray(joints)
    w = np.array(weights, dtype=np.float64)
    if j.ndim != 2 or j.shape[1] != 4 or w.shape != j.shape:
        raise ValueError(f"write_glb: joints and weights must both be (V, 4) (at most 4 influences per "
                         f"vertex), got {j.shape} and {w.shape}")
    if not np.issubdtype(j.dtype, np.integer):
        if not (np.isfinite(j).all() and np.all(j == np.round(j))):
            raise ValueError("write_glb: joint indices must be integers")
    j = j.astype(np.int64)
    if j.min() < 0 or j.max() >= n_joints:
        raise ValueError(f"write_glb: joint indices must lie in [0, {n_joints})")
    if not np.isfinite(w).all() or np.any(w < 0):
        raise ValueError("write_glb: weights must be finite and non-negative")
    for a in range(4):
        for b in range(a + 1, 4):
            same = j[:, b] == j[:, a]
            w[same, a] += w[same, b]
            w[same, b] = 0.0
    total = w.sum(axis=1)
    if np.any(total <= 0):
        bad = np.flatnonzero(total <= 0)
        raise ValueError(f"write_glb: {len(bad)} vertices have no joint weight (first: vertex {bad[0]}); "
                         "every vertex needs a positive weight")
    order = np.argsort(-w, axis=1, kind="stable")
    j, w = np.take_along_axis(j, order, axis=1), np.take_along_axis(w, order, axis=1)
    w32 = (w / total[:, None]).astype(np.float32)
    w32[:, 0] = (1.0 - w32[:, 1:].astype(np.float64).sum(axis=1)).astype(np.float32)
    j[w32 == 0] = 0
    return j.astype("u1" if n_joints <= 256 else "<u2"), w32.astype("<f4")


# ---------------------------------------------------------------------------------------- layout

@dataclass(frozen=True)
class _Data:
    """One accessor's values, laid out in a buffer view of their own.

    values: (count, components) in the final dtype; type: the accessor type (SCALAR, VEC2, VEC3, VEC4,
    MAT4); target: the view's target (ARRAY_BUFFER for vertex attributes, which also get a byteStride,
    ELEMENT_ARRAY_BUFFER for indices, None for inverse bind matrices and animation data); bounds: write
    the accessor's min/max (required for POSITION and animation inputs: "Accessor Bounds").
    """

    values: np.ndarray
    type: str
    target: int | None = None
    bounds: bool = False


def _layout(items: list[_Data]) -> tuple[bytes, list[gl.BufferView], list[gl.Accessor]]:
    """Pack the items one after the other, each view starting on a 4-byte boundary ("Data Alignment")."""
    blob, views, accessors = bytearray(), [], []
    for i, item in enumerate(items):
        values = np.ascontiguousarray(item.values)
        raw = values.tobytes()
        stride = values.itemsize * values.shape[1] if item.target == gl.ARRAY_BUFFER else None
        views.append(gl.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(raw), byteStride=stride,
                                   target=item.target))
        blob += raw + b"\0" * (-len(raw) % 4)
        accessor = gl.Accessor(bufferView=i, byteOffset=0, componentType=_COMPONENT_TYPE[values.dtype],
                               normalized=None, count=len(values), type=item.type)
        if item.bounds:
            accessor.min = [v.item() for v in values.min(axis=0)]
            accessor.max = [v.item() for v in values.max(axis=0)]
        accessors.append(accessor)
    return bytes(blob), views, accessors


def _joint_nodes(names, parents, positions) -> list[gl.Node]:
    """Joint nodes in the bind pose: translation = rest position − parent's, identity rotation."""
    parent_pos = np.where(parents[:, None] >= 0, positions[np.maximum(parents, 0)], 0.0)
    local = positions - parent_pos
    children = [[int(c) for c in np.flatnonzero(parents == i)] for i in range(len(names))]
    return [gl.Node(name=names[i], translation=[float(x) for x in local[i]], children=children[i])
            for i in range(len(names))]


def _inverse_bind_matrices(positions) -> np.ndarray:
    """(J, 16) float32 column-major matrices: the translation by −(rest position) ("Skins")."""
    m = np.tile(np.eye(4), (len(positions), 1, 1))
    m[:, :3, 3] = -positions
    return np.transpose(m, (0, 2, 1)).reshape(len(positions), 16).astype("<f4")


def _animation_data(clip: Animation, n_joints: int, first: int) -> tuple[list[_Data], gl.Animation]:
    """A clip's accessors (numbered from `first`: times, one rotation per joint, root translation) and
    its glTF animation: a LINEAR rotation channel per joint and a translation channel on the root."""
    if clip.n_joints != n_joints:
        raise ValueError(f"write_glb: animation '{clip.name}' has rotations for {clip.n_joints} joints, "
                         f"the skeleton has {n_joints}")
    times = clip.times.astype("<f4")
    if np.any(np.diff(times) <= 0):
        raise ValueError(f"write_glb: animation '{clip.name}': key times collide in float32")
    keys = quaternion_keys(clip.rotations)
    items = ([_Data(times[:, None], "SCALAR", bounds=True)]
             + [_Data(keys[:, j], "VEC4") for j in range(n_joints)]
             + [_Data(clip.root_translation.astype("<f4"), "VEC3")])
    samplers = [gl.AnimationSampler(input=first, output=first + 1 + s, interpolation=gl.ANIM_LINEAR)
                for s in range(n_joints + 1)]
    channels = [gl.AnimationChannel(sampler=j, target=gl.AnimationChannelTarget(node=j, path=gl.ROTATION))
                for j in range(n_joints)]
    channels.append(gl.AnimationChannel(sampler=n_joints,
                                        target=gl.AnimationChannelTarget(node=0, path=gl.TRANSLATION)))
    return items, gl.Animation(name=clip.name, channels=channels, samplers=samplers)


def _glb_container(document: dict, blob: bytes) -> bytes:
    """The GLB container ("GLB File Format Specification"): 12-byte header, JSON chunk padded with
    spaces, BIN chunk padded with zeros."""
    text = json.dumps(document, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    data = blob + b"\0" * (-len(blob) % 4)
    length = 12 + 8 + len(text) + 8 + len(data)
    return b"".join([struct.pack("<4sII", b"glTF", 2, length), struct.pack("<I4s", len(text), b"JSON"), text,
                     struct.pack("<I4s", len(data), b"BIN\0"), data])


def encode_glb(vertices, faces, names, parents, positions, joints, weights, *, normals=None,
               animations=(), extras=None, uvs=None) -> bytes:
    """The .glb file's bytes (see `write_glb`); raises ValueError on bad input."""
    v, f = _mesh_arrays(vertices, faces)
    names, par, pos = _skeleton_arrays(names, parents, positions)
    n_joints = len(names)
    j, w = normalized_influences(joints, weights, n_joints)
    if len(j) != len(v):
        raise ValueError(f"write_glb: joints/weights have {len(j)} rows for {len(v)} vertices")
    if normals is None:
        n = vertex_normals(v, f)
    else:
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != v.shape or not np.isfinite(n).all():
            raise ValueError(f"write_glb: normals must be finite and (V, 3) = {v.shape}, got {n.shape}")
        n = _unit_rows(n)
    clips = tuple(animations)
    if not all(isinstance(c, Animation) for c in clips):
        raise ValueError("write_glb: animations must be diffrig.export.Animation objects")
    if len({c.name for c in clips}) != len(clips):
        raise ValueError("write_glb: animation names must be unique")
    extras = _check_extras(extras)

    items = [_Data(v.astype("<f4"), "VEC3", gl.ARRAY_BUFFER, bounds=True),
             _Data(n.astype("<f4"), "VEC3", gl.ARRAY_BUFFER),
             _Data(j, "VEC4", gl.ARRAY_BUFFER),
             _Data(w, "VEC4", gl.ARRAY_BUFFER)]
    attributes = gl.Attributes(POSITION=0, NORMAL=1, JOINTS_0=2, WEIGHTS_0=3)
    if uvs is not None:
        uv = np.asarray(uvs, dtype=np.float64)
        if uv.shape != (len(v), 2) or not np.isfinite(uv).all():
            raise ValueError(f"write_glb: uvs must be finite and (V, 2) = ({len(v)}, 2), got {uv.shape}")
        attributes.TEXCOORD_0 = len(items)
        items.append(_Data(uv.astype("<f4"), "VEC2", gl.ARRAY_BUFFER))
    index_dtype = "<u2" if len(v) <= 65535 else "<u4"
    indices = len(items)
    items.append(_Data(f.reshape(-1, 1).astype(index_dtype), "SCALAR", gl.ELEMENT_ARRAY_BUFFER))
    ibm = len(items)
    items.append(_Data(_inverse_bind_matrices(pos), "MAT4"))
    gltf_clips = []
    for clip in clips:
        clip_items, gltf_clip = _animation_data(clip, n_joints, first=len(items))
        items += clip_items
        gltf_clips.append(gltf_clip)

    blob, views, accessors = _layout(items)
    mesh_node = n_joints
    doc = gl.GLTF2(
        asset=gl.Asset(generator=GENERATOR, version="2.0"),
        scene=0,
        scenes=[gl.Scene(nodes=[mesh_node, 0])],
        nodes=_joint_nodes(names, par, pos) + [gl.Node(name=MESH_NAME, mesh=0, skin=0)],
        meshes=[gl.Mesh(name=MESH_NAME, primitives=[gl.Primitive(attributes=attributes, indices=indices,
                                                                 mode=gl.TRIANGLES)])],
        skins=[gl.Skin(name=SKIN_NAME, inverseBindMatrices=ibm, joints=list(range(n_joints)), skeleton=0)],
        animations=gltf_clips,
        accessors=accessors,
        bufferViews=views,
        buffers=[gl.Buffer(byteLength=len(blob))],
    )
    document = json.loads(doc.to_json(allow_nan=False))   # pygltflib leaves out None and empty values
    if extras is not None:                                # so extras go in afterwards, verbatim
        document["scenes"][0]["extras"] = {"diffrig": extras}
    return _glb_container(document, blob)


def _write_atomically(path: Path, data: bytes) -> None:
    """Write to a fresh temporary name in the same folder, fsync, then rename over `path`."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_glb(path, vertices, faces, names, parents, positions, joints, weights, *, normals=None,
              animations=(), extras=None, uvs=None) -> str:
    """Write a skinned mesh, its skeleton and animation clips as a glTF 2.0 binary; returns the path.

    vertices: (V, 3) bind-pose positions in the mesh's own coordinates; faces: (F, 3) vertex indices,
    counter-clockwise seen from outside; names / parents / positions: the skeleton (joint 0 the only
    root with parent -1, parents before children, positions (J, 3) rest positions in the mesh's
    coordinates); joints / weights: (V, 4) joint indices and non-negative weights, at most 4 influences a
    vertex (unused slots weight 0; duplicates are merged, the weights renormalised, see
    `normalized_influences`). normals: (V, 3), normalised; computed (area-weighted, `vertex_normals`)
    when None. animations: `Animation` clips with unique names. extras: a JSON-able dict stored as
    ``scenes[0].extras["diffrig"]``. uvs: (V, 2) in glTF's convention (origin at the image's top left,
    v down: flip an OBJ's v as 1 - v). The layout is described in this module's docstring.

    Raises ValueError on bad input, before anything is written; the file appears whole or not at all.
    """
    data = encode_glb(vertices, faces, names, parents, positions, joints, weights, normals=normals,
                      animations=animations, extras=extras, uvs=uvs)
    _write_atomically(Path(path), data)
    return str(path)


__all__ = ["Animation", "write_glb", "encode_glb", "vertex_normals", "normalized_influences", "quaternion_keys",
           "GENERATOR"]
