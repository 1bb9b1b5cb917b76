"""RANSAC over putative correspondences, identical for every thread count.

The learned pose heads (BPNet's ``pose: ransac``) turn the network's matches into a pose
with RANSAC. Open3D's ``registration_ransac_based_on_correspondence`` draws its samples
in OpenMP threads, each with its own random stream, so the pose it returns depends on
how many threads ran (38 of 40 LM-O instances agreed between one and two threads, two
did not): an evaluation could not be replayed on another machine. `ransac_rigid` does
the same search as Open3D's: 3-point samples from the putative correspondences, the
distance checker on the sample, and each hypothesis validated by the *overlap* of the
whole transformed source cloud with the target cloud (the fraction of source points
whose nearest target point lies within ``distance``; ties to the lower RMSE of those
distances), the 0.999-confidence stop on that fraction, the best hypothesis returned as
it is. Every random draw is made up front from one ``numpy.random.Generator`` and the
hypotheses are scored in fixed-size chunks in one process, so the result is a pure
function of the inputs and the seed. (A first version scored hypotheses by their
correspondences alone and registered 0.45 of 80 LM-O instances within 10 degrees where
Open3D's overlap validation registered 0.61.)
`ransac_rigid_naive` is the same search written as a plain loop over hypotheses; the
tests check that the two agree.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..array_checks import check_shape
from .baselines.features import kabsch

CHUNK = 512  # hypotheses scored together; fixed, so the early stop falls at the same place everywhere


class RansacResult(NamedTuple):
    """pose (4, 4) with ``tgt ~= R src + t``; inliers = source points whose nearest target
    point lies within ``distance`` under the pose; hypotheses = samples drawn before the
    search stopped."""

    pose: np.ndarray
    inliers: int
    hypotheses: int


def draw_triples(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    """(count, 3) int64 samples of three distinct indices in [0, n), uniform over ordered triples."""
    a = rng.integers(0, n, size=count)
    b = rng.integers(0, n - 1, size=count)
    c = rng.integers(0, n - 2, size=count)
    b = b + (b >= a)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    c = c + (c >= lo)
    c = c + (c >= hi)
    return np.stack([a, b, c], axis=1)


def _needed(fitness: float, confidence: float, sample: int = 3) -> float:
    """Hypotheses needed to draw one all-inlier sample with ``confidence`` at this inlier ratio."""
    if fitness <= 0.0:
        return math.inf
    p = fitness**sample
    if p >= 1.0:
        return 0.0
    return math.log(1.0 - confidence) / math.log(1.0 - p)


def _check(src, tgt, distance, iterations, confidence) -> tuple[np.ndarray, np.ndarray]:
    dims = check_shape(src, "P 3", "src")
    check_shape(tgt, "P 3", "tgt", dims)  # correspondence i: src[i] <-> tgt[i]
    if not distance > 0 or not math.isfinite(distance):
        raise ValueError(f"distance must be a positive number, got {distance}")
    if int(iterations) < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    return np.asarray(src, dtype=np.float64), np.asarray(tgt, dtype=np.float64)


def _corres_ratio(a: np.ndarray, b: np.ndarray, idx: np.ndarray, T: np.ndarray, d2: float) -> float:
    """Fraction of the correspondences ``idx`` within sqrt(d2) under ``T``: what the
    confidence stop is computed from (as in Open3D; the overlap fraction is far larger and
    would stop the search long before a good sample is likely)."""
    r = ((a[idx] @ T[:3, :3].T + T[:3, 3] - b[idx]) ** 2).sum(-1)
    return float((r < d2).mean())


def _overlap(X: np.ndarray, T: np.ndarray, d2: float, need: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """Per hypothesis: (count of points of X (H, P, 3) whose nearest point of T (Q, 3) is closer
    than sqrt(d2), sum of those squared distances). The nearest squared distance is exact
    (a compiled exhaustive search, `autosynth.nn.compiled.search.nearest_sq_dist_bounded`; 7-8x the
    expanded-form ``einsum`` + ``argmin`` it replaced, which could pick a slightly farther
    point in a near tie). A hypothesis that cannot reach ``need`` points is abandoned part
    way and gets count -1 and sum 0 (it could not win: the search keeps the most points,
    ties to the lower RMSE); every other row is what the full search gives, bitwise."""
    from ..nn.compiled.search import nearest_sq_dist_bounded

    r = np.empty(X.shape[:2], dtype=np.float64)
    alive = np.empty(X.shape[0], dtype=np.bool_)
    nearest_sq_dist_bounded(np.ascontiguousarray(X, dtype=np.float64), np.ascontiguousarray(T, dtype=np.float64),
                            float(d2), int(need), r, alive)
    cnt = np.full(X.shape[0], -1, dtype=np.int64)
    sse = np.zeros(X.shape[0], dtype=np.float64)
    if alive.any():
        ra = r[alive]
        inl = ra < d2
        cnt[alive] = inl.sum(axis=1)
        sse[alive] = np.where(inl, ra, 0.0).sum(axis=1)
    return cnt, sse


def _rigid_possible(pa: np.ndarray, pb: np.ndarray, distance: float) -> np.ndarray:
    """Mask of the samples (source points ``pa``, target points ``pb``, (n, 3, 3) each) that
    the fit's own check could accept.

    If a rigid motion puts every point of a sample within ``distance`` of its partner
    (``|R a_i + t - b_i| < distance``), each edge keeps its length up to twice that:
    ``| |a_i - a_j| - |b_i - b_j| | <= |R (a_i - a_j) - (b_i - b_j)| < 2 distance``. A sample
    that breaks this for some edge fails the check whatever Kabsch returns, so it is
    dropped before the fit (Open3D's edge-length checker does the same test). The bound is
    widened by a relative 1e-9 so that rounding never drops a sample the check would keep:
    the hypotheses that survive, their order and the result are those of the full search.
    """
    keep = np.ones(len(pa), dtype=bool)
    bound = 2.0 * distance * (1.0 + 1e-9)
    for i, j in ((0, 1), (0, 2), (1, 2)):
        la = np.sqrt(((pa[:, i] - pa[:, j]) ** 2).sum(-1))
        lb = np.sqrt(((pb[:, i] - pb[:, j]) ** 2).sum(-1))
        keep &= np.abs(la - lb) < bound
    return keep


def ransac_rigid(src: np.ndarray, tgt: np.ndarray, distance: float, iterations: int, rng: np.random.Generator,
                 confidence: float = 0.999, keep: np.ndarray | None = None) -> RansacResult:
    """Robust rigid fit to putative correspondences ``src[i] <-> tgt[i]`` (P, 3) each.

    Draws up to ``iterations`` 3-point samples among the correspondences ``keep`` (indices;
    default all) (`draw_triples`, in chunks of `CHUNK` from ``rng``), fits each with Kabsch
    (except those whose edge lengths already rule a fit out, `_rigid_possible`: the same
    result, fewer fits), drops those whose own three points do not lie within ``distance``
    after the fit, and
    keeps the hypothesis under which most points of ``src`` have their nearest point of
    ``tgt`` within ``distance`` (ties: the lower RMSE of those distances, then the earlier
    sample). It stops after the chunk in which the drawn count reaches what ``confidence``
    needs at the best hypothesis's fraction of correspondences within ``distance``. Fewer than 3 usable correspondences give
    the identity with 0 inliers.
    """
    a, b = _check(src, tgt, distance, iterations, confidence)
    idx_all = np.arange(len(a)) if keep is None else np.asarray(keep, dtype=np.int64)
    if len(idx_all) < 3:
        return RansacResult(np.eye(4), 0, 0)
    d2 = float(distance) ** 2
    best = (-1, math.inf, None)  # (inliers, rmse, pose)
    need = math.inf
    drawn = 0
    while drawn < int(iterations):
        n = min(CHUNK, int(iterations) - drawn)
        idx = idx_all[draw_triples(rng, len(idx_all), n)]
        drawn += n
        pa, pb = a[idx], b[idx]  # (n, 3, 3)
        keep = _rigid_possible(pa, pb, float(distance))  # only samples a fit could pass: the same result
        pa, pb = pa[keep], pb[keep]
        valid = []
        if len(pa):
            T = kabsch(pa, pb)  # (m, 4, 4)
            R, t = T[:, :3, :3], T[:, :3, 3]
            res_s = ((np.einsum("hij,hkj->hki", R, pa) + t[:, None] - pb) ** 2).sum(-1)
            valid = np.flatnonzero((res_s < d2).all(axis=1))
        if len(valid):
            X = np.einsum("hij,pj->hpi", R[valid], a) + t[valid][:, None]
            cnt, sse = _overlap(X, b, d2, best[0])  # rows that cannot reach the best count are cut short
            rmse = np.sqrt(sse / np.maximum(cnt, 1))
            top = int(cnt.max())
            if top > best[0] or (top == best[0] and rmse[cnt == top].min() < best[1]):
                cand = np.flatnonzero(cnt == top)
                h = cand[np.argmin(rmse[cand])]  # argmin: the earliest of equal RMSE
                best = (top, float(rmse[h]), T[valid[h]])
                need = _needed(_corres_ratio(a, b, idx_all, best[2], d2), confidence)
        if drawn >= need:
            break
    if best[2] is None:
        return RansacResult(np.eye(4), 0, drawn)
    return RansacResult(best[2], best[0], drawn)


def ransac_rigid_naive(src: np.ndarray, tgt: np.ndarray, distance: float, iterations: int, rng: np.random.Generator,
                       confidence: float = 0.999, keep: np.ndarray | None = None) -> RansacResult:
    """`ransac_rigid` as a plain loop, one hypothesis at a time, nearest neighbours from a
    kd-tree (the reference form)."""
    from scipy.spatial import cKDTree

    a, b = _check(src, tgt, distance, iterations, confidence)
    idx_all = np.arange(len(a)) if keep is None else np.asarray(keep, dtype=np.int64)
    if len(idx_all) < 3:
        return RansacResult(np.eye(4), 0, 0)
    tree = cKDTree(b)
    best_n, best_rmse, best_T = -1, math.inf, None
    need = math.inf
    drawn = 0
    while drawn < int(iterations):
        n = min(CHUNK, int(iterations) - drawn)
        idx = idx_all[draw_triples(rng, len(idx_all), n)]
        for h in range(n):
            i = idx[h]
            T = kabsch(a[i], b[i])
            if not all(np.sum((T[:3, :3] @ a[j] + T[:3, 3] - b[j]) ** 2) < distance**2 for j in i):
                continue
            dist, _ = tree.query(a @ T[:3, :3].T + T[:3, 3])
            inl = [float(x) ** 2 for x in dist if x**2 < distance**2]
            rmse = math.sqrt(sum(inl) / max(len(inl), 1))
            if len(inl) > best_n or (len(inl) == best_n and rmse < best_rmse):
                best_n, best_rmse, best_T = len(inl), rmse, T
                ok = [j for j in idx_all if np.sum((T[:3, :3] @ a[j] + T[:3, 3] - b[j]) ** 2) < distance**2]
                need = _needed(len(ok) / len(idx_all), confidence)
        drawn += n
        if drawn >= need:
            break
    if best_T is None:
        return RansacResult(np.eye(4), 0, drawn)
    return RansacResult(best_T, best_n, drawn)
