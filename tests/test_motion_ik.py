"""The IK pieces on a real character and clip: analytic two-bone IK, the JAX leg polish (and its
derivatives, for an implicit adjoint later), the root's drop and lift."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_file

from diffrig.motion import analytic_ik, ik, read_bvh, select_frames
from diffrig.motion.rotations import forward_kinematics
from diffrig.motion.retarget import Target, correspondence, transfer


@pytest.fixture(scope="module")
def target(small_rig):
    return Target.from_rig(small_rig)


@pytest.fixture(scope="module")
def pose(target):
    """The walk copied onto the character without IK: local rotations, root, positions, rotations."""
    m = select_frames(read_bvh(shared_file("bvh/cmu_131_01.bvh")), 300, 500)
    src_of, maps = correspondence(target, m)
    L, root, _ = transfer(target, m, src_of, maps)
    x, G = forward_kinematics(target.parents, target.offsets, L, root)
    return L, root, x, G


def _leg(target):
    return [target.names.index("left_" + n) for n in ("hip", "knee", "ankle", "toe", "toe_end")]


def test_two_bone_reaches_its_goals_and_keeps_bone_lengths(target, pose):
    L, root, x, G = pose
    leg = _leg(target)
    rng = np.random.default_rng(0)
    # goals the leg can reach: the ankle moved by up to 10 % of the height, the toe kept beside it
    goal = x[:, leg[2]] + rng.uniform(-0.1, 0.1, (len(x), 3)) * target.height
    aim = goal + (x[:, leg[3]] - x[:, leg[2]]) + rng.uniform(-0.02, 0.02, (len(x), 3)) * target.height
    D = analytic_ik.two_bone(x[:, leg], G[:, leg[:4]], goal, np.array([0.0, 0.0, -1.0]), aim, None)
    L2 = L.copy()
    for i, j in enumerate(leg[:4]):
        L2[:, j] = L2[:, j] @ D[:, i]
    y, _ = forward_kinematics(target.parents, target.offsets, L2, root)
    reach = np.linalg.norm(goal - x[:, leg[0]], axis=1)
    length = analytic_ik.REACH * sum(np.linalg.norm(target.offsets[j]) for j in leg[1:3])
    ok = reach < length
    assert ok.mean() > 0.8
    assert np.abs(y[ok, leg[2]] - goal[ok]).max() < 1e-6 * target.height
    toe_dir = (y[:, leg[3]] - y[:, leg[2]]) / np.linalg.norm(y[:, leg[3]] - y[:, leg[2]], axis=1, keepdims=True)
    want = (aim - goal) / np.linalg.norm(aim - goal, axis=1, keepdims=True)
    assert np.einsum("fi,fi->f", toe_dir[ok], want[ok]).min() > 1 - 1e-9
    for j in leg[1:]:
        bone = np.linalg.norm(y[:, j] - y[:, target.parents[j]], axis=1)
        assert np.abs(bone - np.linalg.norm(target.offsets[j])).max() < 1e-9 * target.height
    # without the IK the ankle is where the copy put it, far from the goals
    assert np.linalg.norm(x[ok, leg[2]] - goal[ok], axis=1).mean() > 0.02 * target.height


def test_two_bone_turns_the_toe_end_up_to_the_floor(target, pose):
    L, root, x, G = pose
    leg = _leg(target)
    floor = x[:, leg[4], 1].max() + 0.001 * target.height  # above the toe end in every frame
    D = analytic_ik.two_bone(x[:, leg], G[:, leg[:4]], x[:, leg[2]], np.array([0.0, 0.0, -1.0]), x[:, leg[3]], floor)
    L2 = L.copy()
    for i, j in enumerate(leg[:4]):
        L2[:, j] = L2[:, j] @ D[:, i]
    y, _ = forward_kinematics(target.parents, target.offsets, L2, root)
    low = floor - np.linalg.norm(target.offsets[leg[4]]) < y[:, leg[3], 1]  # frames the toe can reach
    assert low.any()
    assert (y[low, leg[4], 1] >= floor - 1e-9 * target.height).all()
    assert np.abs(y[:, leg[3]] - x[:, leg[3]]).max() < 1e-9 * target.height  # the toe itself stays


def _polish_data(target, pose, goal_shift):
    """Leg data for `ik.polish_legs` with the ankle and toe goals moved by goal_shift (× height) up."""
    _, _, x, G = pose
    js = _leg(target)
    Gc, xc = G[:, js], x[:, js]
    goal = np.stack([xc[:, 2], xc[:, 3]], 1)
    goal[..., 1] += goal_shift * target.height
    return {"G0": Gc[:, 0], "C": np.swapaxes(Gc[:, :3], -1, -2) @ Gc[:, 1:4],
            "d": np.einsum("fiba,fib->fia", Gc[:, :4], xc[:, 1:] - xc[:, :4]), "P": xc[:, 0], "goal": goal,
            "floor": np.full((len(x), 3), target.floor - target.height)}


def test_polish_moves_the_leg_onto_a_goal_and_is_differentiable(target, pose):
    import jax
    import jax.numpy as jnp

    data = _polish_data(target, pose, 0.02)
    y = ik.polish_legs(data, target.height)
    a = {k: jnp.asarray(v[0], jnp.float32) for k, v in data.items()}
    a.update(w=jnp.asarray(ik.WEIGHTS, jnp.float32), h=jnp.float32(target.height))
    miss = lambda inc: float(jnp.linalg.norm(ik.leg_positions(jnp.asarray(inc, jnp.float32), a)[2] - a["goal"][0]))
    before, after = miss(np.zeros((4, 3))), miss(y[0])
    assert before == pytest.approx(0.02 * target.height, rel=1e-3)
    assert after < 0.1 * before, (before, after)

    def ankle(goal):
        sol = ik._gauss_newton(ik.leg_residuals, jnp.zeros((4, 3)), {**a, "goal": goal}, ik.GN_STEPS)
        return ik.leg_positions(sol, a)[2]

    jac = jax.jacobian(ankle)(a["goal"])  # d ankle / d goals, through the solver's steps
    assert np.isfinite(np.asarray(jac)).all()
    assert np.abs(np.diag(np.asarray(jac)[:, 0, :])).min() > 0.5  # the ankle follows its goal


def test_root_drop_is_smooth_and_enough():
    ft = 1 / 60
    F = 120
    hips = np.zeros((F, 2, 3))
    hips[..., 1] = 1.0
    goals = np.zeros((F, 2, 3))
    goals[50:60, 0, 1] = -0.05  # a held foot 5 % too far below the hip for ten frames
    weights = np.ones((F, 2))
    drop = analytic_ik.lower_root(hips, goals, [1.0 / analytic_ik.REACH, 1.0 / analytic_ik.REACH], weights, ft, 0.15)
    assert (drop[50:60] >= 0.05 - 1e-12).all()
    assert np.abs(np.diff(drop)).max() < 0.5 * 0.05  # spread over the ramp, not a step
    assert drop[:30].max() == 0.0 and drop[-30:].max() == 0.0
    assert analytic_ik.lower_root(hips, goals, [1.0, 1.0], np.zeros((F, 2)), ft, 0.15).max() == 0.0  # a free foot
