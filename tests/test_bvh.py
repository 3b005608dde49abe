"""BVH reading and writing: parsing, malformed files, up/units detection on the shared clips,
round trips through write_bvh, Euler decomposition, frame selection and resampling."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from functools import lru_cache

import numpy as np
import pytest

from diffrig.motion import bvh, up_axis
from diffrig.motion.bvh import BVHError, Motion, parse_bvh, read_bvh, resample, select_frames, write_bvh
from diffrig.motion.rotations import (euler_to_matrix, matrix_to_euler, matrix_to_quaternion, quaternion_to_matrix,
                                      slerp)

from conftest import shared_file

CLIPS = ("cmu_01_01", "cmu_131_01", "cmu_jumping_jacks", "fair_dab", "fair_zombie", "rokoko_jesse_dance")
ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


@lru_cache(maxsize=None)
def clip(name: str) -> Motion:
    return read_bvh(shared_file(f"bvh/{name}.bvh"))


def raw_offsets(path) -> list[list[float]]:
    """OFFSET lines of a file, read independently of the parser (in file order)."""
    out = []
    for line in open(path).read().splitlines():
        w = line.split()
        if w[:1] == ["OFFSET"]:
            out.append([float(v) for v in w[1:4]])
    return out


# A small file exercising the syntax: tabs, CRLF, blank lines, '{' on the header line, position
# channels on a non-root joint, a joint without channels, two rotation orders, End Sites.
SMALL = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 90 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation

\tJOINT Spine {
\t\tOFFSET 0 10 0
\t\tCHANNELS 6 Xrotation Yrotation Zrotation Xposition Yposition Zposition
\t\tJOINT Head
\t\t{
\t\t\tOFFSET 0   20 0
\t\t\tCHANNELS 0
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 15 0
\t\t\t}
\t\t}
\t}
\tJOINT LeftLeg
\t{
\t\tOFFSET 10 -40 0
\t\tCHANNELS 3 yrotation XROTATION Zrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 -45 5
\t\t}
\t}
\tJOINT RightLeg
\t{
\t\tOFFSET -10 -40 0
\t\tCHANNELS 3 Zrotation Yrotation Xrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 -45 5
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.04

1 88 3 10 20 30 4 5 6 0.5 9 -0.5 7 8 9 -10 -20 -30
2 89 4 11 21 31 5 6 7 0.6 10 -0.6 8 9 10 -11 -21 -31
""".replace("\n", "\r\n")


def test_parse_small_file_values():
    m = parse_bvh(SMALL, "small.bvh", units="cm")
    assert m.names == ("Hips", "Spine", "Head", "Head_end", "LeftLeg", "LeftLeg_end", "RightLeg",
                       "RightLeg_end")
    assert m.parents == (-1, 0, 1, 2, 0, 4, 0, 6)
    assert m.is_end == (False, False, False, True, False, True, False, True)
    assert m.channels[2] == () and m.channels[4] == ("Yrotation", "Xrotation", "Zrotation")
    assert m.n_frames == 2 and m.frame_time == pytest.approx(0.04) and m.fps == 25.0
    assert m.up == "y" and m.units == "cm" and m.scale == 0.01
    np.testing.assert_allclose(m.offsets[4], [0.10, -0.40, 0.0])
    np.testing.assert_allclose(m.root_translation, [[0.01, 0.88, 0.03], [0.02, 0.89, 0.04]])
    # position channels replace the offset of a non-root joint too
    np.testing.assert_allclose(m.translations[:, 1], [[0.005, 0.09, -0.005], [0.006, 0.10, -0.006]])
    np.testing.assert_allclose(m.translations[:, 2], [[0, 0.2, 0]] * 2)
    # rotations compose in channel order: Zrotation Xrotation Yrotation -> Rz @ Rx @ Ry
    expect = euler_to_matrix(np.radians([[10, 20, 30], [11, 21, 31]]), "ZXY")
    np.testing.assert_allclose(m.rotations[:, 0], expect, atol=1e-12)
    rz, rx, ry = (bvh.axis_rotation(a, math.radians(v)) for a, v in ((2, 10), (0, 20), (1, 30)))
    np.testing.assert_allclose(m.rotations[0, 0], rz @ rx @ ry, atol=1e-12)
    np.testing.assert_allclose(m.rotations[:, 4], euler_to_matrix(np.radians([[7, 8, 9], [8, 9, 10]]), "YXZ"))
    np.testing.assert_allclose(m.rotations[:, 2], np.broadcast_to(np.eye(3), (2, 3, 3)))


def test_small_file_detects_centimetres_and_y_up():
    m = parse_bvh(SMALL, "small.bvh")
    # rest height 90 + 10 + 20 + 15 above the root, feet at 90 - 85 = 5: extent 140 cm
    assert (m.up, m.units) == ("y", "cm")
    assert m.height == pytest.approx(np.ptp(m.rest_positions()[:, 1]))
    assert 1.0 < m.height < 2.1


def _mutate(old: str, new: str, count: int = 1) -> str:
    assert old in SMALL
    return SMALL.replace(old, new, count)


MALFORMED = [
    ("CHANNELS 3 yrotation XROTATION Zrotation", "CHANNELS 3 yrotation Xrot Zrotation", "unknown channel 'Xrot'"),
    ("CHANNELS 3 yrotation XROTATION Zrotation", "CHANNELS 4 yrotation XROTATION Zrotation", "CHANNELS 4 lists 3"),
    ("CHANNELS 3 yrotation XROTATION Zrotation", "CHANNELS 3 yrotation Yrotation Zrotation", "repeated"),
    ("CHANNELS 3 yrotation XROTATION Zrotation", "CHANNELS x yrotation", "bad channel count"),
    ("-10 -20 -30\r\n2 89", "-10 -20\r\n2 89", "frame row has 17 values, expected 18"),
    ("Frames: 2", "Frames: 3", "only 2 frame rows, but Frames: 3"),
    ("Frames: 2", "Frames: two", "bad frame count"),
    ("-11 -21 -31", "-11 nan -31", "non-finite value 'nan'"),
    ("-11 -21 -31", "-11 inf -31", "non-finite value 'inf'"),
    ("-11 -21 -31", "-11 abc -31", "non-numeric value 'abc'"),
    ("OFFSET 10 -40 0", "OFFSET 10 -4O 0", "non-numeric value '-4O'"),
    ("OFFSET 10 -40 0", "OFFSET 10 -40", "OFFSET needs 3 numbers"),
    ("MOTION", "MOTIONS", "no MOTION section"),
    ("Frame Time: 0.04", "Frame Time: 0", "Frame Time must be positive"),
    ("\t}\r\n\tJOINT LeftLeg", "\tJOINT LeftLeg", "not closed before MOTION"),
    ("}\r\nMOTION", "}\r\n}\r\nMOTION", "without a matching '{'"),
    ("\t\t}\r\n\t}\r\n\tJOINT LeftLeg", "\t\t}\r\n\t}\r\n\t}\r\n\tJOINT LeftLeg", "JOINT outside"),
    ("\t\t\tCHANNELS 0\r\n", "\t\t\tCHANNELS 0\r\n\t\t\tOFFSET 1 2 3\r\n", "second OFFSET"),
    ("\t\t\t\tOFFSET 0 15 0\r\n", "\t\t\t\tOFFSET 0 15 0\r\n\t\t\t\tCHANNELS 1 Xrotation\r\n", "End Site cannot"),
    ("JOINT RightLeg", "JOINT LeftLeg", "duplicate joint name 'LeftLeg'"),
    ("HIERARCHY", "HIERARCHIE", "expected HIERARCHY"),
]


@pytest.mark.parametrize("old,new,problem", MALFORMED, ids=[p for _, _, p in MALFORMED])
def test_malformed_files_raise_one_line_errors(tmp_path, old, new, problem):
    path = tmp_path / "bad.bvh"
    path.write_text(_mutate(old, new), newline="")
    with pytest.raises(BVHError) as e:
        read_bvh(path)
    err = e.value
    assert isinstance(err, ValueError)
    assert err.path == str(path) and problem in err.problem
    assert str(err) == f"{path}: {err.problem}" and "\n" not in str(err)


def test_several_roots_rejected(tmp_path):
    body = SMALL.split("MOTION")[0].replace("HIERARCHY\r\n", "")
    text = "HIERARCHY\r\n" + body + body.replace("Hips", "Hips2").replace("Spine", "S2").replace(
        "Head", "H2").replace("LeftLeg", "L2").replace("RightLeg", "R2") + "MOTION" + SMALL.split("MOTION")[1]
    with pytest.raises(BVHError, match="several ROOT joints"):
        parse_bvh(text, "two.bvh")


def test_error_names_the_line(tmp_path):
    text = _mutate("-11 -21 -31", "-11 x -31")
    bad_line = next(i for i, line in enumerate(text.split("\r\n"), 1) if " x " in line)
    with pytest.raises(BVHError, match=f"line {bad_line}:"):
        parse_bvh(text, "f.bvh")


def test_extra_rows_are_ignored():
    m = parse_bvh(SMALL + "9 9 9 9 9 9 9 9 9 9 9 9 9 9 9 9 9 9\r\n\r\n", "x.bvh")
    assert m.n_frames == 2 and m.root_translation[-1, 1] == pytest.approx(0.89)


def test_missing_file_is_a_bvh_error(tmp_path):
    with pytest.raises(BVHError, match="cannot read"):
        read_bvh(tmp_path / "nope.bvh")


def test_bvh_module_does_not_import_jax():
    code = "import sys, diffrig.motion, diffrig.motion.bvh, diffrig.motion.names; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ------------------------------------------------------------------------------- the shared clips
@pytest.mark.parametrize("name", CLIPS)
def test_shared_clip_in_metres_y_up(name):
    m = clip(name)
    path = shared_file(f"bvh/{name}.bvh")
    # the file's OFFSETs, scaled and rotated, are the clip's offsets (End Sites included)
    raw = np.array(raw_offsets(path))
    np.testing.assert_allclose(m.offsets, m.scale * raw @ bvh.UP_ROTATIONS[m.up].T, atol=1e-9)
    # a plausible human height in metres, measured on the pose the detector used
    ref = m.reference_positions()
    assert 1.0 < m.height < 2.1 and m.height == pytest.approx(np.ptp(ref[:, 1]))
    # +Y up: the joints highest in the reference pose belong to the upper body, the lowest to the legs
    parts = bvh.body_parts(m.parents)
    assert np.argmax(ref[:, 1]) in parts.upper
    assert np.argmin(ref[:, 1]) in parts.legs[0] + parts.legs[1]
    # the floor is y = 0: over the clip the lowest joint comes within 10 cm of it, and never far below
    x, _ = m.global_pose()
    low = x[..., 1].min(axis=1)
    assert np.quantile(low, 0.1) < 0.10 and low.min() > -0.10
    assert m.fps in (30.0, 100.0, 120.0) and m.n_frames == int(
        next(line.split()[1] for line in open(path) if line.startswith("Frames:")))


def test_z_up_clip_is_rotated_and_overrides_apply():
    path = shared_file("bvh/fair_dab.bvh")
    auto = clip("fair_dab")
    raw = read_bvh(path, up="y", units=1.0)           # as written in the file
    assert (raw.up, raw.units, raw.scale) == ("y", "custom", 1.0)
    # the file's tallest extent is along Z (it is Z-up), and auto rotated it to Y
    assert np.argmax(np.ptp(raw.rest_positions(), axis=0)) == 2
    np.testing.assert_allclose(auto.rest_positions() / auto.scale,
                               raw.rest_positions() @ bvh.UP_ROTATIONS["z"].T, atol=1e-9)
    cm = read_bvh(path, units="cm")
    assert cm.scale == 0.01 and cm.height == pytest.approx(auto.height / auto.scale * 0.01)
    with pytest.raises(BVHError, match="unknown units 'furlong'"):
        read_bvh(path, units="furlong")
    with pytest.raises(BVHError, match="unknown up axis 'w'"):
        read_bvh(path, up="w")


def test_rokoko_rest_pose_is_folded_so_a_frame_is_used():
    m = clip("rokoko_jesse_dance")
    parts = bvh.body_parts(m.parents)
    cos_rest, _ = up_axis._uprightness(m.rest_positions(), parts)
    cos_ref, _ = up_axis._uprightness(m.reference_positions(), parts)
    assert m.reference_frame >= 0
    assert cos_rest > -0.7 > cos_ref


def test_detected_units_follow_the_documented_rule():
    for name in CLIPS:
        m = clip(name)
        h = m.height / m.scale
        dist = {u: abs(math.log(h * bvh.UNIT_SCALES[u] / bvh.TYPICAL_HEIGHT_M)) for u in bvh.DETECTED_UNITS}
        assert m.units == min(dist, key=dist.get)


# --------------------------------------------------------------------------------------- writing
def _assert_same_motion(a: Motion, b: Motion, atol=2e-6):
    assert a.names == b.names and a.parents == b.parents and a.is_end == b.is_end
    assert a.n_frames == b.n_frames and a.frame_time == pytest.approx(b.frame_time, rel=1e-9)
    np.testing.assert_allclose(a.offsets, b.offsets, atol=atol)
    xa, ga = a.global_pose()
    xb, gb = b.global_pose()
    np.testing.assert_allclose(xa, xb, atol=atol * 10)
    np.testing.assert_allclose(ga, gb, atol=1e-6)


@pytest.mark.parametrize("name", ["cmu_131_01", "fair_dab", "rokoko_jesse_dance"])
def test_write_read_round_trip(tmp_path, name):
    m = select_frames(clip(name), 0, 60)
    out = write_bvh(tmp_path / "rt.bvh", m)
    back = read_bvh(out)
    assert (back.up, back.units) == ("y", "m")
    _assert_same_motion(m, back)
    assert all(back.rotation_order(j) in ("", "ZYX") for j in range(back.n_joints))
    assert [p for p in os.listdir(tmp_path)] == ["rt.bvh"]


@pytest.mark.parametrize("order", ORDERS + (None,))
def test_write_in_any_rotation_order(tmp_path, order):
    m = select_frames(clip("cmu_131_01"), 100, 140)
    back = read_bvh(write_bvh(tmp_path / "o.bvh", m, order=order))
    want = {j: (order or m.rotation_order(j)) for j in range(m.n_joints) if m.rotation_order(j)}
    assert {j: back.rotation_order(j) for j in want} == want
    _assert_same_motion(m, back)


@pytest.mark.parametrize("units", ["m", "dm", "cmu", "in", "cm", "mm"])
def test_units_detected_after_writing_in_them(tmp_path, units):
    m = select_frames(clip("cmu_01_01"), 0, 10)
    back = read_bvh(write_bvh(tmp_path / "u.bvh", m, units=units))
    assert back.units == units and back.scale == bvh.UNIT_SCALES[units]
    _assert_same_motion(m, back, atol=1e-5)


def test_z_up_file_written_and_read_back(tmp_path):
    m = select_frames(clip("cmu_jumping_jacks"), 0, 20)
    c = bvh.UP_ROTATIONS["z"].T  # +Y -> +Z: the clip as a Z-up exporter would write it
    zup = Motion(m.names, m.parents, m.offsets @ c.T, m.channels, m.is_end, c @ m.rotations @ c.T,
                 m.translations @ c.T, m.frame_time)
    assert np.argmax(np.ptp(zup.rest_positions(), axis=0)) == 2
    back = read_bvh(write_bvh(tmp_path / "z.bvh", zup))
    assert back.up == "z"
    _assert_same_motion(m, back)


def test_write_is_atomic(tmp_path, monkeypatch):
    m = select_frames(clip("fair_dab"), 0, 5)
    target = tmp_path / "keep.bvh"
    target.write_text("old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(bvh.os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_bvh(target, m)
    assert target.read_text() == "old" and os.listdir(tmp_path) == ["keep.bvh"]


# ------------------------------------------------------------------------------------- rotations
@pytest.mark.parametrize("order", ORDERS)
def test_euler_decomposition_inverts_composition(order):
    rng = np.random.default_rng(ORDERS.index(order))
    ang = rng.uniform(-np.pi, np.pi, (500, 3))
    ang[:, 1] = rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, 500)
    r = euler_to_matrix(ang, order)
    back = matrix_to_euler(r, order)
    np.testing.assert_allclose(back, ang, atol=1e-9)
    # gimbal lock: the middle angle at +-90 degrees still reproduces the matrix
    lock = ang.copy()
    lock[:, 1] = np.where(rng.random(500) < 0.5, np.pi / 2, -np.pi / 2)
    r = euler_to_matrix(lock, order)
    np.testing.assert_allclose(euler_to_matrix(matrix_to_euler(r, order), order), r, atol=1e-9)


def test_euler_orders_differ():
    ang = np.radians([30.0, 40.0, 50.0])
    mats = [euler_to_matrix(ang, o) for o in ORDERS]
    assert all(not np.allclose(a, b) for i, a in enumerate(mats) for b in mats[i + 1:])


def test_quaternion_round_trip_and_slerp():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(1000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    r = quaternion_to_matrix(q)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion(r), q, atol=1e-9)
    a, b = q[:500], q[500:]
    np.testing.assert_allclose(slerp(a, b, 0.0), a, atol=1e-12)
    ends = slerp(a, b, 1.0)
    np.testing.assert_allclose(np.abs(np.sum(ends * b, -1)), 1.0, atol=1e-9)
    # the midpoint is equally far (in angle) from both ends, and on the shortest arc
    mid = slerp(a, b, 0.5)
    da, db = np.abs(np.sum(mid * a, -1)), np.abs(np.sum(mid * b, -1))
    np.testing.assert_allclose(da, db, atol=1e-9)
    assert np.all(da >= np.abs(np.sum(a * b, -1)) - 1e-12)


# ------------------------------------------------------------------------------ frames, resampling
def test_select_frames():
    m = clip("cmu_131_01")
    s = select_frames(m, 10, 110, 2)
    assert s.n_frames == 50 and s.frame_time == pytest.approx(2 * m.frame_time)
    np.testing.assert_array_equal(s.rotations[3], m.rotations[16])
    np.testing.assert_array_equal(s.translations[-1], m.translations[108])


def test_resample_down_keeps_the_matching_frames():
    m = select_frames(clip("cmu_01_01"), 0, 241)  # 2 s at 120 fps
    r = resample(m, 30)
    assert m.fps == 120 and r.n_frames == 61 and r.fps == 30
    # every 4th source frame is a target frame
    np.testing.assert_allclose(r.rotations, m.rotations[::4], atol=1e-9)
    np.testing.assert_allclose(r.translations, m.translations[::4], atol=1e-12)
    # a rate that is not a divisor: 120 -> 50 fps, frame k at source frame 2.4 k
    r50 = resample(m, 50)
    assert r50.n_frames == 101
    np.testing.assert_allclose(r50.translations[5], m.translations[12], atol=1e-12)
    np.testing.assert_allclose(r50.translations[1], 0.6 * m.translations[2] + 0.4 * m.translations[3],
                               atol=1e-12)


def test_resample_up_interpolates_between_frames():
    m = select_frames(clip("fair_zombie"), 0, 31)
    r = resample(m, 2 * m.fps)
    assert r.n_frames == 2 * m.n_frames - 1
    np.testing.assert_allclose(r.rotations[::2], m.rotations, atol=1e-9)
    np.testing.assert_allclose(r.translations[1::2], 0.5 * (m.translations[:-1] + m.translations[1:]), atol=1e-9)
    # an inserted rotation is the geodesic midpoint of its neighbours
    qa, qm, qb = m.quaternions[:-1], r.quaternions[1::2], m.quaternions[1:]
    ang = lambda p, q: 2 * np.arccos(np.clip(np.abs(np.sum(p * q, -1)), 0, 1))
    np.testing.assert_allclose(ang(qa, qm), ang(qm, qb), atol=1e-6)
    np.testing.assert_allclose(ang(qa, qm), 0.5 * ang(qa, qb), atol=1e-6)


def test_zero_frames_and_non_humanoid_skeletons():
    text = SMALL.replace("Frames: 2", "Frames: 0")
    m = parse_bvh(text, "rest.bvh")
    assert m.n_frames == 0 and m.rotations.shape == (0, 8, 3, 3) and m.units == "cm"
    chain = ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n"
             "JOINT b\n{\nOFFSET 150 0 0\nCHANNELS 1 Zrotation\nEnd Site\n{\nOFFSET 50 0 0\n}\n}\n}\n"
             "MOTION\nFrames: 1\nFrame Time: 0.1\n1 2 3 90\n")
    m = parse_bvh(chain, "chain.bvh")   # lies along X: measured by its largest extent, 200 -> cm
    assert (m.up, m.units) == ("y", "cm")
    x, _ = m.global_pose()
    np.testing.assert_allclose(x[0, 2], [0.01 + 1.5, 0.02 + 0.5, 0.03], atol=1e-12)
