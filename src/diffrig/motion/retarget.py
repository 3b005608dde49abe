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
2. **Foot contacts** (`contacts`): a source foot joint (ankle or toe) is planted where it is near
   its lowest height and moves slower than 5 % of the actor's height per second.
3. **Per-frame inverse kinematics** (`solve_ik`): a least-squares problem per frame over rotation
   increments of the legs and arms and the root translation (so bone lengths stay exact), solved with
   optimistix Levenberg–Marquardt, vmapped over frames and warm-started at the transferred pose:
   planted feet stay at their anchors (weights ramped in and out over a few frames, so the motion
   stays smooth), feet stay above the floor, hands and feet follow the source's end-effector paths
   scaled by proportion, and the pose stays close to the transferred one.

Everything is in the target's coordinates (the character's mesh units, +Y up); rotations are local
to the bind pose (identity = bind pose), as diffrig's glTF writes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FEET = ("left_ankle", "left_toe", "right_ankle", "right_toe")
FLOOR_JOINTS = ("left_ankle", "left_toe", "left_toe_end", "right_ankle", "right_toe", "right_toe_end")
EFFECTORS = ("left_wrist", "right_wrist", "left_ankle", "right_ankle")
LIMB_ROOTS = ("left_shoulder", "right_shoulder", "left_hip", "right_hip")  # where each effector's limb starts
IK_JOINTS = ("left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle",
             "left_shoulder", "left_elbow", "right_shoulder", "right_elbow")
CONTACT_SPEED = 0.05  # planted: slower than this × actor height per second ...
CONTACT_HEIGHT = 0.02  # ... and within this × actor height of the joint's lowest height
RAMP_S = 0.1  # contact weights ramp in and out over this many seconds
MAX_IK_STEPS = 20
FRAME_BUCKET = 256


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
    position (F, 3) in target coordinates, frame_time; contacts (F, 4) planted source feet (FEET);
    info: what was mapped, scales, solver statistics."""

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
        from .bvh import forward_kinematics_np

        return forward_kinematics_np(self.parents, target.offsets, self.rotations, self.root)[0]

    def to_animation(self, upright=None):
        """A `diffrig.export.Animation` (quaternions x, y, z, w; times from 0). upright: the
        target's `Target.upright`; the tracks are then expressed in the character file's frame
        (each rotation conjugated, the root path rotated back)."""
        from ..export import Animation
        from .bvh import matrix_to_quaternion

        rot, root = self.rotations, self.root
        if upright is not None and not np.allclose(upright, np.eye(3)):
            r = np.asarray(upright, np.float64)
            rot = np.einsum("ba,fjbc,cd->fjad", r, rot, r)  # Rᵀ Q R
            root = root @ r
        times = np.arange(len(self.root)) * self.frame_time
        return Animation(self.name, times, matrix_to_quaternion(rot), root)

    def to_motion(self, target: Target):
        """A `Motion` on the target skeleton (for `write_bvh`), in target units."""
        from .bvh import Motion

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
    from .names import map_clip, map_joints

    src = map_clip(motion, user_map=user_map)
    from ..skeleton import humanoid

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


def _rotation_between(a, b) -> np.ndarray:
    """The minimal rotation taking unit vector a to unit vector b."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: any perpendicular axis
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _kabsch(a, b) -> np.ndarray:
    """Rotation R minimising Σ |R a_i - b_i|² for unit direction rows a, b."""
    U, _, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rest_offsets(target: Target, motion, src_of: np.ndarray) -> np.ndarray:
    """(J, 3, 3) Q_j: target rest bone directions → source rest bone directions (identity if unmapped).

    Directions go from a joint to each of its mapped descendants that is the first mapped joint on
    its branch."""
    from ..skeleton import children_of

    rest_s = motion.rest_positions()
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
            Q[j] = _rotation_between(*pairs[0])
        elif len(pairs) > 1:
            Q[j] = _kabsch(np.array([a for a, _ in pairs]), np.array([b for _, b in pairs]))
    return Q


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
             rest_align: bool = True):
    """Step 1: local rotations (F, J, 3, 3) and root positions (F, 3) of the target.

    rest_align=False gives the seed app's copy instead: each target joint takes its source joint's
    LOCAL rotation as it is (no rest offsets)."""
    pos_s, rot_s = motion.global_pose()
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
    rest_s = motion.rest_positions()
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


def effector_goals(target: Target, motion, maps: dict) -> np.ndarray:
    """(F, 4, 3) the source's end-effector paths relative to their limb roots (EFFECTORS from
    LIMB_ROOTS), scaled by each limb's target / source length: the paths a proportional character
    would follow."""
    pos_s, _ = motion.global_pose()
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
def contacts(motion, maps: dict) -> np.ndarray:
    """(F, 4) whether each source foot joint of FEET is planted (see the module docstring)."""
    pos, _ = motion.global_pose()
    h = motion.height
    fps = 1.0 / motion.frame_time
    out = np.zeros((len(pos), len(FEET)), bool)
    for c, name in enumerate(FEET):
        s = maps["source"][name]
        if s is None:
            continue
        x = pos[:, motion.names.index(s)]
        v = np.zeros(len(x))
        if len(x) > 1:
            d = np.linalg.norm(np.diff(x[:, [0, 2]], axis=0), axis=1) * fps
            v = np.r_[d[0], 0.5 * (d[1:] + d[:-1]), d[-1]] if len(d) > 1 else np.r_[d, d]
        low = np.percentile(x[:, 1], 2.0)
        out[:, c] = (x[:, 1] <= low + CONTACT_HEIGHT * h) & (v < CONTACT_SPEED * h)
    return out


def _ramped(mask: np.ndarray, n: int) -> np.ndarray:
    """Contact weights in [0, 1]: 1 inside a contact, falling linearly to 0 over n frames at its ends."""
    w = mask.astype(float)
    if n <= 0:
        return w
    out = np.zeros_like(w)
    for c in range(w.shape[1]):
        # distance (in frames) to the nearest frame outside the contact, capped at n
        d = np.full(len(w), n, float)
        inside = mask[:, c]
        last = -np.inf
        for t in range(len(w)):
            last = t if not inside[t] else last
            d[t] = min(d[t], t - last)
        last = np.inf
        for t in range(len(w) - 1, -1, -1):
            last = t if not inside[t] else last
            d[t] = min(d[t], last - t)
        out[:, c] = np.where(inside, np.minimum(d, n) / n, 0.0)
    return out


def anchors(positions: np.ndarray, mask: np.ndarray, foot_idx, floor_min) -> np.ndarray:
    """(F, 4, 3) where each planted foot joint should stay: the mean of its transferred positions
    over the contact, no lower than its floor clearance."""
    F = len(positions)
    out = positions[:, foot_idx].copy()
    for c in range(mask.shape[1]):
        t = 0
        while t < F:
            if not mask[t, c]:
                t += 1
                continue
            e = t
            while e < F and mask[e, c]:
                e += 1
            a = positions[t:e, foot_idx[c]].mean(axis=0)
            a[1] = max(a[1], floor_min[c])
            out[t:e, c] = a
            t = e
    return out


# ----------------------------------------------------------------------------------------- IK
def _rotvec_matrix(w):
    """Rodrigues for rotation vectors (..., 3), smooth at 0."""
    import jax.numpy as jnp

    th2 = jnp.sum(w * w, -1)[..., None, None]
    th = jnp.sqrt(th2 + 1e-20)
    small = th2 < 1e-8
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / (th2 + 1e-20))
    K = jnp.zeros(w.shape[:-1] + (3, 3))
    K = K.at[..., 0, 1].set(-w[..., 2]).at[..., 0, 2].set(w[..., 1]).at[..., 1, 2].set(-w[..., 0])
    K = K - jnp.swapaxes(K, -1, -2)
    return jnp.eye(3) + a * K + b * (K @ K)


def ik_residuals(y, args):
    """Residuals of one frame. y: {"rot": (n_ik, 3) rotation increments, "root": (3,) root offset}.

    args: parents (static, closed over), offsets (J, 3), rotations (J, 3, 3) transferred, root (3,),
    ik (n_ik,) joint indices, feet (4,), anchor (4, 3), contact (4,) weights, floor_joints (k,),
    floor_min (k,), effectors (e,), limb_roots (e,), effector_goal (e, 3): each effector's wanted
    offset from its limb root; weights (5,): contact, floor, effector, rotation prior, root prior;
    scale: target height (residuals are in units of it)."""
    import jax.numpy as jnp

    from .fk import forward_kinematics

    R = args["rotations"].at[args["ik"]].set(args["rotations"][args["ik"]] @ _rotvec_matrix(y["rot"]))
    x, _ = forward_kinematics(args["parents"], args["offsets"], R, args["root"] + y["root"])
    w = args["weights"]
    h = args["scale"]
    contact = (w[0] * args["contact"][:, None] * (x[args["feet"]] - args["anchor"]) / h).ravel()
    floor = w[1] * jnp.maximum(args["floor_min"] - x[args["floor_joints"], 1], 0.0) / h
    reach = x[args["effectors"]] - x[args["limb_roots"]]
    eff = (w[2] * (reach - args["effector_goal"]) / h).ravel()
    return jnp.concatenate([contact, floor, eff, w[3] * y["rot"].ravel(), w[4] * y["root"] / h])


_SOLVERS: dict = {}


def _ik_solver(parents: tuple):
    """A jitted, frame-vmapped Levenberg–Marquardt solve of `ik_residuals` (cached per skeleton)."""
    if parents not in _SOLVERS:
        import equinox as eqx
        import jax
        import optimistix as optx

        def fn(y, args):
            return ik_residuals(y, {**args, "parents": parents})

        def one(y0, args):
            sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-4, atol=1e-5), y0, args,
                                     max_steps=MAX_IK_STEPS, throw=False)
            return sol.value, sol.stats["num_steps"]

        per_frame = ("rotations", "root", "anchor", "contact", "effector_goal")

        @eqx.filter_jit
        def solve(y0, args):
            axes = {k: (0 if k in per_frame else None) for k in args}
            return jax.vmap(one, in_axes=(0, axes))(y0, args)

        _SOLVERS[parents] = solve
    return _SOLVERS[parents]


def solve_ik(target: Target, L, root, goals: dict, weights=(10.0, 10.0, 1.0, 0.3, 0.3)):
    """Step 3: the IK per frame. goals: ik (joints to adjust), feet/anchor/contact, floor_joints/
    floor_min, effectors/limb_roots/effector_goal (numpy). Returns refined (L, root, steps)."""
    import jax.numpy as jnp

    f32 = lambda a: jnp.asarray(a, jnp.float32)
    i32 = lambda a: jnp.asarray(a, jnp.int32)
    ik = i32(goals["ik"])
    args = {"offsets": f32(target.offsets), "rotations": f32(L), "root": f32(root), "ik": ik,
            "feet": i32(goals["feet"]), "anchor": f32(goals["anchor"]), "contact": f32(goals["contact"]),
            "floor_joints": i32(goals["floor_joints"]), "floor_min": f32(goals["floor_min"]),
            "effectors": i32(goals["effectors"]), "limb_roots": i32(goals["limb_roots"]),
            "effector_goal": f32(goals["effector_goal"]),
            "weights": f32(weights), "scale": f32(target.height)}
    F = len(root)
    Fp = -(-F // FRAME_BUCKET) * FRAME_BUCKET  # padded, so that clips of similar length share a compilation
    for k in ("rotations", "root", "anchor", "contact", "effector_goal"):
        a = args[k]
        args[k] = jnp.concatenate([a, jnp.repeat(a[-1:], Fp - F, axis=0)])
    y0 = {"rot": jnp.zeros((Fp, len(ik), 3), jnp.float32), "root": jnp.zeros((Fp, 3), jnp.float32)}
    y, steps = _ik_solver(tuple(int(p) for p in target.parents))(y0, args)
    y = {k: v[:F] for k, v in y.items()}
    steps = steps[:F]
    R = np.asarray(_rotvec_matrix(y["rot"]), np.float64)
    L = L.copy()
    L[:, np.asarray(ik)] = L[:, np.asarray(ik)] @ R
    return L, root + np.asarray(y["root"], np.float64), np.asarray(steps)


# ----------------------------------------------------------------------------------------- the whole
def retarget(target: Target, motion, *, name: str | None = None, user_map=None, in_place: bool = False,
             method: str = "full") -> Retargeted:
    """Retarget `motion` (a `Motion`, +Y up, metres) onto `target`.

    method: "full" (rest alignment + IK), "rotation" (rest-aligned rotation copy, no IK) or "naive"
    (the seed app: local rotations copied by name, root path scaled by height)."""
    import os

    from .bvh import forward_kinematics_np

    if method not in ("full", "rotation", "naive"):
        raise ValueError(f"unknown retargeting method '{method}' (full, rotation or naive)")
    src_of, maps = correspondence(target, motion, user_map)
    L, root, info = transfer(target, motion, src_of, maps, in_place=in_place, rest_align=method != "naive")
    planted = contacts(motion, maps)
    info.update({"method": method, "mapped": int((src_of >= 0).sum()),
                 "missing": list(maps["source"].missing), "ignored": list(maps["source"].ignored),
                 "convention": maps["source"].convention, "in_place": in_place})
    tgt = maps["target"]
    src = maps["source"]
    have = lambda n: n in tgt and src[n] is not None
    foot_c = [c for c, n in enumerate(FEET) if have(n)]
    eff_e = [e for e, (a, b) in enumerate(zip(EFFECTORS, LIMB_ROOTS)) if have(a) and have(b)]
    if method == "full" and foot_c:
        idx = lambda names: [target.names.index(tgt[n]) for n in names]
        x = forward_kinematics_np(target.parents, target.offsets, L, root)[0]
        feet = idx([FEET[c] for c in foot_c])
        floor_joints = idx([n for n in FLOOR_JOINTS if n in tgt])
        floor_min = target.floor + 0.9 * (target.positions[floor_joints, 1] - target.floor)
        foot_floor = target.floor + 0.9 * (target.positions[feet, 1] - target.floor)
        mask = planted[:, foot_c]
        weight = _ramped(mask, max(1, int(round(RAMP_S / motion.frame_time))))
        if in_place:
            weight[:] = 0.0  # the feet slide with the ground when the hips are locked
        goals = {"feet": feet, "anchor": anchors(x, mask, feet, foot_floor), "contact": weight,
                 "floor_joints": floor_joints, "floor_min": floor_min,
                 "effectors": idx([EFFECTORS[e] for e in eff_e]),
                 "limb_roots": idx([LIMB_ROOTS[e] for e in eff_e]),
                 "effector_goal": effector_goals(target, motion, maps)[:, eff_e],
                 "ik": idx([n for n in IK_JOINTS if n in tgt])}
        L, root, steps = solve_ik(target, L, root, goals)
        if in_place:
            root[:, [0, 2]] = target.positions[0, [0, 2]]
        info["ik_steps_mean"] = float(np.mean(steps))
    elif method == "full":
        info["ik"] = "skipped: no foot joint of the target maps to the clip"
    name = name or os.path.splitext(os.path.basename(getattr(motion, "source", "") or "clip"))[0]
    return Retargeted(name, target.names, target.parents, L, root, motion.frame_time, planted, info)
