"""Retargeting: a BVH clip onto a rigged character, with its proportions and clean foot contacts.

Three steps, each usable alone:

1. **Rest alignment and rotation transfer** (`transfer`). Source and target are put in
   correspondence through the template's joint names (`names.map_clip` for the clip, the same map
   for a target that does not use the template's names). For every mapped target joint j with
   source joint s, a constant *rest offset* Q_j rotates the target's rest bone directions onto the
   source's rest bone directions (Kabsch on the directions to all mapped children; the minimal
   rotation for one child). The target's global rotation is then G_t(j) = G_s(s) Q_j, so each target
   bone points where its source bone points in every frame, whatever the two rest poses are (T-pose
   onto A-pose and back, or Rokoko's folded rest). Unmapped joints follow their parent. The root
   trajectory is the source hips' path scaled by the leg-length ratio, standing on the target's
   floor and starting at the target's rest position.
2. **Foot contacts** (`contacts`, see `contacts.py`): each source foot joint (ankle = heel, toe)
   has its own contacts: planted where it is near its lowest height and slower than 5 % of the
   actor's height per second (thresholds in seconds and heights, so any frame rate).
3. **Inverse kinematics** (`solve_ik`, see `analytic_ik.py` and `ik.py`): each foot joint's goal
   is its free path (the source's ankle path relative to the hip, scaled by leg length; the toe
   keeps the foot's transferred direction) pulled onto its anchor while planted, the hold fading
   in and out over `contacts.RAMP_S`; a planted toe makes the heel pivot about it (heel-off). The root drops where
   a held foot is out of reach; analytic two-bone IK puts ankles (and wrists, on their scaled
   source paths) on their goals and aims the toes, keeping toe ends above the floor; a batched
   Gauss–Newton polish in JAX solves the leg-frames the analytic pose leaves off their goals; what
   is still under the floor (a clip whose legs do not map) lifts the root. Only rotations and the
   root's height change, so bone lengths stay exact.

Everything is in the target's coordinates (the character's mesh units, +Y up); rotations are local
to the bind pose (identity = bind pose), as diffrig's glTF writes them.
"""

from __future__ import annotations

import os
import weakref
from dataclasses import dataclass, field

import numpy as np

from ..skeleton import children_of, humanoid
from . import analytic_ik
from . import contacts as C
from .bvh import Motion
from .contacts import detect
from .names import map_clip, map_joints
from .rotations import forward_kinematics, matrix_to_quaternion, rotation_between, rotvec_matrix

FEET = ("left_ankle", "left_toe", "right_ankle", "right_toe")
FLOOR_JOINTS = ("left_ankle", "left_toe", "left_toe_end", "right_ankle", "right_toe", "right_toe_end")
EFFECTORS = ("left_wrist", "right_wrist", "left_ankle", "right_ankle")
LIMB_ROOTS = ("left_shoulder", "right_shoulder", "left_hip", "right_hip")  # where each effector's limb starts
IK_JOINTS = ("left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle",
             "left_shoulder", "left_elbow", "right_shoulder", "right_elbow")


@dataclass(frozen=True)
class Target:
    """The character: joint tree at its bind pose, its floor height and standing height (mesh units),
    all in an upright frame (+Y up, facing +Z). upright: the rotation from the character file's
    frame to that one (identity unless the mesh was rigged with fix_orientation);
    `Retargeted.to_animation(target.upright)` writes a result back in the file's frame."""

    names: tuple[str, ...]
    parents: tuple[int, ...]
    positions: np.ndarray
    floor: float
    height: float
    upright: np.ndarray = field(default_factory=lambda: np.eye(3))

    @property
    def offsets(self) -> np.ndarray:
        p = np.asarray(self.parents)
        return self.positions - np.where(p[:, None] >= 0, self.positions[np.maximum(p, 0)], 0.0)

    @classmethod
    def from_rig(cls, rig) -> "Target":
        """From a `diffrig.Rig` (skeleton in the mesh's input coordinates, turned upright if the
        mesh was rigged with fix_orientation)."""
        sk = rig.skeleton
        return cls._upright(sk.names, sk.parents, sk.positions, rig.mesh.to_input(rig.mesh.vertices),
                            rig.mesh.rotation)

    @classmethod
    def from_glb(cls, data: dict) -> "Target":
        """From `diffrig.export.read_glb`'s dict: skeleton, and floor/height from the mesh; a
        character rigged with fix_orientation carries its rotation to upright in the extras
        (``upright_rotation``), and is turned upright here."""
        r = np.asarray((data.get("extras") or {}).get("upright_rotation", np.eye(3)), np.float64)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6):
            raise ValueError("extras.diffrig.upright_rotation is not a 3×3 rotation")
        return cls._upright(data["names"], [int(p) for p in data["parents"]], data["positions"],
                            data["vertices"], r)

    @classmethod
    def _upright(cls, names, parents, positions, vertices, rotation) -> "Target":
        """The target from a skeleton and mesh in the file's frame, turned upright by `rotation`."""
        r = np.asarray(rotation, np.float64)
        y = (np.asarray(vertices, np.float64) @ r.T)[:, 1]
        return cls(tuple(names), tuple(parents), np.asarray(positions, np.float64) @ r.T,
                   float(y.min()), float(np.ptp(y)), r)


@dataclass(frozen=True)
class Retargeted:
    """A clip on the target: local rotations (F, J, 3, 3) relative to the bind pose, the root's
    position (F, 3) in target coordinates, frame_time; contacts (F, 4) the source foot joints
    (FEET) in contact (`contacts.detect`); info: what was mapped, scales, solver statistics."""

    name: str
    names: tuple[str, ...]
    parents: tuple[int, ...]
    rotations: np.ndarray
    root: np.ndarray
    frame_time: float
    contacts: np.ndarray
    info: dict = field(default_factory=dict)

    def positions(self, target: Target) -> np.ndarray:
        """(F, J, 3) global joint positions (numpy forward kinematics)."""
        return forward_kinematics(self.parents, target.offsets, self.rotations, self.root)[0]

    def to_animation(self, upright=None):
        """A `diffrig.export.Animation` (quaternions x, y, z, w; times from 0). upright: the
        target's `Target.upright`; the tracks are then expressed in the character file's frame
        (each rotation conjugated, the root path rotated back)."""
        from ..export import Animation  # pygltflib: not for the differentiable retargeting's users

        rot, root = self.rotations, self.root
        if upright is not None and not np.allclose(upright, np.eye(3)):
            r = np.asarray(upright, np.float64)
            rot = np.einsum("ba,fjbc,cd->fjad", r, rot, r)  # Rᵀ Q R
            root = root @ r
        times = np.arange(len(self.root)) * self.frame_time
        return Animation(self.name, times, matrix_to_quaternion(rot), root)

    def to_motion(self, target: Target):
        """A `Motion` on the target skeleton (for `write_bvh`), in target units."""
        J = len(self.names)
        channels = tuple(("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
                         if j == 0 else ("Zrotation", "Yrotation", "Xrotation") for j in range(J))
        trans = np.broadcast_to(target.offsets, (len(self.root), J, 3)).copy()
        trans[:, 0] = self.root
        return Motion(self.names, self.parents, target.offsets, channels, (False,) * J,
                      self.rotations, trans, self.frame_time, source=self.name)


# ----------------------------------------------------------------------------------------- mapping
def correspondence(target: Target, motion, user_map=None) -> tuple[np.ndarray, dict]:
    """Per target joint, the source joint index (-1 for none), and the template-name maps."""
    src = map_clip(motion, user_map=user_map)
    template = humanoid().names
    if set(template) <= set(target.names):
        tgt = {n: n for n in template}
    else:
        tm = map_joints(target.names, target.parents, target.offsets, positions=target.positions)
        tgt = {k: v for k, v in tm.as_dict().items() if v is not None}
    s_index = {n: i for i, n in enumerate(motion.names)}
    out = np.full(len(target.names), -1)
    for t_name, s_name in src.as_dict().items():
        if s_name is not None and t_name in tgt:
            out[target.names.index(tgt[t_name])] = s_index[s_name]
    return out, {"source": src, "target": tgt}


_REST: dict = {}


def _rest_of(motion) -> np.ndarray:
    """motion.rest_positions(), kept for the last clip asked (several steps need it)."""
    ref = _REST.get("motion")
    if ref is None or ref() is not motion:
        _REST.update(motion=weakref.ref(motion), rest=motion.rest_positions())
    return _REST["rest"]


def _kabsch(a, b) -> np.ndarray:
    """Rotation R minimising Σ |R a_i - b_i|² for unit direction rows a, b."""
    U, _, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rest_offsets(target: Target, motion, src_of: np.ndarray) -> np.ndarray:
    """(J, 3, 3) Q_j: target rest bone directions → source rest bone directions (identity if unmapped).

    Directions go from a joint to each of its mapped descendants that is the first mapped joint on
    its branch."""
    rest_s = _rest_of(motion)
    ch = children_of(target.parents)
    Q = np.broadcast_to(np.eye(3), (len(target.names), 3, 3)).copy()
    for j in range(len(target.names)):
        if src_of[j] < 0:
            continue
        pairs, stack = [], list(ch[j])
        while stack:
            c = stack.pop()
            if src_of[c] >= 0:
                dt = target.positions[c] - target.positions[j]
                ds = rest_s[src_of[c]] - rest_s[src_of[j]]
                if np.linalg.norm(dt) > 1e-9 and np.linalg.norm(ds) > 1e-9:
                    pairs.append((dt / np.linalg.norm(dt), ds / np.linalg.norm(ds)))
            else:
                stack.extend(ch[c])
        if len(pairs) == 1:
            Q[j] = rotation_between(*pairs[0])
        elif len(pairs) > 1:
            Q[j] = _kabsch(np.array([a for a, _ in pairs]), np.array([b for _, b in pairs]))
    return Q


UPRIGHT_DEG = 50.0  # a clip whose hips → head line is further than this from up (median) is refused


def check_upright(motion, maps: dict, pose=None) -> None:
    """ValueError (one line, naming the clip) unless the clip's body stands upright: the median
    angle of its hips → head line to +Y over the clip is at most UPRIGHT_DEG. pose:
    `motion.global_pose()` if known."""
    src = maps["source"]
    if src["hips"] is None or src["head"] is None:
        return
    pos, _ = pose or motion.global_pose()
    d = pos[:, motion.names.index(src["head"])] - pos[:, motion.names.index(src["hips"])]
    cos = d[:, 1] / np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    angle = float(np.degrees(np.arccos(np.clip(np.median(cos), -1.0, 1.0))))
    if angle > UPRIGHT_DEG:
        name = os.path.basename(getattr(motion, "source", "") or "") or "the clip"
        raise ValueError(f"{name}: not an upright humanoid clip (its hips → head line is {angle:.0f}° from up; "
                         "a quadruped, or a wrong up axis: give it with --up)")


def leg_ratio(target: Target, motion, maps: dict) -> float:
    """Target leg length / source leg length (target units per metre), both legs averaged; the
    standing heights' ratio when no leg is mapped."""
    src, tgt = maps["source"], maps["target"]
    ratios = [limb_ratio(target, motion, maps, side + "hip", side + "ankle") for side in ("left_", "right_")
              if all(n in tgt and src[n] is not None for n in (side + "hip", side + "knee", side + "ankle"))]
    return float(np.mean(ratios)) if ratios else target.height / max(motion.height, 1e-9)


def source_floor(positions, foot_idx) -> float:
    """The source's floor: a low percentile of the lowest foot joint's height over the clip."""
    low = positions[:, foot_idx, 1].min(axis=1)
    return float(np.percentile(low, 2.0))


# ----------------------------------------------------------------------------------------- transfer
def transfer(target: Target, motion, src_of: np.ndarray, maps: dict, *, in_place: bool = False,
             rest_align: bool = True, pose=None):
    """Step 1: local rotations (F, J, 3, 3) and root positions (F, 3) of the target.

    rest_align=False gives the seed app's copy instead: each target joint takes its source joint's
    LOCAL rotation as it is (no rest offsets). pose: `motion.global_pose()` if known."""
    pos_s, rot_s = pose or motion.global_pose()
    F, J = len(pos_s), len(target.names)
    G = np.empty((F, J, 3, 3))
    L = np.empty((F, J, 3, 3))
    Q = rest_offsets(target, motion, src_of) if rest_align else None
    for j, p in enumerate(target.parents):
        if src_of[j] < 0:
            L[:, j] = np.eye(3)
            G[:, j] = G[:, p] if p >= 0 else np.eye(3)
            continue
        if rest_align:
            G[:, j] = rot_s[:, src_of[j]] @ Q[j]
            L[:, j] = G[:, j] if p < 0 else np.swapaxes(G[:, p], -1, -2) @ G[:, j]
        else:
            L[:, j] = motion.rotations[:, src_of[j]]
            G[:, j] = L[:, j] if p < 0 else G[:, p] @ L[:, j]
    # the root's path: the source hips' path, scaled, on the target's floor, starting at rest
    k = leg_ratio(target, motion, maps) if rest_align else target.height / max(motion.height, 1e-9)
    hips_s = src_of[0] if src_of[0] >= 0 else 0
    path = pos_s[:, hips_s]
    foot_s = [motion.names.index(maps["source"][n]) for n in FLOOR_JOINTS if maps["source"][n] is not None]
    floor_s = source_floor(pos_s, foot_s) if foot_s else float(path[:, 1].min() - motion.height / 2)
    root = np.empty((F, 3))
    root[:, 1] = target.floor + k * (path[:, 1] - floor_s)
    for a in (0, 2):
        root[:, a] = target.positions[0, a] + (0.0 if in_place else k * (path[:, a] - path[0, a]))
    info = {"scale": k, "source_floor_m": floor_s}
    return L, root, info


def limb_ratio(target: Target, motion, maps: dict, root: str, end: str) -> float:
    """Target / source length of the chain root → end (sum of its bone lengths at rest)."""
    rest_s = _rest_of(motion)
    src, tgt = maps["source"], maps["target"]

    def chain(names, parents, pos, a, b):
        i, n = names.index(b), 0.0
        stop = names.index(a)
        while i != stop and i >= 0:
            n += float(np.linalg.norm(pos[i] - pos[parents[i]]))
            i = parents[i]
        return n

    lt = chain(target.names, target.parents, target.positions, tgt[root], tgt[end])
    ls = chain(motion.names, motion.parents, rest_s, src[root], src[end])
    return lt / max(ls, 1e-12)


def effector_goals(target: Target, motion, maps: dict, pose=None) -> np.ndarray:
    """(F, 4, 3) the source's end-effector paths relative to their limb roots (EFFECTORS from
    LIMB_ROOTS), scaled by each limb's target / source length: the paths a proportional character
    would follow. pose: `motion.global_pose()` if known."""
    pos_s, _ = pose or motion.global_pose()
    src = maps["source"]
    out = np.empty((len(pos_s), len(EFFECTORS), 3))
    for e, (end, root) in enumerate(zip(EFFECTORS, LIMB_ROOTS)):
        if src[end] is None or src[root] is None or end not in maps["target"] or root not in maps["target"]:
            out[:, e] = np.nan
            continue
        k = limb_ratio(target, motion, maps, root, end)
        out[:, e] = k * (pos_s[:, motion.names.index(src[end])] - pos_s[:, motion.names.index(src[root])])
    return out


# ----------------------------------------------------------------------------------------- contacts
def contacts(motion, maps: dict, pose=None) -> np.ndarray:
    """(F, 4) whether each source foot joint of FEET is in contact (`contacts.detect`). pose:
    `motion.global_pose()` if known."""
    pos, _ = pose or motion.global_pose()
    out = np.zeros((len(pos), len(FEET)), bool)
    have = [c for c, n in enumerate(FEET) if maps["source"][n] is not None]
    if have:
        idx = [motion.names.index(maps["source"][FEET[c]]) for c in have]
        out[:, have] = detect(pos[:, idx], motion.frame_time, motion.height)
    return out


# ----------------------------------------------------------------------------------------- IK
def _chain_length(target: Target, names) -> float:
    """Sum of the bone lengths from names[0] down to names[-1] (through any joints between)."""
    i, stop, n = target.names.index(names[-1]), target.names.index(names[0]), 0.0
    while i != stop and i >= 0:
        n += float(np.linalg.norm(target.offsets[i]))
        i = target.parents[i]
    return n


def solve_ik(target: Target, motion, maps: dict, L, root, planted, *, in_place: bool = False, pose=None):
    """Step 3: feet held at their contacts, hands and feet on their scaled source paths, all above
    the floor. Returns refined (L, root, info)."""
    fk = forward_kinematics
    tgt, src = maps["target"], maps["source"]
    have = lambda n: n in tgt and src[n] is not None
    J = lambda n: target.names.index(tgt[n])
    dt = motion.frame_time
    L, root = L.copy(), root.copy()
    x, G = fk(target.parents, target.offsets, L, root)
    goals_eff = effector_goals(target, motion, maps, pose)
    clearance = lambda j: target.floor + 0.9 * (target.positions[j, 1] - target.floor)
    hold = planted
    weight = np.zeros(hold.shape) if in_place else C.hold_weights(hold, dt)
    legs = []
    for side in ("left_", "right_"):
        if not all(have(side + n) for n in ("hip", "knee", "ankle")):
            continue
        hip, knee, ankle = J(side + "hip"), J(side + "knee"), J(side + "ankle")
        e = EFFECTORS.index(side + "ankle")
        free_a = x[:, hip] + goals_eff[:, e]
        ca, ct = FEET.index(side + "ankle"), FEET.index(side + "toe")
        toe = J(side + "toe") if side + "toe" in tgt else None
        end = J(side + "toe_end") if side + "toe_end" in tgt else None
        if toe is None:
            ga = free_a + weight[:, ca, None] * C.hold_offsets(free_a[:, None], hold[:, [ca]],
                                                               [clearance(ankle)])[:, 0]
            ga[:, 1] = np.maximum(ga[:, 1], clearance(ankle))
            gt = None
        else:
            free_t = free_a + (x[:, toe] - x[:, ankle])
            free = np.stack([free_a, free_t], 1)
            wt = weight[:, ct] if src[side + "toe"] is not None else np.zeros(len(x))
            length = float(np.linalg.norm(x[0, toe] - x[0, ankle]))
            off = C.foot_offsets(free, hold[:, [ca, ct]], [clearance(ankle), clearance(toe)], length)
            ga, gt = C.foot_goals(free_a, free_t, weight[:, ca], wt, off[:, 0], off[:, 1], length, clearance(ankle),
                                  clearance(toe))
        w_hold = np.maximum(weight[:, ca], wt) if toe is not None else weight[:, ca]
        legs.append(dict(side=side, joints=(hip, knee, ankle, toe, end), ga=ga, gt=gt, w=w_hold,
                         length=_chain_length(target, (tgt[side + "hip"], tgt[side + "ankle"]))))
    info = {}
    if legs:  # lower the root where a leg cannot reach its goal
        drop = analytic_ik.lower_root(np.stack([x[:, lg["joints"][0]] for lg in legs], 1),
                             np.stack([lg["ga"] for lg in legs], 1), [lg["length"] for lg in legs],
                             np.stack([lg["w"] for lg in legs], 1), dt, C.RAMP_S)
        if in_place:
            drop[:] = 0.0
        root[:, 1] -= drop
        x = x - drop[:, None, None] * np.array([0.0, 1.0, 0.0])
        info["root_drop_max"] = float(drop.max() / target.height)
    for lg in legs:
        hip, knee, ankle, toe, end = lg["joints"]
        chain = [hip, knee, ankle] + ([toe] if lg["gt"] is not None else [])
        tip = lg["gt"] is not None and end is not None
        D = analytic_ik.two_bone(x[:, chain + ([end] if tip else [])], G[:, chain], lg["ga"], np.array([0.0, 0.0, -1.0]),
                        lg["gt"], clearance(end) + analytic_ik.FLOOR_MARGIN * target.height if tip else None)
        for i, j in enumerate(chain):
            L[:, j] = L[:, j] @ D[:, i]
    for side in ("left_", "right_"):
        e = EFFECTORS.index(side + "wrist")
        if not all(have(side + n) for n in ("shoulder", "elbow", "wrist")):
            continue
        sh, el, wr = J(side + "shoulder"), J(side + "elbow"), J(side + "wrist")
        D = analytic_ik.two_bone(x[:, [sh, el, wr]], G[:, [sh, el, wr]], x[:, sh] + goals_eff[:, e],
                        np.array([0.0, 0.0, 1.0]), None)
        for i, j in enumerate((sh, el)):
            L[:, j] = L[:, j] @ D[:, i]
    full = [lg for lg in legs if lg["gt"] is not None and lg["joints"][4] is not None]
    if full:  # the Gauss–Newton polish of each leg (floor under the toe end, goals out of reach)
        x, G = fk(target.parents, target.offsets, L, root)
        data = {k: [] for k in ("G0", "C", "d", "P", "goal", "floor")}
        for lg in full:
            js = list(lg["joints"])
            Gc, xc = G[:, js], x[:, js]
            data["G0"].append(Gc[:, 0])
            data["C"].append(np.swapaxes(Gc[:, :3], -1, -2) @ Gc[:, 1:4])
            data["d"].append(np.einsum("fiba,fib->fia", Gc[:, :4], xc[:, 1:] - xc[:, :4]))
            data["P"].append(xc[:, 0])
            data["goal"].append(np.stack([lg["ga"], lg["gt"]], 1))
            data["floor"].append(np.broadcast_to([clearance(j) for j in js[2:]], (len(x), 3)))
        data = {k: np.concatenate(v) for k, v in data.items()}
        xs = np.concatenate([x[:, list(lg["joints"])] for lg in full])
        miss = np.maximum(np.linalg.norm(xs[:, 2:4] - data["goal"], axis=2).max(axis=1),
                          (data["floor"] - xs[:, 2:5, 1]).max(axis=1))
        rows = np.flatnonzero(miss > analytic_ik.POLISH_TOL * target.height)
        info["polished"] = int(len(rows))
        if len(rows):
            from . import ik  # JAX: imported only when a leg-frame needs the polish

            y = np.zeros((len(xs), 4, 3))
            y[rows] = ik.polish_legs({k: v[rows] for k, v in data.items()}, target.height)
            F = len(x)
            for n, lg in enumerate(full):
                R = rotvec_matrix(y[n * F:(n + 1) * F])
                for i, j in enumerate(lg["joints"][:4]):
                    L[:, j] = L[:, j] @ R[:, i]
    # what is still under the floor (a leg the clip does not map, a foot out of reach) lifts the root
    floor_joints = [target.names.index(tgt[n]) for n in FLOOR_JOINTS if n in tgt]
    if floor_joints:
        x, _ = fk(target.parents, target.offsets, L, root)
        deficit = (target.floor - x[:, floor_joints, 1]).max(axis=1)
        lift = analytic_ik.envelope(np.where(deficit > 0, deficit + 1e-4 * target.height, 0.0), dt, C.RAMP_S)
        root[:, 1] += lift
        info["root_lift_max"] = float(lift.max() / target.height)
    info["ik"] = "two-bone + gauss-newton" if full else "two-bone"
    return L, root, info


# ----------------------------------------------------------------------------------------- the whole
def retarget(target: Target, motion, *, name: str | None = None, user_map=None, in_place: bool = False,
             method: str = "full") -> Retargeted:
    """Retarget `motion` (a `Motion`, +Y up, metres) onto `target`.

    method: "full" (rest alignment + IK), "rotation" (rest-aligned rotation copy, no IK) or "naive"
    (the seed app: local rotations copied by name, root path scaled by height)."""
    if method not in ("full", "rotation", "naive"):
        raise ValueError(f"unknown retargeting method '{method}' (full, rotation or naive)")
    src_of, maps = correspondence(target, motion, user_map)
    pose = motion.global_pose()
    check_upright(motion, maps, pose)
    L, root, info = transfer(target, motion, src_of, maps, in_place=in_place, rest_align=method != "naive",
                             pose=pose)
    planted = contacts(motion, maps, pose)
    info.update({"method": method, "mapped": int((src_of >= 0).sum()),
                 "missing": list(maps["source"].missing), "ignored": list(maps["source"].ignored),
                 "convention": maps["source"].convention, "in_place": in_place})
    if method == "full":
        L, root, ik_info = solve_ik(target, motion, maps, L, root, planted, in_place=in_place, pose=pose)
        if in_place:
            root[:, [0, 2]] = target.positions[0, [0, 2]]
        info.update(ik_info)
        if not any(n in maps["target"] and maps["source"][n] is not None for n in FEET):
            info["ik"] = "no foot joint of the target maps to the clip: floor only"
    name = name or os.path.splitext(os.path.basename(getattr(motion, "source", "") or "clip"))[0]
    return Retargeted(name, target.names, target.parents, L, root, motion.frame_time, planted, info)
