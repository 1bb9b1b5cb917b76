"""Point-cloud resampling shared by pair making and the learned `Registrar`: voxel-grid
downsampling, seeded subsampling, and the deterministic resampling of a (source,
target) pair to a network's point counts."""

from __future__ import annotations

import numpy as np

from .. import seeding
from ..array_checks import check_shape


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Open3D voxel-grid downsampling (voxel centroids), returned in sorted (x, y, z) order
    so the result does not depend on hash-map iteration order.

    ``points`` (N, 3); ``voxel`` in the points' units (0 = keep all). Returns (M, 3) float64.
    """
    check_shape(points, "N 3", "points")
    from .._o3d import o3d  # lazy: loads open3d

    pts = np.asarray(points, dtype=np.float64)
    if voxel <= 0 or len(pts) == 0:
        return pts
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    out = np.asarray(pcd.voxel_down_sample(voxel_size=float(voxel)).points)
    order = np.lexsort((out[:, 2], out[:, 1], out[:, 0]))
    return out[order]


def subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of ``points`` (N, ...) chosen at random (with replacement only when too few)."""
    idx = rng.choice(len(points), size=n, replace=len(points) < n)
    return points[idx]


def resample_pair(source: np.ndarray, target: np.ndarray, n_src: int, n_tgt: int, voxel: float, seed: int = 0):
    """Deterministic resampling of arbitrary clouds to the network's sizes.

    Both clouds are voxel-downsampled with a voxel of ``voxel`` times the source radius
    (distance of the farthest source point from the source's bounding-box centre), then
    ``n_src`` / ``n_tgt`` points are drawn with a generator fixed by ``seed`` (with
    replacement only when a cloud has too few points).

    Returns ``(source (n_src, 3) float32, target (n_tgt, 3) float32, radius)``.
    """
    check_shape(source, "N 3", "source")
    check_shape(target, "M 3", "target")
    centre = 0.5 * (source.min(0) + source.max(0))
    radius = float(np.linalg.norm(source - centre, axis=1).max())
    v = voxel * radius
    s_d = voxel_downsample(source, v) if v > 0 else source
    t_d = voxel_downsample(target, v) if v > 0 else target
    s_d = s_d if len(s_d) >= min(n_src, len(source)) else source
    t_d = t_d if len(t_d) >= min(n_tgt, len(target)) else target
    rng = seeding.rng(seed, "resample")
    return subsample(s_d, n_src, rng).astype(np.float32), subsample(t_d, n_tgt, rng).astype(np.float32), radius
