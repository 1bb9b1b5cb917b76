"""Putative correspondences from descriptors: mutual and one-sided nearest neighbours."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ...array_checks import check_shape


def mutual_nearest(feat_a: np.ndarray, feat_b: np.ndarray) -> np.ndarray:
    """Index pairs (K, 2) ``(i, j)`` with ``b_j`` the nearest of ``a_i`` and vice versa.

    Args:
        feat_a: (Na, D), feat_b: (Nb, D) descriptors (Euclidean distance).
    Returns pairs sorted by ``i``.
    """
    dims = check_shape(feat_a, "Na D", "feat_a")
    check_shape(feat_b, "Nb D", "feat_b", dims)
    if len(feat_a) == 0 or len(feat_b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    _, ab = cKDTree(feat_b).query(feat_a, k=1)
    _, ba = cKDTree(feat_a).query(feat_b, k=1)
    i = np.arange(len(feat_a))
    keep = ba[ab] == i
    return np.stack([i[keep], ab[keep]], axis=1).astype(np.int64)


def source_nearest(feat_a: np.ndarray, feat_b: np.ndarray) -> np.ndarray:
    """Index pairs (Na, 2) ``(i, j)``: for every ``a_i`` its nearest ``b_j`` in feature space
    (the putative set of Open3D's RANSAC on feature matches without the mutual filter)."""
    dims = check_shape(feat_a, "Na D", "feat_a")
    check_shape(feat_b, "Nb D", "feat_b", dims)
    if len(feat_a) == 0 or len(feat_b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    _, ab = cKDTree(feat_b).query(feat_a, k=1)
    return np.stack([np.arange(len(feat_a)), ab], axis=1).astype(np.int64)
