"""Accuracy of a rig against the shared data's ground truth, for benchmarks/bench_rig.py and contact_sheet.py.

- landmark error (rule rigs: MakeHuman's `*_cmu_mb_rig.txt`, and CesiumMan's rig, whose joints
  landmarks.json names): |joint - ground truth| / (mesh Y extent) * 100 per anatomical landmark;
- "torso": distance of the central joints to the ground truth's central chain, same units;
- CD-J2J (artists' rigs), as RigNet (Xu et al. 2020) defines it: the symmetric Chamfer distance
  between the predicted and the ground-truth joint sets, (mean over predicted joints of the distance
  to the nearest ground-truth joint + mean over ground-truth joints of the distance to the nearest
  predicted joint) / 2, here in % of the mesh's largest bounding-box extent; only ground-truth joints
  that carry skin weight count (Quaternius' IK and pole joints carry none);
- the same for Pinocchio's recorded skeleton.out (its "l" joints lie at -X, the character's right).

All positions are in the input mesh's coordinates.
"""

from __future__ import annotations

import functools
import json
import statistics
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
PINOCCHIO = REPO.parent / "shared" / "baselines" / "pinocchio"

# The ground truth's central chain per convention (root to head), for the "torso" error
CENTRAL_CHAIN = {"cmu_mb": ("Hips", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head", "Head_end"),
                 "cesium": ("Skeleton_torso_joint_1", "Skeleton_torso_joint_2", "torso_joint_3",
                            "Skeleton_neck_joint_1", "Skeleton_neck_joint_2")}
TORSO_JOINTS = ("spine", "chest", "neck", "head")
PINOCCHIO_TORSO = {"back": 1, "shoulders": 0, "head": 3}  # its central joints besides the hips (2)

# Pinocchio's 18-joint skeleton.out, index per anatomical landmark. Its "l" joints (4-7, 12-14) lie at
# -X, which is the character's RIGHT (characters face +Z, left at +X); check_pinocchio_sides() verifies it.
PINOCCHIO_LANDMARKS = {"hips": 2, "left_hip": 8, "left_knee": 9, "left_ankle": 10, "right_hip": 4,
                       "right_knee": 5, "right_ankle": 6, "left_shoulder": 15, "left_elbow": 16,
                       "right_shoulder": 12, "right_elbow": 13}


# ------------------------------------------------------------------------------------------- inputs

def read_obj(path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) and triangles (m, 3) of a mesh file, in the file's coordinates and vertex
    order (diffrig's own reader)."""
    from diffrig.mesh import read_arrays

    return read_arrays(str(path))


def extents(vertices, faces) -> np.ndarray:
    """Bounding-box size (3,) of the vertices that the faces use (all vertices where there are none)."""
    v = np.asarray(vertices)
    used = v[np.unique(faces)] if len(faces) else v
    return np.ptp(used, axis=0)


@functools.lru_cache(maxsize=None)
def read_gt(path: str):
    """The ground-truth rig of a RigNet `*_rig.txt`: (Skeleton, skin {vertex: [(joint, weight), ...]})."""
    import diffrig

    return diffrig.read_rignet(path)


@functools.lru_cache(maxsize=None)
def _landmarks() -> dict:
    """landmarks.json, read once."""
    return json.loads((DATA / "landmarks.json").read_text())


def landmark_order() -> list[str]:
    """The anatomical landmarks of landmarks.json, in its order."""
    return list(_landmarks()["landmarks"])


def convention_of(sk) -> str | None:
    """The landmarks.json convention whose every joint the skeleton has, or None."""
    names = set(sk.names)
    for conv, joints in _landmarks()["conventions"].items():
        if all(j in names for j in joints.values()):
            return conv
    return None


def weighted_joints(sk, skin: dict) -> tuple[list[str], np.ndarray]:
    """Names and positions of the ground-truth joints that carry some skin weight (all where no skin)."""
    used = {j for infl in skin.values() for j, w in infl if w > 0}
    keep = [i for i, n in enumerate(sk.names) if n in used] if used else list(range(len(sk)))
    return [sk.names[i] for i in keep], np.asarray(sk.positions)[keep]


# ----------------------------------------------------------------------------------------- measures

def chamfer_j2j(pred, gt) -> float:
    """RigNet's CD-J2J between two joint sets (k, 3) and (m, 3): the mean nearest-neighbour distance
    from each set to the other, the two means averaged (in the points' units)."""
    a, b = np.asarray(pred, np.float64).reshape(-1, 3), np.asarray(gt, np.float64).reshape(-1, 3)
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return float((d.min(axis=1).mean() + d.min(axis=0).mean()) / 2.0)


def landmark_errors(joints: dict, gt: dict, y_extent: float) -> dict:
    """|joints[lm] - gt[lm]| / y_extent * 100 for every landmark both name."""
    return {lm: float(np.linalg.norm(np.subtract(joints[lm], gt[lm])) / y_extent * 100.0)
            for lm in gt if lm in joints}


def torso_errors(joints: dict, sk, chain, y_extent: float, names=TORSO_JOINTS) -> dict:
    """Distance of each joint of `names` to the ground truth's central chain (a polyline through the
    joints `chain` of `sk`), % of the height."""
    P = np.asarray(sk.positions)[[sk.index(n) for n in chain]]
    a, b = P[:-1], P[1:]
    out = {}
    for n in names:
        p = np.asarray(joints[n], np.float64)
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30), 0, 1)
        out[n] = float(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min() / y_extent * 100)
    return out


# ---------------------------------------------------------------------------------------- Pinocchio

def read_pinocchio_skeleton(name: str, root: Path = PINOCCHIO) -> dict | None:
    """Pinocchio's recorded skeleton.out for a mesh as {index: [x, y, z, parent]}, or None if absent."""
    path = root / name / "skeleton.out"
    if not path.exists():
        return None
    pts = {}
    for line in path.read_text().split("\n"):
        t = line.split()
        if len(t) >= 4:
            pts[int(t[0])] = [float(x) for x in t[1:4]] + [int(t[4]) if len(t) > 4 else -1]
    return pts


def check_pinocchio_sides(pts: dict) -> bool:
    """True if the joints mapped to the character's left (+X) really have larger x than their right twins."""
    pairs = [("left_hip", "right_hip"), ("left_knee", "right_knee"), ("left_ankle", "right_ankle"),
             ("left_shoulder", "right_shoulder"), ("left_elbow", "right_elbow")]
    return all(pts[PINOCCHIO_LANDMARKS[a]][0] > pts[PINOCCHIO_LANDMARKS[b]][0] for a, b in pairs)


def pinocchio_ran(entry: dict | None) -> bool:
    """Whether a results.json entry records a Pinocchio run that produced a skeleton (ok or wrong)."""
    s = str((entry or {}).get("status") or "")
    return s.startswith("ok") or s.startswith("ran")


# ------------------------------------------------------------------------------------------ outcome

def doubts_of(diag: dict | None) -> list[str]:
    """The one-line doubts a rig's diagnostics hold: their top-level "doubts" list where there is one,
    else every "doubts" list found in the stages' nested dicts, in order, without repeats."""
    found: list = []

    def walk(d: dict) -> None:
        for k, v in d.items():
            if k == "doubts":
                found.extend([v] if isinstance(v, str) else list(v or []))
            elif isinstance(v, dict):
                walk(v)

    if isinstance(diag, dict):
        top = diag.get("doubts")
        if top is not None:
            found.extend([top] if isinstance(top, str) else list(top))
        else:
            walk(diag)
    return list(dict.fromkeys(str(d) for d in found))


def outcome_correct(char, status: str) -> bool:
    """Whether the outcome is the expected one: a humanoid rigged, or a non-humanoid refused (the open
    half-bodies may be either rigged or refused)."""
    if status == "ok":
        return char.humanoid
    if status.startswith("refused"):
        return not char.humanoid or char.expected.startswith("a clear error")
    return False


def short_message(msg: str, path) -> str:
    """The exception's message without the mesh path it starts with."""
    msg = str(msg).splitlines()[0] if str(msg) else ""
    for p in (str(path), Path(path).name):
        if msg.startswith(p + ": "):
            return msg[len(p) + 2:]
    return msg


def pinocchio_correct(char, entry: dict | None) -> bool | None:
    """Whether Pinocchio's recorded outcome is the expected one: a humanoid rigged ("ok", welded or
    not), or a non-humanoid stopped with an error message (not a crash); None where it has no record."""
    if not entry:
        return None
    s = str(entry.get("status") or "")
    if s.startswith("ok"):
        return char.humanoid
    if s.startswith("ran"):
        return False
    return not char.humanoid and "segfault" not in s.split("(")[0] and not s.startswith("crash")


# ------------------------------------------------------------------------------------------ summary

def _landmark_block(joints: dict, gt: dict, order: list, y_extent: float) -> dict:
    """Landmark errors in landmarks.json's order, with their mean and maximum."""
    err = landmark_errors(joints, gt, y_extent)
    return {"per_landmark": {lm: err[lm] for lm in order if lm in err},
            "mean": statistics.fmean(err.values()), "max": max(err.values())}


def evaluate(char, joints: dict | None, ext: np.ndarray, pinocchio_entry: dict | None = None) -> dict:
    """Accuracy of one character: our joints {name: xyz} (None if not rigged) and Pinocchio's recorded
    skeleton against the character's ground-truth rig; `ext` is the mesh's bounding-box size."""
    out: dict = {}
    if char.rig is None:
        return out
    sk, skin = read_gt(str(char.rig))
    pts = read_pinocchio_skeleton(char.name) if pinocchio_ran(pinocchio_entry) else None
    y_extent, big = float(ext[1]), float(np.max(ext))
    conv = convention_of(sk)
    if conv is not None:
        lms = _landmarks()["conventions"][conv]
        gt = {lm: [float(c) for c in sk.positions[sk.index(j)]] for lm, j in lms.items()}
        order = [lm for lm in landmark_order() if lm in gt]
        lm_out: dict = {"convention": conv, "landmarks": order}
        if joints:
            lm_out["ours"] = _landmark_block(joints, gt, order, y_extent)
            if conv in CENTRAL_CHAIN and all(n in joints for n in TORSO_JOINTS):
                lm_out["torso"] = torso_errors(joints, sk, CENTRAL_CHAIN[conv], y_extent)
                lm_out["torso_mean"] = statistics.fmean(lm_out["torso"].values())
        if pts is not None:
            lm_out["pinocchio_sides_verified"] = check_pinocchio_sides(pts)
            pin = {lm: pts[i][:3] for lm, i in PINOCCHIO_LANDMARKS.items()}
            lm_out["pinocchio"] = _landmark_block(pin, gt, order, y_extent)
            if conv in CENTRAL_CHAIN:
                lm_out["pinocchio_torso"] = torso_errors({n: pts[i][:3] for n, i in PINOCCHIO_TORSO.items()}, sk,
                                                         CENTRAL_CHAIN[conv], y_extent, tuple(PINOCCHIO_TORSO))
                lm_out["pinocchio_torso_mean"] = statistics.fmean(lm_out["pinocchio_torso"].values())
        out["landmarks"] = lm_out
    if not char.rule_rig:
        names, gtp = weighted_joints(sk, skin)
        cd: dict = {"gt_joints": len(names), "gt_joints_all": len(sk), "extent": big}
        if joints:
            cd["ours"] = chamfer_j2j(list(joints.values()), gtp) / big * 100.0
            cd["ours_joints"] = len(joints)
        if pts is not None:
            cd["pinocchio"] = chamfer_j2j([p[:3] for p in pts.values()], gtp) / big * 100.0
        out["cd_j2j"] = cd
    return out


def _self_check() -> None:
    """CD-J2J on hand-made joint sets with known answers."""
    a = [[0, 0, 0], [1, 0, 0]]
    b = [[0, 0, 0], [1, 0, 0], [1, 2, 0]]
    # a→b: 0, 0 (mean 0); b→a: 0, 0, 2 (mean 2/3): (0 + 2/3) / 2 = 1/3
    assert abs(chamfer_j2j(a, b) - 1 / 3) < 1e-12
    assert abs(chamfer_j2j(b, a) - 1 / 3) < 1e-12
    assert chamfer_j2j(a, a) == 0.0
    # a shifted by (0, 0, 0.5): every nearest distance 0.5
    assert abs(chamfer_j2j(a, np.add(a, [0, 0, 0.5])) - 0.5) < 1e-12
    # one point against three at distances 3, 4, 5: (3 + (3 + 4 + 5) / 3) / 2 = 3.5
    assert abs(chamfer_j2j([[0, 0, 0]], [[3, 0, 0], [0, 4, 0], [0, 0, 5]]) - 3.5) < 1e-12
    print("chamfer_j2j self-check:", chamfer_j2j(a, b), chamfer_j2j(a, np.add(a, [0, 0, 0.5])),
          chamfer_j2j([[0, 0, 0]], [[3, 0, 0], [0, 4, 0], [0, 0, 5]]))


if __name__ == "__main__":
    _self_check()
