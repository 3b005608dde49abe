"""Discrete embedding (A* over the sphere graph) on real lowpoly meshes."""

from __future__ import annotations

import numpy as np
import pytest

from diffrig import reduce

from conftest import SMALL_MESH, Problem, shared_file

OTHER_LOWPOLY = ["meshes/lowpoly/human_female.obj", "meshes/lowpoly/anime_male.obj",
                 "meshes/lowpoly/anime_female.obj"]
FOOT = {"ankle", "toe", "toe_end"}


@pytest.fixture(scope="module", params=[SMALL_MESH] + OTHER_LOWPOLY, ids=lambda p: p.split("/")[-1])
def problem(request, small_problem):
    if request.param == SMALL_MESH:
        return small_problem
    return Problem(shared_file(request.param))


def test_every_reduced_joint_placed(problem):
    sk, d, e = problem.skeleton, problem.disc, problem.embedding
    red = reduce(sk)
    assert len(e.spheres) == len(red.joints) == 7
    assert all(0 <= s < len(d.centers) for s in e.spheres)
    assert e.positions.shape == (len(sk), 3)
    assert np.isfinite(e.positions).all()
    np.testing.assert_allclose(e.positions[red.joints[0]], d.centers[e.spheres[0]])  # the root
    # leaf joints (except the "fat" head_end, which may take any large sphere) sit on extremities
    kids = sk.children
    for k, j in enumerate(red.joints):
        if not kids[j] and j not in sk.fat:
            assert d.extremity[e.spheres[k]], sk.names[j]
    # no two limbs ends on the same sphere
    leaf_spheres = [e.spheres[k] for k, j in enumerate(red.joints) if not kids[j]]
    assert len(set(leaf_spheres)) == len(leaf_spheres)


def test_penalty_finite(problem):
    e = problem.embedding
    assert np.isfinite(e.penalty) and e.penalty >= 0
    assert e.penalty < e.threshold
    assert e.expanded >= 1


def test_anatomy(problem):
    sk, e = problem.skeleton, problem.embedding
    pos = dict(zip(sk.names, e.positions))
    y = {n: p[1] for n, p in pos.items()}
    # head highest
    assert max(y, key=y.get) == "head_end"
    # feet lowest: the lowest joints are foot joints, and every foot joint is below every knee
    lowest = sorted(y, key=y.get)[:4]
    assert all(n.split("_", 1)[1] in FOOT for n in lowest), lowest
    for side in ("left_", "right_"):
        assert max(y[side + f] for f in FOOT) < min(y["left_knee"], y["right_knee"])
        assert y[side + "knee"] < y[side + "hip"] < y[side + "shoulder"] < y["head_end"]
    # the character's left is +X
    for n in ("hand_end", "wrist", "elbow", "shoulder", "knee", "ankle", "toe_end"):
        assert pos["left_" + n][0] > 0 > pos["right_" + n][0], n
    # toes point forward (+Z) from the ankles
    for side in ("left_", "right_"):
        assert pos[side + "toe_end"][2] > pos[side + "ankle"][2]


def test_joints_inside_and_leaves_on_surface(problem):
    sk, m, d, e = problem.skeleton, problem.mesh, problem.disc, problem.embedding
    h = d.grid.spacing
    kids = sk.children
    depth = d.grid.depth_at(e.positions)
    for j, n in enumerate(sk.names):
        if kids[j]:
            assert depth[j] > 0, n  # inner joints inside the body
        else:
            # leaves are moved to the surface tip of their extremity: a mesh vertex
            gap = np.linalg.norm(m.vertices - e.positions[j], axis=1).min()
            assert gap < 1e-9, n
            assert abs(depth[j]) < 2 * h, n


def test_pair_terms_follow_pinocchios_definitions(small_problem):
    """The short-bones and orientation terms of every reduced joint, for a few parent spheres and all
    their candidates, against their definitions in ../shared/PINOCCHIO.md written out here one pair
    at a time; and the leaf-extremity term against a plain loop over candidates."""
    from diffrig.embed import REJECT, WEIGHTS, _Problem, _unit

    p = small_problem
    prob = _Problem(p.disc, p.skeleton, reduce(p.skeleton))
    c, r, dist = p.disc.centers, p.disc.radii, p.disc.dist
    sps = np.array([0, 3, 7, len(c) // 2, len(c) - 1])
    leaves, flagged, rejected = 0, 0, 0
    for k in range(1, len(prob.red.joints)):
        block = prob.pair_block(k, sps)
        chain = list(prob.red.chains[k])
        t_len = np.linalg.norm(np.diff(prob.tpl[chain], axis=0), axis=1).sum()
        t_dir = _unit(prob.tpl[chain[-1]] - prob.tpl[chain[0]])
        for i, sp in enumerate(sps):
            for ci, s in enumerate(prob.cands[k]):
                if not np.isfinite(dist[sp, s]):
                    continue
                ratio = t_len / (dist[sp, s] + 0.7 * (r[sp] + r[s]))
                short = REJECT if ratio > 2 else np.clip((2 * (ratio - 0.5)) ** 3, 0, 27)
                e = c[s] - c[sp]
                dot = float(_unit(e) @ t_dir) if np.linalg.norm(e) > 1e-12 else 1.0
                orient = REJECT if dot < 0 else 0.5 * max(0.0, (4 * (1 - dot)) ** 2 - 0.1)
                assert block["terms"]["short_bones"][i, ci] == pytest.approx(WEIGHTS["short_bones"] * short)
                assert block["terms"]["orientation"][i, ci] == pytest.approx(WEIGHTS["orientation"] * orient)
                rejected += int(not np.isfinite(block["total"][i, ci]))
        if p.skeleton.children[prob.red.joints[k]]:
            continue
        leaves += 1
        for i, sp in enumerate(sps):
            nodes = block["nodes"][i]
            ref = np.zeros(len(prob.cands[k]))
            for ci, s in enumerate(prob.cands[k]):
                path = nodes[ci][nodes[ci] >= 0]
                if not len(path) or s == sp:
                    continue
                inc = _unit(c[s] - c[path[-2] if len(path) > 1 else path[0]])
                nb = np.array(prob.adj[s], int)
                if len(nb):
                    ref[ci] = float(((r[nb] >= 0.5 * r[s]) & ((_unit(c[nb] - c[s]) @ inc) > 0.8)).any())
            np.testing.assert_allclose(block["terms"]["leaf_extremity"][i], WEIGHTS["leaf_extremity"] * ref)
            flagged += int((ref > 0).sum())
    assert leaves >= 4  # hands, feet (and the head) are leaves of the reduced skeleton
    assert flagged > 0 and rejected > 0  # the comparisons saw the terms switched on


def test_joint_blocks_in_chunks_match_one_parent_at_a_time(small_problem, monkeypatch):
    """A joint's block (every parent sphere at once, here in chunks of a few parents) gives each
    parent sphere the totals that `pair_block` gives it alone, lower bounds their minima, the
    membership of each candidate's path, and the A* search's result does not depend on the chunk
    size."""
    import diffrig.embed as embed_mod
    from diffrig.embed import _Problem, astar

    p = small_problem
    red = reduce(p.skeleton)
    whole = astar(p.disc, p.skeleton)
    monkeypatch.setattr(embed_mod, "BLOCK_PATHS", 40)
    prob = _Problem(p.disc, p.skeleton, red)
    lean = _Problem(p.disc, p.skeleton, red)  # recomputes the paths instead of keeping them
    monkeypatch.setattr(embed_mod, "KEEP_PATH_NODES", 0)
    assert all(lean.block(k)["nodes"] is None for k in range(1, len(red.joints)))
    monkeypatch.setattr(embed_mod, "KEEP_PATH_NODES", 4_000_000)
    chunked = 0
    for k in range(1, len(red.joints)):
        b = prob.block(k)
        sps = prob.cands[red.parents[k]]
        chunked += int(len(sps) > max(1, 40 // max(len(prob.cands[k]), 1)))
        assert b["total"].shape == (len(sps), len(prob.cands[k]))
        for sp in sps[:: max(1, len(sps) // 7)]:
            one = prob.pair_block(k, np.array([sp]))
            row = prob.pair_terms(k, int(sp))
            np.testing.assert_array_equal(row["total"], one["total"][0])
            assert prob.lower_bound(k, int(sp)) == one["total"][0].min()
            assert prob.block(k)["nodes"] is not None
            np.testing.assert_array_equal(lean.pair_terms(k, int(sp))["membership"], row["membership"])
            # membership: each candidate's path, sphere by sphere, at its position along the path
            for ci in range(len(prob.cands[k])):
                path = one["nodes"][0, ci][one["nodes"][0, ci] >= 0]
                np.testing.assert_array_equal(row["membership"][ci, path], np.arange(len(path)))
                assert (row["membership"][ci] >= 0).sum() == len(set(path.tolist()))
    assert chunked >= 3  # the blocks really were computed in several chunks
    assert whole[:3] == astar(p.disc, p.skeleton)[:3]


def test_points_along_paths_interpolate_arc_length(small_problem):
    """`along_paths` puts each fraction's point at that share of the polyline's length through the
    path's sphere centres (np.interp over the cumulative length, path by path), for paths of
    different lengths padded with -1, and for a path of a single sphere."""
    from diffrig.embed import _Problem

    p = small_problem
    prob = _Problem(p.disc, p.skeleton, reduce(p.skeleton))
    c = p.disc.centers
    rng = np.random.default_rng(5)
    targets = rng.choice(len(c), 40, replace=False)
    nodes = prob.paths_from(0, np.concatenate([[0], targets]))
    fractions = np.array([0.0, 0.2, 0.5, 0.9, 1.0])
    got = prob.along_paths(nodes, fractions)
    assert (nodes < 0).any() and len({int((row >= 0).sum()) for row in nodes}) > 3
    for row, pts in zip(nodes, got):
        poly = c[row[row >= 0]]
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
        ref = np.stack([np.interp(fractions * cum[-1], cum, poly[:, k]) for k in range(3)], axis=1)
        np.testing.assert_allclose(pts, ref, atol=1e-12)


def _armless_template():
    """The default template without arms: trunk, head and legs."""
    import diffrig

    sk = diffrig.humanoid()
    keep = [i for i, n in enumerate(sk.names)
            if not any(k in n for k in ("clavicle", "shoulder", "elbow", "wrist", "hand"))]
    return diffrig.Skeleton.from_dict({
        "joints": [{"name": sk.names[i], "parent": None if sk.parents[i] < 0 else sk.names[sk.parents[i]],
                    "position": sk.positions[i].tolist()} for i in keep],
        "fat": ["hips", "chest", "head_end"]})


def _cheapest_by_enumeration(prob):
    """The cheapest complete placement, by trying every candidate of every joint in turn (the same
    terms A* adds, without its bound)."""
    K, best = len(prob.red.joints), [np.inf, None]

    def visit(placed, cost):
        m = len(placed)
        if m == K:
            if cost < best[0]:
                best[:] = [cost, placed]
            return
        pt = prob.pair_terms(m, placed[prob.red.parents[m]])
        total = pt["total"] + prob.state_terms(m, placed, pt)
        for s, c in zip(prob.cands[m].tolist(), total.tolist()):
            if np.isfinite(c):
                visit(placed + (s,), cost + c)

    for s in prob.cands[0].tolist():
        visit((s,), 0.0)
    return best


def test_astar_finds_the_cheapest_embedding(monkeypatch):
    """On a coarse discretization of a real body (25 spheres) with an armless template (hips, head
    and toes to place), A* returns
    the least penalty that exhaustive enumeration finds; with an inadmissible bound (the cheapest
    candidate's terms plus noise) it returns a dearer one, so the check can fail."""
    from diffrig import discretize as disc_mod
    from diffrig import embed as embed_mod
    from diffrig.mesh import load_mesh

    m = load_mesh(shared_file(SMALL_MESH))
    d = disc_mod.discretize(m.vertices, m.faces, resolution=64, max_spheres=25)
    sk = _armless_template()
    prob = embed_mod._Problem(d, sk, reduce(sk))
    assert sum(len(c) > 10 for c in prob.cands) >= 2  # a real choice for several joints
    cost, placed = _cheapest_by_enumeration(prob)
    assert placed is not None
    found = embed_mod.astar(d, sk, threshold=1e9, max_expansions=10**7, problem=prob)
    assert found is not None and found[1] == pytest.approx(cost, rel=1e-9, abs=1e-12)

    cheapest = embed_mod._Problem.lower_bound
    noise = np.random.default_rng(0).random(len(d.centers)) * 0.05
    monkeypatch.setattr(embed_mod._Problem, "lower_bound",
                        lambda self, k, sp: cheapest(self, k, sp) + noise[sp])
    wrong = embed_mod.astar(d, sk, threshold=1e9, max_expansions=10**7,
                            problem=embed_mod._Problem(d, sk, reduce(sk)))
    assert wrong is None or wrong[1] > cost + 1e-9
