"""Kabsch / weighted Procrustes: the rigid transform that best maps corresponding points."""

from __future__ import annotations

import numpy as np

from ...array_checks import check_shape


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Rigid transform (4, 4) minimising ``sum_i w_i ||R src_i + t - dst_i||^2``.

    Args:
        src, dst: (N, 3) corresponding points; or batched (B, N, 3) (then returns (B, 4, 4)).
        weights: (N,) or (B, N) non-negative weights, default all ones.
    """
    pattern = "N 3" if np.ndim(src) == 2 else "B N 3"
    dims = check_shape(src, pattern, "src")
    check_shape(dst, pattern, "dst", dims)
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    single = a.ndim == 2
    if single:
        a, b = a[None], b[None]
    w = np.ones(a.shape[:2]) if weights is None else np.asarray(weights, dtype=np.float64).reshape(a.shape[:2])
    ws = np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    ca = (w[..., None] * a).sum(axis=1) / ws
    cb = (w[..., None] * b).sum(axis=1) / ws
    H = np.einsum("bn,bni,bnj->bij", w, a - ca[:, None], b - cb[:, None])
    R = rotation_from_cross_covariance(H)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = cb - np.einsum("bij,bj->bi", R, ca)
    return T[0] if single else T


def rotation_from_cross_covariance(H: np.ndarray) -> np.ndarray:
    """Proper rotation(s) R maximising ``trace(R H)`` for H = sum a_i b_i^T, (B, 3, 3) or (3, 3)."""
    check_shape(H, "... 3 3", "H")
    H = np.asarray(H, dtype=np.float64)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
