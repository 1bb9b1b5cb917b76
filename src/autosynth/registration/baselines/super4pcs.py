"""Super4PCS (Mellado, Aiger, Mitra, SGP 2014) on top of 4PCS (Aiger, Mitra, Cohen-Or,
SIGGRAPH 2008), implemented from the papers in NumPy/SciPy.

A *base* is four (nearly) coplanar, wide-apart points of the target. Its diagonals
``b0b1`` and ``b2b3`` cross at ``e``; the ratios ``r1 = |b0 e| / |b0 b1|`` and
``r2 = |b2 e| / |b2 b3|`` are invariant under affine maps. Every 4-point set of the
source congruent to the base (up to the tolerance ``eps``) is found as follows:

* all source point pairs at distance ``d1 = |b0 b1| +- eps`` and ``d2 = |b2 b3| +- eps``
  in the ``sample_size`` sample, both orderings (`pairs_at_distance`: every pair for small
  samples, or `pairs_in_shell`, a grid standing in for the paper's sphere rasterisation,
  that compares only cells whose distance range meets the shell);
* Super4PCS's smart indexing: the intermediate points ``p + r1 (q - p)`` of the first
  pair set are hashed in a grid (cell ``2 eps``, each filed under the <= 8 cells its
  eps-ball touches); each pair of the second set looks up only the cell of its own
  intermediate point ``p + r2 (q - p)``, and a match is
  kept when the two points are within ``eps`` *and* the angle between the two pair
  directions equals the base's angle (the rigid invariant 4PCS lacks). The cost is
  linear in the number of pairs plus the output, instead of quadratic.

Every congruent set gives a rigid transform (batched Kabsch); candidates are verified
(first on 32 target points, then the best 64 on all ``verify_size``) by the largest
common point set (LCP): the fraction of a target sample that has a
source point within ``max(delta, 2 x the source's median point spacing)`` after the
transform (a sparse source cannot match closer than its own spacing). The best transform over
``L = log(1 - p) / log(1 - overlap^4)`` bases (clipped to ``[min_bases, max_bases]``) is
kept, optionally refined by Open3D point-to-plane ICP, and flagged ``failed=True`` when its LCP is below
``min_lcp``.

``overlap`` is the estimated fraction of the target that lies on the source and
``delta`` (``delta_ratio`` x diameter) the distance tolerance; lengths scale with the
source diameter. Measured success rates (README, asserted in ``tests/registration/baselines/test_super4pcs.py``):
on the LM-O ape, full overlap and a 60% plane cut of the target each recover the pose
(rotation < 2 deg, translation < 1% of the diameter) in at least 4 of 5 random poses
(measured 10/10 for full pairs, 60% cuts and camera depth views in
``benchmarks/bench_global.py --sweep``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from ...array_checks import check_shape
from ...errors import InputError
from ...seeding import rng as make_rng
from ..base import RegistrationResult, Timer, params_factory, register_method
from .clouds import prepare
from .measure import diameter, median_spacing
from .parts import Refinement, Verification, as_float, check_choice, checked_pair
from .procrustes import kabsch


# ---------------------------------------------------------------------------- bases
@dataclasses.dataclass
class Base:
    """A coplanar 4-point base: ``points`` (4, 3), diagonals b0b1 and b2b3, invariants."""

    points: np.ndarray
    r1: float
    r2: float
    d1: float
    d2: float
    cos_angle: float


def line_invariants(b: np.ndarray) -> tuple[float, float, float]:
    """Closest points of lines b0b1 and b2b3 (b (4, 3)): returns (r1, r2, gap distance)."""
    check_shape(b, "4 3", "b")
    u, v = b[1] - b[0], b[3] - b[2]
    w = b[0] - b[2]
    A = np.array([[u @ u, -(u @ v)], [u @ v, -(v @ v)]])
    rhs = -np.array([u @ w, v @ w])
    if abs(np.linalg.det(A)) < 1e-18:
        return np.nan, np.nan, np.inf
    s, t = np.linalg.solve(A, rhs)
    gap = float(np.linalg.norm((b[0] + s * u) - (b[2] + t * v)))
    return float(s), float(t), gap


def make_base(b: np.ndarray) -> Base:
    """`Base` of four points, diagonals (b0, b1) and (b2, b3)."""
    check_shape(b, "4 3", "b")
    b = np.asarray(b, dtype=np.float64)
    r1, r2, _ = line_invariants(b)
    u, v = b[1] - b[0], b[3] - b[2]
    c = float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))
    return Base(b, r1, r2, float(np.linalg.norm(u)), float(np.linalg.norm(v)), c)


def select_base(points: np.ndarray, max_dist: float, eps: float, rng: np.random.Generator,
                tries: int = 64) -> Base | None:
    """A wide, nearly coplanar 4-point base from ``points`` (N, 3) (4PCS base selection).

    Three points span the largest-area triangle among ``tries`` random triples with all
    sides <= ``max_dist``; the fourth is the point that, with them, forms two crossing
    diagonals (invariants in [0.1, 0.9]) with the smallest off-plane gap (< ``eps``) and
    the widest spread. Returns None when no such point exists (e.g. collinear input).
    """
    check_shape(points, "N 3", "points")
    n = len(points)
    if n < 4:
        return None
    tri = rng.integers(0, n, size=(tries, 3))
    p = points[tri]
    sides = np.stack([np.linalg.norm(p[:, 0] - p[:, 1], axis=1), np.linalg.norm(p[:, 1] - p[:, 2], axis=1),
                      np.linalg.norm(p[:, 0] - p[:, 2], axis=1)], axis=1)
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    area[(sides > max_dist).any(axis=1)] = -1.0
    order = np.argsort(-area)
    for k in order[:8]:
        if area[k] <= 0:
            break
        a, b, c = p[k]
        nrm = np.cross(b - a, c - a)
        nrm /= np.linalg.norm(nrm)
        off = np.abs((points - a) @ nrm)
        cand = np.nonzero(off < eps)[0]
        best, best_score = None, 0.0
        for q in cand:
            d = points[q]
            if min(np.linalg.norm(d - a), np.linalg.norm(d - b), np.linalg.norm(d - c)) < 0.1 * max_dist:
                continue
            if max(np.linalg.norm(d - a), np.linalg.norm(d - b), np.linalg.norm(d - c)) > max_dist:
                continue
            for quad in ((a, d, b, c), (a, b, c, d), (a, c, b, d)):  # the three pairings
                quad = np.array(quad)
                r1, r2, gap = line_invariants(quad)
                if not (0.1 <= r1 <= 0.9 and 0.1 <= r2 <= 0.9 and gap < eps):
                    continue
                score = min(np.linalg.norm(quad[1] - quad[0]), np.linalg.norm(quad[3] - quad[2]))
                if score > best_score:
                    best, best_score = quad, score
        if best is not None:
            return make_base(best)
    return None


# ---------------------------------------------------------------------------- congruent sets
def pairs_at_distance(points: np.ndarray, dist: float, eps: float, method: str = "auto") -> np.ndarray:
    """Ordered index pairs (K, 2) ``(i, j)``, i != j, with ``| ||p_j - p_i|| - dist | <= eps``.

    Sorted by ``(i, j)``. ``method``: ``"brute"`` (every pair, in row blocks),
    ``"grid"`` (`pairs_in_shell`: the points are filed in a grid and only cells whose
    distance range meets the shell are compared, as Super4PCS's sphere rasterisation) or
    ``"auto"`` (grid from 2000 points on, where it was faster). Both give the same array.
    """
    check_shape(points, "N 3", "points")
    if method not in ("auto", "brute", "grid"):
        raise ValueError(f"method must be auto, brute or grid, got {method!r}")
    if method == "grid" or (method == "auto" and len(points) >= 2000):
        return pairs_in_shell(points, dist, eps)
    n = len(points)
    out = []
    for s in range(0, n, 512):
        i = np.arange(s, min(n, s + 512))
        d = np.linalg.norm(points[i, None, :] - points[None, :, :], axis=-1)
        r, c = np.nonzero(np.abs(d - dist) <= eps)
        keep = i[r] != c
        out.append(np.stack([i[r][keep], c[keep]], axis=1))
    return np.concatenate(out).astype(np.int64) if out else np.zeros((0, 2), dtype=np.int64)


def pairs_in_shell(points: np.ndarray, dist: float, eps: float, cell: float | None = None,
                   chunk: int = 2_000_000) -> np.ndarray:
    """`pairs_at_distance` by a grid: point pairs are tested only between cells that can
    hold a pair in the shell ``[dist - eps, dist + eps]``.

    The points (N, 3) are filed in cubic cells of side ``cell`` (default ``2 eps``). Two
    cells with centres ``c_a, c_b`` can hold such a pair only if ``| ||c_b - c_a|| - dist |
    <= eps + sqrt(3) cell``; those cell pairs come from a kd-tree over the occupied cell
    centres, and only their points are compared (in chunks of ``chunk`` point pairs). The
    work is the pairs in that thickened shell instead of all N^2; the output itself is
    still quadratic in N for a fixed relative ``eps``. Returns (K, 2) int64 sorted by (i, j).
    """
    check_shape(points, "N 3", "points")
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    if n < 2:
        return np.zeros((0, 2), dtype=np.int64)
    h = float(cell) if cell else 2.0 * float(eps)
    h = max(h, 1e-12)
    q = np.floor((p - p.min(axis=0)) / h).astype(np.int64)
    key = _cell_keys(q)
    order = np.argsort(key, kind="stable")  # points grouped by cell, index order inside
    first = np.concatenate([[True], key[order][1:] != key[order][:-1]])
    inv = np.empty(n, dtype=np.int64)
    inv[order] = np.cumsum(first) - 1
    cells = q[order][first]
    count = np.bincount(inv, minlength=len(cells))
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    centre = (cells + 0.5) * h
    slack = eps + np.sqrt(3.0) * h
    tree = cKDTree(centre)
    cp = tree.query_pairs(r=dist + slack, output_type="ndarray").astype(np.int64)
    if len(cp):
        cd = np.linalg.norm(centre[cp[:, 1]] - centre[cp[:, 0]], axis=1)
        cp = cp[cd >= dist - slack]
    if dist - eps <= np.sqrt(3.0) * h:  # a pair inside one cell can be in the shell
        same = np.arange(len(cells))
        cp = np.concatenate([cp, np.stack([same, same], axis=1)])
    out = []
    if len(cp):
        ca, cb = cp[:, 0], cp[:, 1]
        work = count[ca] * count[cb]
        bounds = np.searchsorted(np.cumsum(work), np.arange(chunk, int(work.sum()) + chunk, chunk), side="right")
        lo = 0
        for hi in np.unique(np.concatenate([bounds, [len(cp)]])):
            hi = int(min(max(hi, lo + 1), len(cp)))
            a, b, w = ca[lo:hi], cb[lo:hi], work[lo:hi]
            lo = hi
            if w.sum() == 0:
                continue
            pair = np.repeat(np.arange(len(a)), w)
            k = np.arange(int(w.sum())) - np.repeat(np.cumsum(w) - w, w)  # rank inside the cell pair
            nb = count[b][pair]
            i = order[start[a][pair] + k // nb]
            j = order[start[b][pair] + k % nb]
            dd = np.linalg.norm(p[j] - p[i], axis=1)
            # a pair inside one cell comes twice (both orders): keep i < j there
            keep = (np.abs(dd - dist) <= eps) & np.where(a[pair] == b[pair], i < j, True)
            out.append(np.stack([i[keep], j[keep]], axis=1))
            if lo >= len(cp):
                break
    if not out:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = np.concatenate(out)
    # each unordered pair once: add the other order and sort by (i, j)
    code = np.sort(np.concatenate([pairs[:, 0] * n + pairs[:, 1], pairs[:, 1] * n + pairs[:, 0]]))
    return np.stack([code // n, code % n], axis=1).astype(np.int64)


def _cell_keys(cells: np.ndarray) -> np.ndarray:
    c = cells.astype(np.int64) + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def congruent_sets(points: np.ndarray, base: Base, eps: float, angle_tol: float,
                   pair_search: str = "auto") -> np.ndarray:
    """All 4-point sets (K, 4) of ``points`` (N, 3) congruent to ``base``, as indices.

    A set ``(i, j, k, l)`` matches ``(b0, b1, b2, b3)`` when ``| |p_i p_j| - d1 | <= eps``,
    ``| |p_k p_l| - d2 | <= eps``, the intermediate points ``p_i + r1 (p_j - p_i)`` and
    ``p_k + r2 (p_l - p_k)`` are within ``eps``, and the angle between ``p_j - p_i`` and
    ``p_l - p_k`` is within ``angle_tol`` radians of the base's. Intermediate points are
    matched by grid hashing (Super4PCS), so the search is linear in the number of pairs
    (plus a sort); ``pair_search`` is `pairs_at_distance`'s ``method``.
    Rows are sorted lexicographically.
    """
    check_shape(points, "N 3", "points")
    pts = np.asarray(points, dtype=np.float64)
    P1 = pairs_at_distance(pts, base.d1, eps, pair_search)
    P2 = pairs_at_distance(pts, base.d2, eps, pair_search)
    if len(P1) == 0 or len(P2) == 0:
        return np.zeros((0, 4), dtype=np.int64)
    e1 = pts[P1[:, 0]] + base.r1 * (pts[P1[:, 1]] - pts[P1[:, 0]])
    e2 = pts[P2[:, 0]] + base.r2 * (pts[P2[:, 1]] - pts[P2[:, 0]])
    u1 = pts[P1[:, 1]] - pts[P1[:, 0]]
    u1 /= np.linalg.norm(u1, axis=1, keepdims=True)
    u2 = pts[P2[:, 1]] - pts[P2[:, 0]]
    u2 /= np.linalg.norm(u2, axis=1, keepdims=True)
    # Each e1 is filed under every cell (side 2 eps) its eps-ball touches (at most 8);
    # a pair of the second set then looks up the one cell holding its e2.
    h = 2.0 * eps
    lo_c = np.floor((e1 - eps) / h).astype(np.int64)
    hi_c = np.floor((e1 + eps) / h).astype(np.int64)
    keys_l, idx_l = [], []
    for corner in np.ndindex(2, 2, 2):
        use_hi = np.array(corner, dtype=bool)
        cells = np.where(use_hi, hi_c, lo_c)
        valid = ~(use_hi & (hi_c == lo_c)).any(axis=1)  # skip duplicate cells
        keys_l.append(_cell_keys(cells[valid]))
        idx_l.append(np.nonzero(valid)[0])
    keys1 = np.concatenate(keys_l)
    owner = np.concatenate(idx_l)
    order = np.argsort(keys1, kind="stable")
    skeys, owner = keys1[order], owner[order]
    k2 = _cell_keys(np.floor(e2 / h).astype(np.int64))
    lo = np.searchsorted(skeys, k2, side="left")
    cnt = np.searchsorted(skeys, k2, side="right") - lo
    b_idx = np.repeat(np.arange(len(P2)), cnt)
    start = np.repeat(lo - np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt)
    a_idx = owner[start + np.arange(int(cnt.sum()))]
    close = np.sum((e1[a_idx] - e2[b_idx]) ** 2, axis=1) <= eps**2
    a_idx, b_idx = a_idx[close], b_idx[close]
    ang = float(np.arccos(np.clip(base.cos_angle, -1.0, 1.0)))
    theta = np.arccos(np.clip(np.sum(u1[a_idx] * u2[b_idx], axis=1), -1.0, 1.0))
    ok = np.abs(theta - ang) <= angle_tol
    a_idx, b_idx = a_idx[ok], b_idx[ok]
    quads = np.concatenate([P1[a_idx], P2[b_idx]], axis=1)
    q = quads
    distinct = ((q[:, 0] != q[:, 2]) & (q[:, 0] != q[:, 3]) & (q[:, 1] != q[:, 2]) & (q[:, 1] != q[:, 3]))
    quads = quads[distinct]  # (i != j and k != l hold by construction)
    if len(quads) == 0:
        return np.zeros((0, 4), dtype=np.int64)
    return np.unique(quads, axis=0)


# ---------------------------------------------------------------------------- method
@dataclasses.dataclass
class Super4PCS:
    """Super4PCS global registration. Lengths are fractions of the source diameter.

    Parameters:
        diameter: object diameter (metres); None = largest pairwise distance of the source.
        overlap: estimated fraction of the target lying on the source (0, 1], default 0.9;
            sets the number of bases and the base width (``overlap`` x target diameter).
        delta_ratio: distance tolerance delta for LCP (x diameter), default 0.02.
        eps_ratio: congruence tolerance (x diameter), default = delta_ratio.
        sample_size: points drawn from each cloud for the congruent-set search, default 400
            (the source sample must be dense relative to eps for congruent sets to exist).
        verify_size: target points used to score each candidate (LCP), default 200.
        success_probability: p in the number of bases L, default 0.99.
        min_bases, max_bases: clip L (default 10, 60).
        min_lcp: an LCP (before or after ICP) below this gives ``failed=True`` (default 0.6;
            lower it when the target holds clutter or outliers).
        terminate_lcp: stop early at this LCP (default 0.95).
        icp: refine with Open3D point-to-plane ICP (target normals estimated) within the LCP
            tolerance (default True).
        pair_search: how pairs at a base's diagonal length are found in the sample:
            ``"auto"`` (default), ``"brute"`` (all pairs) or ``"grid"`` (`pairs_in_shell`);
            the same pairs either way.
        seed: seed of the random samples and bases.
    """

    diameter: float | None = None
    overlap: float = 0.9
    delta_ratio: float = 0.02
    eps_ratio: float | None = None
    sample_size: int = 400
    verify_size: int = 200
    success_probability: float = 0.99
    min_bases: int = 10
    max_bases: int = 60
    min_lcp: float = 0.6
    terminate_lcp: float = 0.95
    icp: bool = True
    pair_search: str = "auto"
    seed: int = 0
    name: str = "super4pcs"

    def __post_init__(self) -> None:
        self.verification = Verification.parse("super4pcs", self.diameter, self.min_lcp, score_key="min_lcp")
        self.refinement = Refinement.parse("super4pcs", self.icp)
        self.overlap = as_float("super4pcs.overlap", self.overlap, high=1.0)
        self.delta_ratio = as_float("super4pcs.delta_ratio", self.delta_ratio)
        if self.eps_ratio is not None:
            self.eps_ratio = as_float("super4pcs.eps_ratio", self.eps_ratio)
        self.success_probability = as_float("super4pcs.success_probability", self.success_probability, high=0.999999)
        if int(self.sample_size) < 4 or int(self.verify_size) < 4:
            raise InputError("super4pcs.sample_size and verify_size must be at least 4")
        check_choice("super4pcs.pair_search", self.pair_search, ("auto", "brute", "grid"))
        if int(self.min_bases) < 1 or int(self.max_bases) < int(self.min_bases):
            raise InputError("super4pcs needs 1 <= min_bases <= max_bases")

    def num_bases(self) -> int:
        """L = log(1 - p) / log(1 - overlap^4), clipped to [min_bases, max_bases]."""
        f4 = self.overlap**4  # probability that a random base lies in the overlap
        L = 1.0 if f4 >= 1 else np.log(1 - self.success_probability) / np.log(1 - f4)
        return int(np.clip(np.ceil(L), self.min_bases, self.max_bases))

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult:
        """Register ``source`` (N, 3) to ``target`` (M, 3), metres; see the module docstring."""
        timer = Timer()
        src, tgt, why = checked_pair("super4pcs", source, target, min_points=4)
        if why:
            return RegistrationResult.failure(timer, {"reason": why})
        g = make_rng(self.seed, "super4pcs")
        d = self.verification.object_diameter(src)
        delta = self.delta_ratio * d
        eps = (self.eps_ratio or self.delta_ratio) * d
        with timer("sample"):
            S = src[g.choice(len(src), min(len(src), int(self.sample_size)), replace=False)]
            Q = tgt[g.choice(len(tgt), min(len(tgt), int(self.sample_size)), replace=False)]
            V = tgt[g.choice(len(tgt), min(len(tgt), int(self.verify_size)), replace=False)]
            tree = cKDTree(src)
            # LCP tolerance: delta, but never below the source's own sampling spacing
            lcp_tol = max(delta, 2.0 * median_spacing(src))
            base_width = self.overlap * diameter(Q)
        best_T, best_lcp, n_cand, n_bases = self._search(S, Q, V, tree, lcp_tol, eps, base_width, g, timer)
        min_lcp = self.verification.min_score
        info = {"diameter": d, "bases": n_bases, "candidates": int(n_cand), "lcp": float(max(best_lcp, 0.0))}
        if best_lcp < min_lcp:
            info["reason"] = f"best LCP {max(best_lcp, 0.0):.3f} below min_lcp {min_lcp}"
            return RegistrationResult.timed(timer, pose=best_T, score=max(best_lcp, 0.0), failed=True, info=info)
        T = best_T
        if self.refinement.enabled:
            with timer("refine"):
                tgt_pcd = prepare(tgt, 0.0, max(2.0 * lcp_tol, 0.04 * d), orient="none").pcd
                T, fit_icp, rmse, _ = self.refinement.run(src, tgt_pcd, T, lcp_tol)
            info.update(icp_fitness=fit_icp, icp_rmse=rmse)
        final, _ = self._best_lcp(T[None], V, tree, lcp_tol)
        info["final_lcp"] = final
        failed = final < min_lcp
        if failed:
            info["reason"] = f"LCP after refinement {final:.3f} below min_lcp {min_lcp}"
        return RegistrationResult.timed(timer, pose=T, score=final, failed=failed, info=info)

    def _search(self, S: np.ndarray, Q: np.ndarray, V: np.ndarray, tree: cKDTree, lcp_tol: float, eps: float,
                base_width: float, g: np.random.Generator, timer: Timer) -> tuple[np.ndarray, float, int, int]:
        """The base loop: ``(best transform, its LCP (-1 when none), candidates, bases)`` over
        `num_bases` bases of the target sample ``Q`` matched in the source sample ``S``."""
        best_T, best_lcp, n_cand, n_bases = np.eye(4), -1.0, 0, 0
        for _ in range(self.num_bases()):
            with timer("base"):
                base = select_base(Q, base_width, eps, g)
            if base is None:
                continue
            n_bases += 1
            with timer("congruent"):
                angle_tol = 2.0 * np.arcsin(min(1.0, eps / min(base.d1, base.d2)))
                quads = congruent_sets(S, base, eps, angle_tol, self.pair_search)
            if len(quads) == 0:
                continue
            n_cand += len(quads)
            with timer("verify"):
                T = kabsch(S[quads], np.broadcast_to(base.points, (len(quads), 4, 3)))
                fit = np.sqrt(np.mean(np.sum((np.einsum("bij,bnj->bni", T[:, :3, :3], S[quads])
                                                  + T[:, None, :3, 3] - base.points) ** 2, -1), -1))
                T = T[fit <= eps]
                if len(T) > 64:  # cheap first pass on a few points, full LCP for the best
                    quick = self._lcp(T, V[:32], tree, lcp_tol)
                    T = T[np.argsort(-quick, kind="stable")[:64]]
                lcp, T = self._best_lcp(T, V, tree, lcp_tol)
            if lcp > best_lcp:
                best_T, best_lcp = T, lcp
            if best_lcp >= self.terminate_lcp:
                break
        return best_T, best_lcp, n_cand, n_bases

    @staticmethod
    def _lcp(T: np.ndarray, V: np.ndarray, tree: cKDTree, tol: float) -> np.ndarray:
        """LCP (B,) of transforms T (B, 4, 4): fraction of target points V (M, 3) whose
        inverse-transformed position has a source point within ``tol``."""
        out = np.empty(len(T))
        for s in range(0, len(T), 256):
            Tb = T[s : s + 256]
            X = np.einsum("bji,bnj->bni", Tb[:, :3, :3], V[None] - Tb[:, None, :3, 3])  # R^T (y - t)
            dist, _ = tree.query(X.reshape(-1, 3), k=1, distance_upper_bound=tol)
            out[s : s + 256] = np.isfinite(dist).reshape(len(Tb), -1).mean(axis=1)
        return out

    @classmethod
    def _best_lcp(cls, T: np.ndarray, V: np.ndarray, tree: cKDTree, tol: float) -> tuple[float, np.ndarray]:
        """Best candidate (LCP, 4x4) of transforms T (B, 4, 4); (-1, I) when there is none."""
        if len(T) == 0:
            return -1.0, np.eye(4)
        lcp = cls._lcp(T, V, tree, tol)
        k = int(np.argmax(lcp))
        return float(lcp[k]), T[k]


@register_method("super4pcs")
def make_super4pcs(arg: str | None = None, **kwargs) -> Super4PCS:
    """Factory for ``get_method("super4pcs", **params)``; see `Super4PCS` for the parameters."""
    return params_factory(Super4PCS, "super4pcs", arg, kwargs)
