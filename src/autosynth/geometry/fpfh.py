"""The one FPFH service of the package: normals, their orientation, and Fast Point Feature
Histograms (FPFH, Rusu et al. 2009) exactly as Open3D 0.20 makes them.

Every FPFH in the package comes from here: the classical baselines (RANSAC, FGR), TEASER++
and the other baselines' cloud preparation (`autosynth.registration.baselines.clouds`), and
the learned descriptors of BPNet, IDAM and the FPFH metric
(`autosynth.registration.learned.descriptors`).

* `estimate_normals`: Open3D's ``estimate_normals`` (hybrid radius / max_nn search,
  unoriented), optionally with the normal of the k nearest points for points whose
  radius ball is too sparse;
* `orient_normals`: each normal flipped away from a centre (``outward``), towards a
  viewpoint (``camera``), or left as is (``none``);
* `fpfh(points, normals, radius, max_nn, impl=...)`: the histograms, the implementation
  chosen by name: ``"numba"`` (the kernel below, the default) or ``"open3d"``
  (`fpfh_open3d`, ``compute_fpfh_feature`` itself: the reference the tests compare the
  kernel with, and what the classical baselines keep calling).

The kernel returns what ``o3d.pipelines.registration.compute_fpfh_feature(pcd,
KDTreeSearchParamHybrid(radius, max_nn))`` returns (transposed to (N, 33)), in float64
with the same operations, several times faster on one core: the neighbourhoods come from
one SciPy kd-tree pair query and the histograms from serial Numba loops (``cache=True``,
no ``fastmath``: IEEE arithmetic, deterministic).

Definition (Open3D's ``Feature.cpp`` and ``KDTreeFlann::SearchHybrid``, and where the
two differ, what its x86-64 0.20 build executes):

* Neighbours of point i: the ``max_nn`` points nearest to it (itself included) whose
  squared distance, summed as nanoflann sums it (``0 + dx*dx + dy*dy + dz*dz``), is
  strictly below ``radius * radius``, in ascending distance; the first (the point
  itself, or a copy of it at distance 0) is skipped. Copies of a point count as
  neighbours at distance 0.
* Pair features of (p1, n1) and (p2, n2), d = p2 - p1: zero when |d| = 0. With
  a1 = n1.d / |d| and a2 = n2.d / |d|, the roles swap (n1 <-> n2, d -> -d, third
  feature -a2; else a1) when ``acos(|a1|) > acos(|a2|)`` in the source, which the build
  evaluates as ``|a2| > |a1|`` (they disagree only for |a1|, |a2| within an ulp of each
  other near 0, where acos rounds both to one value). Then v = d x n1 (zero features
  when |v| = 0), v /= |v|, w = n1 x v; second feature v.n2, first ``atan2(w.n2,
  n1.n2)``.
* SPFH of a point with m > 0 neighbours: three 11-bin histograms, each neighbour adding
  100 / m to bin ``floor(11 (f0 + pi) / (2 pi))``, ``floor(11 (f1 + 1) / 2)`` and
  ``floor(11 (f2 + 1) / 2)`` (+ 11, + 22), clamped to [0, 10] (a pair at distance 0
  lands in bin 5 of each). No neighbour: zeros.
* FPFH of a point with m > 0 neighbours: the sum over its neighbours j at squared
  distance d2 > 0 of SPFH(j) / d2, each third scaled to sum to 100 (left as is when it
  sums to 0), plus SPFH(i). No neighbour: zeros.

The pair features of (i, j) and (j, i) are the same numbers: the swap rule puts the same
normal first and d -> -d is exact, so each pair is computed once, except where the
reversal is not bitwise exact (|a1| = |a2|, or a zero component of d, whose sign
flips), where both orders are computed.

Agreement with Open3D (tests/geometry/test_fpfh.py, benchmarks/bench_fpfh.py): the neighbour sets
and their squared distances are Open3D's, and the SPFH histograms do not depend on the
order of the neighbours (each adds the same increment), but the FPFH sums the weighted
neighbour histograms in the kd-tree's pair order where Open3D sums them by ascending
distance (sorting every row cost more than the rest of the kernel), so the two agree to
a few units in the last place (about 1e-13 on values up to 200), not bitwise. The one
real ambiguity is a tie at the ``max_nn`` boundary: when the ``max_nn``-th and the next
nearest point lie at exactly the same distance (a regular lattice, not sampled or
measured points), Open3D keeps whichever its kd-tree visits first and this the first in
pair order; that row's SPFH, and the FPFH of its neighbours, can then differ. Copies of
a point tie harmlessly when their normals agree: same coordinates, same pair features.

Cost: time and memory grow with the number of pairs within ``radius``. With the learned
features' settings (a few tens of neighbours) the kernel takes a fraction of Open3D's
time; where most balls hold several times ``max_nn`` points (Open3D caps its work at
``max_nn`` per point, this enumerates every pair in the ball first) the gain shrinks
(numbers in benchmarks/results/bench_fpfh.json).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

#: bins per angular feature, and the descriptor length (three features)
BINS = 11
DIM = 3 * BINS

#: the kd-tree pair query's radius is this much wider than ``radius``, so that no pair
#: Open3D keeps is lost to SciPy's own rounding of the distance; the exact test
#: ``d2 < radius * radius`` is applied afterwards
_WIDEN = 1.0 + 1e-9


class Neighbours(NamedTuple):
    """Hybrid-search neighbourhoods of every point of a cloud, its first hit (the point
    itself) left out.

    Row i is entries ``indptr[i]:indptr[i + 1]``, in the kd-tree's pair order (not by
    distance): neighbour ``index``, squared distance ``dist2`` and ``pair``: 2 p + s for
    row p of ``pairs`` (P, 2) (the unordered pairs within the radius, each once), s = 1
    when point i is that pair's second point. Rows hold at most ``max_nn - 1`` entries:
    the nearest, ties at the last place taken in pair order.
    """

    indptr: np.ndarray  #: (N + 1,) int64
    index: np.ndarray  #: (E,) int64
    dist2: np.ndarray  #: (E,) float64
    pair: np.ndarray  #: (E,) int64
    pairs: np.ndarray  #: (P, 2) int64


def _check(points, normals=None) -> tuple[np.ndarray, np.ndarray | None]:
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("points must be finite")
    if normals is None:
        return p, None
    n = np.ascontiguousarray(normals, dtype=np.float64)
    if n.shape != p.shape:
        raise ValueError(f"normals must be (N, 3) like the points {p.shape}, got shape {n.shape}")
    if not np.isfinite(n).all():
        raise ValueError("normals must be finite")
    return p, n


def _check_search(radius: float, max_nn: int) -> tuple[float, int]:
    r = float(radius)
    if not (math.isfinite(r) and r > 0.0):
        raise ValueError(f"radius must be positive and finite, got {radius!r}")
    if int(max_nn) != max_nn or max_nn < 1:
        raise ValueError(f"max_nn must be a positive integer, got {max_nn!r}")
    return r, int(max_nn)


def hybrid_neighbours(points: np.ndarray, radius: float, max_nn: int = 100) -> Neighbours:
    """Open3D's ``KDTreeSearchParamHybrid(radius, max_nn)`` search of every point of
    ``points`` (N, 3) in the cloud itself, without its first hit (the point itself).

    One ``cKDTree.query_pairs`` over a slightly wider radius gives every candidate pair
    once; the squared distances are recomputed as Open3D's kd-tree (nanoflann) sums
    them and cut at ``< radius**2``, and rows longer than ``max_nn - 1`` keep their
    ``max_nn - 1`` nearest. Time and memory grow with the number of pairs within
    ``radius``: a radius that takes in most of a large cloud is slow here (Open3D caps
    the work at ``max_nn``).
    """
    p, _ = _check(points)
    r, max_nn = _check_search(radius, max_nn)
    if len(p) == 0:
        z = np.zeros(0, np.int64)
        return Neighbours(np.zeros(1, np.int64), z, np.zeros(0, np.float64), z, np.zeros((0, 2), np.int64))
    from scipy.spatial import cKDTree

    pairs = cKDTree(p).query_pairs(r * _WIDEN, output_type="ndarray")
    pairs = np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2)
    return Neighbours(*_rows_from_pairs(p, pairs, r * r, max_nn - 1), pairs)


#: the FPFH implementations `fpfh` takes by name: the kernel of this module and Open3D's
IMPLS = ("numba", "open3d")


def fpfh(points: np.ndarray, normals: np.ndarray, radius: float, max_nn: int = 100,
         neighbours: Neighbours | None = None, impl: str = "numba") -> np.ndarray:
    """(N, 33) float64 FPFH of the cloud ``points`` (N, 3) with ``normals`` (N, 3), as
    Open3D's ``compute_fpfh_feature`` with ``KDTreeSearchParamHybrid(radius, max_nn)``
    (see the module docstring). ``neighbours``: a `hybrid_neighbours` result of the same
    points, radius and max_nn, to reuse one search (not checked; kernel only).
    ``impl``: ``"numba"`` (the kernel) or ``"open3d"`` (`fpfh_open3d`): the same numbers
    to about 1e-13, the kernel about three times faster."""
    if impl == "open3d":
        if neighbours is not None:
            raise ValueError("fpfh: neighbours are the kernel's (impl='numba'); Open3D searches itself")
        return fpfh_open3d(points, normals, radius, max_nn)
    if impl != "numba":
        raise ValueError(f"fpfh impl must be one of {', '.join(IMPLS)}, got {impl!r}")
    return _histograms(points, normals, radius, max_nn, neighbours, final=True)


def spfh(points: np.ndarray, normals: np.ndarray, radius: float, max_nn: int = 100,
         neighbours: Neighbours | None = None) -> np.ndarray:
    """(N, 33) float64 simplified point feature histograms, the first stage of `fpfh`."""
    return _histograms(points, normals, radius, max_nn, neighbours, final=False)


def _histograms(points, normals, radius, max_nn, neighbours, final: bool) -> np.ndarray:
    p, n = _check(points, normals)
    r, max_nn = _check_search(radius, max_nn)
    order = None
    if neighbours is None and len(p) > 1:
        # work in a space-filling-curve order of the points: neighbours then sit close in
        # memory (SPFH rows, normals, pair bins), which the results do not depend on
        order = _local_order(p, r)
        p, n = p[order], n[order]
    nb = hybrid_neighbours(p, r, max_nn) if neighbours is None else neighbours
    bins = _pair_bins_table(p, n, nb.pairs, nb.pair)
    out = np.zeros((len(p), DIM), dtype=np.float64)
    _spfh_from_bins(nb.indptr, nb.pair, nb.pairs, bins, out)
    if final:
        table, out = out, np.zeros((len(p), DIM), dtype=np.float64)
        _fpfh(table, nb.indptr, nb.index, nb.dist2, out)
    if order is None:
        return out
    res = np.empty_like(out)
    res[order] = out
    return res


def _local_order(p: np.ndarray, r: float) -> np.ndarray:
    """A permutation of the points along a Morton (Z-order) curve of cells of size ``r``."""
    cell = np.floor((p - p.min(0)) / r)
    cell = np.minimum(cell, 2.0 ** 21 - 1).astype(np.int64)
    return np.argsort(_morton(cell), kind="stable")


def spfh_direct(points: np.ndarray, normals: np.ndarray, radius: float, max_nn: int = 100) -> np.ndarray:
    """`spfh` with the pair features computed for every (point, neighbour) in that order,
    the loop of Open3D's ``ComputeSPFHFeature``: the reference of the pair sharing."""
    p, n = _check(points, normals)
    r, max_nn = _check_search(radius, max_nn)
    nb = hybrid_neighbours(p, r, max_nn)
    out = np.zeros((len(p), DIM), dtype=np.float64)
    _spfh_direct(p, n, nb.indptr, nb.index, out)
    return out


def fpfh_open3d(points: np.ndarray, normals: np.ndarray, radius: float, max_nn: int = 100) -> np.ndarray:
    """(N, 33) float64 ``o3d.pipelines.registration.compute_fpfh_feature`` of the same
    cloud: the reference of `fpfh` (tests, benchmarks)."""
    from .._o3d import o3d  # lazy: loads open3d

    p, n = _check(points, normals)
    r, max_nn = _check_search(radius, max_nn)
    if len(p) == 0:
        return np.zeros((0, DIM), dtype=np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.normals = o3d.utility.Vector3dVector(n)
    f = o3d.pipelines.registration.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=r, max_nn=max_nn))
    return np.asarray(f.data, dtype=np.float64).T.copy()


#: normal orientations `orient_normals` takes
ORIENTATIONS = ("outward", "camera", "none")


def estimate_normals(points: np.ndarray, radius: float, max_nn: int = 30, sparse_knn: int | None = None) -> np.ndarray:
    """(N, 3) float64 unit normals of ``points`` (N, 3): Open3D's ``estimate_normals`` with
    ``KDTreeSearchParamHybrid(radius, max_nn)``, unoriented (the eigen-solver's sign).

    ``sparse_knn``: points with fewer than 4 points in their ``radius`` ball take the normal
    of their ``sparse_knn`` nearest points instead (Open3D gives them a fixed (0, 0, 1),
    which no rotation of the cloud moves); None keeps Open3D's.
    """
    from .._o3d import o3d  # lazy: loads open3d

    p, _ = _check(points)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=int(max_nn)))
    n = np.asarray(pcd.normals).copy()
    if sparse_knn is not None and len(p):
        from scipy.spatial import cKDTree

        sparse = cKDTree(p).query_ball_point(p, float(radius), return_length=True) < 4
        if sparse.any():
            knn = o3d.geometry.PointCloud(pcd.points)
            knn.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=int(sparse_knn)))
            n[sparse] = np.asarray(knn.normals)[sparse]
    return n


def orient_normals(points: np.ndarray, normals: np.ndarray, orient: str = "outward", centre: np.ndarray | None = None,
                   viewpoint: np.ndarray | None = None) -> np.ndarray:
    """A copy of ``normals`` (N, 3) of ``points`` (N, 3), each flipped where it points the
    wrong way: ``"outward"``: away from ``centre`` (default the points' centroid: the
    outside of a whole object; a depth view's centroid lies behind its surface, so its
    normals then face the camera); ``"camera"``: towards ``viewpoint`` (default the origin,
    a depth view in the camera frame); ``"none"``: as given."""
    p = np.asarray(points, dtype=np.float64)
    n = np.array(normals, dtype=np.float64)
    if orient == "outward":
        away = p - (p.mean(axis=0) if centre is None else np.asarray(centre, dtype=np.float64))
        n[np.einsum("ij,ij->i", n, away) < 0] *= -1
    elif orient == "camera":
        vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
        n[np.einsum("ij,ij->i", n, vp - p) < 0] *= -1
    elif orient != "none":
        raise ValueError(f"normal orientation must be one of {', '.join(ORIENTATIONS)}, got {orient!r}")
    return n


# ----------------------------------------------------------------------------- kernels


@njit(cache=True, nogil=True)
# long because: one Numba kernel, its passes share the count/fill/key arrays; split into kernels they would pass them around and re-read the pair arrays
def _rows_from_pairs(p, pairs, r2, keep):
    """CSR rows (both directions) of the pairs at squared distance < r2, in pair order,
    rows longer than ``keep`` cut to their ``keep`` nearest (ties at the cut in pair
    order). Returns (indptr, index, dist2, pair) (see `Neighbours`)."""
    n = p.shape[0]
    m = pairs.shape[0]
    d2 = np.empty(m, dtype=np.float64)
    count = np.zeros(n, dtype=np.int64)
    for e in range(m):
        i = pairs[e, 0]
        j = pairs[e, 1]
        # nanoflann's L2 metric: the squares of (query - point) added x, y, z to 0.0
        dx = p[i, 0] - p[j, 0]
        dy = p[i, 1] - p[j, 1]
        dz = p[i, 2] - p[j, 2]
        s = 0.0
        s += dx * dx
        s += dy * dy
        s += dz * dz
        d2[e] = s
        if s < r2:
            count[i] += 1
            count[j] += 1
    start = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        start[i + 1] = start[i] + count[i]
    fill = start[:-1].copy()
    # one sequential pass over the pairs writes each entry's neighbour, squared distance
    # and pair id (pair id * 2 + 1 when the row's point is the pair's second one), so no
    # later loop reads the (large) pair arrays at random
    j_all = np.empty(start[n], dtype=np.int64)
    pid_all = np.empty(start[n], dtype=np.int64)
    key = np.empty(start[n], dtype=np.float64)
    for e in range(m):
        s = d2[e]
        if s < r2:
            i = pairs[e, 0]
            j = pairs[e, 1]
            f = fill[i]
            j_all[f] = j
            pid_all[f] = 2 * e
            key[f] = s
            fill[i] = f + 1
            f = fill[j]
            j_all[f] = i
            pid_all[f] = 2 * e + 1
            key[f] = s
            fill[j] = f + 1
    indptr = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        indptr[i + 1] = indptr[i] + min(count[i], keep)
    index = np.empty(indptr[n], dtype=np.int64)
    dist2 = np.empty(indptr[n], dtype=np.float64)
    pair = np.empty(indptr[n], dtype=np.int64)
    for i in range(n):
        a = start[i]
        b = start[i + 1]
        c = indptr[i + 1] - indptr[i]
        o = indptr[i]
        if b - a > c:  # capped: the c nearest, ties at the c-th distance in fill order
            thr = np.partition(key[a:b], c - 1)[c - 1] if c > 0 else -1.0
            w = o
            for t in range(a, b):
                if key[t] < thr:
                    index[w] = j_all[t]
                    dist2[w] = key[t]
                    pair[w] = pid_all[t]
                    w += 1
            for t in range(a, b):
                if w - o == c:
                    break
                if key[t] == thr:
                    index[w] = j_all[t]
                    dist2[w] = key[t]
                    pair[w] = pid_all[t]
                    w += 1
        else:
            for t in range(c):
                index[o + t] = j_all[a + t]
                dist2[o + t] = key[a + t]
                pair[o + t] = pid_all[a + t]
    return indptr, index, dist2, pair


@njit(cache=True, nogil=True)
def _morton(cell):
    """Z-order keys of non-negative integer cells (M, 3) (21 bits per axis)."""
    out = np.zeros(cell.shape[0], dtype=np.int64)
    for i in range(cell.shape[0]):
        k = 0
        for b in range(21):
            k |= ((cell[i, 0] >> b) & 1) << (3 * b)
            k |= ((cell[i, 1] >> b) & 1) << (3 * b + 1)
            k |= ((cell[i, 2] >> b) & 1) << (3 * b + 2)
        out[i] = k
    return out


@njit(cache=True, nogil=True, inline="always")
def _bin(x: float) -> int:
    """``(int)floor(x)`` clamped to [0, BINS - 1], as Open3D's x86-64 build computes it:
    NaN and values outside the 32-bit range convert to INT_MIN, hence bin 0."""
    if not (x > -2147483649.0 and x < 2147483648.0):
        return 0
    h = int(math.floor(x))
    if h < 0:
        return 0
    if h >= BINS:
        return BINS - 1
    return h


@njit(cache=True, nogil=True, inline="always")
def _pair_bins(p, nrm, i, j):
    """Histogram bins (b0, b1, b2) of Open3D's ComputePairFeatures(p_i, n_i, p_j, n_j),
    and whether the reversed pair (j, i) could give other bits (``exact_reverse`` False:
    |a1| = |a2| or a zero component of d)."""
    f0 = 0.0
    f1 = 0.0
    f2 = 0.0
    dx = p[j, 0] - p[i, 0]
    dy = p[j, 1] - p[i, 1]
    dz = p[j, 2] - p[i, 2]
    exact_reverse = dx != 0.0 and dy != 0.0 and dz != 0.0
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    if dist != 0.0:
        ax, ay, az = nrm[i, 0], nrm[i, 1], nrm[i, 2]
        bx, by, bz = nrm[j, 0], nrm[j, 1], nrm[j, 2]
        angle1 = (ax * dx + ay * dy + az * dz) / dist
        angle2 = (bx * dx + by * dy + bz * dz) / dist
        if abs(angle1) == abs(angle2):
            exact_reverse = False
        # the build's form of acos(|a1|) > acos(|a2|); selects, not a branch (it is a
        # coin flip per pair, and a mispredicted branch costs more than the selects)
        swap = abs(angle2) > abs(angle1)
        ax, bx = (bx, ax) if swap else (ax, bx)
        ay, by = (by, ay) if swap else (ay, by)
        az, bz = (bz, az) if swap else (az, bz)
        sign = -1.0 if swap else 1.0
        dx = dx * sign
        dy = dy * sign
        dz = dz * sign
        third = -angle2 if swap else angle1
        vx = dy * az - dz * ay  # v = d x n1
        vy = dz * ax - dx * az
        vz = dx * ay - dy * ax
        vn = math.sqrt(vx * vx + vy * vy + vz * vz)
        if vn != 0.0:
            vx = vx / vn
            vy = vy / vn
            vz = vz / vn
            wx = ay * vz - az * vy  # w = n1 x v
            wy = az * vx - ax * vz
            wz = ax * vy - ay * vx
            f1 = vx * bx + vy * by + vz * bz
            f0 = math.atan2(wx * bx + wy * by + wz * bz, ax * bx + ay * by + az * bz)
            f2 = third
    b0 = _bin(11.0 * (f0 + math.pi) / (2.0 * math.pi))
    b1 = _bin(11.0 * (f1 + 1.0) * 0.5)
    b2 = _bin(11.0 * (f2 + 1.0) * 0.5)
    return b0, b1, b2, exact_reverse


@njit(cache=True, nogil=True)
def _pair_bins_table(p, nrm, pairs, used):
    """(P, 6) uint8: the bins of each pair in the kept entries ``used``, as (first,
    second) [:3] and as (second, first) [3:]; other pairs are left unset."""
    m = pairs.shape[0]
    bins = np.empty((m, 6), dtype=np.uint8)
    need = np.zeros(m, dtype=np.bool_)
    for t in range(used.shape[0]):
        need[used[t] >> 1] = True
    for e in range(m):
        if not need[e]:
            continue
        i = pairs[e, 0]
        j = pairs[e, 1]
        b0, b1, b2, exact = _pair_bins(p, nrm, i, j)
        bins[e, 0] = b0
        bins[e, 1] = b1
        bins[e, 2] = b2
        if not exact:
            b0, b1, b2, exact = _pair_bins(p, nrm, j, i)
        bins[e, 3] = b0
        bins[e, 4] = b1
        bins[e, 5] = b2
    return bins


@njit(cache=True, nogil=True)
def _spfh_from_bins(indptr, pair, pairs, bins, out):
    """out[i] += SPFH of point i from the pair bins (out zeroed by the caller)."""
    for i in range(indptr.shape[0] - 1):
        a = indptr[i]
        b = indptr[i + 1]
        if b == a:
            continue
        incr = 100.0 / float(b - a)
        for t in range(a, b):
            e = pair[t] >> 1
            o = 3 * (pair[t] & 1)
            out[i, bins[e, o]] += incr
            out[i, BINS + bins[e, o + 1]] += incr
            out[i, 2 * BINS + bins[e, o + 2]] += incr


@njit(cache=True, nogil=True)
def _spfh_direct(p, nrm, indptr, index, out):
    """out[i] += SPFH of point i, each (i, neighbour) pair computed in that order."""
    for i in range(indptr.shape[0] - 1):
        a = indptr[i]
        b = indptr[i + 1]
        if b == a:
            continue
        incr = 100.0 / float(b - a)
        for t in range(a, b):
            b0, b1, b2, _ = _pair_bins(p, nrm, i, index[t])
            out[i, b0] += incr
            out[i, BINS + b1] += incr
            out[i, 2 * BINS + b2] += incr


@njit(cache=True, nogil=True)
def _fpfh(spfh, indptr, index, dist2, out):
    """out[i] = FPFH of point i from the SPFH table (out zeroed by the caller).

    As Open3D: for each neighbour spfh[j, k] / d2 is added to out[i, k] and to its
    third's sum, k ascending (Open3D takes the neighbours by ascending distance, this in
    row order: the last bits can differ); the divisions and the additions to out are
    independent (vectorised), each third's sum is one chain."""
    tmp = np.empty(DIM, dtype=np.float64)
    for i in range(spfh.shape[0]):
        a = indptr[i]
        b = indptr[i + 1]
        if b == a:
            continue
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for t in range(a, b):
            d = dist2[t]
            if d == 0.0:
                continue
            j = index[t]
            for k in range(DIM):
                tmp[k] = spfh[j, k] / d
            for k in range(DIM):
                out[i, k] += tmp[k]
            for k in range(BINS):
                s0 += tmp[k]
                s1 += tmp[BINS + k]
                s2 += tmp[2 * BINS + k]
        if s0 != 0.0:
            s0 = 100.0 / s0
        if s1 != 0.0:
            s1 = 100.0 / s1
        if s2 != 0.0:
            s2 = 100.0 / s2
        for k in range(DIM):
            s = s0 if k < BINS else (s1 if k < 2 * BINS else s2)
            out[i, k] = out[i, k] * s + spfh[i, k]
