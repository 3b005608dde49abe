"""Skinning game characters: no crash on degenerate input, no weight on control joints, and bone heat
beating the seed app's nearest-joint binding against the artists' weights on shared characters."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_file

import diffrig
from diffrig.mesh import mesh_from_arrays
from diffrig.skeleton import Skeleton, read_rignet, rignet_weights
from diffrig.skin import metrics as MT
from diffrig.skin import skin
from diffrig.skin.heat import solid_faces
from test_skin import bar_skeleton, tube


def bar_with_debris():
    """The tube bar plus a triangle that welding collapses to one isolated vertex and a collinear
    (zero-area) triangle: the inputs that made the heat system exactly singular."""
    v, f = tube()
    n = len(v)
    tiny = [[1.0, 0.5, 0.0], [1.0 + 1e-9, 0.5, 0.0], [1.0, 0.5 + 1e-9, 0.0]]
    sliver = [[0.5, 0.0, 0.0], [0.7, 0.0, 0.0], [0.9, 0.0, 0.0]]
    v = np.concatenate([v, tiny, sliver])
    f = np.concatenate([f, [[n, n + 1, n + 2], [n + 3, n + 4, n + 5]]])
    return mesh_from_arrays(v, f, path="<debris>", repair=False)


@pytest.mark.parametrize("method", ["heat", "fitted"])
def test_isolated_vertex_and_zero_area_face_get_weights(method):
    m = bar_with_debris()
    w = skin(m, bar_skeleton(), method, fit_options={"max_steps": 5})
    assert np.isfinite(w.matrix).all()
    assert np.allclose(w.matrix.sum(axis=1), 1.0, atol=1e-5), "every vertex gets weights"
    d = w.diagnostics
    assert d["isolated_vertices"] >= 1 and d["degenerate_faces"] >= 1, "the repair is reported"
    # the tube itself still bends across the middle joint
    xin = m.to_input(m.vertices)
    on_tube = np.abs(np.linalg.norm(xin[:, 1:], axis=1) - 0.2) < 1e-6
    middle = on_tube & (np.abs(xin[:, 0] - 1.0) < 0.03)
    assert middle.sum() >= 16 and 0.2 < w.matrix[middle, 0].mean() < 0.8


def test_solid_faces_drops_only_degenerate():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [1e-12, 1e-12, 0.0]], float)
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 4, 1]])
    assert solid_faces(v, f).tolist() == [True, False, False]


def test_fewer_joints_than_influences_pad_to_four():
    m = bar_with_debris()
    w = skin(m, bar_skeleton(), "heat")
    idx, val = w.top(4)
    assert idx.shape == (len(m.vertices), 4) and val.shape == idx.shape
    assert np.allclose(val.sum(axis=1), 1.0, atol=1e-5) and (val[:, 3] == 0).all()


def _artist(rel_mesh: str, rel_rig: str):
    m = diffrig.load_mesh(shared_file(rel_mesh))
    sk, sw = read_rignet(shared_file(rel_rig))
    G = rignet_weights(sw, sk, len(m.input_to_vertex))
    vin = m.to_input(m.vertices)[m.input_to_vertex]
    return m, sk, G, vin


def test_control_joints_outside_take_no_weight():
    """Quaternius' robot has its root at the floor and IK feet parented to it; the artist weights
    neither the root nor the pole targets."""
    m, sk, G, _ = _artist("meshes/robot/q_cyberpunk_enemy_2legs/q_cyberpunk_enemy_2legs.obj",
                          "meshes/robot/q_cyberpunk_enemy_2legs/q_cyberpunk_enemy_2legs_rig.txt")
    W = skin(m, sk, "heat").for_input(m)
    for name in ("Root", "PT.L", "PT.R"):
        assert G[:, sk.index(name)].sum() == 0
        assert W[:, sk.index(name)].max() == 0, name


@pytest.mark.parametrize("name", ["q_women_soldier", "q_women_formal", "m2m_kenney_zombie"])
def test_heat_beats_nearest_joint_on_game_characters(name):
    cat = {"q_women_soldier": "helmet_armour", "q_women_formal": "dress_hair", "m2m_kenney_zombie": "game_lowpoly"}[name]
    m, sk, G, vin = _artist(f"meshes/{cat}/{name}/{name}.obj", f"meshes/{cat}/{name}/{name}_rig.txt")
    height = float(np.ptp(vin[:, 1]))
    T = MT.random_poses(sk.parents, sk.positions, 8, 40.0, seed=0)
    err = {k: MT.deformation_error(vin, skin(m, sk, k).for_input(m), G, T, height)["mean_pct"]
           for k in ("nearest", "heat")}
    assert err["heat"] < 0.8 * err["nearest"], err


@pytest.mark.parametrize("name", ["q_cyberpunk_enemy_2legs", "q_mech_finn_frog", "q_mech_george"])
def test_default_and_heat_beat_nearest_joint_on_robots_of_rigid_parts(name):
    """Robots made of separate rigid parts, whose leaf joints (lower legs, feet) carry whole parts."""
    from diffrig.skin import DEFAULT

    m, sk, G, vin = _artist(f"meshes/robot/{name}/{name}.obj", f"meshes/robot/{name}/{name}_rig.txt")
    height = float(np.ptp(vin[:, 1]))
    T = MT.random_poses(sk.parents, sk.positions, 20, 40.0, seed=0)
    err = {k: MT.deformation_error(vin, skin(m, sk, k).for_input(m), G, T, height)["mean_pct"]
           for k in ("nearest", "heat", DEFAULT)}
    assert err["heat"] < err["nearest"] and err[DEFAULT] < err["nearest"], err


def _write_obj(path, v, f):
    with open(path, "w") as fh:
        fh.writelines(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in v)
        fh.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)


def test_cli_skin_on_awkward_inputs_exits_0_or_2_in_one_line(tmp_path):
    """`diffrig skin MESH --skeleton RIG` on a robot of 21 open parts, on a mesh with debris (an
    isolated vertex, a zero-area face), with a skeleton outside the mesh and with a one-joint
    skeleton: weights (exit 0) or one line (exit 2), never a traceback."""
    import json
    import subprocess
    import sys

    v, f = tube()
    n = len(v)
    v = np.concatenate([v, [[1.0, 0.5, 0.0], [1.0 + 1e-9, 0.5, 0.0], [1.0, 0.5 + 1e-9, 0.0]],
                        [[0.5, 0.0, 0.0], [0.7, 0.0, 0.0], [0.9, 0.0, 0.0]]])
    f = np.concatenate([f, [[n, n + 1, n + 2], [n + 3, n + 4, n + 5]]])
    _write_obj(tmp_path / "debris.obj", v, f)
    bar = bar_skeleton()
    far = Skeleton(bar.names, bar.parents, bar.positions + [0.0, 50.0, 0.0])
    one = Skeleton(("only",), (-1,), bar.positions[:1])
    for name, sk in (("bar", bar), ("far", far), ("one", one)):
        (tmp_path / f"{name}.json").write_text(json.dumps(sk.to_dict()))
    robot = "meshes/robot/q_cyberpunk_enemy_2legs/q_cyberpunk_enemy_2legs"
    cases = [(shared_file(robot + ".obj"), shared_file(robot + "_rig.txt"), (0,)),
             (tmp_path / "debris.obj", tmp_path / "bar.json", (0,)),
             (tmp_path / "debris.obj", tmp_path / "far.json", (0, 2)),
             (tmp_path / "debris.obj", tmp_path / "one.json", (0, 2))]
    for k, (mesh, rig, codes) in enumerate(cases):
        out = tmp_path / f"out{k}"
        r = subprocess.run([sys.executable, "-m", "diffrig.cli", "skin", str(mesh), "--skeleton", str(rig),
                            "-o", str(out)], capture_output=True, text=True, timeout=600)
        assert r.returncode in codes and "Traceback" not in r.stderr, (mesh, rig, r.stderr[-2000:])
        if r.returncode == 0:
            w = np.load(out / "weights.npz")
            rows = np.zeros(int(w["vertex"].max()) + 1)
            np.add.at(rows, w["vertex"], w["weight"])
            present = rows > 0  # (an input vertex no face uses has no weights)
            assert np.allclose(rows[present], 1.0, atol=1e-4) and present.mean() > 0.9, (mesh, rig)
        else:
            assert len(r.stderr.strip().splitlines()) == 1, r.stderr
