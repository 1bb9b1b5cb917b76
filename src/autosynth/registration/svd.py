"""Weighted rigid alignment (Kabsch / Procrustes) by SVD, batched, differentiable.

Convention: given corresponding points ``src[b, i]`` and ``tgt[b, i]`` and weights
``w[b, i] >= 0``, find the rotation ``R`` (det +1) and translation ``t`` minimising
``sum_i w_i |R src_i + t - tgt_i|^2``; so ``tgt ~= src @ R.T + t``. Reflections are
never returned: when the best orthogonal matrix has det -1, the sign of the singular
vector of the smallest singular value is flipped (Umeyama 1991).

Legal but degenerate input (fewer than three points with weight, all weight zero,
collinear points) gives a non-unique rotation: a `DegenerateAlignmentWarning` is
issued and the result is still a valid rigid transform.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from ..array_checks import check_shape


class DegenerateAlignmentWarning(UserWarning):
    """The correspondences do not determine a unique rotation."""


class Alignment(NamedTuple):
    """R: (B, 3, 3) rotations; t: (B, 3) translations (same dtype/device as the input)."""

    R: object
    t: object


def _check(src, tgt, weights) -> None:
    dims = check_shape(src, "B N 3", "src")
    check_shape(tgt, "B N 3", "tgt", dims)
    if weights is not None:
        check_shape(weights, "B N", "weights", dims)


def weighted_procrustes(src, tgt, weights=None, eps: float = 1e-9, warn: bool = True) -> Alignment:
    """Batched weighted Kabsch in torch; gradients flow to ``src``, ``tgt`` and ``weights``.

    Args:
        src: (B, N, 3) source points.
        tgt: (B, N, 3) corresponding target points.
        weights: (B, N) non-negative weights, or None for uniform. They need not sum to 1.
        eps: added to the weight sum.
        warn: issue `DegenerateAlignmentWarning` for degenerate batches.

    Returns:
        `Alignment(R (B,3,3), t (B,3))` with ``tgt ~= src @ R.transpose(1,2) + t``.
    """
    import torch

    _check(src, tgt, weights)
    B, N, _ = src.shape
    if weights is None:
        weights = torch.ones(B, N, dtype=src.dtype, device=src.device)
    w = weights.to(src.dtype)
    wsum = w.sum(dim=1, keepdim=True)
    wn = w / (wsum + eps)  # (B, N)
    mu_s = (wn.unsqueeze(-1) * src).sum(dim=1)  # (B, 3)
    mu_t = (wn.unsqueeze(-1) * tgt).sum(dim=1)
    xs = src - mu_s.unsqueeze(1)
    xt = tgt - mu_t.unsqueeze(1)
    H = (xs * wn.unsqueeze(-1)).transpose(1, 2) @ xt  # (B, 3, 3) = sum w s t^T
    # SVD in float64 for stability; the matrix is only 3x3.
    U, S, Vh = torch.linalg.svd(H.double())
    V = Vh.transpose(1, 2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(1, 2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=1))
    R = (V @ D @ U.transpose(1, 2)).to(src.dtype)
    t = mu_t - (R @ mu_s.unsqueeze(-1)).squeeze(-1)
    if warn:
        with torch.no_grad():
            nz = (w > 0).sum(dim=1)
            s = S.detach()
            rel = s[:, 1] / s[:, 0].clamp_min(1e-300)
            bad = (nz < 3) | (wsum.squeeze(1) <= 0) | (s[:, 0] <= 1e-12) | (rel < 1e-6)
            if bool(bad.any()):
                idx = torch.nonzero(bad).flatten().tolist()
                warnings.warn(
                    f"weighted_procrustes: correspondences of batch item(s) {idx[:8]} do not "
                    "determine a unique rotation (fewer than 3 weighted points, zero weights "
                    "or collinear points); the returned rotation is one of many solutions",
                    DegenerateAlignmentWarning,
                    stacklevel=2,
                )
    return Alignment(R, t)


def weighted_procrustes_naive(src: np.ndarray, tgt: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reference implementation: a plain loop over the batch in NumPy float64.

    Same contract as `weighted_procrustes`; returns (R (B,3,3), t (B,3)).
    """
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    _check(src, tgt, weights)
    B, N, _ = src.shape
    w_all = np.ones((B, N)) if weights is None else np.asarray(weights, dtype=np.float64)
    Rs, ts = np.zeros((B, 3, 3)), np.zeros((B, 3))
    for b in range(B):
        w = w_all[b] / max(w_all[b].sum(), 1e-300)
        ms = (w[:, None] * src[b]).sum(0)
        mt = (w[:, None] * tgt[b]).sum(0)
        H = np.zeros((3, 3))
        for i in range(N):
            H += w[i] * np.outer(src[b, i] - ms, tgt[b, i] - mt)
        U, _, Vt = np.linalg.svd(H)
        R = Vt.T @ U.T
        if np.linalg.det(R) < 0:
            Vt[2] *= -1
            R = Vt.T @ U.T
        Rs[b], ts[b] = R, mt - R @ ms
    return Rs, ts


def rigid_from_correspondences(src: np.ndarray, tgt: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """4x4 float64 ``T_target_from_source`` from (N, 3) correspondences (NumPy in, NumPy out)."""
    import torch

    dims = check_shape(src, "N 3", "src")
    check_shape(tgt, "N 3", "tgt", dims)
    if weights is not None:
        check_shape(weights, "N", "weights", dims)
    s = torch.as_tensor(np.asarray(src, dtype=np.float64))[None]
    t = torch.as_tensor(np.asarray(tgt, dtype=np.float64))[None]
    w = None if weights is None else torch.as_tensor(np.asarray(weights, dtype=np.float64))[None]
    R, tr = weighted_procrustes(s, t, w)
    T = np.eye(4)
    T[:3, :3] = R[0].numpy()
    T[:3, 3] = tr[0].numpy()
    return T
