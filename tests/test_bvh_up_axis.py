"""Up-axis detection on every shared clip (mocap and glTF-converted game clips), and on the clips turned
to every other up axis and facing, rescaled, resampled, or carried by position channels alone."""

from __future__ import annotations

import json
from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest

from diffrig.motion import bvh
from diffrig.motion.bvh import Motion, read_bvh, resample
from diffrig.motion.names import map_clip
from diffrig.motion.up_axis import detect_up_and_units, to_project_frame

from conftest import shared_data_dir, shared_file

MOCAP = ("cmu_01_01", "cmu_131_01", "cmu_jumping_jacks", "cmu_12_01_walk", "fair_dab", "fair_zombie",
         "rokoko_jesse_dance")
GAME = ("kaykit_walking_a", "kaykit_running_a", "kaykit_jump_full_long", "kaykit_sneaking",
        "robotexpressive_walking", "quaternius_knight_walking", "quaternius_mech_george_walk",
        "quaternius_cyberpunk_run_left", "godot_robot_run")
HUMANOID = MOCAP + GAME
QUADRUPED = "m2m_fox_walk"
# The manifest gives every clip as +Y up; the two AnimatedDrawings clips are Z-up in the file: their
# hierarchy and every frame stand along +Z, and AnimatedDrawings' own motion config for dab says `up: +z`.
FILE_UP = {"fair_dab": "z", "fair_zombie": "z"}


@lru_cache(maxsize=None)
def clip(name: str) -> Motion:
    return read_bvh(shared_file(f"bvh/{name}.bvh"))


def yaw(deg: float) -> np.ndarray:
    return bvh.axis_rotation(1, np.radians(deg))


def turned(m: Motion, c: np.ndarray, scale: float = 1.0) -> Motion:
    """The clip with every position mapped by x -> scale * c x (as an exporter in that frame would write it)."""
    return replace(m, offsets=scale * m.offsets @ c.T, translations=scale * m.translations @ c.T,
                   rotations=c @ m.rotations @ c.T, up="y", units="m", scale=1.0, reference_frame=-1, source="")


def hips_to_head_deg(m: Motion) -> float:
    """Median angle between +Y and the hips -> head line over the clip (as retargeting checks it)."""
    jm = map_clip(m)
    x, _ = m.global_pose()
    d = x[:, m.index(jm["head"])] - x[:, m.index(jm["hips"])]
    return float(np.degrees(np.arccos(np.median(d[:, 1] / np.linalg.norm(d, axis=1)))))


@pytest.mark.parametrize("name", HUMANOID)
def test_shared_clip_is_read_upright(name):
    m = clip(name)
    assert m.up == FILE_UP.get(name, "y") and m.up_doubt == ""
    assert hips_to_head_deg(m) < 30.0
    # the legs hang below the pelvis, the chest sits above it
    parts = bvh.body_parts(m.parents)
    x = m.reference_positions()
    legs = x[list(parts.legs[0] + parts.legs[1])]
    assert legs[:, 1].mean() < x[parts.pelvis, 1] < x[parts.chest, 1]


def test_manifest_up_axes():
    """Every clip of the manifest is detected with its listed up axis (the quadruped stays at +Y with a
    doubt), except the two files whose data contradict it (FILE_UP)."""
    clips = json.loads((shared_data_dir() / "manifest.json").read_text())["clips"]
    assert {c["name"] for c in clips} == set(HUMANOID) | {QUADRUPED}
    for c in clips:
        listed = c["up_axis"].split()[0].lower().lstrip("+")
        got = clip(c["name"])
        assert got.up == FILE_UP.get(c["name"], listed), c["name"]
        assert (c["name"] in FILE_UP) == (got.up != listed)


def test_quadruped_stays_y_up_with_a_doubt():
    m = read_bvh(shared_file(f"bvh/{QUADRUPED}.bvh"))
    assert m.up == "y" and "quadruped" in m.up_doubt and "\n" not in m.up_doubt


def test_helper_bones_do_not_make_a_pelvis():
    """IK feet, pole targets and control bones hanging from the root are not limbs: the pelvis is where
    the legs meet the spine, not the root."""
    want = {"robotexpressive_walking": ("Body", "Torso_1", {"UpperLegL", "UpperLegR"}),
            "quaternius_knight_walking": ("Body", "Torso", {"UpperLeg.L", "UpperLeg.R"}),
            "quaternius_cyberpunk_run_left": ("Body", "Chest", {"UpperLeg.L", "UpperLeg.R"}),
            "godot_robot_run": ("hip", "chest", {"r-thigh", "l-thigh"}),
            "kaykit_walking_a": ("hips", "chest", {"upperleg.l", "upperleg.r"})}
    for name, (pelvis, chest, legs) in want.items():
        m = clip(name)
        parts = bvh.body_parts(m.parents)
        got = (m.names[parts.pelvis], m.names[parts.chest], {m.names[leg[0]] for leg in parts.legs})
        assert got == (pelvis, chest, legs), name


@pytest.mark.parametrize("name", HUMANOID)
def test_turned_clip_is_detected_and_brought_back(name):
    """The clip written by an exporter with any up axis, facing +Z or -Z (or sideways), comes back
    upright: the same poses as the clip read from the shared file, turned only about +Y."""
    m = clip(name)
    frames = np.linspace(0, m.n_frames - 1, 5).astype(int)
    want = m.global_pose(frames)[0]
    for up, c in bvh.UP_ROTATIONS.items():
        for deg in (0.0, 180.0, 90.0):
            det = detect_up_and_units(turned(m, c.T @ yaw(deg)))
            assert (det.up, det.doubt) == (up, ""), (up, deg)
            back = to_project_frame(turned(m, c.T @ yaw(deg)), det)
            np.testing.assert_allclose(back.global_pose(frames)[0], want @ yaw(deg).T, atol=1e-9)


@pytest.mark.parametrize("name", ["kaykit_running_a", "quaternius_cyberpunk_run_left",
                                  "godot_robot_run", "rokoko_jesse_dance", "cmu_131_01"])
def test_units_and_frame_rate_leave_the_axis(name):
    """Metres, centimetres, millimetres or inches, and any frame rate, give the same up axis, and the
    units that give the same height."""
    m = clip(name)
    for unit in ("m", "cm", "mm", "in"):
        det = detect_up_and_units(turned(m, bvh.UP_ROTATIONS["z"].T, 1.0 / bvh.UNIT_SCALES[unit]))
        assert (det.up, det.units) == ("z", unit)
        assert det.source_height * det.scale == pytest.approx(m.height, rel=1e-9)
    for fps in (24, 60, 120):
        r = resample(m, fps)
        assert detect_up_and_units(r).up == "y"
        assert detect_up_and_units(turned(r, bvh.UP_ROTATIONS["-x"].T)).up == "-x"


@pytest.mark.parametrize("name", ["robotexpressive_walking", "godot_robot_run", "cmu_131_01", "fair_dab"])
def test_position_channels_on_every_joint(name):
    """Every joint carried by position channels and the OFFSETs all zero (the rest pose a point): the
    frames alone give the axis and the reference pose, and the joint map is unchanged."""
    m = clip(name)
    chans = tuple(("Xposition", "Yposition", "Zposition") + tuple(c for c in ch if c.endswith("rotation"))
                  for ch in m.channels)
    bare = replace(m, offsets=np.zeros_like(m.offsets), channels=chans)
    z = turned(bare, bvh.UP_ROTATIONS["z"].T)
    det = detect_up_and_units(z)
    assert det.up == "z" and det.reference_frame >= 0 and det.doubt == ""
    back = to_project_frame(z, det)
    assert back.height == pytest.approx(np.ptp(back.reference_positions()[:, 1]))
    assert map_clip(back).as_dict() == map_clip(m).as_dict()


def test_rest_pose_and_motion_that_disagree_give_y_with_a_doubt():
    """A rest pose standing along +Y under a motion standing along +Z: no guess, +Y and a doubt; a
    rest pose folded (Rokoko's) under a standing motion: the motion's axis, no doubt."""
    m = clip("cmu_jumping_jacks")
    c = bvh.UP_ROTATIONS["z"].T
    rot = m.rotations.copy()
    rot[:, 0] = c @ rot[:, 0]
    split = replace(m, rotations=rot, translations=m.translations.copy())
    split.translations[:, 0] = m.translations[:, 0] @ c.T
    det = detect_up_and_units(split)
    assert det.up == "y" and "rest pose stands along +Y but the motion along +Z" in det.doubt
    r = clip("rokoko_jesse_dance")
    det = detect_up_and_units(turned(r, bvh.UP_ROTATIONS["-z"].T))
    assert det.up == "-z" and det.doubt == "" and det.reference_frame >= 0
