"""RANSAC over putative correspondences, identical for every thread count.

The learned pose heads (BPNet's ``pose: ransac``) turn the network's matches into a pose
with RANSAC. Open3D's ``registration_ransac_based_on_correspondence`` draws its samples
in OpenMP threads, each with its own random stream, so the pose it returns depends on
how many threads ran (38 of 40 LM-O instances agreed between one and two threads, two
did not): an evaluation could not be replayed on another machine. `ransac_rigid` does
the same search (3-point samples, the distance checker on the sample, most inliers wins,
ties to the lower inlier RMSE, the 0.999-confidence stop) with every random draw made
up front from one ``numpy.random.Generator`` and every hypothesis scored in fixed-size
chunks in one process, so the result is a pure function of the inputs and the seed.
`ransac_rigid_naive` is the same search written as a plain loop over hypotheses; the
tests check that the two agree.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..shapes import check_shape
from .baselines.features import kabsch

CHUNK = 512  # hypotheses scored together; fixed, so the early stop falls at the same place everywhere


class RansacResult(NamedTuple):
    """pose (4, 4) with ``tgt ~= R src + t``; inliers = correspondences within ``distance``
    of the final pose; hypotheses = samples drawn before the search stopped."""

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
    check_shape(tgt, "P 3", "tgt", dims)
    if not distance > 0 or not math.isfinite(distance):
        raise ValueError(f"distance must be a positive number, got {distance}")
    if int(iterations) < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    return np.asarray(src, dtype=np.float64), np.asarray(tgt, dtype=np.float64)


def _refit(a: np.ndarray, b: np.ndarray, pose: np.ndarray, distance: float) -> tuple[np.ndarray, int]:
    """Least-squares pose on the inliers of ``pose`` (kept when fewer than 3), and their count."""
    r = np.linalg.norm(a @ pose[:3, :3].T + pose[:3, 3] - b, axis=1)
    inl = r < distance
    if inl.sum() >= 3:
        pose = kabsch(a[inl], b[inl])
        inl = np.linalg.norm(a @ pose[:3, :3].T + pose[:3, 3] - b, axis=1) < distance
    return pose, int(inl.sum())


def ransac_rigid(src: np.ndarray, tgt: np.ndarray, distance: float, iterations: int, rng: np.random.Generator,
                 confidence: float = 0.999) -> RansacResult:
    """Robust rigid fit to correspondences ``src[i] <-> tgt[i]`` (P, 3) each.

    Draws up to ``iterations`` 3-point samples (`draw_triples`, in chunks of `CHUNK` from
    ``rng``), fits each with Kabsch, drops those whose own three points do not lie within
    ``distance`` after the fit, and keeps the hypothesis with the most correspondences
    within ``distance`` (ties: the lower inlier RMSE, then the earlier sample). It stops
    after the chunk in which the drawn count reaches what ``confidence`` needs at the best
    inlier ratio so far, and re-fits the best pose to its inliers. Fewer than 3
    correspondences give the identity with 0 inliers.
    """
    a, b = _check(src, tgt, distance, iterations, confidence)
    P = len(a)
    if P < 3:
        return RansacResult(np.eye(4), 0, 0)
    d2 = float(distance) ** 2
    best = (-1, math.inf, None)  # (inliers, rmse, pose)
    drawn = 0
    while drawn < int(iterations):
        n = min(CHUNK, int(iterations) - drawn)
        idx = draw_triples(rng, P, n)
        drawn += n
        T = kabsch(a[idx], b[idx])  # (n, 4, 4)
        R, t = T[:, :3, :3], T[:, :3, 3]
        res_s = ((np.einsum("hij,hkj->hki", R, a[idx]) + t[:, None] - b[idx]) ** 2).sum(-1)
        valid = (res_s < d2).all(axis=1)
        res = ((np.einsum("hij,pj->hpi", R, a) + t[:, None] - b[None]) ** 2).sum(-1)  # (n, P)
        inl = res < d2
        count = np.where(valid, inl.sum(axis=1), -1)
        sse = np.where(inl, res, 0.0).sum(axis=1)
        rmse = np.sqrt(sse / np.maximum(count, 1))
        top = count.max()
        if top > best[0] or (top == best[0] and top >= 0 and rmse[count == top].min() < best[1]):
            cand = np.flatnonzero(count == top)
            h = cand[np.argmin(rmse[cand])]  # argmin: the earliest of equal RMSE
            best = (int(count[h]), float(rmse[h]), T[h])
        if best[2] is not None and drawn >= _needed(best[0] / P, confidence):
            break
    if best[2] is None:
        return RansacResult(np.eye(4), 0, drawn)
    pose, n_in = _refit(a, b, best[2], float(distance))
    return RansacResult(pose, n_in, drawn)


def ransac_rigid_naive(src: np.ndarray, tgt: np.ndarray, distance: float, iterations: int, rng: np.random.Generator,
                       confidence: float = 0.999) -> RansacResult:
    """`ransac_rigid` as a plain loop, one hypothesis at a time (the reference form)."""
    a, b = _check(src, tgt, distance, iterations, confidence)
    P = len(a)
    if P < 3:
        return RansacResult(np.eye(4), 0, 0)
    best_n, best_rmse, best_T = -1, math.inf, None
    drawn = 0
    while drawn < int(iterations):
        n = min(CHUNK, int(iterations) - drawn)
        idx = draw_triples(rng, P, n)
        for h in range(n):
            i = idx[h]
            T = kabsch(a[i], b[i])
            if not all(np.sum((T[:3, :3] @ a[j] + T[:3, 3] - b[j]) ** 2) < distance**2 for j in i):
                continue
            r2 = [float(np.sum((T[:3, :3] @ a[p] + T[:3, 3] - b[p]) ** 2)) for p in range(P)]
            inl = [x for x in r2 if x < distance**2]
            rmse = math.sqrt(sum(inl) / max(len(inl), 1))
            if len(inl) > best_n or (len(inl) == best_n and rmse < best_rmse):
                best_n, best_rmse, best_T = len(inl), rmse, T
        drawn += n
        if best_T is not None and drawn >= _needed(best_n / P, confidence):
            break
    if best_T is None:
        return RansacResult(np.eye(4), 0, drawn)
    pose, n_in = _refit(a, b, best_T, float(distance))
    return RansacResult(pose, n_in, drawn)
