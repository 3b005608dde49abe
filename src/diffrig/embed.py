"""Discrete embedding stage: Pinocchio's penalty-guided A* over sphere centres (numpy).

Baran & Popović 2007, §3.2-3.3, and the companion report "Penalty Functions for Automatic Rigging and
Animation of 3D Characters": the reduced skeleton's joints are placed on sphere centres of the
discretization so that a weighted sum of 9 penalty terms is minimal. The search is A* over partial
embeddings (joints placed in the reduced order), keyed by a lower bound: the accumulated penalty plus,
for every unplaced joint whose parent is placed, its cheapest candidate's parent-only terms.

Changes against Pinocchio:
- the sphere graph only joins spheres whose segment stays inside (discretize.sphere_graph), so two
  legs that touch do not merge their paths through the air between them;
- extremities are local maxima of the geodesic distance from the torso's sphere;
- a leaf is placed at its extremity's surface tip, not at the sphere centre;
- the mirror plane is where the spheres' volume is; leaves keep to their side of it and the
  midline joints (hips, chest, head) near it, so ears, a hat's brim or a shoulder pad do not draw
  them aside;
- shapes without two separate, thin legs are reported as doubtful humanoids (`humanoid_problem`).

All parent-only penalties of a joint are computed once, for every candidate under every sphere its
parent may take, in one block vectorised over both (a few hundred spheres: tens of thousands of
paths); A* then reads its terms and lower bounds from those blocks.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np

from .discretize import Discretization
from .skeleton import Reduced, Skeleton, reduce

# Pinocchio's learned weights, in its code order (../shared/PINOCCHIO.md)
WEIGHTS = {
    "short_bones": 0.027,
    "orientation": 0.023,
    "symmetry": 0.007,
    "sharing": 0.046,
    "feet": 0.014,
    "zero_length": 0.012,
    "bone_orientation": 0.072,
    "leaf_extremity": 0.005,
    "disjoint": 0.033,
}
REJECT = np.inf
MAX_EXPANSIONS = 4_000  # A* states per threshold; the shared humanoids need at most ~2,000
HEIGHT_BAND = 0.35  # a leaf's sphere lies within this fraction of the height of the template's leaf
CENTRE_BAND = 0.08  # a joint of the midline (hips, chest, head) lies within this fraction of the
# height of the torso's mirror plane, where any candidate does; tuning humanoids' ≤ 0.032 off it
LIMB_RADIUS_RATIO = 0.9  # a limb's outer half is at most this thick relative to the torso's sphere
TEMPLATE_HEIGHT_FRACTION = 0.6  # template size relative to the mesh, as Pinocchio's 0.5 × 0.7 scaling
BLOCK_PATHS = 32768  # parent-candidate paths per `pair_block` call when a joint's block is computed
KEEP_PATH_NODES = 4_000_000  # a block keeps its paths' sphere indices up to this many (int32)


@dataclass(frozen=True)
class Embedding:
    """Result of the discrete search: a sphere per reduced joint, full joint positions, penalty."""

    spheres: tuple[int, ...]
    positions: np.ndarray  # (n_joints, 3), normalised frame
    penalty: float
    expanded: int
    threshold: float
    terms: dict = field(default_factory=dict)
    doubts: tuple[str, ...] = ()  # what looks unlike a humanoid but did not stop the embedding


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


class _Problem:
    """Precomputed, cached quantities for one (discretization, skeleton) pair."""

    def __init__(self, disc: Discretization, sk: Skeleton, red: Reduced):
        self.d, self.sk, self.red = disc, sk, red
        c, r = disc.centers, disc.radii
        self.n = len(c)
        height = np.ptp(disc.centers[:, 1]) + r.max()  # ≈ figure height; refined below
        tpl = sk.positions - sk.positions[0]
        t_height = max(np.ptp(sk.positions[:, 1]), 1e-9)
        self.tpl = tpl * (TEMPLATE_HEIGHT_FRACTION * height / t_height)
        self.lowest = float((c[:, 1] - r).min())
        fat = set(sk.fat)
        kids = sk.children
        side = self.sides()
        band = self.height_band(c[:, 1] - r, c[:, 1] + r)
        self.cands = []
        self.mid = float(np.average(c[:, 0], weights=r**3))  # the mirror plane: where the volume is
        dx = c[:, 0] - self.mid
        central = self.central = np.abs(dx) <= CENTRE_BAND * height
        for k, j in enumerate(red.joints):
            if j in fat:
                cand = np.arange(self.n) < 50
            elif not kids[j]:
                cand = disc.extremity & (side[j] * dx >= 0)
                cand = cand & band[j] if (cand & band[j]).any() else cand
            else:
                cand = np.ones(self.n, bool)
            if side[j] == 0 and (cand & central).any():
                cand = cand & central
            self.cands.append(np.flatnonzero(cand))
        self.feet = {red.joints.index(f) for f in sk.feet if f in red.joints}
        mirror = sk.mirror_of()
        self.red_mirror = {}
        for k, j in enumerate(red.joints):
            if mirror[j] != j and mirror[j] in red.joints:
                self.red_mirror[k] = red.joints.index(mirror[j])
        # reduced-tree ancestry for disjointness
        self.red_parent = red.parents
        self.ancestors = []
        for k in range(len(red.joints)):
            a, p = [k], red.parents[k]
            while p >= 0:
                a.append(p)
                p = red.parents[p]
            self.ancestors.append(a)
        self.adj = [[] for _ in range(self.n)]
        for i, j in disc.edges:
            self.adj[i].append(j)
            self.adj[j].append(i)
        width = max([len(a) for a in self.adj] + [1])
        self.adj_pad = np.full((self.n, width), -1, np.int64)  # neighbours, -1 padded
        for i, a in enumerate(self.adj):
            self.adj_pad[i, :len(a)] = a
        self._blocks: dict = {}
        self._membership: dict = {}
        self._path_cache: dict = {}

    def sides(self) -> np.ndarray:
        """+1 / -1 for the template's joints of a mirror pair at +X / -X, 0 for the others.

        In the canonical frame (the character's left at +X) a left leaf joint lies on the +X side of
        the mirror plane (`mid`), a right one on the -X side: the search is kept to that side, so
        that legs joined by a dress or limbs touching the body are not crossed."""
        sk = self.sk
        mirror = sk.mirror_of()
        x = sk.positions[:, 0] - sk.positions[0, 0]
        paired = np.array([mirror[j] != j for j in range(len(sk))])
        return np.where(paired & (np.abs(x) > 1e-9), np.sign(x), 0.0)

    def height_band(self, lows: np.ndarray, highs: np.ndarray) -> np.ndarray:
        """(joints, spheres): whether each sphere lies within HEIGHT_BAND of the joint's height in
        the template, both as fractions of the figure's height (feet near the floor, the head on
        top, the hands anywhere in between)."""
        t = self.sk.positions[:, 1]
        t = (t - t.min()) / max(np.ptp(t), 1e-12)
        lo, hi = lows.min(), highs.max()
        mid = (0.5 * (lows + highs) - lo) / max(hi - lo, 1e-12)
        return np.abs(mid[None, :] - t[:, None]) <= HEIGHT_BAND

    # ------------------------------------------------------------------ paths and sub-bones
    def path(self, a: int, b: int) -> np.ndarray:
        key = (a, b)
        p = self._path_cache.get(key)
        if p is None:
            p = np.array(self.d.path(a, b), int)
            self._path_cache[key] = p
        return p

    def chain_fractions(self, k: int) -> np.ndarray:
        """Cumulative template length fractions of the chain's joints (0 … 1)."""
        chain = self.red.chains[k]
        seg = np.linalg.norm(np.diff(self.sk.positions[list(chain)], axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        return cum / max(cum[-1], 1e-12)

    def paths_from(self, a: int, targets: np.ndarray) -> np.ndarray:
        """Shortest paths from sphere a to every target at once: (n_targets, L) node matrix, a first,
        padded with -1 after each target (unreachable targets give a row of -1)."""
        targets = np.asarray(targets, np.int64)
        return self.paths_between(np.full(len(targets), a, np.int64), targets)

    def paths_between(self, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Shortest paths from sources[i] to targets[i] for every i at once: (n, L) node matrix,
        the source first, padded with -1 after the target (a row of -1 where unreachable)."""
        pred = self.d.pred
        a = np.asarray(sources, np.int64)
        cur = np.asarray(targets, np.int64).copy()
        cur[~np.isfinite(self.d.dist[a, cur])] = -1
        steps = [cur.copy()]
        while True:
            live = (cur >= 0) & (cur != a)
            if not live.any():
                break
            nxt = np.where(live, pred[a, np.maximum(cur, 0)], -1)
            cur = np.where(live, nxt, -1)
            steps.append(cur.copy())
        rev = np.stack(steps, axis=1)  # target first, then towards a, -1 after a
        length = (rev >= 0).sum(1)
        L = rev.shape[1]
        idx = length[:, None] - 1 - np.arange(L)[None, :]
        out = np.where(idx >= 0, np.take_along_axis(rev, np.maximum(idx, 0), axis=1), -1)
        return out

    def along_paths(self, nodes: np.ndarray, fractions: np.ndarray) -> np.ndarray:
        """Points at arc-length fractions along the polylines through each padded path's sphere
        centres: (n_paths, len(fractions), 3)."""
        c = self.d.centers
        valid = nodes >= 0
        pts = c[np.maximum(nodes, 0)]
        d = np.diff(pts, axis=1)  # lengths written out: norms over a last axis of 3 are slow
        seg = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])
        seg = seg * valid[:, 1:]
        cum = np.concatenate([np.zeros((len(nodes), 1)), np.cumsum(seg, axis=1)], axis=1)
        s = fractions[None, :] * cum[:, -1:]  # (P, F)
        # segment index: last node with cum <= s (among valid nodes), counted one node at a time
        last = np.count_nonzero(valid, axis=1) - 1
        reached = s + 1e-15
        j = np.full(s.shape, -1)
        for col in cum.T:
            j += col[:, None] <= reached
        j = np.clip(j, 0, np.maximum(last - 1, 0)[:, None])
        j1 = np.minimum(j + 1, last[:, None])
        c0 = np.take_along_axis(cum, j, axis=1)
        c1 = np.take_along_axis(cum, j1, axis=1)
        w = np.where(c1 > c0, (s - c0) / np.maximum(c1 - c0, 1e-15), 0.0)
        rows = np.arange(len(nodes))[:, None]
        p0, p1 = pts[rows, j], pts[rows, j1]
        return p0 + w[..., None] * (p1 - p0)

    # ------------------------------------------------------------------ parent-only terms
    def pair_block(self, k: int, sps: np.ndarray) -> dict:
        """Weighted terms of placing reduced joint k at each candidate, given only its parent's
        sphere, for several parent spheres at once: "total" and each of "terms" are (S, C) for
        S = len(sps) parents and C candidates; "nodes": (S, C, L) the paths from parent to
        candidate (parent first, -1 padded)."""
        d, cand = self.d, self.cands[k]
        c, r = d.centers, d.radii
        sps = np.asarray(sps, np.int64)
        S, C = len(sps), len(cand)
        p = self.red.parents[k]
        t_vec = self.tpl[self.red.joints[k]] - self.tpl[self.red.joints[p]]
        chain = self.red.chains[k]
        t_len = np.linalg.norm(np.diff(self.tpl[list(chain)], axis=0), axis=1).sum()
        g = d.dist[sps[:, None], cand[None, :]]
        reach = np.isfinite(g)
        out = {}
        # 1 short bones
        ratio = t_len / (np.where(reach, g, 1.0) + 0.7 * (r[sps][:, None] + r[cand][None, :]))
        sb = np.clip((2 * (ratio - 0.5)) ** 3, 0, 27)
        sb = np.where(ratio > 2, REJECT, sb)
        out["short_bones"] = WEIGHTS["short_bones"] * sb
        # 2 orientation vs parent
        e = c[cand][None, :, :] - c[sps][:, None, :]
        dot = _unit(e) @ _unit(t_vec)
        o = 0.5 * np.maximum(0, (4 * (1 - dot)) ** 2 - 0.1)
        o = np.where(dot < 0, REJECT, o)
        o = np.where(np.linalg.norm(e, axis=-1) < 1e-12, 0.0, o)
        out["orientation"] = WEIGHTS["orientation"] * o
        # 5 feet lowest
        feet = ((c[cand, 1] - r[cand] - self.lowest) / self.scale_h if k in self.feet
                else np.zeros(C))
        out["feet"] = WEIGHTS["feet"] * np.broadcast_to(feet, (S, C))
        # 6 zero length
        out["zero_length"] = WEIGHTS["zero_length"] * (cand[None, :] == sps[:, None]).astype(float)
        # 7 bone orientation of the chain's sub-bones, placed along the path
        fr = self.chain_fractions(k)
        t_sub = np.diff(self.tpl[list(chain)], axis=0)
        nodes = self.paths_between(np.repeat(sps, C), np.tile(cand, S))  # (S·C, L)
        valid = nodes >= 0
        pts = self.along_paths(nodes, fr)  # (S·C, len(fr), 3)
        sub = np.diff(pts, axis=1)
        dt = (_unit(sub) * _unit(t_sub)[None]).sum(-1)
        gfac = 1 + np.clip(-dt, 0, 0.5) * 10
        ln2 = (sub ** 2).sum(-1) / self.scale_h ** 2
        bo = (ln2 * 50 * ((1 - dt) * gfac) ** 2).sum(1) if len(t_sub) > 1 else np.zeros(S * C)
        out["bone_orientation"] = WEIGHTS["bone_orientation"] * np.where(reach, bo.reshape(S, C), 0.0)
        # 8 leaf at an extremity: no neighbour continues the leaf's direction
        le = np.zeros(S * C)
        if not self.sk.children[self.red.joints[k]]:
            length = valid.sum(1)
            prev = nodes[np.arange(S * C), np.maximum(length - 2, 0)]
            s_all = np.tile(cand, S)
            inc = _unit(c[s_all] - c[prev])
            nb = self.adj_pad[s_all]  # (S·C, D)
            real = nb >= 0
            nbs = np.maximum(nb, 0)
            cont = (real & (r[nbs] >= 0.5 * r[s_all][:, None])
                    & ((_unit(c[nbs] - c[s_all][:, None]) * inc[:, None]).sum(-1) > 0.8))
            le = cont.any(1).astype(float)
            le[~reach.ravel() | (s_all == np.repeat(sps, C))] = 0.0
        out["leaf_extremity"] = WEIGHTS["leaf_extremity"] * le.reshape(S, C)
        unreachable = np.where(reach, 0.0, REJECT)
        total = sum(out.values()) + unreachable
        # a single weighted term above 1 rejects the candidate
        worst = np.max(np.stack(list(out.values())), axis=0)
        total = np.where(worst > 1, REJECT, total)
        return {"total": total, "terms": out, "nodes": nodes.reshape(S, C, -1)}

    def block(self, k: int) -> dict:
        """The parent-only penalty of joint k for every candidate under every sphere its parent may
        take, computed once (`pair_block` in chunks of at most BLOCK_PATHS parent-candidate paths):
        "total" (S, C), "row": each sphere's row (-1 where the parent cannot take it), "lower": each
        row's cheapest candidate, the A* lower bound of joint k under that parent sphere; "nodes":
        the paths (S, C, L), kept where they fit in KEEP_PATH_NODES entries, else None (then
        `pair_terms` recomputes the paths of the parents A* expands)."""
        hit = self._blocks.get(k)
        if hit is not None:
            return hit
        sps = self.cands[self.red.parents[k]]
        C = len(self.cands[k])
        row = np.full(self.n, -1, np.int64)
        row[sps] = np.arange(len(sps))
        total, nodes = np.zeros((len(sps), 0)), None
        if C:
            step = max(1, BLOCK_PATHS // C)
            parts = [self.pair_block(k, sps[i:i + step]) for i in range(0, len(sps), step)]
            total = np.concatenate([b["total"] for b in parts])
            L = max(b["nodes"].shape[2] for b in parts)
            if len(sps) * C * L <= KEEP_PATH_NODES:  # small enough to keep for `pair_terms`
                nodes = np.concatenate([np.pad(b["nodes"], ((0, 0), (0, 0), (0, L - b["nodes"].shape[2])),
                                               constant_values=-1).astype(np.int32) for b in parts])
        res = {"total": total, "row": row, "nodes": nodes,
               "lower": total.min(axis=1) if C else np.full(len(sps), REJECT)}
        self._blocks[k] = res
        return res

    def pair_terms(self, k: int, sp: int) -> dict:
        """Joint k's row of `block` under parent sphere sp ("total"), with each candidate path's
        membership ("membership", (C, n)): the position of each sphere along the path from sp (-1 if
        not on it)."""
        b = self.block(k)
        mem = self._membership.get((k, sp))
        if mem is None:
            kept = b["nodes"]
            nodes = kept[b["row"][sp]] if kept is not None else self.paths_from(sp, self.cands[k])
            n_cand = len(self.cands[k])
            mem = np.full((n_cand, self.n), -1, np.int32)
            rows = np.repeat(np.arange(n_cand), nodes.shape[1])
            cols = np.tile(np.arange(nodes.shape[1]), n_cand)
            ok = (nodes >= 0).ravel()
            mem[rows[ok], nodes.ravel()[ok]] = cols[ok]
            self._membership[(k, sp)] = mem
        return {"total": b["total"][b["row"][sp]], "membership": mem}

    def lower_bound(self, k: int, sp):
        """A* lower bound of joint k under parent sphere sp (an int, or an array of spheres)."""
        b = self.block(k)
        return b["lower"][b["row"][sp]]

    @property
    def scale_h(self) -> float:
        return 0.9  # penalties were learned in Pinocchio's frame (extent 0.9) — ours is the same

    # ------------------------------------------------------------------ state-dependent terms
    def state_terms(self, k: int, placed: tuple[int, ...], pt: dict) -> np.ndarray:
        d, cand = self.d, self.cands[k]
        c, r = d.centers, d.radii
        p = self.red.parents[k]
        sp = placed[p]
        extra = np.zeros(len(cand))
        # 2b orientation vs already placed siblings
        for j in range(len(placed)):
            if j != k and self.red.parents[j] == p:
                t_vec = self.tpl[self.red.joints[k]] - self.tpl[self.red.joints[j]]
                e = c[cand] - c[placed[j]]
                dot = _unit(e) @ _unit(t_vec)
                o = 0.5 * np.maximum(0, (2 * (1 - dot)) ** 2 - 0.5)
                extra += WEIGHTS["orientation"] * np.where(dot < -0.5, REJECT, o)
        # 3 symmetry with the mirror joint, if placed (and both parents are the same)
        m = self.red_mirror.get(k)
        if m is not None and m < len(placed):
            sm, smp = placed[m], placed[self.red.parents[m]]
            la, lb = np.linalg.norm(c[cand] - c[sp], axis=1), np.linalg.norm(c[sm] - c[smp])
            ga = d.dist[sp, cand] - r[sp] - r[cand]
            gb = d.dist[smp, sm] - r[smp] - r[sm]
            ra = np.maximum(la, lb) / np.maximum(np.minimum(la, lb), 1e-9)
            rb = np.maximum(ga, gb) / np.maximum(np.minimum(ga, gb), 1e-9)
            rb = np.where(np.minimum(ga, gb) <= 0, ra, rb)
            extra += WEIGHTS["symmetry"] * np.maximum(0, (0.2 * ra + 0.8 * rb) ** 3 - 1.2)
        # 4 chains sharing spheres with earlier chains (beyond the common parent sphere)
        mem = pt["membership"]
        used = set()
        for j in range(1, len(placed)):
            used.update(self.path(placed[self.red.parents[j]], placed[j]).tolist())
        used.discard(sp)
        if used:
            used = np.fromiter(used, int)
            pos = mem[:, used]
            shared = pos > 0
            any_shared = shared.any(axis=1)
            thin = (shared & (r[used][None, :] < 0.02)).any(axis=1)
            val = np.where(shared, 0.5 / (np.maximum(pos, 0).astype(float) + 1) ** 2, 0).sum(axis=1) + 0.5 * any_shared
            extra += WEIGHTS["sharing"] * np.where(thin, REJECT, val)
        # 9 disjointness: tree distance vs graph distance to every placed joint
        depth = [0.0] * len(placed)
        for j in range(1, len(placed)):
            depth[j] = depth[self.red.parents[j]] + d.dist[placed[self.red.parents[j]], placed[j]]
        dk = depth[p] + d.dist[sp, cand]
        dis = np.zeros(len(cand))
        for j in range(len(placed)):
            if j in self.ancestors[k]:
                continue
            lca = next(a for a in self.ancestors[k][1:] if a in self.ancestors[j])
            tree = dk + depth[j] - 2 * depth[lca]
            dis += tree > 2 * d.dist[cand, placed[j]] + 1e-9
        extra += WEIGHTS["disjoint"] * dis
        return extra


def astar(disc: Discretization, sk: Skeleton, threshold: float = 1.0, max_expansions: int = 200_000,
          problem: "_Problem | None" = None):
    """Best placement of the reduced skeleton's joints on spheres (A* with Pinocchio's pruning).

    Returns (spheres per reduced joint, penalty, expanded states, problem) or None if every
    embedding's penalty reaches `threshold`; `problem` (its precomputed terms) may be passed back in
    for another threshold.
    """
    red = reduce(sk)
    prob = _Problem(disc, sk, red) if problem is None else problem
    K = len(red.joints)
    heap: list = []
    counter = 0
    for s in prob.cands[0]:
        heap.append((0.0, 0.0, counter, (int(s),)))
        counter += 1
    heapq.heapify(heap)
    expanded = 0
    while heap and expanded < max_expansions:
        bound, cost, _, placed = heapq.heappop(heap)
        expanded += 1
        m = len(placed)
        if m == K:
            return placed, cost, expanded, prob
        pt = prob.pair_terms(m, placed[red.parents[m]])
        total = pt["total"] + prob.state_terms(m, placed, pt)
        ok = np.flatnonzero(np.isfinite(total) & (cost + total < threshold))
        spheres = prob.cands[m][ok]
        g = cost + total[ok]
        h = np.zeros(len(ok))
        for j in range(m + 1, K):  # the placed joints' unplaced children, for every candidate at once
            if red.parents[j] == m:
                h = h + prob.lower_bound(j, spheres)
            elif red.parents[j] < m:
                h = h + prob.lower_bound(j, placed[red.parents[j]])
        for s, gs, fs in zip(spheres.tolist(), g.tolist(), (g + h).tolist()):
            if fs < threshold:
                heapq.heappush(heap, (fs, gs, counter, placed + (s,)))
                counter += 1
    return None


def embed(disc: Discretization, sk: Skeleton, vertices: np.ndarray | None = None,
          thresholds=(1.0, 5.0)) -> Embedding:
    """Discrete embedding of every template joint: A* on the reduced skeleton, then the dropped joints
    back along the graph's shortest paths at the template's bone-length fractions."""
    res, prob = None, _Problem(disc, sk, reduce(sk))
    for th in thresholds:
        res = astar(disc, sk, threshold=th, max_expansions=MAX_EXPANSIONS, problem=prob)
        if res is not None:
            break
    if res is None:
        return Embedding(spheres=(), positions=box_fit(disc, sk, vertices), penalty=float("inf"),
                         expanded=0, threshold=float("inf"), doubts=(
                             "no embedding met the humanoid penalties (legs or arms not found as "
                             "separate limbs); the template was fitted to the mesh's box instead",))
    placed, cost, expanded, prob = res
    red = prob.red
    placed = _fat_leaves_to_tips(prob, placed)
    pos = np.zeros((len(sk), 3))
    pos[red.joints[0]] = disc.centers[placed[0]]
    for k in range(1, len(red.joints)):
        nodes = prob.paths_from(placed[red.parents[k]], np.array([placed[k]]))
        pts = prob.along_paths(nodes, prob.chain_fractions(k))[0]
        for j, x in zip(red.chains[k], pts):
            pos[j] = x
    pos = _uncross(pos, prob.sides(), sk.mirror_of(), prob.mid)
    pos = _extend_leaves(disc, sk, pos, vertices, prob.mid)
    problem = humanoid_problem(prob, placed)
    return Embedding(spheres=tuple(placed), positions=pos, penalty=float(cost), expanded=expanded,
                     threshold=th, doubts=(problem,) if problem else ())


LEAF_CONTINUES = 0.7  # a sphere continues a leaf's limb if it lies within ~45° of the limb's way
LEAF_DETOUR = 1.15  # ... and the way to it from the torso through the leaf's sphere is this near the shortest
LEAF_BULGE = 0.8  # ... and it is about as thick: the head past the neck, not the skull's top or a hat's
LEAF_NECK = 0.5  # ... past a narrowing this thin (a neck) on the way there


def _fat_leaves_to_tips(prob: "_Problem", placed: tuple[int, ...]) -> tuple[int, ...]:
    """The embedding with each leaf that is restricted to large spheres (the head's tip) moved past
    a narrowing: where the A* took a sphere below the neck (paths that share the upper chest's
    sphere cost it less), the leaf goes to the thickest sphere beyond that continues its limb's way
    (the chain's direction blended with the template's last bone) past a sphere less than half as
    thick. The chain's joints (neck, head) are then placed along the path to it."""
    d, sk, red = prob.d, prob.sk, prob.red
    c, g = d.centers, d.dist[d.root_sphere]
    fat, kids, mirror = set(sk.fat), sk.children, sk.mirror_of()
    out = list(placed)
    for k in range(1, len(red.joints)):
        j = red.joints[k]
        if j not in fat or kids[j]:
            continue
        way = _unit(_unit(c[out[k]] - c[out[red.parents[k]]])
                    + _unit(sk.positions[j] - sk.positions[sk.parents[j]]))
        s = out[k]
        e = c - c[s]
        beyond = d.dist[s] + g[s] <= LEAF_DETOUR * g + 1e-9  # s on (nearly) a shortest path to it
        ahead = beyond & ((_unit(e) @ way) > LEAF_CONTINUES) & (d.radii >= LEAF_BULGE * d.radii[s])
        if mirror[j] == j:
            ahead &= prob.central  # a midline leaf stays on the midline: not an ear
        if ahead.any():
            t = int(np.flatnonzero(ahead)[np.argmax(d.radii[ahead])])
            if d.radii[d.path(s, t)].min() < LEAF_NECK * min(d.radii[s], d.radii[t]):
                s = t
        out[k] = s
    return tuple(out)


FLIP_MARGIN = 3.0  # penalty ratio that settles up from down; on the tuning humanoids ≥ 26


HEAD_DOWN = (np.diag([-1.0, -1.0, 1.0]), np.diag([1.0, -1.0, -1.0]))  # half turns about Z and X


def upside_down(disc: Discretization, sk: Skeleton, vertices, upright: Embedding):
    """Whether the mesh is upside down, by embedding the template turned head down as well (half a
    turn about Z, or about X for one that also faces away): (True, the turn) or (False, None)
    where the best head-down embedding's penalty and the upright one's differ by FLIP_MARGIN,
    else (None, None)."""
    best, turn = np.inf, None
    for r in HEAD_DOWN:
        pen = embed(disc, sk.with_positions(sk.positions @ r.T), vertices).penalty
        if pen < best:
            best, turn = pen, r
    if best * FLIP_MARGIN < upright.penalty:
        return True, turn
    if upright.penalty * FLIP_MARGIN < best:
        return False, None
    return None, None


def _uncross(pos: np.ndarray, side: np.ndarray, mirror, mid: float) -> np.ndarray:
    """Mirror pairs of joints put on each other's side of the midplane x = mid (a path through a
    dress or a thigh gap that crosses over) swapped back; a joint alone on the wrong side is
    reflected onto its own."""
    out = pos.copy()
    for j, m in enumerate(mirror):
        if side[j] <= 0 or m == j:
            continue
        wrong_j = (out[j, 0] - mid) < 0
        wrong_m = (out[m, 0] - mid) > 0
        if wrong_j and wrong_m:
            out[[j, m]] = out[[m, j]]
        elif wrong_j or wrong_m:
            k = j if wrong_j else m
            out[k, 0] = 2 * mid - out[k, 0]
    return out


def box_fit(disc: Discretization, sk: Skeleton, vertices: np.ndarray | None) -> np.ndarray:
    """The template stretched onto the mesh's bounding box, its arms turned towards the mesh's
    outermost points on each side: a skeleton of the right size and sides where no embedding was
    found (the refinement then centres it in the mesh)."""
    pts = disc.centers if vertices is None else vertices
    lo, hi = pts.min(0), pts.max(0)
    t = sk.positions
    t_lo, t_hi = t.min(0), t.max(0)
    scale = (hi - lo) / np.maximum(t_hi - t_lo, 1e-9)
    scale[0] = scale[2] = scale[1]  # the template's own proportions across; its height along Y
    pos = lo + (t - t_lo) * scale
    pos[:, [0, 2]] += disc.centers[0, [0, 2]] - pos[0, [0, 2]]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        chain = [f"{side}_{n}" for n in ("shoulder", "elbow", "wrist", "hand_end")]
        if not all(n in sk.names for n in chain):
            continue
        idx = [sk.index(n) for n in chain]
        upper = pts[pts[:, 1] > pos[sk.index(chain[0]), 1] - 0.3 * (hi[1] - lo[1])]
        tip = upper[np.argmax(sign * upper[:, 0])]
        bones = np.linalg.norm(np.diff(t[idx], axis=0), axis=1)
        frac = np.concatenate([[0.0], np.cumsum(bones)]) / max(bones.sum(), 1e-9)
        start = pos[idx[0]]
        pos[idx] = start + frac[:, None] * (tip - start)
    return pos


def humanoid_problem(prob: "_Problem", placed) -> str | None:
    """Why an embedding is not a plausible limbed figure, or None.

    A box or a blob admits a cheap embedding too; what it lacks are legs. Each foot must end a leg
    thinner than the body (median sphere radius along the outer half of its path ≤
    LIMB_RADIUS_RATIO × the torso's sphere, the largest), and the feet must be on separate legs,
    joined only through the body (graph distance ≥ 1.5 × straight distance). The torso's sphere,
    not the hips': a robot's hips may sit in a narrow pelvis between thick legs.
    """
    d, red, sk = prob.d, prob.red, prob.sk
    r_body = d.radii[d.root_sphere]
    for k in sorted(prob.feet):
        j = red.joints[k]
        path = prob.path(placed[red.parents[k]], placed[k])
        outer = path[len(path) // 2:]
        if len(outer) and np.median(d.radii[outer]) > LIMB_RADIUS_RATIO * r_body:
            return f"'{sk.names[j]}' ends no leg (the path is as thick as the body)"
    for k, m in prob.red_mirror.items():
        if m > k and k in prob.feet:
            a, b = placed[k], placed[m]
            straight = np.linalg.norm(d.centers[a] - d.centers[b])
            if straight > 0 and d.dist[a, b] < 1.5 * straight:
                return f"'{sk.names[red.joints[k]]}' and its mirror are not separate limbs"
    return None


def _extend_leaves(disc: Discretization, sk: Skeleton, pos: np.ndarray, vertices: np.ndarray | None,
                   mid: float):
    """Move each leaf joint from its sphere centre to the surface tip of its extremity.

    The tip is the mesh vertex near the leaf sphere that reaches furthest along the blend of the
    embedded chain's direction and the template's last-bone direction (a toe points forward even
    though the leg points down; a hand tip follows the arm whatever the arm pose); a leaf of the
    midline (the head) keeps to it, so that ears or a hat's brim do not draw it aside.
    """
    out = pos.copy()
    if vertices is None:
        return out
    kids = sk.children
    red = reduce(sk)
    chain_start = {red.chains[k][-1]: red.chains[k][0] for k in range(1, len(red.joints))}
    mirror = sk.mirror_of()
    central = np.abs(vertices[:, 0] - mid) <= CENTRE_BAND * np.ptp(vertices[:, 1])
    for j, p in enumerate(sk.parents):
        if p < 0 or kids[j]:
            continue
        base = pos[chain_start.get(j, p)]
        d_chain = _unit(pos[j] - base)
        d_tpl = _unit(sk.positions[j] - sk.positions[p])
        d = _unit(d_chain + d_tpl)
        r = disc.radii[np.argmin(np.linalg.norm(disc.centers - pos[j], axis=1))]
        near = np.linalg.norm(vertices - pos[j], axis=1) < 2.5 * r + 0.04
        if mirror[j] == j and (near & central).any():  # a midline leaf's tip is on the midline
            near &= central
        if not near.any():
            continue
        cand = vertices[near]
        out[j] = cand[np.argmax((cand - pos[j]) @ d)]
    return out
