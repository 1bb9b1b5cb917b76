"""Rigid (or any affine) 4x4 transforms applied to points.

Convention: ``T`` is a homogeneous 4x4 matrix acting as ``x' = R x + t`` with
``R = T[:3, :3]`` and ``t = T[:3, 3]``; points are rows (N, 3), in metres where a length
is meant.
"""

from __future__ import annotations

import numpy as np

from ..array_checks import check_shape


def transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform (or a batch (B, 4, 4)) to points (N, 3) -> (N, 3) / (B, N, 3)."""
    check_shape(points, "N 3", "points")
    check_shape(T, "... 4 4", "T")
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(points, np.float64) @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., :3, 3][..., None, :]
