"""Foot contacts per joint on real shared clips: heel-off, flight, 30 and 120 fps, pops, any direction.

The sliding measure is the issue's: a target foot joint's horizontal speed over the frame pairs where
the SOURCE joint is planted (low and slower than 5 % of the actor's height per second), in % of the
target's height per second, beside the source joint's own speed on the same frames."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import shared_file

from diffrig.motion import metrics as MM
from diffrig.motion import map_clip, read_bvh, resample, select_frames
from diffrig.motion import retarget as RT
from diffrig.motion.contacts import planted
from diffrig.motion.retarget import FEET, Target, correspondence, retarget

PER_JOINT = RT.contacts  # the detection as shipped (the heel-off test swaps RT.contacts for variants)
FLOOR_JOINTS = ("left_ankle", "left_toe", "left_toe_end", "right_ankle", "right_toe", "right_toe_end")


@pytest.fixture(scope="module")
def target(small_rig):
    return Target.from_rig(small_rig)


def _clip(name, *frames):
    m = read_bvh(shared_file(f"bvh/{name}.bvh"))
    return select_frames(m, *frames) if frames else m


def _sliding(target, motion, r):
    """{foot joint: (target sliding, source sliding)} (nan where the source joint is never planted)."""
    src = correspondence(target, motion)[1]["source"]
    pos, _ = motion.global_pose()
    per = MM.sliding_beside_source(r.positions(target), [target.names.index(n) for n in FEET], pos,
                                   [motion.names.index(src[n]) for n in FEET], motion.frame_time,
                                   target.height, motion.height)
    return dict(zip(FEET, per))


def _within(t, s):
    return np.isnan(s) or t <= (max(s, 1.0) if s < 1.0 else s)


def _check_clip(target, motion):
    """Sliding within the actor's on every foot joint, floor respected, bone lengths exact."""
    full, rot = retarget(target, motion), retarget(target, motion, method="rotation")
    slide = _sliding(target, motion, full)
    assert any(not np.isnan(s) for _, s in slide.values()), "no planted frames: the clip tests nothing"
    assert all(_within(t, s) for t, s in slide.values()), slide
    # the measure bites: the copy without IK slides more than the actor on some joint
    assert not all(_within(t, s) for t, s in _sliding(target, motion, rot).values())
    x = full.positions(target)
    assert MM.frames_below_floor(x, [target.names.index(n) for n in FLOOR_JOINTS], target.floor, target.height) == 0
    assert MM.bone_length_error(x, target.parents, target.positions) < 1e-5


def test_30_fps_clip(target):
    m = _clip("cmu_jumping_jacks")
    assert m.fps == pytest.approx(30)
    _check_clip(target, m)


def test_120_fps_clip(target):
    m = _clip("cmu_12_01_walk")
    assert m.fps == pytest.approx(120)
    _check_clip(target, m)


def test_contacts_do_not_depend_on_the_frame_rate():
    """The same walk at 120 and at 30 fps: each foot joint is in contact on about the same share of
    the clip (thresholds in seconds and heights, speed over a span in seconds). The speed between
    neighbouring frames alone, which mocap noise raises at 120 fps, does not manage it."""
    m = _clip("cmu_01_01", 0, 1200)
    slow = resample(m, 30.0)
    maps = {"source": map_clip(m)}
    a, b = RT.contacts(m, maps).mean(axis=0), RT.contacts(slow, maps).mean(axis=0)
    assert a.min() > 0.2 and np.abs(a - b).max() < 0.07, (a, b)
    feet = lambda clip: clip.global_pose()[0][:, [clip.names.index(maps["source"][n]) for n in FEET]]
    raw = [planted(feet(c), c.frame_time, c.height).mean(axis=0) for c in (m, slow)]
    assert np.abs(raw[0] - raw[1]).max() > 0.07, raw


def _heel_off_frames(motion, maps, side):
    """Frame pairs where the source toe is planted and its ankle is not (the heel lifts)."""
    c = PER_JOINT(motion, maps)
    ankle, toe = FEET.index(side + "ankle"), FEET.index(side + "toe")
    ho = c[:, toe] & ~c[:, ankle]
    return ho[1:] & ho[:-1]


def _speeds(x, joint, frame_time, height):
    return np.linalg.norm(np.diff(x[:, joint][:, [0, 2]], axis=0), axis=1) / frame_time / height * 100.0


def _heel_off_measures(target, motion, r):
    """Over the heel-off frame pairs of the right foot: (target toe speed, actor toe speed, target
    ankle speed, actor ankle speed), means in % of each one's height per second."""
    maps = correspondence(target, motion)[1]
    pairs = _heel_off_frames(motion, maps, "right_")
    pos, _ = motion.global_pose()
    x = r.positions(target)
    src = maps["source"]
    out = []
    for n in ("right_toe", "right_ankle"):
        out.append(_speeds(x, target.names.index(n), motion.frame_time, target.height)[pairs].mean())
        out.append(_speeds(pos, motion.names.index(src[n]), motion.frame_time, motion.height)[pairs].mean())
    return out, int(pairs.sum())


def test_heel_off_toe_stays_while_the_heel_moves(target, monkeypatch):
    """cmu_12_01_walk: the right toe stays planted while its heel lifts. The target's toe is held
    (far slower than the actor's, which creeps), its ankle moves as the actor's does (not held with
    the toe)."""
    m = _clip("cmu_12_01_walk")
    (toe, toe_src, ankle, ankle_src), n = _heel_off_measures(target, m, retarget(target, m))
    assert n >= 20, n  # the clip has heel-off phases
    assert toe <= 0.25 * toe_src, (toe, toe_src)  # held (the actor's own toe creeps)
    assert ankle > 0.5 * ankle_src, (ankle, ankle_src)

    # one contact per foot fails it: planted only where both joints are (the toe slides) ...
    def both(motion, maps, pose=None):
        c = PER_JOINT(motion, maps, pose)
        for a, t in ((0, 1), (2, 3)):
            c[:, a] = c[:, t] = c[:, [a, t]].all(axis=1)
        return c

    # ... or planted where either is (the heel is held down with the toe)
    def either(motion, maps, pose=None):
        c = PER_JOINT(motion, maps, pose)
        for a, t in ((0, 1), (2, 3)):
            c[:, a] = c[:, t] = c[:, [a, t]].any(axis=1)
        return c

    for variant, fails in ((both, lambda v: v[0] > 0.25 * v[1]), (either, lambda v: v[2] <= 0.5 * v[3])):
        monkeypatch.setattr(RT, "contacts", variant)
        values, _ = _heel_off_measures(target, m, retarget(target, m))
        assert fails(values), (variant.__name__, values)
        monkeypatch.undo()


def test_flight_phase_has_no_contact_and_the_feet_leave_the_floor(target):
    """kaykit_jump_full_long: take-off, flight, landing. No foot joint is planted while all of the
    actor's feet are off the floor, and the target's feet are off its floor there too (a detector on
    speed alone plants the slow feet at the top of the jump)."""
    m = _clip("kaykit_jump_full_long")
    maps = correspondence(target, m)[1]
    pos, _ = m.global_pose()
    src = [m.names.index(maps["source"][n]) for n in FEET]
    up = (pos[:, src, 1] - np.percentile(pos[:, src, 1], 2, axis=0)) / m.height
    flight = (up > 0.03).all(axis=1)
    assert flight.sum() >= 10
    r = retarget(target, m)
    assert not r.contacts[flight].any()
    assert r.contacts[~flight].any()  # take-off and landing are planted
    x = r.positions(target)
    lowest = (x[:, [target.names.index(n) for n in FEET], 1].min(axis=1) - target.floor) / target.height
    assert (lowest[flight] > 0.5 * up[flight].min(axis=1)).all()
    # speed alone would plant joints in the flight phase
    speed_only = np.linalg.norm(np.diff(pos[:, src][..., [0, 2]], axis=0), axis=-1) / m.frame_time < 0.05 * m.height
    assert speed_only[flight[1:]].any()


def test_no_pop_when_a_contact_starts_or_ends(target, monkeypatch):
    """The IK's correction of the feet (full minus the copy without IK) changes smoothly: switching
    holds on and off in one frame instead of over RAMP_S makes it jump several times faster."""
    from diffrig.motion import contacts as C

    m = _clip("cmu_131_01")
    ref = retarget(target, m, method="rotation").positions(target)
    feet = [target.names.index(n) for n in FEET]
    smooth = MM.correction_speed(retarget(target, m).positions(target), ref, feet, m.frame_time, target.height)
    monkeypatch.setattr(C, "RAMP_S", 1e-6)
    hard = MM.correction_speed(retarget(target, m).positions(target), ref, feet, m.frame_time, target.height)
    assert smooth < 0.5 * hard, (smooth, hard)


def _turned(motion, degrees):
    """The clip turned about the vertical axis (root position and rotation)."""
    a = np.radians(degrees)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rot, trans = motion.rotations.copy(), motion.translations.copy()
    rot[:, 0] = R @ rot[:, 0]
    trans[:, 0] = trans[:, 0] @ R.T
    return replace(motion, rotations=rot, translations=trans)


@pytest.mark.parametrize("degrees", [0.0, 135.0])
def test_any_direction_and_a_first_frame_that_is_not_rest(target, degrees):
    """Mid-walk (frame 300 is a step, not the rest pose), walking along any direction."""
    m = _turned(_clip("cmu_131_01", 300, 700), degrees)
    slide = _sliding(target, m, retarget(target, m))
    assert sum(not np.isnan(s) for _, s in slide.values()) >= 3
    assert all(_within(t, s) for t, s in slide.values()), slide


def test_quadruped_clip_refused_in_one_line(target):
    m = _clip("m2m_fox_walk")
    with pytest.raises(ValueError) as exc:
        retarget(target, m)
    msg = str(exc.value)
    assert "m2m_fox_walk.bvh" in msg and "upright" in msg and "\n" not in msg


def test_detection_is_the_measures_definition():
    """contacts.planted: low (within 2 %H of the joint's low height) and slower than 5 %H/s."""
    ft = 0.01
    x = np.zeros((200, 1, 3))
    x[:100, 0, 0] = np.arange(100) * 0.04 * ft  # 4 %H/s: planted
    x[100:, 0, 0] = x[99, 0, 0] + np.arange(1, 101) * 0.06 * ft  # 6 %H/s: sliding
    x[150:, 0, 1] = 0.03  # and lifted by 3 %H
    p = planted(x, ft, 1.0)[:, 0]
    assert p[1:99].all() and not p[101:].any()
