"""Reading a skinned glTF back (`read_glb`), adding clips to a diffrig .glb (`add_animations`), and
running the Khronos glTF validator on a file (`validate`).

The reader takes any skinned glTF (first node with a mesh and a skin), and a diffrig file in full;
what a diffrig .glb holds is described in `gltf`, the writer.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pygltflib as gl

from ..motion.rotations import quaternion_to_matrix
from .gltf import GENERATOR, Animation, write_glb

VALIDATOR_SCRIPT = Path(__file__).resolve().parents[3] / "viewer" / "scripts" / "validate-gltf.mjs"

_IDENTITY_QUATERNION = np.array([0.0, 0.0, 0.0, 1.0])
_COMPONENT_DTYPE = {gl.BYTE: np.dtype("i1"), gl.UNSIGNED_BYTE: np.dtype("u1"), gl.SHORT: np.dtype("<i2"),
                    gl.UNSIGNED_SHORT: np.dtype("<u2"), gl.UNSIGNED_INT: np.dtype("<u4"),
                    gl.FLOAT: np.dtype("<f4")}
_N_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


# --------------------------------------------------------------------------------------- reading

def _buffer_bytes(doc: gl.GLTF2, index: int) -> bytes:
    uri = doc.buffers[index].uri
    if uri is None:
        blob = doc.binary_blob()
        if blob is None:
            raise ValueError("read_glb: buffer without a uri and no GLB BIN chunk")
        return blob
    if uri.startswith("data:"):
        return doc.decode_data_uri(uri)
    return (Path(getattr(doc, "_path", ".")) / uri).read_bytes()


def _read_accessor(doc: gl.GLTF2, index: int, buffers: dict) -> np.ndarray:
    """An accessor's values as a (count, components) array (float for normalised integers)."""
    acc = doc.accessors[index]
    if acc.sparse is not None and acc.sparse.count:
        raise ValueError(f"read_glb: sparse accessor {index} is not supported")
    dtype, n = _COMPONENT_DTYPE[acc.componentType], _N_COMPONENTS[acc.type]
    if acc.bufferView is None:
        return np.zeros((acc.count, n), dtype=dtype)
    view = doc.bufferViews[acc.bufferView]
    if view.buffer not in buffers:
        buffers[view.buffer] = _buffer_bytes(doc, view.buffer)
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    stride = view.byteStride or dtype.itemsize * n
    values = np.ndarray((acc.count, n), dtype=dtype, buffer=buffers[view.buffer], offset=start,
                        strides=(stride, dtype.itemsize)).copy()
    if acc.normalized and dtype.kind in "iu":
        values = np.maximum(values / np.iinfo(dtype).max, -1.0)
    return values


def _local_matrix(node: gl.Node) -> np.ndarray:
    """A node's local 4×4 matrix: its `matrix` (column-major) or T · R · S ("Transformations")."""
    if node.matrix is not None:
        return np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T
    m = np.eye(4)
    if node.rotation is not None:
        m[:3, :3] = quaternion_to_matrix(node.rotation)
    if node.scale is not None:
        m[:3, :3] = m[:3, :3] * np.asarray(node.scale, dtype=np.float64)[None, :]
    if node.translation is not None:
        m[:3, 3] = node.translation
    return m


def _node_parents(doc: gl.GLTF2) -> list[int]:
    parent = [-1] * len(doc.nodes)
    for i, node in enumerate(doc.nodes):
        for c in node.children or []:
            parent[c] = i
    return parent


def _world_matrices(doc: gl.GLTF2, parent: list[int]) -> list[np.ndarray]:
    world: list[np.ndarray | None] = [None] * len(doc.nodes)

    def resolve(i: int) -> np.ndarray:
        chain = []
        while i >= 0 and world[i] is None:
            chain.append(i)
            i = parent[i]
        m = np.eye(4) if i < 0 else world[i]
        for k in reversed(chain):
            m = world[k] = m @ _local_matrix(doc.nodes[k])
        return world[chain[0]] if chain else m

    return [resolve(i) for i in range(len(doc.nodes))]


def _read_animation(doc, k: int, joint_of: dict, root: int, rest_root, buffers) -> Animation | None:
    """One glTF animation as an `Animation` (rotation channels of joints, the root's translation);
    other channels are ignored; None when it animates none of the joints."""
    anim = doc.animations[k]
    used = [ch for ch in anim.channels
            if ch.target.node in joint_of and (ch.target.path == gl.ROTATION
                                               or (ch.target.path == gl.TRANSLATION
                                                   and joint_of[ch.target.node] == root))]
    if not used:
        return None
    samplers = [anim.samplers[ch.sampler] for ch in used]
    if any((s.interpolation or gl.ANIM_LINEAR) != gl.ANIM_LINEAR for s in samplers):
        raise ValueError(f"read_glb: animation '{anim.name}' is not LINEAR (not a diffrig clip)")
    inputs = {s.input for s in samplers}
    key_times = [_read_accessor(doc, i, buffers)[:, 0] for i in sorted(inputs)]
    if any(len(t) != len(key_times[0]) or np.any(t != key_times[0]) for t in key_times):
        raise ValueError(f"read_glb: animation '{anim.name}': channels with different key times "
                         "(not a diffrig clip)")
    times = key_times[0].astype(np.float64)
    rot = np.tile(_IDENTITY_QUATERNION, (len(times), len(joint_of), 1))
    root_t = np.tile(np.asarray(rest_root, dtype=np.float64), (len(times), 1))
    for ch, s in zip(used, samplers):
        values = _read_accessor(doc, s.output, buffers).astype(np.float64)
        if ch.target.path == gl.ROTATION:
            rot[:, joint_of[ch.target.node]] = values
        else:
            root_t[:] = values
    return Animation(anim.name or f"animation_{k}", times, rot, root_t)


def read_glb(path) -> dict:
    """Read a skinned glTF (.glb or .gltf; first node with a mesh and a skin, its first primitive).

    Returns a dict: ``vertices`` (V, 3) float32, ``faces`` (F, 3) int64, ``normals`` (V, 3) float32 or
    None, ``uvs`` (V, 2) float32 or None, ``joints`` (V, 4) int64 (JOINTS_0), ``weights`` (V, 4) float32
    (WEIGHTS_0); the skin's joints in skin order: ``names`` (tuple of str), ``parents`` (tuple of int, -1
    for a joint with no joint above it), ``positions`` (J, 3) float64 world positions in the bind pose,
    ``world_matrices`` (J, 4, 4) and ``inverse_bind_matrices`` (J, 4, 4) float64 acting on column vectors
    (``M @ [x, y, z, 1]``); ``animations``: a tuple of `Animation` (joint rotation channels, the root's
    translation channel; joints without a channel keep their rest rotation, which for a diffrig file is
    the identity); ``extras``: ``scenes[0].extras["diffrig"]`` or None; ``generator``: asset.generator.
    """
    doc = gl.GLTF2.load(str(path))
    if doc is None:
        raise ValueError(f"read_glb: {path} is not a glTF file")
    skinned = [i for i, node in enumerate(doc.nodes) if node.mesh is not None and node.skin is not None]
    if not skinned:
        raise ValueError(f"read_glb: {path} has no skinned mesh node")
    node = doc.nodes[skinned[0]]
    prim = doc.meshes[node.mesh].primitives[0]
    skin = doc.skins[node.skin]
    buffers: dict = {}

    def attribute(name: str):
        index = getattr(prim.attributes, name, None)
        return None if index is None else _read_accessor(doc, index, buffers)

    vertices = attribute("POSITION").astype(np.float32)
    faces = (np.arange(len(vertices)) if prim.indices is None
             else _read_accessor(doc, prim.indices, buffers)[:, 0]).astype(np.int64).reshape(-1, 3)
    normals, uvs = attribute("NORMAL"), attribute("TEXCOORD_0")

    node_parent = _node_parents(doc)
    world = _world_matrices(doc, node_parent)
    joint_nodes = list(skin.joints)
    joint_of = {n: j for j, n in enumerate(joint_nodes)}

    def joint_parent(n: int) -> int:
        n = node_parent[n]
        while n >= 0 and n not in joint_of:
            n = node_parent[n]
        return joint_of.get(n, -1)

    parents = tuple(joint_parent(n) for n in joint_nodes)
    world_j = np.stack([world[n] for n in joint_nodes])
    ibm = (np.tile(np.eye(4), (len(joint_nodes), 1, 1)) if skin.inverseBindMatrices is None else
           _read_accessor(doc, skin.inverseBindMatrices, buffers)[:len(joint_nodes)]
           .astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1))
    root = parents.index(-1)
    rest_root = doc.nodes[joint_nodes[root]].translation or [0.0, 0.0, 0.0]
    clips = [_read_animation(doc, k, joint_of, root, rest_root, buffers) for k in range(len(doc.animations))]
    scene = doc.scenes[doc.scene or 0] if doc.scenes else None
    extras = (scene.extras or {}).get("diffrig") if scene is not None else None
    return {
        "vertices": vertices,
        "faces": faces,
        "normals": None if normals is None else normals.astype(np.float32),
        "uvs": None if uvs is None else uvs.astype(np.float32),
        "joints": attribute("JOINTS_0").astype(np.int64),
        "weights": attribute("WEIGHTS_0").astype(np.float32),
        "names": tuple(doc.nodes[n].name for n in joint_nodes),
        "parents": parents,
        "positions": world_j[:, :3, 3].copy(),
        "world_matrices": world_j,
        "inverse_bind_matrices": ibm,
        "animations": tuple(c for c in clips if c is not None),
        "extras": extras,
        "generator": doc.asset.generator if doc.asset else None,
    }


def _merge_clips(old: tuple, new: tuple, replace_same_name: bool, path) -> tuple:
    if len({c.name for c in new}) != len(new):
        raise ValueError("add_animations: the new animations' names must be unique")
    merged = list(old)
    names = [c.name for c in merged]
    for clip in new:
        if clip.name not in names:
            merged.append(clip)
            names.append(clip.name)
        elif replace_same_name:
            merged[names.index(clip.name)] = clip
        else:
            raise ValueError(f"add_animations: {path} already has an animation '{clip.name}' "
                             "(pass replace_same_name=True to replace it)")
    return tuple(merged)


def add_animations(path, animations, *, replace_same_name=True) -> str:
    """Rewrite a diffrig .glb (one `write_glb` wrote) with more clips, atomically; returns the path.

    A clip whose name the file already has replaces it in place when `replace_same_name`, else raises
    ValueError; other clips are appended. Mesh, skeleton, weights, normals, uvs and extras are kept.
    """
    rig = read_glb(path)
    if not str(rig["generator"] or "").startswith(GENERATOR):
        raise ValueError(f"add_animations: {path} was not written by diffrig (generator "
                         f"{rig['generator']!r}); only diffrig files can be rewritten without loss")
    clips = _merge_clips(rig["animations"], tuple(animations), replace_same_name, path)
    return write_glb(path, rig["vertices"], rig["faces"], rig["names"], rig["parents"], rig["positions"],
                     rig["joints"], rig["weights"], normals=rig["normals"], uvs=rig["uvs"],
                     animations=clips, extras=rig["extras"])


# ------------------------------------------------------------------------------------ validation

def validate(path, *, script=None, timeout_s: float = 120.0) -> dict:
    """Run the Khronos glTF validator (``node viewer/scripts/validate-gltf.mjs PATH``) on a .glb/.gltf.

    Returns ``{"errors": n, "warnings": n, "infos": n, "hints": n, "messages": [...], "truncated": bool,
    "info": {...}}``: the report's counts, its messages (dicts with ``code``, ``message``, ``severity``
    0 error / 1 warning / 2 info / 3 hint, ``pointer``) and its ``info`` section. Raises RuntimeError with
    a clear message when node, the script or the npm package gltf-validator (``npm ci`` in viewer/) is
    missing, or when the validator cannot read the file at all.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"validate: {path} not found")
    script = Path(script) if script is not None else VALIDATOR_SCRIPT
    node = shutil.which("node")
    if node is None:
        raise RuntimeError("validate: `node` (Node.js >= 18) is not on PATH; the Khronos glTF validator "
                           "runs in Node.js")
    if not script.is_file():
        raise RuntimeError(f"validate: the validator script {script} is missing (it is part of the "
                           "diffrig source tree: viewer/scripts/validate-gltf.mjs)")
    try:
        proc = subprocess.run([node, str(script), str(path)], capture_output=True, text=True,
                              timeout=timeout_s)
    except subprocess.TimeoutExpired:
        message = f"validate: the glTF validator took longer than {timeout_s:g} s on {path}"
        raise RuntimeError(message) from None
    if proc.returncode != 0:
        raise RuntimeError(f"validate: {proc.stderr.strip()[-1000:] or f'exit status {proc.returncode}'}")
    try:
        report = json.loads(proc.stdout)
    except json.JSONDecodeError:
        raise RuntimeError(f"validate: the validator script printed no JSON report for {path}") from None
    issues = report.get("issues", {})
    return {"errors": int(issues.get("numErrors", 0)), "warnings": int(issues.get("numWarnings", 0)),
            "infos": int(issues.get("numInfos", 0)), "hints": int(issues.get("numHints", 0)),
            "messages": list(issues.get("messages", [])), "truncated": bool(issues.get("truncated", False)),
            "info": report.get("info", {})}


__all__ = ["read_glb", "add_animations", "validate", "VALIDATOR_SCRIPT"]
