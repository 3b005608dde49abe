"""Discretization stage: the depth field against analytic distances, medial samples, packed spheres
and the sphere graph; and that real multi-part / seam-split meshes discretize."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

import diffrig
from diffrig.discretize import discretize

from conftest import shared_file

CAP_RADIUS, CAP_LENGTH = 0.1, 0.7  # capsule along Z: a segment of length 0.7, total extent 0.9
BOX = np.array([0.3, 0.9, 0.2])  # box extents


def capsule_depth(p):
    """Analytic signed distance of the capsule, positive inside."""
    p = np.asarray(p, float)
    z = np.clip(p[..., 2], -CAP_LENGTH / 2, CAP_LENGTH / 2)
    return CAP_RADIUS - np.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2 + (p[..., 2] - z) ** 2)


def box_depth(p):
    q = np.abs(np.asarray(p, float)) - BOX / 2
    outside = np.linalg.norm(np.maximum(q, 0), axis=-1)
    inside = np.minimum(q.max(-1), 0)
    return -(outside + inside)


@pytest.fixture(scope="module")
def capsule():
    cap = trimesh.creation.capsule(height=CAP_LENGTH, radius=CAP_RADIUS, count=[48, 48])
    assert cap.is_watertight
    return discretize(np.asarray(cap.vertices), np.asarray(cap.faces))


@pytest.fixture(scope="module")
def box():
    b = trimesh.creation.box(BOX)
    return discretize(np.asarray(b.vertices), np.asarray(b.faces))


def _grid_points(grid):
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in grid.depth.shape], indexing="ij"), -1)
    return grid.origin + grid.spacing * idx.reshape(-1, 3), grid.depth.reshape(-1)


@pytest.mark.parametrize("shape", ["capsule", "box"])
def test_depth_sign_and_accuracy_on_grid(request, shape):
    d = request.getfixturevalue(shape)
    exact = capsule_depth if shape == "capsule" else box_depth
    h = d.grid.spacing
    assert h == pytest.approx(0.9 / 128)
    pts, depth = _grid_points(d.grid)
    a = exact(pts)
    clear = np.abs(a) > 1.0 * h
    assert (np.sign(depth[clear]) == np.sign(a[clear])).all()  # > 0 inside, < 0 outside
    assert (depth[a > 1.0 * h] > 0).sum() > 1000
    # exact (closest point) inside; outside, beyond a narrow band, a distance transform to the inside
    # voxels (off by up to sqrt(3) h at corners); grid points exactly on a face (the box's top and
    # bottom lie on grid planes) may fall on either side
    inside = a > 0.5 * h
    assert np.abs(depth[inside] - a[inside]).max() < 1.5 * h
    assert np.abs(depth - a).max() < 2.0 * h


@pytest.mark.parametrize("point", [(0, 0, 0), (0.05, 0, 0.2), (0, 0.09, -0.3), (0, 0, 0.42),
                                   (0.115, 0, 0), (0.06, 0.06, 0.1), (0, 0, 0.455), (0.08, 0.0, -0.4)])
def test_capsule_depth_at_points(capsule, point):
    h = capsule.grid.spacing
    got = float(capsule.grid.depth_at(np.array(point, float)))
    assert got == pytest.approx(float(capsule_depth(point)), abs=1.5 * h)


def test_box_depth_at_points(box):
    h = box.grid.spacing
    pts = np.array([[0, 0, 0], [0.1, 0.3, 0.05], [-0.14, -0.44, 0.09], [0.16, 0, 0], [0, 0.46, -0.02]])
    np.testing.assert_allclose(box.grid.depth_at(pts), box_depth(pts), atol=1.5 * h)


def test_capsule_medial_samples_on_axis(capsule):
    h = capsule.grid.spacing
    m = capsule.medial
    assert len(m) >= 50
    off_axis = np.hypot(m[:, 0], m[:, 1])
    assert off_axis.max() < 1.5 * h
    assert np.abs(m[:, 2]).max() <= CAP_LENGTH / 2 + 1.5 * h
    # they cover the axis, not just a piece of it
    assert m[:, 2].min() < -CAP_LENGTH / 2 + 0.05 and m[:, 2].max() > CAP_LENGTH / 2 - 0.05
    np.testing.assert_allclose(capsule.medial_depth, capsule_depth(m), atol=1.5 * h)


@pytest.mark.parametrize("shape", ["capsule", "box"])
def test_spheres_inside(request, shape):
    d = request.getfixturevalue(shape)
    exact = capsule_depth if shape == "capsule" else box_depth
    h = d.grid.spacing
    assert len(d.centers) == len(d.radii) >= 2
    assert (d.grid.depth_at(d.centers) > 0).all()
    assert (exact(d.centers) > 0).all()
    assert (d.radii > 0).all()
    assert (d.radii <= exact(d.centers) + 1.5 * h).all()  # a sphere does not stick out of the shape
    assert (np.diff(d.radii) <= 1e-12).all()  # packed largest first
    assert d.root_sphere == 0


def _check_graph(d):
    n = len(d.centers)
    e = d.edges
    assert e.ndim == 2 and e.shape[1] == 2 and len(e) >= n - 1
    assert (e[:, 0] != e[:, 1]).all() and e.min() >= 0 and e.max() < n
    a = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    assert connected_components(a, directed=False)[0] == 1
    dist = d.dist
    assert dist.shape == (n, n)
    assert np.isfinite(dist).all()
    np.testing.assert_allclose(dist, dist.T, atol=1e-12)
    np.testing.assert_allclose(np.diag(dist), 0.0, atol=1e-12)
    # a path is never shorter than the straight line between its ends
    euclid = np.linalg.norm(d.centers[:, None] - d.centers[None], axis=-1)
    assert (dist >= euclid - 1e-9).all()
    # the triangle inequality, on random triples
    rng = np.random.default_rng(0)
    i, j, k = rng.integers(0, n, size=(3, 5000))
    assert (dist[i, k] <= dist[i, j] + dist[j, k] + 1e-9).all()
    # paths recovered from the predecessors have the graph distance as length
    for a_, b_ in rng.integers(0, n, size=(20, 2)):
        p = d.path(int(a_), int(b_))
        assert p[0] == a_ and p[-1] == b_
        length = np.linalg.norm(np.diff(d.centers[p], axis=0), axis=1).sum()
        assert length == pytest.approx(dist[a_, b_], abs=1e-9)
    # every edge's segment stays inside the shape
    t = np.linspace(0, 1, 11)[None, :, None]
    seg = d.centers[e[:, 0], None] * (1 - t) + d.centers[e[:, 1], None] * t
    assert (d.grid.depth_at(seg) > 0).all()


def test_capsule_graph(capsule):
    _check_graph(capsule)
    assert capsule.extremity.sum() >= 1


def test_real_mesh_graph(small_problem):
    d = small_problem.disc
    _check_graph(d)
    assert len(d.centers) > 50
    assert d.extremity.sum() >= 5  # head, two hands, two feet
    assert (d.grid.depth_at(d.centers) > 0).all()


@pytest.mark.parametrize("relative", ["meshes/soma/soma_base_body.obj", "meshes/cesium/CesiumMan.obj"])
def test_multi_part_and_seam_split_meshes(relative):
    m = diffrig.load_mesh(shared_file(relative))
    d = discretize(m.vertices, m.faces)
    assert len(d.medial) > 500
    assert len(d.centers) > 50
    assert d.extremity.sum() >= 5
    assert (d.grid.depth_at(d.centers) > 0).all()
    _check_graph(d)
    # the sphere graph spans the whole figure, head to feet
    lo, hi = m.vertices[:, 1].min(), m.vertices[:, 1].max()
    assert d.centers[:, 1].min() < lo + 0.1 and d.centers[:, 1].max() > hi - 0.1


def test_flat_mesh_is_refused():
    # a single flat sheet (two triangles) encloses no volume
    v = np.array([[0, 0, 0], [0.9, 0, 0], [0.9, 0.9, 0], [0, 0.9, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    with pytest.raises(ValueError):
        discretize(v, f)


def test_dilation_is_scipys():
    """`dilate` gives scipy.ndimage.binary_dilation's 6-neighbour result, at the grid's faces too."""
    import scipy.ndimage as ndi

    from diffrig.discretize import dilate

    rng = np.random.default_rng(1)
    mask = rng.uniform(size=(9, 11, 7)) < 0.05
    mask[0, 0, 0] = mask[-1, 5, -1] = True  # seeds on the border
    for k in (1, 2, 3):
        np.testing.assert_array_equal(dilate(mask, k), ndi.binary_dilation(mask, iterations=k))
    assert dilate(mask, 1).sum() > mask.sum()


def test_worker_thread_changes_nothing(small_mesh_path, monkeypatch):
    """The distance transforms run in the worker thread beside libigl's queries; done in line
    instead, the depth field, the directions and the refinement's medial field are the same."""
    from concurrent.futures import Future

    import diffrig.discretize as D
    from diffrig import refine
    from diffrig.skeleton import humanoid

    class InLine:
        def submit(self, fn, *args):
            done = Future()
            done.set_result(fn(*args))
            return done

    m = diffrig.load_mesh(small_mesh_path)
    threaded = D.discretize(m.vertices, m.faces)
    sk = humanoid()
    initial = np.repeat(threaded.centers[:1], len(sk), axis=0)  # any joints will do
    _, data_t = refine.build_arrays(threaded, sk, initial, m.vertices, m.faces)
    monkeypatch.setattr(D, "worker", lambda: InLine())
    inline = D.discretize(m.vertices, m.faces)
    _, data_i = refine.build_arrays(inline, sk, initial, m.vertices, m.faces)
    np.testing.assert_array_equal(threaded.grid.depth, inline.grid.depth)
    np.testing.assert_array_equal(threaded.medial, inline.medial)
    np.testing.assert_array_equal(data_t.medial_dist, data_i.medial_dist)
    assert (threaded.grid.depth < 0).mean() > 0.5  # the far field was really filled in


def test_sphere_graph_is_the_brute_force_graph():
    """The sphere graph's edges are, by brute force over all pairs: the overlapping spheres and the
    Delaunay edges that are relaxed Gabriel pairs (at most two other centres strictly inside their
    diametral ball), kept where the segment stays deeper than half the smaller radius; each edge
    once, (i < j), in lexicographic order."""
    from scipy.spatial import Delaunay

    from diffrig.discretize import Grid, sphere_graph

    rng = np.random.default_rng(4)
    centers = rng.uniform(-0.3, 0.3, (120, 3))
    radii = rng.uniform(0.01, 0.06, 120)
    h = 0.01
    ax = np.arange(-0.45, 0.45 + h / 2, h)
    gx, gy, gz = np.meshgrid(ax, ax, ax, indexing="ij")
    r = np.sqrt(gx ** 2 + gy ** 2 + gz ** 2)
    # a ball of radius 0.4 with a slab cut out: some segments leave the shape
    depth = np.minimum(0.4 - r, np.abs(gx) - 0.03).astype(np.float32)
    grid = Grid(np.full(3, ax[0]), h, depth)
    got = sphere_graph(centers, radii, grid)

    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    delaunay = {(min(a, b), max(a, b))
                for t in Delaunay(centers).simplices for a in t for b in t if a != b}
    expected = []
    for i in range(len(centers)):
        for j in range(i + 1, len(centers)):
            mid, half = 0.5 * (centers[i] + centers[j]), 0.5 * dist[i, j]
            others = np.delete(np.arange(len(centers)), [i, j])
            inside = (np.linalg.norm(centers[others] - mid, axis=1) < half * (1 - 1e-9)).sum()
            if dist[i, j] < radii[i] + radii[j] or ((i, j) in delaunay and inside <= 2):
                seg = centers[i] + np.linspace(0, 1, 21)[:, None] * (centers[j] - centers[i])
                if (grid.depth_at(seg) >= 0.5 * min(radii[i], radii[j])).all():
                    expected.append((i, j))
    assert len(expected) > 50 and any(dist[i, j] < radii[i] + radii[j] for i, j in expected)
    assert len(expected) < len(delaunay)  # the depth and Gabriel tests removed some
    np.testing.assert_array_equal(got, np.array(expected))


def test_first_points_of_labelled_regions():
    """`first_points` gives each label's first grid point in C order (np.unique's first indices),
    for scipy's own numbering and for the same regions numbered in another order."""
    import scipy.ndimage as ndi

    from diffrig.discretize import first_points

    rng = np.random.default_rng(6)
    labels, n = ndi.label(rng.uniform(size=(12, 10, 9)) < 0.3)
    assert n > 20
    for image in (labels, np.concatenate([[0], rng.permutation(n) + 1])[labels]):
        _, first = np.unique(image.ravel(), return_index=True)
        np.testing.assert_array_equal(first_points(image, n), first[1:])


@pytest.mark.parametrize("shape", ["box", "lowpoly"])
def test_band_grid_reads_as_the_finished_grid_where_discretize_reads_it(shape, small_mesh_path):
    """`depth_band`'s first grid (−√3 h beyond the band) and the finished one differ beyond the band,
    but read the same by trilinear interpolation in every cell with an inside corner (a box's
    corners have such cells), read ≤ 0 in every other cell, and give the same sphere graph."""
    from diffrig.discretize import depth_band, dilate, sphere_graph

    if shape == "box":
        box_mesh = trimesh.creation.box(BOX)
        v, f = np.asarray(box_mesh.vertices), np.asarray(box_mesh.faces)
    else:
        m = diffrig.load_mesh(small_mesh_path)
        v, f = m.vertices, m.faces
    near, inside, _, full = depth_band(v, f)
    full = full.result()
    far = ~dilate(inside, 2)  # beyond the band
    assert far.sum() > 1000 and (full.depth[far] < near.depth[far]).mean() > 0.5
    rng = np.random.default_rng(7)
    cells = np.argwhere(np.ones(np.array(inside.shape) - 1, bool))
    corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    has_inside = np.zeros(len(cells), bool)
    for off in corners:
        has_inside |= inside[tuple((cells + off).T)]
    touches_far = np.zeros(len(cells), bool)
    for off in corners:
        touches_far |= far[tuple((cells + off).T)]
    mixed = cells[has_inside & touches_far]
    assert len(mixed) >= 8 or shape != "box"  # the placeholder read next to inside corners
    for group, same in ((mixed, True), (cells[~has_inside & touches_far], False)):
        if not len(group):
            continue
        pick = group[rng.choice(len(group), min(len(group), 4000), replace=False)]
        pts = near.origin + near.spacing * (pick + rng.uniform(size=pick.shape))
        a, b = near.depth_at(pts), full.depth_at(pts)
        if same:
            np.testing.assert_array_equal(a, b)
        else:
            assert (a <= 0).all() and (b <= 0).all()
    d = discretize(v, f)
    np.testing.assert_array_equal(sphere_graph(d.centers, d.radii, near),
                                  sphere_graph(d.centers, d.radii, full))


@pytest.mark.parametrize("relative", ["meshes/lowpoly/human_male.obj", "meshes/cesium/CesiumMan.obj"])
def test_inside_mask_is_the_winding_number_at_every_grid_point(relative):
    """`inside_mask` (the winding number at the surface cells, one evaluation per remaining region)
    labels every grid point as the winding number evaluated there does, on a low-poly body and on
    CesiumMan (split at its UV seams: open where the seams are)."""
    from diffrig.discretize import grid_points, inside_mask
    from diffrig.geometry import surface_queries

    m = diffrig.load_mesh(shared_file(relative))
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    lo, hi = v.min(0), v.max(0)
    h = float((hi - lo).max()) / 128
    shape = tuple(int(n) for n in np.ceil((hi - lo) / h).astype(int) + 1 + 6)
    origin = lo - 3 * h
    got = inside_mask(v, f, origin, h, shape)
    every = surface_queries(v, f).inside(grid_points(np.arange(int(np.prod(shape))), origin, h, shape))
    assert got.sum() > 10000
    np.testing.assert_array_equal(got.ravel(), every)


def test_a_neck_through_a_box_torso_joins_the_head():
    """A box robot (12-triangle torso) whose neck rod pokes through the middle of the torso's top
    face: the four test points of that face all lie beside the rod, so it was kept whole as
    boundary and the depth fell to zero where the rod meets it (on a Kenney robot, that cut the
    head's spheres off the graph)."""
    torso = trimesh.creation.box([0.5, 0.5, 0.5])
    neck = trimesh.creation.cylinder(radius=0.04, height=0.2, sections=12)
    neck.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    neck.apply_translation([0, 0.3, 0])  # from 0.2 to 0.4: 0.05 into the torso
    head = trimesh.creation.box([0.2, 0.2, 0.2])
    head.apply_translation([0, 0.48, 0])
    parts = trimesh.util.concatenate([torso, neck, head])
    d = discretize(np.asarray(parts.vertices), np.asarray(parts.faces))
    _check_graph(d)
    top = parts.vertices[:, 1].max()
    assert d.centers[:, 1].max() > top - 0.1  # the head's spheres are in the torso's graph
    # where the rod passes the torso's top face, the depth is the rod's, not the face's
    assert d.grid.depth_at(np.array([[0.0, 0.25, 0.0]]))[0] > 0.5 * 0.04
