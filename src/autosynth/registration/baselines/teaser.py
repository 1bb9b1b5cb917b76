"""TEASER++ (Yang, Shi, Carlone, "TEASER: Fast and Certifiable Point Cloud Registration",
T-RO 2020), implemented from the paper in NumPy with python-igraph for the maximum clique.

Pipeline of `Teaser.register(source, target)`:

1. both clouds are voxel down-sampled (``voxel_ratio`` x diameter), normals and FPFH
   (Open3D) are computed, and putative correspondences are every source point's nearest
   target feature, the set Open3D's RANSAC uses (``mutual=True``: mutual nearest
   neighbours only, as TEASER++'s FPFH example; at most ``max_correspondences``, best
   descriptor distance first);
2. translation- and rotation-invariant measurements (TIMs, ``b_j - b_i`` vs ``a_j - a_i``)
   give a pairwise-consistency graph: i and j are consistent when
   ``| ||b_j - b_i|| - ||a_j - a_i|| | <= 2 beta`` (scale known to be 1);
3. the maximum clique of that graph keeps the mutually consistent correspondences:
   k-core pruning (igraph core numbers) below a greedy lower bound, then an exact
   branch and bound with colouring bounds (Tomita's MCQ, on Python-int bitsets; it was
   30x faster than igraph's ``clique_number`` on these graphs), with a node budget as
   TEASER++ has a time limit;
4. the rotation is the truncated-least-squares (TLS) estimate over the clique's TIMs
   by graduated non-convexity (GNC, Yang et al. RA-L 2020), with TIM bound ``2 beta``;
5. the translation is the TLS estimate of ``b_i - R a_i``, one axis at a time, by
   adaptive voting (exact 1D TLS over the interval arrangement), bound ``beta``;
6. mirror cliques (not in TEASER++): pairwise distances do not tell a reflection from a
   rotation, and on objects with a near symmetry plane the maximum clique of FPFH
   matches is often a mirror-image matching that no rotation fits. When fewer
   than ``rigid_fraction`` of the clique survive stages 4-5, its other members are removed
   and the clique search repeated (at most ``max_cliques`` searches); each search's pose is
   refined by ICP and the one explaining most of the target is kept. ``max_cliques=1``,
   ``mutual=True``, ``spacing_floor=2.5`` is the earlier plain TEASER++.

``beta`` (the noise bound) is ``noise_ratio`` x diameter, where the diameter is the
source's (estimated from the cloud when not given), scaled up with the voxel when the
voxel is enlarged to ``spacing_floor`` x the source's point spacing (default 0: the
voxel is ``voxel_ratio`` x diameter, as RANSAC's). The result is flagged
``failed=True`` when the maximum clique has fewer than ``min_inliers``
correspondences, when the final pose explains less than ``min_score`` of the target, or
when the input is degenerate (collinear / planar).

Measured success rates (docs/baselines.md, asserted in ``tests/registration/baselines/test_teaser.py``):
on the LM-O ape (obj 1), 100 correspondences with noise 0.5% of the diameter and
0 / 50 / 90% random outliers, every one of 8 random poses is recovered (rotation error
< 2 deg, translation < 1% of the diameter); from clouds (FPFH, 2000 points) 10/10 60%
plane cuts and 9/10 camera depth views (plain TEASER++: 9/10 and 4/10; RANSAC on the same
features 10/10 and 10/10), every miss flagged ``failed``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ...array_checks import check_shape
from ...errors import InputError
from ...seeding import rng as make_rng
from ..base import RegistrationResult, Timer, params_factory, register_method
from .clouds import prepare
from .matching import mutual_nearest, source_nearest
from .measure import median_spacing
from .parts import Composed, as_float, check_count, checked_pair, most_explained
from .procrustes import rotation_from_cross_covariance


# ---------------------------------------------------------------------------- stages
def consistency_edges(src: np.ndarray, dst: np.ndarray, noise_bound: float) -> np.ndarray:
    """Edges (E, 2) of the pairwise-consistency graph of correspondences ``src_i <-> dst_i``.

    ``(i, j)`` (i < j) is an edge when ``| ||dst_j - dst_i|| - ||src_j - src_i|| | <= 2 noise_bound``.
    Args: src, dst (N, 3) metres; noise_bound ``beta`` metres.
    """
    check_shape(dst, "N 3", "dst", check_shape(src, "N 3", "src"))
    n = len(src)
    out = []
    for s in range(0, n, 256):  # rows in chunks: memory O(256 N)
        i = np.arange(s, min(n, s + 256))
        da = np.linalg.norm(src[i, None, :] - src[None, :, :], axis=-1)
        db = np.linalg.norm(dst[i, None, :] - dst[None, :, :], axis=-1)
        ok = np.abs(db - da) <= 2.0 * noise_bound
        ok &= np.arange(n)[None, :] > i[:, None]
        r, c = np.nonzero(ok)
        out.append(np.stack([i[r], c], axis=1))
    return np.concatenate(out, axis=0) if out else np.zeros((0, 2), dtype=np.int64)


def _greedy_clique(adj: np.ndarray, order: np.ndarray) -> np.ndarray:
    """A clique built greedily along ``order`` (a lower bound for the maximum clique)."""
    best = np.zeros(0, dtype=np.int64)
    for seed in order[: min(len(order), 32)]:
        cand = adj[seed].copy()
        clique = [seed]
        while cand.any():
            idx = np.nonzero(cand)[0]
            # the candidate with most neighbours among the remaining candidates
            v = idx[np.argmax(adj[np.ix_(idx, idx)].sum(axis=1))]
            clique.append(v)
            cand &= adj[v]
        if len(clique) > len(best):
            best = np.array(clique, dtype=np.int64)
    return best


def _bitsets(adj: np.ndarray) -> list[int]:
    """Row i of a boolean adjacency matrix as a Python int bitset."""
    w = np.packbits(adj, axis=1, bitorder="little")
    return [int.from_bytes(row.tobytes(), "little") for row in w]


def _mcq(adj: list[int], candidates: int, best: list[int], budget: int) -> tuple[list[int], bool]:
    """Maximum clique by branch and bound with greedy-colouring bounds (Tomita's MCQ).

    ``adj``: neighbour bitsets; ``candidates``: bitset of the vertices to search;
    ``best``: a known clique (lower bound). Stops after ``budget`` branch nodes and then
    returns the best clique found with ``exact=False``.
    """
    best = list(best)
    nodes = 0
    exact = True

    def colour_sort(P: int) -> tuple[list[int], list[int]]:
        order, cols = [], []
        col = 0
        Q = P
        while Q:
            col += 1
            avail = Q
            while avail:
                low = avail & -avail
                v = low.bit_length() - 1
                avail &= ~adj[v] & ~low
                Q &= ~low
                order.append(v)
                cols.append(col)
        return order, cols

    def expand(R: list[int], P: int) -> None:
        nonlocal nodes, exact, best
        order, cols = colour_sort(P)
        for k in range(len(order) - 1, -1, -1):
            if len(R) + cols[k] <= len(best):
                return
            nodes += 1
            if nodes > budget:
                exact = False
                return
            v = order[k]
            R.append(v)
            P2 = P & adj[v]
            if P2:
                expand(R, P2)
            elif len(R) > len(best):
                best = list(R)
            R.pop()
            P &= ~(1 << v)
            if not exact:
                return

    expand([], candidates)
    return best, exact


def max_clique(n: int, edges: np.ndarray, budget: int = 200_000) -> np.ndarray:
    """Vertices (sorted) of a maximum clique; see `max_clique_search`."""
    return max_clique_search(n, edges, budget)[0]


def max_clique_search(n: int, edges: np.ndarray, budget: int = 200_000) -> tuple[np.ndarray, bool]:
    """Vertices (sorted) of a maximum clique of the undirected graph (n vertices, edges (E, 2)).

    As TEASER++ does: a greedy clique gives a lower bound ``w``; vertices whose core
    number (igraph) is below ``w - 1`` cannot be in a larger clique and are dropped; an
    exact branch and bound with colouring bounds searches the rest, vertices taken in
    degeneracy order. After ``budget`` branch nodes the best clique found so far is
    returned with ``exact=False``, like TEASER++'s time limit.

    Returns ``(vertices sorted (K,) int64, exact)``.
    """
    import igraph as ig

    if n == 0:
        return np.zeros(0, dtype=np.int64), True
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(edges) == 0:
        return np.zeros(1, dtype=np.int64), True
    g = ig.Graph(n=n, edges=edges.tolist())
    core = np.asarray(g.coreness())
    adj = np.zeros((n, n), dtype=bool)
    adj[edges[:, 0], edges[:, 1]] = True
    adj[edges[:, 1], edges[:, 0]] = True
    lower = _greedy_clique(adj, np.argsort(-core, kind="stable"))
    keep = np.nonzero(core >= len(lower) - 1)[0]
    # search order: high core number first (bit i of the sub-problem = keep[order[i]])
    keep = keep[np.argsort(-core[keep], kind="stable")]
    sub = adj[np.ix_(keep, keep)]
    pos = {int(v): i for i, v in enumerate(keep)}
    start = [pos[int(v)] for v in lower if int(v) in pos]
    if len(start) != len(lower):
        start = []
    found, exact = _mcq(_bitsets(sub), (1 << len(keep)) - 1, start, budget)
    best = sorted(keep[found].tolist()) if len(found) >= len(lower) else sorted(lower.tolist())
    return np.asarray(best, dtype=np.int64), exact


@dataclasses.dataclass
class GncResult:
    """GNC-TLS rotation: ``R`` (3, 3), ``inliers`` (M,) bool, ``iterations``, TLS ``cost``."""

    R: np.ndarray
    inliers: np.ndarray
    iterations: int
    cost: float


def tls_cost(R: np.ndarray, a: np.ndarray, b: np.ndarray, bound: float) -> float:
    """Truncated least squares ``sum_i min(||b_i - R a_i||^2, bound^2)``."""
    check_shape(R, "3 3", "R")
    check_shape(b, "M 3", "b", check_shape(a, "M 3", "a"))
    r2 = np.sum((b - a @ R.T) ** 2, axis=1)
    return float(np.minimum(r2, bound**2).sum())


def gnc_tls_rotation(
    a: np.ndarray,
    b: np.ndarray,
    bound: float,
    gnc_factor: float = 1.4,
    max_iterations: int = 100,
    cost_threshold: float = 1e-12,
) -> GncResult:
    """Rotation minimising the TLS cost ``sum_i min(||b_i - R a_i||^2, bound^2)`` by GNC.

    Args:
        a, b: (M, 3) measurements (TIMs: translation-free) with ``b_i ~ R a_i``.
        bound: inlier bound (metres) on the residual norm.
        gnc_factor: growth of the GNC parameter mu per iteration (TEASER++ uses 1.4).
    Each iteration solves a weighted Procrustes problem and updates the TLS weights
    (Black-Rangarajan duality): w = 1 if r^2 <= mu/(mu+1) c^2, 0 if r^2 >= (mu+1)/mu c^2,
    else ``c sqrt(mu (mu + 1)) / r - mu``. Starts at ``mu = 1 / (2 max r^2 / c^2 - 1)``.
    """
    check_shape(b, "M 3", "b", check_shape(a, "M 3", "a"))
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c2 = max(float(bound) ** 2, 1e-18)
    w = np.ones(len(a))
    mu = 1.0
    prev = np.inf
    it = 0
    R = np.eye(3)
    for it in range(1, max_iterations + 1):
        R = rotation_from_cross_covariance(np.einsum("n,ni,nj->ij", w, a, b))
        r2 = np.sum((b - a @ R.T) ** 2, axis=1)
        if it == 1:
            rmax = r2.max() if len(r2) else 0.0
            if rmax <= c2:  # every measurement is an inlier: least squares is optimal
                break
            mu = 1.0 / (2.0 * rmax / c2 - 1.0)
        th_out = (mu + 1.0) / mu * c2
        th_in = mu / (mu + 1.0) * c2
        cost = float(np.sum(w * r2))
        w = np.where(
            r2 >= th_out, 0.0,
            np.where(r2 <= th_in, 1.0, np.sqrt(c2 * mu * (mu + 1.0) / np.maximum(r2, 1e-300)) - mu),
        )
        if abs(cost - prev) < cost_threshold or not w.any():
            break
        prev = cost
        mu *= gnc_factor
    r2 = np.sum((b - a @ R.T) ** 2, axis=1)
    return GncResult(R, r2 <= c2, it, float(np.minimum(r2, c2).sum()))


def adaptive_voting(values: np.ndarray, bound: float) -> tuple[float, np.ndarray]:
    """Exact 1D TLS estimate ``argmin_x sum_i min((x - v_i)^2, bound^2)`` and its inliers.

    The line is cut at the 2N interval ends ``v_i -/+ bound``; inside each piece the
    consensus set is fixed, so the optimum there is its mean clipped to the piece. The
    best piece is the global optimum (TEASER++'s adaptive voting, made exact by clipping).
    Args: values (N,); bound > 0. Returns (x, inliers (N,) bool).
    """
    check_shape(values, "N", "values")
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        raise ValueError("adaptive_voting needs at least one value")
    c2 = float(bound) ** 2
    ends = np.concatenate([v - bound, v + bound])
    kind = np.concatenate([np.ones(len(v)), -np.ones(len(v))])
    order = np.lexsort((-kind, ends))  # at equal positions, enter before leave
    ends, kind = ends[order], kind[order]
    vals = np.concatenate([v, v])[order]
    cnt = np.cumsum(kind)
    s1 = np.cumsum(kind * vals)
    s2 = np.cumsum(kind * vals**2)
    lo, hi = ends[:-1], ends[1:]
    cnt, s1, s2 = cnt[:-1], s1[:-1], s2[:-1]
    ok = cnt > 0.5
    mean = np.where(ok, s1 / np.maximum(cnt, 1), 0.0)
    x = np.clip(mean, lo, hi)
    cost = s2 - 2 * x * s1 + cnt * x**2 + (len(v) - cnt) * c2
    cost = np.where(ok, cost, np.inf)
    k = int(np.argmin(cost))
    xb = float(x[k]) if np.isfinite(cost[k]) else float(np.median(v))
    return xb, np.abs(v - xb) <= bound


@dataclasses.dataclass
class TeaserSolution:
    """``T`` (4, 4) target-from-source; ``clique`` and ``inliers`` index the correspondences;
    ``clique_exact`` is False when the clique search hit its node budget; ``round`` is the
    clique search that gave this solution and ``searches`` how many were run."""

    T: np.ndarray
    clique: np.ndarray
    inliers: np.ndarray
    rotation_iterations: int
    clique_exact: bool = True
    round: int = 1
    searches: int = 1
    candidates: list = dataclasses.field(default_factory=list, repr=False)


def _rigid_solve(src: np.ndarray, dst: np.ndarray, clique: np.ndarray, noise_bound: float, gnc_factor: float,
                 max_iterations: int, max_rotation_tims: int, seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """GNC-TLS rotation over the clique's TIMs, then adaptive-voting translation.

    Returns ``(T (4, 4), inliers (K,) indices into the correspondences, GNC iterations)``;
    the inliers are the clique members within ``noise_bound`` of the translation vote on
    every axis.
    """
    if len(clique) < 2:
        T = np.eye(4)
        if len(clique) == 1:
            T[:3, 3] = dst[clique[0]] - src[clique[0]]
        return T, clique.copy(), 0
    i, j = np.triu_indices(len(clique), k=1)
    if len(i) > max_rotation_tims:
        pick = make_rng(seed, "teaser-tims").choice(len(i), size=max_rotation_tims, replace=False)
        i, j = i[pick], j[pick]
    a = src[clique[j]] - src[clique[i]]
    b = dst[clique[j]] - dst[clique[i]]
    gnc = gnc_tls_rotation(a, b, 2.0 * noise_bound, gnc_factor, max_iterations)
    R = gnc.R
    resid = dst[clique] - src[clique] @ R.T
    t = np.zeros(3)
    inl = np.ones(len(clique), dtype=bool)
    for ax in range(3):
        t[ax], m = adaptive_voting(resid[:, ax], noise_bound)
        inl &= m
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T, clique[inl], gnc.iterations


def solve_correspondences(
    src: np.ndarray,
    dst: np.ndarray,
    noise_bound: float,
    gnc_factor: float = 1.4,
    max_iterations: int = 100,
    max_rotation_tims: int = 20000,
    seed: int = 0,
    clique_budget: int = 200_000,
    max_cliques: int = 1,
    rigid_fraction: float = 0.5,
) -> TeaserSolution:
    """TEASER++ on given correspondences ``dst_i ~ R src_i + t`` (both (N, 3), metres).

    ``noise_bound`` (beta) bounds the inlier error of one correspondence. The rotation
    uses the complete graph of TIMs among the clique (a seeded random subset of
    ``max_rotation_tims`` of them when the clique is large).

    Mirror cliques: pairwise distances are also preserved by reflections, so on an object
    with a near symmetry plane the maximum clique can be a mirror-image matching that no
    rotation fits (seen on the LM-O ape: cliques of 53-64 FPFH matches that an improper
    transform explains completely and the best rotation only in part, next to 3-9 true
    matches). With ``max_cliques`` > 1, when fewer than ``rigid_fraction`` of a clique's
    members survive the rotation and translation stages, those that did not are removed
    from the graph and the maximum clique is searched again (at most ``max_cliques``
    searches). The solution with the most final inliers is returned; every search's
    solution is in its ``candidates`` (for a verification against the clouds, as
    `Teaser.register` does). ``max_cliques=1`` is plain TEASER++.
    """
    check_shape(dst, "N 3", "dst", check_shape(src, "N 3", "src"))
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    n = len(src)
    edges = consistency_edges(src, dst, noise_bound)
    active = np.ones(n, dtype=bool)
    found: list[TeaserSolution] = []
    for rnd in range(max(1, int(max_cliques))):
        sub_edges = edges[active[edges[:, 0]] & active[edges[:, 1]]] if rnd else edges
        clique, exact = max_clique_search(n, sub_edges, clique_budget)
        clique = clique[active[clique]]
        if rnd and len(clique) < 3:
            break
        T, inliers, iters = _rigid_solve(src, dst, clique, noise_bound, gnc_factor, max_iterations,
                                         max_rotation_tims, seed)
        found.append(TeaserSolution(T, clique, inliers, iters, exact, rnd + 1))
        if len(inliers) >= rigid_fraction * len(clique) or len(clique) < 3:
            break
        active[np.setdiff1d(clique, inliers)] = False
    best = max(found, key=lambda x: len(x.inliers))  # first of the largest
    best.searches = len(found)
    best.candidates = found
    return best


# ---------------------------------------------------------------------------- method
@dataclasses.dataclass
class Teaser(Composed):
    """TEASER++ with FPFH correspondences. Lengths are fractions of the object diameter.

    Parameters:
        diameter: object diameter in metres; None = largest pairwise distance of the source.
        voxel_ratio: voxel size for down-sampling / features (x diameter), default 0.03;
            never below 2.5 x the source's median point spacing (a sparse cloud has no
            finer features), in which case the noise bound grows with it.
        normal_ratio, fpfh_ratio: normal and FPFH radii in voxels (2 and 5).
        noise_ratio: noise bound beta (x diameter), default 0.03 (one voxel, as in the
            TEASER++ examples: voxel centres of two samplings differ by up to a voxel).
            With half a voxel most true matches are pairwise inconsistent and the largest
            clique is often made of outliers.
        max_correspondences: keep at most this many matches (lowest descriptor distance
            first), default 500.
        mutual: keep only mutual nearest neighbours in feature space (True, as TEASER++'s
            FPFH example); default False = each source point's nearest target feature, the
            putative set of Open3D's RANSAC (2-4x more true matches on depth views).
        max_cliques, rigid_fraction: mirror-clique rejection (module docstring, stage 6);
            defaults 8 and 0.8; ``max_cliques=1`` = plain TEASER++.
        spacing_floor: the voxel is at least this x the source's median point spacing
            (default 0 = off, the voxel RANSAC uses; 2.5 in the first version).
        min_inliers: a maximum clique smaller than this gives ``failed=True`` (default 5).
        gnc_factor, max_iterations: GNC schedule.
        icp: refine with Open3D point-to-plane ICP on the full-resolution source (default
            True). With FPFH correspondences between voxel centres the plain TEASER++
            estimate is typically 1-5 degrees off on clean pairs; ``icp=False`` gives the
            plain estimator of the paper's table. ``icp_ratio``: ICP distance threshold
            (x diameter), default 0.02.
        min_score: the result is ``failed=True`` when the final pose puts fewer than this
            fraction of the (down-sampled) target within ``max(icp_ratio, noise_ratio)``
            x diameter of the source (default 0.6: on rendered LM-O views correct poses
            explained 0.97-0.99 of the target, wrong ones at most 0.52; lower it when the
            target holds clutter or outliers).
        seed: seed for the random subset of rotation TIMs.
    """

    voxel_ratio: float = 0.03
    normal_ratio: float = 2.0
    fpfh_ratio: float = 5.0
    noise_ratio: float = 0.03
    max_correspondences: int = 500
    mutual: bool = False
    min_inliers: int = 5
    max_cliques: int = 8
    rigid_fraction: float = 0.8
    spacing_floor: float = 0.0
    gnc_factor: float = 1.4
    max_iterations: int = 100
    icp_ratio: float = 0.02
    seed: int = 0
    name: str = "teaser"

    def __post_init__(self) -> None:
        super().__post_init__()
        for k in ("voxel_ratio", "normal_ratio", "fpfh_ratio", "noise_ratio"):
            setattr(self, k, as_float(f"teaser.{k}", getattr(self, k)))
        self.gnc_factor = as_float("teaser.gnc_factor", self.gnc_factor, low=1.0)
        self.rigid_fraction = as_float("teaser.rigid_fraction", self.rigid_fraction, high=1.0)
        self.spacing_floor = as_float("teaser.spacing_floor", self.spacing_floor, low=0.0, low_open=False)
        check_count("teaser.max_cliques", self.max_cliques)
        if int(self.max_correspondences) < 3 or int(self.min_inliers) < 3:
            raise InputError("teaser.max_correspondences and teaser.min_inliers must be at least 3")

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult:
        """Register ``source`` (N, 3) to ``target`` (M, 3), metres; see the module docstring."""
        timer = Timer()
        src, tgt, why = checked_pair("teaser", source, target)
        if why:
            return RegistrationResult.failure(timer, {"reason": why})
        with timer("features"):
            d = self.verification.object_diameter(src)
            # never finer than the data: FPFH of a sparse cloud is noise
            vox = max(self.voxel_ratio * d, self.spacing_floor * median_spacing(src))
            beta = self.noise_ratio / self.voxel_ratio * vox
            ps = prepare(src, vox, self.normal_ratio * vox, self.fpfh_ratio * vox, orient="none")
            pt = prepare(tgt, vox, self.normal_ratio * vox, self.fpfh_ratio * vox, orient="none")
        with timer("match"):
            pairs = self._matches(ps.fpfh, pt.fpfh)
        info = {"diameter": d, "voxel": vox, "noise_bound": beta, "correspondences": int(len(pairs))}
        if len(pairs) < self.min_inliers:
            info["reason"] = f"only {len(pairs)} mutual FPFH correspondences"
            return RegistrationResult.failure(timer, info)
        with timer("solve"):
            sol = solve_correspondences(
                ps.points[pairs[:, 0]], pt.points[pairs[:, 1]], beta,
                self.gnc_factor, self.max_iterations, seed=self.seed, max_cliques=int(self.max_cliques),
                rigid_fraction=self.rigid_fraction,
            )
        # every clique search's solution is a hypothesis; with one search this is plain
        # TEASER++ (+ ICP); with several, the one explaining most of the target wins
        cands = [c for c in sol.candidates if len(c.clique) >= self.min_inliers and len(c.inliers) >= 3]
        if not cands:
            info.update(clique=int(len(sol.clique)), inliers=int(len(sol.inliers)), clique_searches=sol.searches)
            info["reason"] = (f"maximum clique of {len(sol.clique)} correspondences "
                              f"({len(sol.inliers)} final inliers), {self.min_inliers} needed")
            return RegistrationResult.timed(timer, pose=sol.T, score=len(sol.clique) / max(1, len(pairs)), failed=True, info=info)
        refined = [c.T for c in cands]
        if self.refinement.enabled:
            with timer("refine"):
                icps = [self.refinement.run(src, pt.pcd, T, self.refinement.ratio * d) for T in refined]
            refined = [r.pose for r in icps]
        with timer("verify"):
            k, explained = most_explained(refined, src, pt.points, max(self.refinement.ratio * d, beta), margin=1e-12)
        c = cands[k]
        info.update(clique=int(len(c.clique)), inliers=int(len(c.inliers)),
                    gnc_iterations=c.rotation_iterations, clique_exact=c.clique_exact,
                    clique_round=c.round, clique_searches=sol.searches, explained=explained)
        if self.refinement.enabled:
            info.update(icp_fitness=icps[k].fitness, icp_rmse=icps[k].inlier_rmse)
        failed = explained < self.verification.min_score
        if failed:
            info["reason"] = f"pose explains {explained:.3f} of the target, min_score {self.verification.min_score}"
        score = len(c.clique) / max(1, len(pairs))
        return RegistrationResult.timed(timer, pose=refined[k], score=score, failed=failed, info=info)

    def _matches(self, fs: np.ndarray, ft: np.ndarray) -> np.ndarray:
        """Putative correspondences (K, 2) of source / target FPFH ``fs`` / ``ft``: mutual or
        source-nearest, at most ``max_correspondences`` of the lowest descriptor distance."""
        pairs = mutual_nearest(fs, ft) if self.mutual else source_nearest(fs, ft)
        if len(pairs) > self.max_correspondences:
            fd = np.linalg.norm(fs[pairs[:, 0]] - ft[pairs[:, 1]], axis=1)
            pairs = pairs[np.sort(np.argsort(fd, kind="stable")[: self.max_correspondences])]
        return pairs


@register_method("teaser")
def make_teaser(arg: str | None = None, **kwargs) -> Teaser:
    """Factory for ``get_method("teaser", **params)``; see `Teaser` for the parameters."""
    return params_factory(Teaser, "teaser", arg, kwargs)
