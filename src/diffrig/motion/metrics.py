"""How good a retargeted clip is: foot sliding, floor penetration, bone lengths, end-effector paths
and rest alignment. All take global joint positions (F, J, 3) of the target (in its units) and give
lengths in % of the target's height.
"""

from __future__ import annotations

import numpy as np

from .contacts import planted

LIMBS = (("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"), ("right_shoulder", "right_elbow"),
         ("right_elbow", "right_wrist"), ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
         ("right_hip", "right_knee"), ("right_knee", "right_ankle"))


def foot_sliding(positions, feet, planted, frame_time: float, height: float) -> float:
    """Mean horizontal speed (% of height per second) of the joints `feet` over the frame pairs in
    which the corresponding column of `planted` (F, len(feet)) is true in both frames; nan if none."""
    x = np.asarray(positions)[:, feet][:, :, [0, 2]]
    v = np.linalg.norm(np.diff(x, axis=0), axis=-1) / frame_time / height * 100.0
    both = planted[1:] & planted[:-1]
    return float(v[both].mean()) if both.any() else float("nan")


def sliding_beside_source(target_positions, target_joints, source_positions, source_joints, frame_time: float,
                          target_height: float, source_height: float) -> list[tuple[float, float]]:
    """Per foot joint pair (target joint, source joint): (target sliding, source sliding), each the
    mean horizontal speed (% of its own height per second) over the frame pairs where the SOURCE
    joint is planted (`contacts.planted`: low and slower than 5 % of height per second); nan where
    it never is."""
    src = np.asarray(source_positions)
    mask = planted(src[:, list(source_joints)], frame_time, source_height)
    out = []
    for c, (tj, sj) in enumerate(zip(target_joints, source_joints)):
        out.append((foot_sliding(target_positions, [tj], mask[:, [c]], frame_time, target_height),
                    foot_sliding(src, [sj], mask[:, [c]], frame_time, source_height)))
    return out


def correction_speed(positions, reference, joints, frame_time: float, height: float,
                     percentile: float = 100.0) -> float:
    """How fast (% of height per second; the given percentile over frames, the maximum by default)
    the horizontal displacement of `joints` from a reference motion (the same clip without IK)
    changes: a hold that starts or ends in one frame shows as a peak of the length jumped per frame
    time. The reference's own jitter counts too."""
    d = (np.asarray(positions)[:, joints] - np.asarray(reference)[:, joints])[..., [0, 2]]
    if len(d) < 2:
        return 0.0
    v = np.linalg.norm(np.diff(d, axis=0), axis=-1).max(axis=1) / frame_time / height * 100.0
    return float(np.percentile(v, percentile))


def frames_below_floor(positions, joints, floor: float, height: float, tolerance: float = 0.0) -> int:
    """Frames where any of `joints` is below the floor by more than tolerance × height."""
    y = np.asarray(positions)[:, joints, 1]
    return int((y < floor - tolerance * height).any(axis=1).sum())


def bone_length_error(positions, parents, rest_positions) -> float:
    """Largest relative change of any bone's length over the clip."""
    p = np.asarray(parents)
    child = np.flatnonzero(p >= 0)
    rest = np.linalg.norm(rest_positions[child] - rest_positions[p[child]], axis=-1)
    ok = rest > 1e-9
    now = np.linalg.norm(positions[:, child] - positions[:, p[child]], axis=-1)
    return float(np.max(np.abs(now[:, ok] - rest[ok]) / rest[ok])) if ok.any() else 0.0


def effector_path_error(positions, effectors, limb_roots, goals, height: float) -> float:
    """Mean distance (%H) between each effector's offset from its limb root and the source's scaled
    offset (`retarget.effector_goals`)."""
    reach = positions[:, effectors] - positions[:, limb_roots]
    d = np.linalg.norm(reach - goals, axis=-1)
    return float(np.nanmean(d) / height * 100.0)


def limb_direction_error(target_positions, target_names, source_positions, source_names, jmap: dict,
                         frames: int = 10) -> float:
    """Mean angle (degrees) between target and source limb directions (upper/lower arms and legs)
    over the first `frames` frames: 0 when the rest poses are aligned."""
    angles = []
    for a, b in LIMBS:
        if a not in jmap or b not in jmap or jmap[a] is None or jmap[b] is None:
            continue
        ta, tb = target_names.index(a), target_names.index(b)
        sa, sb = source_names.index(jmap[a]), source_names.index(jmap[b])
        dt = target_positions[:frames, tb] - target_positions[:frames, ta]
        ds = source_positions[:frames, sb] - source_positions[:frames, sa]
        c = np.einsum("fk,fk->f", dt, ds) / (np.linalg.norm(dt, axis=1) * np.linalg.norm(ds, axis=1))
        angles.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return float(np.mean(angles)) if angles else float("nan")
