"""Mesh stage: reading every supported format, welding, the normalised frame, bad input, orientation
detection and repair of half bodies."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh

import diffrig
from diffrig import MeshError, load_mesh
from diffrig.mesh import NORMALISED_EXTENT, edge_topology, mesh_from_arrays
from diffrig.orientation import detect_orientation

from conftest import SMALL_MESH, input_vertices, shared_file

LOWPOLY = ["meshes/lowpoly/human_male.obj", "meshes/lowpoly/human_female.obj",
           "meshes/lowpoly/anime_male.obj", "meshes/lowpoly/anime_female.obj"]
UPRIGHT = LOWPOLY + ["meshes/cesium/CesiumMan.obj", "meshes/soma/soma_base_body.obj",
                     "meshes/makehuman/mh_female_child/mh_female_child.obj"]
HALF_BODIES = ["meshes/open/human_half_female.obj", "meshes/open/human_half_male.obj"]


def _raw(relative):
    tm = trimesh.load(str(shared_file(relative)), process=False, force="mesh")
    return np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64)


def _rotation(axis: int, degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i] = r[j, j] = c
    r[i, j], r[j, i] = -s, s
    return r


# ------------------------------------------------------------------------------------------ formats

@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """The small mesh written in every supported format (trimesh export), keyed by a label."""
    src = trimesh.load(str(shared_file(SMALL_MESH)), process=False, force="mesh")
    folder = tmp_path_factory.mktemp("formats")
    out = {}
    for label, name, kwargs in [
        ("obj", "m.obj", dict(file_type="obj")),
        ("off", "m.off", dict(file_type="off")),
        ("ply-ascii", "a.ply", dict(file_type="ply", encoding="ascii")),
        ("ply-binary", "b.ply", dict(file_type="ply", encoding="binary")),
        ("glb", "m.glb", dict(file_type="glb")),
        ("stl-binary", "b.stl", dict(file_type="stl")),
        ("stl-ascii", "a.stl", dict(file_type="stl_ascii")),
    ]:
        data = src.export(**kwargs)
        path = folder / name
        path.write_bytes(data if isinstance(data, bytes) else data.encode())
        out[label] = path
    return out


@pytest.mark.parametrize("label", ["obj", "off", "ply-ascii", "ply-binary", "glb", "stl-binary",
                                   "stl-ascii"])
def test_formats_give_the_same_welded_mesh(converted, label):
    reference = load_mesh(shared_file(SMALL_MESH))
    m = load_mesh(converted[label])
    assert len(m.vertices) == len(reference.vertices) == 713
    assert len(m.faces) == len(reference.faces)
    # same geometry in the same normalised frame (the welded order may differ: match nearest)
    from scipy.spatial import cKDTree

    gap, match = cKDTree(reference.vertices).query(m.vertices)
    assert gap.max() < 1e-5
    assert len(np.unique(match)) == len(m.vertices)
    assert m.scale == pytest.approx(reference.scale, rel=1e-6)


ALL_OBJ = LOWPOLY + HALF_BODIES + ["meshes/cesium/CesiumMan.obj", "meshes/soma/soma_base_body.obj",
                                   "meshes/scan/armadillo.obj"] + [
    f"meshes/makehuman/{n}/{n}.obj" for n in ("mh_base", "mh_male_young", "mh_female_young", "mh_female_child")]


@pytest.mark.parametrize("relative", ALL_OBJ)
def test_obj_reader_gives_trimeshs_mesh(relative):
    """diffrig's OBJ reader (the command line's, without trimesh's import) gives the triangles trimesh
    gives, in the same order, on the file's own vertices (trimesh also drops unreferenced ones)."""
    from diffrig.mesh import read_obj

    path = shared_file(relative)
    v, f = read_obj(str(path))
    tm = trimesh.load(str(path), process=False, force="mesh")
    used = np.unique(f)
    np.testing.assert_array_equal(v, input_vertices(path))
    np.testing.assert_array_equal(v[used], tm.vertices)
    np.testing.assert_array_equal(np.searchsorted(used, f), tm.faces)


def test_obj_reader_statements(tmp_path):
    """Negative indices, v/vt/vn corners, a w coordinate, mixed polygons (fans), runs of spaces and
    tabs, and ignored statements; files it cannot read go to trimesh (None)."""
    from diffrig.mesh import read_obj

    text = ("# comment\nmtllib m.mtl\no body\nv 0 0 0 1\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n"
            "g a\nusemtl x\ns off\nf 1/1/1 \t2/1/1  3/1/1\t\nf -4//1\t-2//1\t \t-1//1\nv 0 0 1\nv 2 0 0\n"
            "f 1 2 3 4\nf 1 2 3 4 5 6\n")
    path = tmp_path / "m.obj"
    path.write_text(text)
    v, f = read_obj(str(path))
    assert v.shape == (6, 3) and v[0].tolist() == [0, 0, 0] and v[5].tolist() == [2, 0, 0]
    # triangles in file order, then the quad's halves, then the hexagon's fan
    assert f.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2], [2, 3, 0], [0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]]
    tm = trimesh.load(str(path), process=False, force="mesh")
    assert len(tm.faces) == len(f)
    for bad in ("v 0 0 0\n  v 1 0 0\n", "v 0 0\nv 1 0 0\n", "v 0 0 0 \\\n 1\n", "v 0 0 0\ncurv 0 1 1 2\n", "v a b c\n",
                "v 0 0 0\nf 1 2\n", "v 0 0 0\nf 0 1 2\n", "v 0 0 0\nf 1 2 3 # c\n"):
        path.write_text(bad)
        assert read_obj(str(path)) is None, bad
    path.write_bytes(b"v 0 0 0\n# caf\xe9\n")
    assert read_obj(str(path)) is None


def test_obj_keywords_followed_by_tabs(tmp_path):
    """`v\t` and `f\t` are legal OBJ (a keyword ends at any whitespace): read as with spaces, and
    such a file loads as a mesh (trimesh alone skips those lines and finds no vertices)."""
    from pathlib import Path

    from diffrig.mesh import read_obj

    text = (Path(diffrig.__file__).parent / "data" / "default.obj").read_text()  # the demo's body
    lines = [ln.replace("v ", "v\t", 1) if ln.startswith("v ") else
             ln.replace("f ", "f\t", 1) if ln.startswith("f ") else ln for ln in text.splitlines()]
    a, b = tmp_path / "spaces.obj", tmp_path / "tabs.obj"
    a.write_text(text)
    b.write_text("\n".join(lines) + "\n")
    va, fa = read_obj(str(a))
    vb, fb = read_obj(str(b))
    assert len(fb) > 0 and "v\t" in b.read_text()
    np.testing.assert_array_equal(va, vb)
    np.testing.assert_array_equal(fa, fb)
    assert load_mesh(b).report.n_input_vertices == len(va)


def test_ply_encodings_really_differ(converted):
    """Guard for the test above: the ascii and binary PLY copies are what their names say."""
    assert b"format ascii" in converted["ply-ascii"].read_bytes()[:200]
    assert b"format binary" in converted["ply-binary"].read_bytes()[:200]


def test_stl_triangle_soup_is_welded(converted):
    """STL stores three separate corners per triangle: welding must find the shared vertices."""
    m = load_mesh(converted["stl-binary"])
    r = m.report
    assert r.n_input_vertices == 3 * r.n_input_faces
    assert r.n_welded == r.n_input_vertices - 713
    assert r.n_components == 1
    assert r.n_boundary_edges == 0
    assert any("welded" in s for s in r.repairs)


# ------------------------------------------------------------------------------------------ welding

def test_cesium_pieces_weld_into_one_body():
    v, f = _raw("meshes/cesium/CesiumMan.obj")
    _, _, n_raw_components = edge_topology(f, len(v))
    assert n_raw_components == 138  # split at UV seams in the file
    m = load_mesh(shared_file("meshes/cesium/CesiumMan.obj"))
    r = m.report
    assert r.n_components == 1
    assert r.n_welded > 0 and len(m.vertices) == r.n_input_vertices - r.n_welded
    assert r.n_boundary_edges == 0
    assert any("welded" in s for s in r.repairs)
    # every input vertex maps to a welded vertex at the same place
    back = m.to_input(m.vertices[m.input_to_vertex])
    np.testing.assert_allclose(back, v, atol=1e-6 * np.ptp(v, axis=0).max())


def test_unreferenced_vertices_dropped_and_input_map():
    box = trimesh.creation.box((0.4, 1.0, 0.2))
    v = np.asarray(box.vertices, float)
    f = np.asarray(box.faces, np.int64)
    # insert two unreferenced vertices, one of them far away (it must not change the frame)
    far = np.array([[100.0, 100.0, 100.0], [0.05, 0.05, 0.05]])
    v2 = np.vstack([v[:3], far, v[3:]])
    f2 = np.where(f >= 3, f + 2, f)
    # and a coincident duplicate of vertex 0, used by the first face
    v2 = np.vstack([v2, v2[0]])
    f2[0, np.flatnonzero(f2[0] == 0)] = len(v2) - 1
    assert (f2[0] == len(v2) - 1).any()

    m = mesh_from_arrays(v2, f2, path="arrays.obj")
    r = m.report
    assert r.n_input_vertices == len(v2) == 11
    assert len(m.vertices) == 8
    assert r.n_unreferenced_dropped == 2
    assert r.n_welded == 1
    assert r.n_components == 1 and r.n_boundary_edges == 0 and r.n_nonmanifold_edges == 0
    assert m.input_to_vertex.shape == (len(v2),)
    assert (m.input_to_vertex[[3, 4]] == -1).all()
    ref = m.input_to_vertex >= 0
    assert ref.sum() == 9
    np.testing.assert_allclose(m.to_input(m.vertices[m.input_to_vertex[ref]]), v2[ref], atol=1e-12)
    assert m.input_to_vertex[-1] == m.input_to_vertex[0]  # the duplicate joins vertex 0
    # the far unreferenced vertex does not enter the frame: the box's own height is 0.9
    assert np.ptp(m.vertices, axis=0).max() == pytest.approx(NORMALISED_EXTENT)
    assert m.input_height == pytest.approx(1.0)
    # faces are the box's 12 triangles, in welded indices
    assert len(m.faces) == 12 and m.faces.max() < 8


# ----------------------------------------------------------------------------------- normalised frame

@pytest.mark.parametrize("relative", [SMALL_MESH, "meshes/makehuman/mh_female_child/mh_female_child.obj"])
def test_normalised_frame_and_round_trip(relative):
    path = shared_file(relative)
    m = load_mesh(path)
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    assert np.max(hi - lo) == pytest.approx(NORMALISED_EXTENT, rel=1e-9)
    np.testing.assert_allclose(0.5 * (lo + hi), 0.0, atol=1e-12)
    v = input_vertices(path)
    # to_input of the welded vertices gives the input file's vertices
    np.testing.assert_allclose(m.to_input(m.vertices[m.input_to_vertex]), v,
                               atol=1e-6 * np.ptp(v, axis=0).max())
    # from_input and to_input are inverse (on arbitrary points, not just vertices)
    pts = np.random.default_rng(0).uniform(-5, 5, size=(50, 3))
    np.testing.assert_allclose(m.from_input(m.to_input(pts)), pts, atol=1e-10)
    np.testing.assert_allclose(m.to_input(m.from_input(pts)), pts, atol=1e-9)
    assert m.input_height == pytest.approx(np.ptp(v[:, 1]), rel=1e-9)


# ---------------------------------------------------------------------------------------- bad input

BAD_FILES = {
    "empty.obj": b"",
    "garbage.obj": b"this is not a mesh\n!@#$%^&*() 12 ab\nlorem ipsum\n",
    "binary_noise.obj": bytes(np.random.default_rng(1).integers(0, 256, 3000, dtype=np.uint8)),
    "nan.obj": b"v nan 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n",
    "inf.obj": b"v 0 0 0\nv inf 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n",
    "no_faces.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n",
    "flat.obj": b"v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n",
    "mesh.xyz": b"0 0 0\n1 0 0\n0 1 0\n",
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_files_raise_mesh_error(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(BAD_FILES[name])
    with pytest.raises(MeshError) as info:
        load_mesh(path)
    message = str(info.value)
    assert str(path) in message
    assert "\n" not in message


def test_missing_file_and_folder_raise_mesh_error(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        load_mesh(tmp_path / "missing.obj")
    folder = tmp_path / "folder.obj"
    folder.mkdir()
    with pytest.raises(MeshError):
        load_mesh(folder)


def test_bad_arrays_raise_mesh_error():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    mesh_from_arrays(v, f)  # the valid tetrahedron loads
    bad_v = v.copy()
    bad_v[2, 1] = np.nan
    with pytest.raises(MeshError, match="NaN"):
        mesh_from_arrays(bad_v, f)
    with pytest.raises(MeshError):
        mesh_from_arrays(v, np.zeros((0, 3), int))
    with pytest.raises(MeshError):
        mesh_from_arrays(np.zeros((0, 3)), f)
    with pytest.raises(MeshError):
        mesh_from_arrays(v, f + 10)  # faces index vertices that do not exist


# -------------------------------------------------------------------------------------- orientation

@pytest.mark.parametrize("relative", UPRIGHT)
def test_real_meshes_are_upright_facing_z(relative):
    m = load_mesh(shared_file(relative))
    o = m.report.orientation
    assert o.ok, o.message
    assert o.up == (1, 1) and o.forward == (2, 1)
    assert not any("re-oriented" in s for s in m.report.repairs)


def _axis_rotations():
    """The 24 proper rotations that map the coordinate axes onto signed coordinate axes."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            r = np.zeros((3, 3))
            r[range(3), perm] = signs
            if np.linalg.det(r) > 0:
                out.append(r)
    return out


# tuning sources (benchmarks/corpus.py), where the orientation test's thresholds were fitted
ROTATED = ["meshes/lowpoly/human_male.obj", "meshes/lowpoly/anime_female.obj",
           "meshes/adult_tpose/m2m_quaternius_male/m2m_quaternius_male.obj",
           "meshes/makehuman/mh_female_child/mh_female_child.obj"]


@pytest.mark.parametrize("relative", ROTATED)
def test_axis_rotations_are_fixed_or_kept_with_a_doubt(relative):
    """In every axis-aligned orientation a character is either turned exactly upright or left in
    the file's frame with the doubt reported; never turned the wrong way. Upright, it is never
    rotated."""
    v, f = _raw(relative)
    fixed = 0
    for r in _axis_rotations():
        m = mesh_from_arrays(v @ r.T, f, path="rotated.obj")
        o = m.report.orientation
        if np.allclose(r, np.eye(3)):
            assert o.ok and not m.reoriented and not o.doubts
        elif m.reoriented:
            np.testing.assert_allclose(m.rotation @ r, np.eye(3), atol=1e-12)
            assert any("re-oriented" in s for s in m.report.repairs)
            fixed += 1
        else:
            assert o.doubts, o.message
    assert fixed >= 1


def test_fixed_orientation_gives_the_upright_mesh_exactly():
    relative = "meshes/lowpoly/human_female.obj"
    v, f = _raw(relative)
    upright = mesh_from_arrays(v, f)
    done = 0
    for r in _axis_rotations():
        rotated = v @ r.T
        fixed = mesh_from_arrays(rotated, f, path="rotated.obj")
        if not fixed.reoriented:
            continue
        done += 1
        assert np.linalg.det(fixed.rotation) == pytest.approx(1.0)
        assert mesh_from_arrays(fixed.vertices, fixed.faces).report.orientation.ok
        np.testing.assert_allclose(fixed.vertices[fixed.input_to_vertex],
                                   upright.vertices[upright.input_to_vertex], atol=1e-9)
        np.testing.assert_allclose(fixed.to_input(fixed.vertices[fixed.input_to_vertex]), rotated,
                                   atol=1e-9 * np.abs(v).max())
        kept = mesh_from_arrays(rotated, f, fix_orientation=False)
        assert not kept.reoriented and kept.report.orientation.doubts
    assert done >= 1


@pytest.mark.parametrize("relative", ["meshes/lowpoly/human_male.obj",
                                      "meshes/makehuman/mh_female_child/mh_female_child.obj"])
def test_orientations_the_cues_cannot_settle_are_settled_by_the_embedding(relative):
    """Lying down or standing on its head, where the width cues are weak: `rig` tries the
    template head up and head down and keeps the frame it fits far better, so most of the 24
    orientations come out upright; none comes out wrong without a doubt or a refusal."""
    v, f = _raw(relative)
    settled = 0
    for r in _axis_rotations():
        m = mesh_from_arrays(v @ r.T, f, path="rotated.obj")
        try:
            rig = diffrig.rig(m, skin=None, refine=False)
        except diffrig.RigError as exc:
            assert "--fix-orientation" in str(exc)
            continue
        if np.allclose(rig.mesh.rotation @ r, np.eye(3), atol=1e-12):
            settled += 1
            assert np.allclose(r, np.eye(3)) or any("re-oriented" in s for s in rig.mesh.report.repairs)
        else:
            assert rig.diagnostics["doubts"]
    assert settled >= 20  # of 24 (the cues alone: 4 on the low-poly man)


# ------------------------------------------------------------------------------ repairs, components

@pytest.mark.parametrize("relative", HALF_BODIES)
def test_half_body_is_mirrored(relative):
    path = shared_file(relative)
    v = input_vertices(path)
    assert min(abs(v[:, 0].min()), abs(v[:, 0].max())) < 0.05 * np.ptp(v[:, 0])  # it is a half body
    m = load_mesh(path)
    r = m.report
    assert any("mirroring" in s for s in r.repairs), r.repairs
    assert 1.6 <= r.n_vertices / r.n_input_vertices <= 2.0
    assert r.n_components == 1
    vi = m.to_input(m.vertices)
    assert vi[:, 0].min() == pytest.approx(-vi[:, 0].max(), rel=1e-6)  # symmetric about the cut
    assert vi[:, 0].max() == pytest.approx(np.abs(v[:, 0]).max(), rel=1e-6)
    assert r.orientation.ok
    # input vertices still map to welded vertices at the same place
    np.testing.assert_allclose(m.to_input(m.vertices[m.input_to_vertex]), v, atol=1e-6 * np.ptp(v))
    # without repair it stays a half body
    half = load_mesh(path, repair=False)
    assert not any("mirroring" in s for s in half.report.repairs)
    assert half.report.n_vertices == r.n_input_vertices - half.report.n_welded


@pytest.mark.parametrize("relative", HALF_BODIES)
def test_mirrored_half_body_is_nearly_closed(relative):
    """The completed bodies keep only a few edge defects; they come from the files themselves (a
    non-manifold shoulder edge, a fin in the mirror plane, a vertex just past the plane), not from
    the cut, which would leave a whole open loop of boundary edges."""
    r = load_mesh(shared_file(relative)).report
    half = load_mesh(shared_file(relative), repair=False).report
    assert r.n_boundary_edges + r.n_nonmanifold_edges <= 10
    assert r.n_faces >= 1.8 * half.n_faces


def test_symmetric_full_body_is_not_mirrored():
    for relative in LOWPOLY:
        assert not any("mirroring" in s for s in load_mesh(shared_file(relative)).report.repairs)


def test_soma_reports_four_components():
    r = load_mesh(shared_file("meshes/soma/soma_base_body.obj")).report
    assert r.n_components == 4
    assert r.orientation.ok
    assert not any("mirroring" in s for s in r.repairs)


def test_report_as_dict_is_json_serialisable():
    import json

    d = load_mesh(shared_file("meshes/cesium/CesiumMan.obj")).report.as_dict()
    back = json.loads(json.dumps(d))
    assert back["n_components"] == 1
    assert back["orientation"] == {"up": "+Y", "forward": "+Z", "ok": True, "sure": True,
                                   "message": "upright, facing +Z", "doubts": []}


def test_inside_out_mesh_is_flipped_and_rigs_like_the_original(small_mesh_path, small_rig, tmp_path):
    import trimesh

    import diffrig

    m = trimesh.load(str(small_mesh_path), process=False, force="mesh")
    flipped = tmp_path / "inside_out.obj"
    trimesh.Trimesh(m.vertices, np.asarray(m.faces)[:, ::-1], process=False).export(flipped)
    mesh = diffrig.load_mesh(flipped)
    assert any("inside out" in r for r in mesh.report.repairs)
    assert diffrig.mesh.signed_volume(mesh.vertices, mesh.faces) > 0
    assert not any("inside out" in r for r in small_rig.mesh.report.repairs)
    r = diffrig.rig(mesh, skin=None)
    height = np.ptp(small_rig.positions[:, 1])
    assert np.abs(r.positions - small_rig.positions).max() < 0.01 * height


def _tube(radius: float, centre, sections: int = 48) -> tuple[np.ndarray, np.ndarray]:
    t = trimesh.creation.cylinder(radius=radius, height=1.0, sections=sections)
    t.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))  # axis along Y
    t.apply_translation(centre)
    return np.asarray(t.vertices), np.asarray(t.faces)


def test_plane_section_of_a_tube():
    from diffrig.geometry import plane_sections

    v, f = _tube(0.3, [1.0, 2.0, 3.0])
    point = np.array([1.1, 2.1, 2.95])  # inside, off the axis
    (loop,) = plane_sections(v, f, point, [0.0, 1.0, 0.0])
    np.testing.assert_allclose(loop.centroid, [1.0, 2.1, 3.0], atol=1e-9)
    # the outline is the 48-gon (each side cut in two by the side's diagonal): segment midpoints lie
    # between r·cos(π/48) and r from the axis
    assert 0.3 * np.cos(np.pi / 48) - 1e-9 <= loop.radius <= 0.3
    assert loop.perimeter == pytest.approx(2 * 48 * 0.3 * np.sin(np.pi / 48), rel=1e-6)
    assert abs(loop.winding) == pytest.approx(1.0, abs=1e-6)
    (beside,) = plane_sections(v, f, [1.6, 2.1, 3.0], [0.0, 1.0, 0.0])  # same loop, point outside
    assert abs(beside.winding) < 1e-6
    assert plane_sections(v, f, [1.0, 5.0, 3.0], [0.0, 1.0, 0.0]) == []  # the plane misses the tube


def test_enclosing_section_picks_the_loop_around_the_point():
    """Two tubes cut by one plane (two legs): the loop returned is the one around the point, and a
    plane tilted against the tube gives an ellipse whose centroid is still on the axis."""
    from diffrig.geometry import enclosing_section

    v1, f1 = _tube(0.2, [0.0, 0.0, 0.0])
    v2, f2 = _tube(0.1, [0.5, 0.0, 0.0])
    v, f = np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])
    sec = enclosing_section(v, f, [0.55, 0.0, 0.02], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(sec.centroid, [0.5, 0.0, 0.0], atol=1e-9)
    sec = enclosing_section(v, f, [0.05, 0.1, 0.0], [0.3, 1.0, 0.0])
    np.testing.assert_allclose(sec.centroid[[0, 2]], [0.0, 0.0], atol=2e-3)
    assert enclosing_section(v, f, [0.3, 0.0, 0.0], [0.0, 1.0, 0.0]) is None  # between the tubes


def test_a_section_through_holes_is_one_loop_around_the_limb():
    """A tube with two faces missing where the plane cuts it: the section is still one loop around
    the axis, centred on it (without the bridges it fell into two open pieces, one of which wound
    more than half-way round with its centroid 0.2 of the radius off the axis); a half-tube's
    opening, wider than a hole, stays open, and an open loop encloses nothing."""
    from diffrig.geometry import enclosing_section, plane_sections

    v, f = _tube(0.3, [0.0, 0.0, 0.0])
    c = v[f].mean(1)
    angle = np.arctan2(c[:, 2], c[:, 0])
    cut = np.abs(c[:, 1]) < 0.6  # the side faces
    holes = cut & ((np.abs(angle - 0.3) < 0.07) | (np.abs(angle + 2.0) < 0.07))
    assert holes.sum() >= 4
    (loop,) = plane_sections(v, f[~holes], [0.05, 0.1, 0.02], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(loop.centroid, [0.0, 0.1, 0.0], atol=1e-9)
    assert abs(loop.winding) == pytest.approx(1.0, abs=1e-6)
    half = f[~(cut & (angle > 0))]
    (arc,) = plane_sections(v, half, [0.0, 0.1, 0.0], [0.0, 1.0, 0.0])
    assert arc.perimeter == pytest.approx(0.5 * loop.perimeter, rel=0.05)  # not closed across
    # and an open arc goes around no point, though it turns more than half-way round this one
    (near,) = plane_sections(v, half, [0.0, 0.1, -0.1], [0.0, 1.0, 0.0])
    assert 0.5 < abs(near.winding) < 0.9
    assert enclosing_section(v, half, [0.0, 0.1, -0.1], [0.0, 1.0, 0.0]) is None


@pytest.mark.parametrize("relative", ["meshes/open/human_half_male.obj", "meshes/cesium/CesiumMan.obj"])
def test_inside_is_the_accurate_winding_number(relative):
    """SurfaceQueries.inside (a quick winding number, redone at full accuracy near 1/2) agrees with
    the full-accuracy winding number on the grid points next to an open and a split surface (those
    the discretization asks about), where the quick pass alone does not."""
    import scipy.ndimage as ndi

    from diffrig.discretize import grid_points, surface_voxels
    from diffrig.geometry import surface_queries

    m = load_mesh(shared_file(relative), repair=False)
    v, f = m.vertices, m.faces
    h = float(np.ptp(v, axis=0).max()) / 128
    origin = v.min(0) - 3 * h
    shape = tuple(int(n) for n in np.ceil(np.ptp(v, axis=0) / h).astype(int) + 7)
    near = ndi.binary_dilation(surface_voxels(v, f, origin, h, shape), iterations=1)
    pts = grid_points(np.flatnonzero(near), origin, h, shape)
    q = surface_queries(v, f)
    accurate = q.winding_number(pts) > 0.5
    np.testing.assert_array_equal(q.inside(pts), accurate)
    assert ((q.winding_number(pts, 1.0) > 0.5) != accurate).sum() > 10


def test_unique_rows_is_numpys_unique_over_rows():
    """Packed keys give np.unique's first indices and groups, for negative and repeated rows, of
    three columns and of two (edges), and for ranges too wide to pack (the fallback)."""
    from diffrig.mesh import unique_rows

    rng = np.random.default_rng(2)
    small = rng.integers(-5, 6, (3000, 3))
    wide = small * 10 ** 7  # spans whose product is beyond 2^62: not packable
    for a in (small, wide, small[:1], small[:, 1:]):
        _, first, inverse = np.unique(a, axis=0, return_index=True, return_inverse=True)
        got_first, got_inverse = unique_rows(a)
        np.testing.assert_array_equal(got_first, first)
        np.testing.assert_array_equal(got_inverse, inverse.ravel())
    assert len(unique_rows(small)[0]) < len(small)  # there were repeats to merge


def test_sorted_rows_is_numpys_sort_along_rows():
    """Rows of two and three integers, with ties and negatives, sorted as np.sort(axis=1) does."""
    from diffrig.mesh import sorted_rows

    rng = np.random.default_rng(3)
    for cols in (2, 3):
        a = rng.integers(-4, 5, (2000, cols))
        assert (a[:, 0] == a[:, 1]).any() and not (np.diff(a, axis=1) >= 0).all()  # ties, unsorted
        np.testing.assert_array_equal(sorted_rows(a), np.sort(a, axis=1))


def test_surface_queries_known_by_identity_for_a_meshs_read_only_arrays(small_mesh_path):
    """A Mesh's arrays are read-only and find their search trees by identity; writable arrays by
    their contents, so an edited copy gets trees of its own."""
    from diffrig.geometry import clear_surface_queries, surface_queries

    m = load_mesh(small_mesh_path)
    assert not m.vertices.flags.writeable and not m.faces.flags.writeable
    with pytest.raises(ValueError):
        m.vertices[0, 0] = 1.0
    clear_surface_queries()
    q = surface_queries(m.vertices, m.faces)
    assert surface_queries(m.vertices, m.faces) is q
    copy = m.vertices.copy()  # writable: known by contents
    assert surface_queries(copy, m.faces) is not q
    assert surface_queries(copy.copy(), m.faces) is surface_queries(copy, m.faces)
    copy[:, 0] += 0.1
    moved = surface_queries(copy, m.faces)
    assert moved.squared_distance(m.vertices[:5])[0].max() > 1e-4  # the edited surface's own trees
