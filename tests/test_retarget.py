"""Retargeting: rest alignment, proportions, foot contacts, IK, glTF/BVH output, `diffrig animate`."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT, shared_file

from diffrig.motion import read_bvh, select_frames
from diffrig.motion import metrics as MM
from diffrig.motion.retarget import EFFECTORS, FEET, LIMB_ROOTS, Target, correspondence, effector_goals, retarget

CLIPS = ("cmu_01_01", "cmu_131_01", "cmu_jumping_jacks", "fair_dab", "fair_zombie", "rokoko_jesse_dance")


@pytest.fixture(scope="module")
def target(small_rig):
    return Target.from_rig(small_rig)


@pytest.fixture(scope="module")
def walk():
    """256 frames of the start-walk-stop clip (CMU 3dsMax names, T-pose rest, 120 fps)."""
    return select_frames(read_bvh(shared_file("bvh/cmu_131_01.bvh")), 300, 556)


@pytest.fixture(scope="module")
def walk_results(target, walk):
    return {m: retarget(target, walk, method=m) for m in ("naive", "rotation", "full")}


def _idx(target, names):
    return [target.names.index(n) for n in names]


@pytest.mark.parametrize("clip", CLIPS)
def test_rest_alignment_points_limbs_like_the_source(target, clip):
    m = select_frames(read_bvh(shared_file(f"bvh/{clip}.bvh")), 0, 10)
    src_pos, _ = m.global_pose()
    _, maps = correspondence(target, m)
    jmap = maps["source"].as_dict()
    errs = {}
    for method in ("naive", "rotation"):
        r = retarget(target, m, method=method)
        errs[method] = MM.limb_direction_error(r.positions(target), target.names, src_pos, m.names, jmap)
    assert errs["rotation"] < 2.0, errs  # every limb points where the source's does
    if clip.startswith("cmu"):  # T-pose rest onto the A-pose character: the copy is far off
        assert errs["naive"] > 10.0, errs


def test_bone_lengths_exact_and_feet_planted(target, walk, walk_results):
    rest = target.positions
    for method, r in walk_results.items():
        x = r.positions(target)
        assert MM.bone_length_error(x, target.parents, rest) < 1e-5, method
    feet = _idx(target, FEET)
    slide = {m: MM.foot_sliding(r.positions(target), feet, r.contacts, walk.frame_time, target.height)
             for m, r in walk_results.items()}
    assert walk_results["full"].contacts.any()
    assert slide["full"] < 0.7 * slide["rotation"] and slide["full"] < 0.5 * slide["naive"], slide
    toes = _idx(target, ("left_toe_end", "right_toe_end", "left_ankle", "right_ankle"))
    below = MM.frames_below_floor(walk_results["full"].positions(target), toes, target.floor, target.height)
    assert below == 0


def test_full_follows_the_scaled_effector_paths_better_than_naive(target, walk, walk_results):
    _, maps = correspondence(target, walk)
    goals = effector_goals(target, walk, maps)
    err = {m: MM.effector_path_error(r.positions(target), _idx(target, EFFECTORS), _idx(target, LIMB_ROOTS),
                                     goals, target.height) for m, r in walk_results.items()}
    assert err["full"] <= err["rotation"] + 1e-6 and err["full"] < err["naive"], err


def test_root_scaled_by_leg_length_and_in_place(target, walk, walk_results):
    r = walk_results["rotation"]
    src = walk.global_pose()[0][:, 0]
    travelled_src = np.linalg.norm(src[-1, [0, 2]] - src[0, [0, 2]])
    travelled = np.linalg.norm(r.root[-1, [0, 2]] - r.root[0, [0, 2]])
    assert travelled == pytest.approx(r.info["scale"] * travelled_src, rel=1e-6)
    # scale = leg-length ratio: a character with legs twice as long strides twice as far
    big = Target(target.names, target.parents, target.positions * 2.0, target.floor * 2.0, target.height * 2.0)
    assert retarget(big, walk, method="rotation").info["scale"] == pytest.approx(2 * r.info["scale"], rel=1e-6)
    locked = retarget(target, walk, in_place=True)
    assert np.ptp(locked.root[:, 0]) < 1e-9 and np.ptp(locked.root[:, 2]) < 1e-9
    assert np.ptp(locked.root[:, 1]) > 0  # the hips still bob


def test_unknown_names_map_by_geometry(target, walk):
    from dataclasses import replace

    rng = np.random.default_rng(0)
    renamed = replace(walk, names=tuple(f"j{rng.integers(1e9)}" for _ in walk.names))
    a = retarget(target, walk, method="rotation")
    b = retarget(target, renamed, method="rotation")
    assert b.info["convention"] == "geometry"
    xa, xb = a.positions(target), b.positions(target)
    main = _idx(target, ("hips", "left_knee", "right_knee", "left_wrist", "right_wrist", "head"))
    assert np.abs(xa[:, main] - xb[:, main]).max() < 0.02 * target.height


def test_bvh_out_round_trip(tmp_path, target, walk_results):
    from diffrig.motion import write_bvh

    r = walk_results["full"]
    path = write_bvh(tmp_path / "walk.bvh", r.to_motion(target))
    back = read_bvh(path, up="y", units="m")
    x, _ = back.global_pose()
    assert back.names[:len(target.names)] == target.names
    assert np.abs(x[:, :len(target.names)] - r.positions(target)).max() < 1e-4 * target.height


def _run(args, env=None):
    return subprocess.run([sys.executable, "-m", "diffrig.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO_ROOT, timeout=600, env=env)


@pytest.fixture(scope="module")
def rigged(tmp_path_factory, small_mesh_path):
    out = tmp_path_factory.mktemp("animate") / "out"
    env = {**os.environ, "DIFFRIG_JAX_CACHE": str(tmp_path_factory.mktemp("jax"))}
    p = _run(["rig", small_mesh_path, "-o", out], env)
    assert p.returncode == 0, p.stderr[-2000:]
    return out, env


def test_cli_animate_adds_valid_animations(rigged):
    from diffrig.export import read_glb

    out, env = rigged
    clip = shared_file("bvh/cmu_jumping_jacks.bvh")
    p = _run(["animate", out, clip, shared_file("bvh/fair_dab.bvh"), "--frames", "0:60", "--bvh-out", "--json"], env)
    assert p.returncode == 0, p.stderr[-2000:]
    # units and up axis given instead of detected (fair_dab is Z-up, in inches): the same motion
    q = _run(["animate", out, shared_file("bvh/fair_dab.bvh"), "--frames", "0:60", "--units", "in", "--up", "z",
              "--json"], env)
    assert q.returncode == 0, q.stderr[-2000:]
    given = json.loads(q.stdout)["clips"][0]
    assert given["scale"] == pytest.approx(json.loads(p.stdout)["clips"][1]["scale"], rel=1e-6)
    assert p.returncode == 0, p.stderr[-2000:]
    summary = json.loads(p.stdout)
    assert [c["animation"] for c in summary["clips"]] == ["cmu_jumping_jacks", "fair_dab"]
    g = read_glb(out / "character.glb")
    anims = {a.name: a for a in g["animations"]}
    assert set(anims) == {"cmu_jumping_jacks", "fair_dab"}
    a = anims["cmu_jumping_jacks"]
    assert a.rotations.shape == (60, len(g["names"]), 4)
    assert np.ptp(a.rotations, axis=0).max() > 0.1  # the joints move
    assert (out / "cmu_jumping_jacks.bvh").is_file()
    import shutil

    from conftest import _in_ci

    if shutil.which("node") and (REPO_ROOT / "viewer/node_modules/gltf-validator").is_dir():
        from diffrig.export import validate

        assert validate(out / "character.glb")["errors"] == 0
    elif _in_ci():
        pytest.fail("node / gltf-validator missing under CI")


@pytest.mark.parametrize("problem", ["bad_bvh", "no_character", "bad_frames", "bad_units", "quadruped"])
def test_cli_animate_user_errors(tmp_path, rigged, problem):
    out, env = rigged
    clip = shared_file("bvh/cmu_jumping_jacks.bvh")
    before = (out / "character.glb").read_bytes()
    if problem == "bad_bvh":
        bad = tmp_path / "bad.bvh"
        bad.write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 2 Xposition\n}\nMOTION\n")
        args = ["animate", out, bad]
        name = "bad.bvh"
    elif problem == "no_character":
        args = ["animate", tmp_path, clip]
        name = "character.glb"
    elif problem == "bad_frames":
        args = ["animate", out, clip, "--frames", "x:y"]
        name = "--frames"
    elif problem == "bad_units":
        args = ["animate", out, clip, "--units", "furlong"]
        name = "furlong"
    else:  # a fox: refused, not retargeted onto the humanoid
        args = ["animate", out, shared_file("bvh/m2m_fox_walk.bvh")]
        name = "m2m_fox_walk.bvh"
    p = _run(args, env)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and name in lines[0] and "Traceback" not in p.stderr
    assert (out / "character.glb").read_bytes() == before


def test_a_pose_source_onto_a_t_pose_target(tmp_path, target, walk_results):
    """And back: a clip whose rest pose is the A-pose character's bind pose (written as BVH) drives a
    T-pose copy of the character with the same limb directions."""
    from diffrig.motion import write_bvh

    clip = read_bvh(write_bvh(tmp_path / "a_pose.bvh", walk_results["full"].to_motion(target)), up="y", units="m")
    pos = target.positions.copy()
    for side, sx in (("left_", 1.0), ("right_", -1.0)):  # arms straight out along ±X from the shoulder
        s = target.names.index(side + "shoulder")
        reach = 0.0
        for name in ("elbow", "wrist", "hand_end"):
            j = target.names.index(side + name)
            reach += np.linalg.norm(target.positions[j] - target.positions[target.parents[j]])
            pos[j] = pos[s] + [sx * reach, 0.0, 0.0]
    t_pose = Target(target.names, target.parents, pos, target.floor, target.height)
    src_pos, _ = clip.global_pose()
    jmap = correspondence(t_pose, clip)[1]["source"].as_dict()
    err = {m: MM.limb_direction_error(retarget(t_pose, clip, method=m).positions(t_pose), t_pose.names,
                                      src_pos, clip.names, jmap) for m in ("naive", "rotation")}
    assert err["rotation"] < 2.0 and err["naive"] > 10.0, err


def _animated_joints(glb_path, name: str) -> np.ndarray:
    """(F, J, 3) joint positions of one animation of a character.glb, in the file's frame."""
    from diffrig.export import read_glb
    from diffrig.motion.rotations import forward_kinematics, quaternion_to_matrix

    g = read_glb(glb_path)
    (a,) = [a for a in g["animations"] if a.name == name]
    pos = np.asarray(g["positions"])
    par = np.asarray(g["parents"])
    offsets = pos - np.where(par[:, None] >= 0, pos[np.maximum(par, 0)], 0.0)
    return forward_kinematics(tuple(g["parents"]), offsets, quaternion_to_matrix(a.rotations),
                                 a.root_translation)[0]


def test_animate_a_character_rigged_lying_down(tmp_path, small_rig, small_mesh_path):
    """A mesh that lies down, rigged with fix_orientation, is animated upright: its animation, turned
    upright, is the upright character's (the glb carries the rotation; the tracks come back in the
    file's frame). Without the rotation the clip would be retargeted onto a character 'standing'
    as tall as the body is thick."""
    import trimesh

    import diffrig
    from diffrig.mesh import mesh_from_arrays

    tm = trimesh.load(str(small_mesh_path), process=False, force="mesh")
    a = np.radians(90.0)
    lie = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    lying = diffrig.rig(mesh_from_arrays(np.asarray(tm.vertices) @ lie.T, np.asarray(tm.faces),
                                         path="lying.obj", fix_orientation=True))
    clip = shared_file("bvh/cmu_jumping_jacks.bvh")
    paths = {}
    for label, r in (("upright", small_rig), ("lying", lying)):
        out = tmp_path / label
        diffrig.write_outputs(r, out)
        diffrig.animate(out, [clip], frames=(0, 40))
        paths[label] = out / "character.glb"
    up = _animated_joints(paths["upright"], "cmu_jumping_jacks")
    back = _animated_joints(paths["lying"], "cmu_jumping_jacks") @ lie  # file frame → upright
    height = float(np.ptp(np.asarray(tm.vertices)[:, 1]))
    assert np.abs(back - up).max() < 1e-3 * height
    assert np.ptp(up[:, :, 1], axis=0).max() > 0.05 * height  # it is a jump: the joints do move
