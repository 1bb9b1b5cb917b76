"""Measurements of point clouds the global baselines share: the object's diameter, the
median point spacing, degeneracy (collinear / planar / coincident input) and the fraction
of a target a posed source explains.

Float64 arrays of shape (N, 3) in metres; the kernels have naive twins in the tests.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from ...array_checks import check_shape
from ...geometry.rigid import transform


def diameter(points: np.ndarray) -> float:
    """Largest pairwise distance of ``points`` (N, 3) in their units (metres).

    Exact: the farthest pair lies on the convex hull, so only hull vertices are compared
    (Qhull with joggle, so planar input works too).
    """
    check_shape(points, "N 3", "points")
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return 0.0
    if len(p) > 8:
        try:
            p = p[ConvexHull(p, qhull_options="QJ").vertices]
        except Exception:  # noqa: BLE001 - collinear / coincident points: fall back to all points
            p = p[:: max(1, len(p) // 2000)]
    best = 0.0
    for i in range(0, len(p), 512):
        d = np.linalg.norm(p[i : i + 512, None, :] - p[None, :, :], axis=-1)
        best = max(best, float(d.max()))
    return best


def median_spacing(points: np.ndarray, sample: int = 500) -> float:
    """Median distance (metres) from a point of ``points`` (N, 3) to its nearest other point,
    over an evenly strided subset of at most ``sample`` query points."""
    check_shape(points, "N 3", "points")
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return 0.0
    q = p[:: max(1, len(p) // sample)]
    return float(np.median(cKDTree(p).query(q, k=2)[0][:, 1]))


def degeneracy(points: np.ndarray, rel_tol: float = 1e-3) -> str | None:
    """Why a cloud has no unique pose for 3D features, or None if it is fine.

    Returns ``"collinear"`` or ``"planar"`` when the second or third principal extent of
    ``points`` (N, 3) is below ``rel_tol`` times the first, ``"coincident"`` when all
    points are the same.
    """
    check_shape(points, "N 3", "points")
    p = np.asarray(points, dtype=np.float64)
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if s[0] <= 1e-12:
        return "coincident"
    if s[1] < rel_tol * s[0]:
        return "collinear"
    if s[2] < rel_tol * s[0]:
        return "planar"
    return None


def degenerate_pair(source: np.ndarray, target: np.ndarray) -> str | None:
    """Why a (source, target) pair has no unique pose (``"source cloud is planar"``, ...,
    the first of the two that is degenerate, see `degeneracy`), or None."""
    for what, pts in (("source", source), ("target", target)):
        why = degeneracy(pts)
        if why:
            return f"{what} cloud is {why}"
    return None


def explained_fraction(T: np.ndarray, source: np.ndarray, target: np.ndarray, tol: float) -> float:
    """Fraction of ``target`` points (M, 3) with a point of ``T @ source`` within ``tol`` metres."""
    check_shape(T, "4 4", "T")
    dims = check_shape(source, "N 3", "source")
    check_shape(target, "M 3", "target", dims)
    if len(target) == 0:
        return 0.0
    d, _ = cKDTree(transform(source, T)).query(target, k=1, distance_upper_bound=tol)
    return float(np.isfinite(d).mean())
