"""(c) Retargeting as a differentiable function of the character's joints: the clip's rest-aligned
rotations on the character's bones, the root path scaled by its leg length, and each leg's IK solve
(`motion.ik.leg_residuals`, optimistix Levenberg–Marquardt with its implicit adjoint), so a motion
loss (foot sliding) can be differentiated w.r.t. the character's proportions.

    clip = retarget.prepare(target, motion)          # numpy, through motion.retarget's public steps
    rot, root = retarget.retarget(joints, clip)      # JAX: (F, J, 3, 3) local rotations, (F, 3) root
    loss = retarget.foot_sliding(joints, rot, root, clip)

What is held from the clip (not differentiated): the rest-aligned local rotations (`transfer`; they
depend on the bones' directions, which a change of the legs' length keeps), the contacts and their
hold weights (`contacts`, `contacts.hold_weights`). The root path is the source hips' path times
k = the character's mean leg length / the source's (as `transfer` scales it), on the character's
floor; each foot's goal is its transferred path pulled, with the hold weight, onto where it stood
when its contact began; the IK then places hip, knee, ankle and toe on those goals above the floor.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..least_squares import LevenbergMarquardt
from ..motion import retarget as rt
from ..motion.contacts import hold_weights, intervals
from ..motion.fk import forward_kinematics
from ..motion.ik import leg_residuals
from ..motion.ik import rotvec_matrix  # noqa: F401  (the legs' rotations; also this module's API)
from .pytrees import register_static_tail

SIDES = ("left_", "right_")
# `motion.ik.leg_residuals`' weights (goal, floor, increment size): the polish there starts from the
# analytic two-bone pose, this solve from the transferred one, so its increments are held far less
IK_WEIGHTS = (10.0, 30.0, 0.01)
LEG = ("hip", "knee", "ankle", "toe", "toe_end")


class Clip(NamedTuple):
    """A clip prepared for one skeleton (a pytree: arrays are leaves, the index structure static).
    rotations (F, J, 3, 3): rest-aligned local rotations; path (F, 3): the source hips; hold (F, 2)
    ankle hold weights; anchor (F, 2): the frame each held ankle stands where it stood; floor_s,
    src_leg (2,): the source's floor and leg lengths; floor, height: the character's."""

    rotations: np.ndarray
    path: np.ndarray
    hold: np.ndarray
    anchor: np.ndarray
    floor_s: np.ndarray
    src_leg: np.ndarray
    floor: np.ndarray
    height: np.ndarray
    frame_time: np.ndarray
    parents: tuple
    legs: tuple  # ((hip, knee, ankle, toe, toe_end) per side)


register_static_tail(Clip, 2)


def _anchor_frames(mask: np.ndarray) -> np.ndarray:
    """(F,) for each frame the first frame of the nearest contact (itself where there is none)."""
    F = len(mask)
    out = np.arange(F)
    spans = intervals(mask)
    if not spans:
        return out
    starts = np.array([a for a, _ in spans])
    ends = np.array([b for _, b in spans])  # exclusive
    t = np.arange(F)[:, None]
    gap = np.where(t < starts, starts - t, np.where(t >= ends, t - ends + 1, 0))
    return starts[np.argmin(gap, axis=1)]


def prepare(target, motion, frames: slice | None = None, dtype=np.float64) -> Clip:
    """The clip's parts that retargeting holds fixed, for `target` (a `motion.retarget.Target`)."""
    src_of, maps = rt.correspondence(target, motion)
    pose = motion.global_pose()
    L, _, info = rt.transfer(target, motion, src_of, maps, pose=pose)
    sel = slice(None) if frames is None else frames
    planted = rt.contacts(motion, maps, pose)[sel]
    tgt, src = maps["target"], maps["source"]
    idx = lambda n: target.names.index(tgt[n])
    legs, src_leg, hold, anchor = [], [], [], []
    rest_s = motion.rest_positions()
    for side in SIDES:
        legs.append(tuple(idx(side + n) for n in LEG))
        chain = [motion.names.index(src[side + n]) for n in ("hip", "knee", "ankle")]
        src_leg.append(sum(float(np.linalg.norm(rest_s[b] - rest_s[a])) for a, b in zip(chain, chain[1:])))
        c = rt.FEET.index(side + "ankle")
        hold.append(hold_weights(planted[:, [c]], motion.frame_time)[:, 0])
        anchor.append(_anchor_frames(planted[:, c]))
    hips_s = src_of[0] if src_of[0] >= 0 else 0
    anchor = np.stack(anchor, 1)
    f = lambda a: np.asarray(a, dtype)
    return Clip(f(L[sel]), f(pose[0][:, hips_s][sel]), f(np.stack(hold, 1)), anchor.astype(np.int32),
                f(info["source_floor_m"]), f(src_leg), f(target.floor), f(target.height),
                f(motion.frame_time), tuple(target.parents), tuple(legs))


def _offsets(joints, parents):
    """(J, 3) bone offsets of joints (J, 3): each joint from its parent, the root's position for it."""
    par = np.maximum(np.asarray(parents), 0)
    return jnp.where((np.asarray(parents) >= 0)[:, None], joints - joints[par], joints)


def leg_length(joints, clip: Clip):
    """(2,) hip → knee → ankle length of each leg."""
    n = lambda a, b: jnp.sqrt(((joints[b] - joints[a]) ** 2).sum() + 1e-30)
    return jnp.stack([n(h, k) + n(k, a) for h, k, a, *_ in clip.legs])


def root_path(joints, clip: Clip):
    """(F, 3): the source hips' path scaled by the leg-length ratio, on the character's floor,
    starting at the character's root (`motion.retarget.transfer`'s)."""
    k = (leg_length(joints, clip) / clip.src_leg).mean()
    y = clip.floor + k * (clip.path[:, 1] - clip.floor_s)
    xz = joints[0, jnp.array([0, 2])] + k * (clip.path[:, [0, 2]] - clip.path[0, [0, 2]])
    return jnp.stack([xz[:, 0], y, xz[:, 1]], 1)


def _solve_leg(args, rtol, atol, max_steps):
    solver = LevenbergMarquardt(rtol=rtol, atol=atol)
    y0 = jnp.zeros((4, 3), args["P"].dtype)
    sol = optx.least_squares(leg_residuals, solver, y0, args=args, max_steps=max_steps, throw=False,
                             adjoint=optx.ImplicitAdjoint())
    return sol.value


def leg_problems(joints, clip: Clip):
    """(root (F, 3), the legs' IK problems: `motion.ik.leg_residuals`' args, batched over the two
    legs × F frames, left leg first) of the clip transferred onto `joints` (J, 3)."""
    root = root_path(joints, clip)
    x, G = forward_kinematics(clip.parents, _offsets(joints, clip.parents), clip.rotations, root)
    F = x.shape[0]
    args = []
    for s, js in enumerate(clip.legs):
        js = list(js)
        free = x[:, js[2]]
        pull = clip.hold[:, s, None] * (free[clip.anchor[:, s]] - free)  # onto where the contact began
        goal = jnp.stack([free + pull, x[:, js[3]] + pull], 1)
        clearance = clip.floor + 0.9 * (joints[jnp.array(js[2:]), 1] - clip.floor)
        Gc, xc = G[:, js], x[:, js]
        args.append(dict(G0=Gc[:, 0], C=jnp.swapaxes(Gc[:, :3], -1, -2) @ Gc[:, 1:4],
                         d=jnp.einsum("fiba,fib->fia", Gc[:, :4], xc[:, 1:] - xc[:, :4]), P=xc[:, 0],
                         goal=goal, floor=jnp.broadcast_to(clearance, (F, 3))))
    return root, jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *args)


def solve_legs(batch, clip: Clip, *, rtol: float = 1e-6, atol: float = 1e-8, max_steps: int = 64,
               weights=IK_WEIGHTS):
    """(2F, 4, 3) rotation-vector increments of hip, knee, ankle and toe solving each leg problem
    (vmapped Levenberg–Marquardt, implicit adjoint)."""
    consts = dict(w=jnp.asarray(weights, batch["P"].dtype), h=clip.height)
    return jax.vmap(lambda a: _solve_leg({**a, **consts}, rtol, atol, max_steps))(batch)


def retarget(joints, clip: Clip, **solve):
    """(local rotations (F, J, 3, 3), root (F, 3)) of the clip on a character whose bind-pose joints
    are `joints` (J, 3), the legs solved by IK onto their held goals (`solve_legs`' options)."""
    root, batch = leg_problems(joints, clip)
    F = root.shape[0]
    R = rotvec_matrix(solve_legs(batch, clip, **solve)).reshape(len(clip.legs), F, 4, 3, 3)
    rot = jnp.asarray(clip.rotations)
    for s, js in enumerate(clip.legs):
        for i, j in enumerate(js[:4]):
            rot = rot.at[:, j].set(rot[:, j] @ R[s, :, i])
    return rot, root


def positions(joints, rotations, root, clip: Clip):
    """(F, J, 3) joint positions of a retargeted clip."""
    return forward_kinematics(clip.parents, _offsets(joints, clip.parents), rotations, root)[0]


def foot_sliding(joints, rotations, root, clip: Clip):
    """Mean horizontal ankle speed while held (weighted by the hold), in heights per second."""
    x = positions(joints, rotations, root, clip)
    ankles = x[:, jnp.array([lg[2] for lg in clip.legs])][..., jnp.array([0, 2])]  # (F, 2, 2)
    speed = jnp.sqrt(((ankles[1:] - ankles[:-1]) ** 2).sum(-1) + 1e-20) / clip.frame_time
    w = jnp.minimum(clip.hold[1:], clip.hold[:-1])
    return (w * speed).sum() / jnp.maximum(w.sum(), 1e-12) / clip.height


def scale_legs(joints, clip: Clip, s):
    """The joints with each leg below its hip scaled by s about the hip (the character's leg length)."""
    for lg in clip.legs:
        hip = joints[lg[0]]
        idx = np.array(lg[1:])
        joints = joints.at[idx].set(hip + s * (joints[idx] - hip))
    return joints
