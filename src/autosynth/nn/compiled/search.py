"""Numba loops for nearest-neighbour search in small 3-D clouds (serial, deterministic).

These are the searches behind `autosynth.nn.knn` (kNN graphs), `autosynth.nn.chamfer`
(nearest neighbours both ways) and `autosynth.registration.ransac` (the overlap of every
RANSAC hypothesis); they take NumPy arrays and know nothing of torch.

* `select_k_smallest`: the k smallest entries of every row of a distance block (the
  kNN selection). A bound from block minima, a branch-free list of the entries within
  it, and a k-slot insertion buffer for those only: about 2N compares per row and a
  few dozen shifts, instead of ``torch.topk``'s partial sort.
* `nearest_brute` / `knn_brute`: nearest neighbours (both ways, Chamfer) and k nearest
  neighbours (kNN graph) of small 3-D clouds by exhaustive search in float64, the same
  squared distances as the kd-tree's; below a few hundred points per cloud this is faster
  than building kd-trees (``BRUTE_PAIRS`` in `autosynth.nn.chamfer` / `autosynth.nn.knn`).
* `nearest_sq_dist`: the same search for many transformed copies of one cloud;
  `nearest_sq_dist_bounded` (the overlap of RANSAC's hypotheses) the same with rows that
  cannot reach a count abandoned (references: `nearest_sq_dist` row by row, and the
  kd-tree of `ransac_rigid_naive`).

References the tests compare with: ``torch.topk`` / `autosynth.nn.knn.knn_naive` (kNN),
SciPy's kd-tree (nearest neighbours). Ties: the earliest index wins (the lower column).
Compiled functions are cached on disk (``cache=True``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: entries scanned per block in `select_k_smallest` before testing against the k-th best
_BLOCK = 16


@njit(cache=True, nogil=True, inline="always")
def _insert(vals: np.ndarray, idx: np.ndarray, k: int, v, j: int) -> None:
    """Insert (v, j) into the ascending k-slot buffer, dropping its last entry."""
    u = k - 1
    while u > 0 and vals[u - 1] > v:
        vals[u] = vals[u - 1]
        idx[u] = idx[u - 1]
        u -= 1
    vals[u] = v
    idx[u] = j


@njit(cache=True, nogil=True)
def select_k_smallest(d: np.ndarray, k: int, out: np.ndarray) -> None:
    """out[r, :] = column indices of the k smallest d[r, :] (ascending), d (R, N).

    Per row: the minima of blocks of ``_BLOCK`` entries give a bound T (the k-th
    smallest block minimum: k blocks hold an entry <= T, so the k-th smallest entry is
    <= T); a branch-free pass lists the columns with entries <= T (about 15 of 256 at
    k = 10), and only those are inserted, in column order, into a k-slot sorted buffer:
    the same result as inserting every entry in column order, without a mispredicted
    branch per candidate. NaN entries are never selected while k finite entries exist;
    indices stay in range whatever the input.
    """
    rows, n = d.shape
    nb = (n + _BLOCK - 1) // _BLOCK
    vals = np.empty(k, dtype=d.dtype)
    idx = np.empty(k, dtype=np.int64)
    mins = np.empty(nb, dtype=d.dtype)
    cand = np.empty(n, dtype=np.int64)
    inf = np.inf
    for r in range(rows):
        row = d[r]
        bound = inf
        if nb >= k:
            for b in range(nb):
                s = b * _BLOCK
                e = min(n, s + _BLOCK)
                m = row[s]
                for t in range(s + 1, e):
                    m = min(m, row[t])
                mins[b] = m
            # k-th smallest block minimum (vals and idx used as scratch)
            for t in range(k):
                vals[t] = inf
            for b in range(nb):
                if mins[b] < vals[k - 1]:
                    _insert(vals, idx, k, mins[b], b)
            bound = vals[k - 1]
        c = 0  # the columns within the bound, in column order (no branch)
        for j in range(n):
            cand[c] = j
            c += 1 if row[j] <= bound else 0
        for t in range(k):
            vals[t] = inf
            idx[t] = t
        for u in range(c):
            j = cand[u]
            v = row[j]
            if v < vals[k - 1]:
                _insert(vals, idx, k, v, j)
        for t in range(k):
            out[r, t] = idx[t]


@njit(cache=True, nogil=True, inline="always")
def _distance_row(a: np.ndarray, i: int, b: np.ndarray, out: np.ndarray) -> None:
    """out[j] = squared distance of a[i] and b[j], (P, D) float64 arrays, summed in
    coordinate order; D = 3 unrolled."""
    m, dim = b.shape
    if dim == 3:
        a0, a1, a2 = a[i, 0], a[i, 1], a[i, 2]
        for j in range(m):
            t0 = a0 - b[j, 0]
            t1 = a1 - b[j, 1]
            t2 = a2 - b[j, 2]
            out[j] = t0 * t0 + t1 * t1 + t2 * t2
    else:
        for j in range(m):
            s = 0.0
            for c in range(dim):
                t = a[i, c] - b[j, c]
                s += t * t
            out[j] = s


@njit(cache=True, nogil=True, inline="always")
def _nearest_in_row(a: np.ndarray, i: int, b: np.ndarray, d: np.ndarray) -> float:
    """Smallest squared distance of a[i] to the points of b (``d``: scratch of len(b))."""
    _distance_row(a, i, b, d)
    best = d[0]
    for j in range(1, b.shape[0]):
        if d[j] < best:
            best = d[j]
    return best


@njit(cache=True, nogil=True)
def nearest_sq_dist(x: np.ndarray, y: np.ndarray, out: np.ndarray) -> None:
    """out[h, p] <- squared distance from x[h, p] to its nearest point of y, x (H, P, 3),
    y (Q, 3) float64, by exhaustive search, summed in coordinate order as the kd-tree and
    `nearest_brute` do (RANSAC's overlap of every hypothesis, `autosynth.registration.ransac`)."""
    n_h, n_p, _ = x.shape
    m = y.shape[0]
    d = np.empty(m, dtype=np.float64)
    for h in range(n_h):
        for i in range(n_p):
            out[h, i] = _nearest_in_row(x[h], i, y, d)


@njit(cache=True, nogil=True)
def nearest_sq_dist_bounded(x: np.ndarray, y: np.ndarray, d2: float, need: int, out: np.ndarray,
                            alive: np.ndarray) -> None:
    """`nearest_sq_dist` for hypotheses that matter: row h of ``out`` is filled (exactly as
    `nearest_sq_dist` fills it) unless fewer than ``need`` points of x[h] could end within
    ``d2``: once the points found so far plus the points left cannot reach ``need``, the
    row is abandoned and ``alive[h]`` set to False (its row of ``out`` is then undefined)."""
    n_h, n_p, _ = x.shape
    m = y.shape[0]
    d = np.empty(m, dtype=np.float64)
    for h in range(n_h):
        xh = x[h]
        alive[h] = True
        hits = 0
        for i in range(n_p):
            best = _nearest_in_row(xh, i, y, d)
            out[h, i] = best
            if best < d2:
                hits += 1
            elif hits + (n_p - i - 1) < need:
                alive[h] = False
                break


@njit(cache=True, nogil=True)
def nearest_brute(x: np.ndarray, y: np.ndarray, x_to_y: np.ndarray, y_to_x: np.ndarray) -> None:
    """Nearest neighbours both ways by exhaustive search, x (B, n, D), y (B, m, D) float64.

    x_to_y (B, n) <- index of the nearest y of every x; y_to_x (B, m) <- the nearest x of
    every y. The squared distance is summed over the D coordinates in order, in float64,
    as the kd-tree computes it, so both give the same neighbours (ties: the lowest index).
    For small clouds (a few hundred points) this beats building two kd-trees per item.
    """
    b, n, _ = x.shape
    m = y.shape[1]
    d = np.empty(m, dtype=np.float64)
    best = np.empty(m, dtype=np.float64)
    arg = np.empty(m, dtype=np.int64)
    for bi in range(b):
        xb, yb = x[bi], y[bi]
        best[:] = np.inf
        arg[:] = 0
        for i in range(n):
            _distance_row(xb, i, yb, d)  # branch-free distance row (vectorises)
            # minima by selects, not branches (strict <: the first index wins, as before)
            bx = d[0]
            ax = 0
            for j in range(1, m):
                v = d[j]
                up = v < bx
                bx = v if up else bx
                ax = j if up else ax
            x_to_y[bi, i] = ax
            for j in range(m):  # the column minima: independent lanes, vectorises
                v = d[j]
                up = v < best[j]
                best[j] = v if up else best[j]
                arg[j] = i if up else arg[j]
        for j in range(m):
            y_to_x[bi, j] = arg[j]


@njit(cache=True, nogil=True)
def knn_brute(x: np.ndarray, k: int, out: np.ndarray) -> None:
    """out (B, N, k) <- the k nearest points of every point of x (B, N, D) float64
    (itself included), ascending by squared distance summed over D in float64 as the
    kd-tree does; ties: the lower index. The distance rows of an item, then
    `select_k_smallest` on them. Exhaustive: for small clouds only."""
    b, n, _ = x.shape
    d = np.empty((n, n), dtype=np.float64)
    for bi in range(b):
        xb = x[bi]
        for i in range(n):
            _distance_row(xb, i, xb, d[i])
        select_k_smallest(d, k, out[bi])
