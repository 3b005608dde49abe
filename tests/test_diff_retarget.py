"""(c) of the differentiable layer: the gradient of a retargeted walk's foot sliding w.r.t. the
character's leg length, through the legs' IK (implicit adjoint), agrees with float64 finite
differences, and the check rejects the gradient that holds the IK's solution constant."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_file
from diffrig.diff import check, retarget

GOAL = 1e-3


@pytest.fixture(scope="module")
def setup(small_rig):
    from diffrig.motion import read_bvh
    from diffrig.motion.retarget import Target

    return Target.from_rig(small_rig), read_bvh(str(shared_file("bvh/cmu_12_01_walk.bvh")))


def test_sliding_gradient_through_the_ik(setup):
    target, motion = setup
    good = check.retarget_check(target, motion, frames=slice(0, 60))
    print(f"\n(c) d sliding / d leg length {good['grad']}, finite differences {good['fd']}, "
          f"error {good['error']:.2e}")
    assert good["loss"] > 0 and abs(good["fd"][0]) > 1e-4
    assert good["error"] < GOAL
    assert check.retarget_check(target, motion, frames=slice(0, 60), wrong=True)["error"] > 10 * GOAL


def test_ik_puts_the_feet_on_their_goals(setup):
    """The solved ankles and toes are much nearer their (held) goals than the transferred pose's,
    and the held ankles slide less."""
    import jax
    import jax.numpy as jnp

    from diffrig.motion.ik import leg_positions

    target, motion = setup
    clip = retarget.prepare(target, motion, slice(0, 60), dtype=np.float32)
    j = jnp.asarray(target.positions, jnp.float32)
    root, batch = retarget.leg_problems(j, clip)
    y = retarget.solve_legs(batch, clip)
    miss = lambda y: np.asarray(jnp.linalg.norm(jax.vmap(leg_positions)(y, batch)[:, 2:4] - batch["goal"], axis=-1))
    before, after = miss(jnp.zeros_like(y)), miss(y)
    print(f"\nfeet from their goals: transferred {before.mean():.4f}, after IK {after.mean():.4f} (heights "
          f"{float(clip.height):.3f})")
    assert after.mean() < 0.2 * before.mean()
    rot, root = retarget.retarget(j, clip)
    assert (float(retarget.foot_sliding(j, rot, root, clip))
            < float(retarget.foot_sliding(j, jnp.asarray(clip.rotations), root, clip)))


def test_vmap_and_jit(setup):
    """`retarget` and `foot_sliding` under jax.jit(jax.vmap(...)) over characters with longer or
    shorter legs give each character's sliding as calling them one at a time does, and the
    characters' slidings differ by far more than that."""
    import jax
    import jax.numpy as jnp

    target, motion = setup
    clip = retarget.prepare(target, motion, slice(0, 60), dtype=np.float32)
    j = jnp.asarray(target.positions, jnp.float32)

    def sliding(s):
        x = retarget.scale_legs(j, clip, s)
        rot, root = retarget.retarget(x, clip)
        return retarget.foot_sliding(x, rot, root, clip)

    scales = jnp.asarray([0.9, 1.0, 1.1], jnp.float32)
    batched = np.asarray(jax.jit(jax.vmap(sliding))(scales))
    one = np.array([float(jax.jit(sliding)(s)) for s in scales])
    np.testing.assert_allclose(batched, one, rtol=1e-3)
    assert np.ptp(one) > 10 * 1e-3 * np.abs(one).max()
