"""Area-uniform surface sampling of triangle soups, and unit-sphere normalisation.

`sample_triangles` is the kernel used by the synthetic-shape point path; its naive
twin `sample_triangles_naive` (one point at a time, linear scan) is kept for tests.
"""

from __future__ import annotations

import numpy as np


def triangle_areas(tris: np.ndarray) -> np.ndarray:
    """Areas of triangles ``tris`` (f, 3, 3) -> (f,)."""
    return 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)


def choose_weighted(cum: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` indices drawn with probabilities proportional to increments of ``cum``.

    ``cum`` is the (k,) cumulative sum of non-negative weights (``cum[-1] > 0``).
    """
    return np.minimum(np.searchsorted(cum, rng.random(n) * cum[-1], side="right"), len(cum) - 1)


def barycentric_points(tris: np.ndarray, idx: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniform point inside each triangle ``tris[idx]`` (by the square-root-free fold)."""
    r = rng.random((len(idx), 2))
    flip = r.sum(axis=1) > 1.0
    r[flip] = 1.0 - r[flip]
    t = tris[idx]
    return t[:, 0] + r[:, :1] * (t[:, 1] - t[:, 0]) + r[:, 1:] * (t[:, 2] - t[:, 0])


def sample_triangles(tris: np.ndarray, n: int, rng: np.random.Generator,
                     areas: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform by area on triangles ``tris`` (f, 3, 3).

    Returns ``(points (n, 3) float64, face index (n,) int64)``.
    """
    a = triangle_areas(tris) if areas is None else areas
    cum = np.cumsum(a)
    if not cum[-1] > 0:
        raise ValueError("cannot sample a surface of zero area")
    idx = choose_weighted(cum, n, rng)
    return barycentric_points(tris, idx, rng), idx


def sample_triangles_naive(tris: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Reference for `sample_triangles`: one point at a time, linear scan of the CDF."""
    a = [0.5 * float(np.linalg.norm(np.cross(t[1] - t[0], t[2] - t[0]))) for t in tris]
    total = sum(a)
    pts, ids = [], []
    for _ in range(n):
        u = rng.random() * total
        acc, k = 0.0, len(a) - 1
        for i, ai in enumerate(a):
            acc += ai
            if u < acc:
                k = i
                break
        r1, r2 = rng.random(), rng.random()
        if r1 + r2 > 1.0:
            r1, r2 = 1.0 - r1, 1.0 - r2
        t = tris[k]
        pts.append(t[0] + r1 * (t[1] - t[0]) + r2 * (t[2] - t[0]))
        ids.append(k)
    return np.array(pts).reshape(-1, 3), np.array(ids, dtype=np.int64)


def normalise_unit_sphere(x: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and scale that map ``x`` (n, 3) into the unit sphere.

    The centre is the bounding-box centre and the scale the largest distance of a point
    from it, so ``(x - centre) / scale`` has max norm exactly 1. Raises ``ValueError`` for
    empty or degenerate (single-point) input.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise ValueError(f"expected (n, 3) points with n > 0, got shape {x.shape}")
    c = (x.min(axis=0) + x.max(axis=0)) / 2.0
    s = float(np.sqrt(((x - c) ** 2).sum(axis=1).max()))
    if not s > 0 or not np.isfinite(s):
        raise ValueError("points are degenerate (all equal) or not finite")
    return c, s
