"""Poses from a soft assignment (B, N+1, M+1) of a matching network (BPNet, the FPFH metric).

* `pose_from_assignment`: each target point takes its most likely row; confident real
  matches go to an unweighted SVD (BPNet's reference head, ``pose: svd``);
* `pose_ransac`: each target point's most likely real source point, the confident (or
  the most likely) correspondences through a robust estimator (``pose: ransac``);
* `ransac_from_correspondences`: that estimator on putative correspondences, 3-point
  RANSAC validated by the overlap of the whole clouds (`autosynth.registration.ransac`).

All work in the Match-Normalised frame of `autosynth.registration.learned.frames`.
"""

from __future__ import annotations

import numpy as np
import torch

from ... import seeding
from ...array_checks import check_shape
from .. import ransac
from ..svd import DegenerateAlignmentWarning, weighted_procrustes


def _check_assignment(log_p, src, tgt) -> None:
    """log_p (B, N+1, M+1) against src (B, N, 3) and tgt (B, M, 3)."""
    dims = check_shape(src, "B N 3", "src")
    check_shape(tgt, "B M 3", "tgt", dims)
    check_shape(log_p, f"B {dims['N'] + 1} {tgt.shape[1] + 1}", "log_p", dims)


def pose_from_assignment(log_p, src, tgt, min_confidence: float, min_matches: int = 3, fallback_fraction: float = 0.1):
    """Rigid pose from a log-assignment (B,N+1,M+1).

    As in the reference: each target point takes its most likely row (the dustbin row
    included); matches to the dustbin or with probability <= ``min_confidence`` are
    dropped, and an unweighted SVD fits the rest. When fewer than ``min_matches``
    survive (an undertrained network sends everything to the dustbin), the
    ``fallback_fraction`` of target points with the most likely *real* source point are
    used instead, so the pose still reflects the network's preferences; ``confidence``
    is then 0.

    Returns R (B,3,3), t (B,3), confidence (B,) = fraction of target points kept.
    """
    _check_assignment(log_p, src, tgt)
    import warnings

    B, N1, M1 = log_p.shape
    N, M = N1 - 1, M1 - 1
    p = log_p[:, :, :M].exp()  # (B, N+1, M)
    val, row = p.max(dim=1)  # best row (incl. dustbin) per target point
    keep = (row < N) & (val > float(min_confidence))
    enough = keep.sum(dim=1) >= int(min_matches)
    real_val, real_row = p[:, :N].max(dim=1)  # best real source point per target point
    k = min(M, max(int(min_matches), int(round(fallback_fraction * M))))
    top = real_val.topk(k, dim=1).indices
    fallback = torch.zeros_like(keep).scatter(1, top, True)
    w = torch.where(enough[:, None], keep, fallback).to(src.dtype)
    rows = torch.where(enough[:, None], row.clamp(max=N - 1), real_row)
    src_m = torch.gather(src, 1, rows[..., None].expand(B, M, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DegenerateAlignmentWarning)
        R, t = weighted_procrustes(src_m, tgt, w)
    return R, t, keep.to(src.dtype).mean(dim=1) * enough.to(src.dtype)


def ransac_from_correspondences(src: np.ndarray, tgt: np.ndarray, weight: np.ndarray, distance: float,
                                iterations: int, seed: int = 0, min_keep: int = 3) -> tuple[np.ndarray, int]:
    """Robust rigid fit to putative correspondences ``src[i] <-> tgt[i]`` (P, 3) each.

    `autosynth.registration.ransac.ransac_rigid`: 3-point samples among the
    correspondences with positive ``weight``, each hypothesis validated by the overlap of
    all of ``src`` (transformed) with all of ``tgt`` within ``distance`` (as Open3D's
    correspondence RANSAC does), at most ``iterations`` hypotheses, confidence 0.999, the
    samples drawn from ``seed`` alone: the same inputs and seed give the same pose with
    any number of threads. Returns the 4x4 pose (``tgt ~= R src + t``) and the overlap
    count (0 when fewer than ``min_keep`` correspondences are usable: identity pose).
    """
    dims = check_shape(src, "P 3", "src")
    check_shape(tgt, "P 3", "tgt", dims)
    check_shape(weight, "P", "weight", dims)
    keep = np.flatnonzero(np.asarray(weight) > 0)
    if len(keep) < max(3, int(min_keep)):
        return np.eye(4), 0
    res = ransac.ransac_rigid(np.asarray(src, dtype=np.float64), np.asarray(tgt, dtype=np.float64),
                              float(distance), int(iterations), seeding.rng(int(seed), "pose-ransac"), keep=keep)
    return res.pose, res.inliers


def pose_ransac(log_p, src, tgt, min_confidence: float, distance: float, iterations: int, fraction: float = 0.5):
    """Rigid pose from a log-assignment (B,N+1,M+1) through a robust estimator.

    Each target point takes its most likely *real* source point; the correspondences
    whose probability exceeds ``min_confidence`` (at least the ``fraction`` most likely
    ones, so an unsure network still proposes some) go to
    `ransac_from_correspondences` with inlier distance ``distance`` (normalised frame).
    Learned correspondences + a robust estimator is how the strongest learned
    registration methods turn matches into poses: one wrong match no longer moves the
    pose. Returns R (B,3,3), t (B,3), confidence (B,) = inlier fraction of the target.
    """
    _check_assignment(log_p, src, tgt)
    B, N1, M1 = log_p.shape
    N, M = N1 - 1, M1 - 1
    p = log_p[:, :N, :M].exp()
    val, row = p.max(dim=1)  # (B, M)
    k = min(M, max(3, int(round(fraction * M))))
    top = val.topk(k, dim=1).indices
    w = (val > float(min_confidence)) | torch.zeros_like(val, dtype=torch.bool).scatter(1, top, True)
    src_m = torch.gather(src, 1, row[..., None].expand(B, M, 3))
    S, T, W = (a.detach().double().cpu().numpy() for a in (src_m, tgt, w))
    Rs, ts, conf = [], [], []
    for b in range(B):
        pose, n_in = ransac_from_correspondences(S[b], T[b], W[b], distance, iterations, seed=b)
        Rs.append(pose[:3, :3])
        ts.append(pose[:3, 3])
        conf.append(n_in / M)
    as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=src.dtype, device=src.device)  # noqa: E731
    return as_t(Rs), as_t(ts), as_t(conf)
