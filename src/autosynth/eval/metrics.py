"""Pose-error functions: the paper's rotation/translation/ADD and BOP's VSD, MSSD, MSPD.

Definitions follow the BOP benchmark (Hodan et al., ECCV'18 / BOP'19 challenge), written
from the published definitions:

* rotation error ``re = arccos((tr(R_e R_g^T) - 1) / 2)`` in degrees;
* translation error ``te = ||t_e - t_g||`` (metres here);
* ADD = mean distance between model points under the two poses; ADD-S (ADI) = mean
  distance from each ground-truth-posed point to its nearest estimated-posed point;
* MSSD = min over symmetries S of max_x ||T_e x - T_g S x|| (metres);
* MSPD = min over symmetries S of max_x ||proj(T_e x) - proj(T_g S x)|| (pixels);
* VSD = fraction of the union of the visible masks (GT and estimate) where the two
  rendered *distance* images differ by ``>= tau``, with BOP'19 visibility (pixels with no
  measured depth count as visible) and ``tau`` a fraction of the object diameter.

Convention: poses are 4x4 float64 ``T_cam_from_model`` (``x_cam = R x + t``), lengths in
metres, ``K`` a 3x3 OpenCV intrinsic matrix (pixels). Symmetries are 4x4 transforms in the
model frame (metres), the identity included.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.render import depth_to_dist
from ..geometry.rigid import transform
from ..geometry.rotations import rotation_error_deg

#: BOP'19 correctness thresholds.
VSD_TAUS = tuple(np.round(np.arange(0.05, 0.51, 0.05), 3))  # fraction of the diameter
VSD_THRESHOLDS = tuple(np.round(np.arange(0.05, 0.51, 0.05), 3))  # error below this = correct
VSD_DELTA_M = 0.015  # visibility tolerance, 15 mm
MSSD_THRESHOLDS = tuple(np.round(np.arange(0.05, 0.51, 0.05), 3))  # fraction of the diameter
MSPD_THRESHOLDS_PX = tuple(float(k) for k in range(5, 51, 5))  # pixels at 640 px image width

#: the paper's Table-1 thresholds.
ROT_THRESHOLDS_DEG = (5.0, 10.0, 20.0)
TRANS_THRESHOLDS_M = (0.01, 0.02, 0.05)
ADD_THRESHOLD_D = 0.1


def _Rt(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, :3], T[..., :3, 3]


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Euclidean distance between translations (same units as the input), (...,)."""
    return np.linalg.norm(np.asarray(t_est, float) - np.asarray(t_gt, float), axis=-1)


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) of two 4x4 poses."""
    Re, te = _Rt(T_est)
    Rg, tg = _Rt(T_gt)
    return float(rotation_error_deg(Re, Rg)), float(translation_error(te, tg))


def add(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD: mean ||T_est x - T_gt x|| over model points (N, 3), metres."""
    return float(np.linalg.norm(transform(points, T_est) - transform(points, T_gt), axis=1).mean())


def adi(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray, tree: cKDTree | None = None) -> float:
    """ADD-S / ADI: mean distance from each GT-posed point to the closest estimated-posed point.

    Computed in the model frame of the estimate (distances are invariant to the rigid
    map), so a ``tree`` = ``cKDTree(points)`` built once per model can be passed in.
    """
    T_rel = np.linalg.inv(np.asarray(T_est, np.float64)) @ np.asarray(T_gt, np.float64)
    q = transform(points, T_rel)
    d, _ = (tree if tree is not None else cKDTree(points)).query(q, k=1)
    return float(d.mean())


_CHUNK = 2_000_000  # points x symmetries handled at once (bounds memory for continuous symmetries)


def _sym_chunks(syms: np.ndarray, n: int):
    step = max(1, _CHUNK // max(1, n))
    for i in range(0, len(syms), step):
        yield syms[i:i + step]


def mssd(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray, syms: np.ndarray) -> float:
    """Maximum Symmetry-aware Surface Distance, metres (points (N, 3) m, syms (S, 4, 4))."""
    pe = transform(points, T_est)  # (N, 3)
    best = np.inf
    for chunk in _sym_chunks(np.asarray(syms), len(pe)):
        pg = transform(points, np.asarray(T_gt) @ chunk)  # (s, N, 3)
        best = min(best, float(np.linalg.norm(pg - pe[None], axis=2).max(axis=1).min()))
    return best


def project_points(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points (..., N, 3) -> pixels (..., N, 2)."""
    uvw = np.asarray(points_cam, np.float64) @ np.asarray(K, np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def mspd(T_est: np.ndarray, T_gt: np.ndarray, K: np.ndarray, points: np.ndarray, syms: np.ndarray) -> float:
    """Maximum Symmetry-aware Projection Distance, pixels."""
    pe = project_points(transform(points, T_est), K)
    best = np.inf
    for chunk in _sym_chunks(np.asarray(syms), len(pe)):
        pg = project_points(transform(points, np.asarray(T_gt) @ chunk), K)
        best = min(best, float(np.linalg.norm(pg - pe[None], axis=2).max(axis=1).min()))
    return best


def vsd(
    depth_test: np.ndarray,
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    K: np.ndarray,
    diameter: float,
    delta: float = VSD_DELTA_M,
    taus: Sequence[float] = VSD_TAUS,
    offset: tuple[int, int] = (0, 0),
) -> np.ndarray:
    """Visible Surface Discrepancy (BOP'19 visibility, step cost), one error per tau.

    Args:
        depth_test: (H, W) measured z-depth, metres, 0 where missing.
        depth_est, depth_gt: (H, W) z-depth of the model alone rendered at the estimated
            and ground-truth poses, metres, 0 where the model is not hit.
        K: 3x3 intrinsics. ``offset``: pixel (u0, v0) of element [0, 0] when the three
            images are the same crop of the full image (VSD is exact on any crop that
            contains both renderings, since pixels off both renderings do not count).
        diameter: object diameter, metres; ``taus`` are fractions of it, ``delta`` metres.

    Returns:
        (len(taus),) float64 errors in [0, 1]; 1 when both visible masks are empty.
    """
    dist_test = depth_to_dist(depth_test, K, offset)
    dist_est = depth_to_dist(depth_est, K, offset)
    dist_gt = depth_to_dist(depth_gt, K, offset)
    visib_gt = ((dist_gt - dist_test <= delta) | (dist_test == 0)) & (dist_gt > 0)
    visib_est = ((dist_est - dist_test <= delta) | (dist_test == 0)) & (dist_est > 0)
    visib_est |= visib_gt & (dist_est > 0)
    inter = visib_gt & visib_est
    union_count = int((visib_gt | visib_est).sum())
    taus = np.asarray(taus, dtype=np.float64)
    if union_count == 0:
        return np.ones(len(taus))
    comp = union_count - int(inter.sum())
    d = np.abs(dist_gt[inter] - dist_est[inter]) / diameter
    costs = (d[None, :] >= taus[:, None]).sum(axis=1)
    return (costs + comp) / float(union_count)


def overlapping_sphere_projections(radius: float, p1: np.ndarray, p2: np.ndarray) -> bool:
    """BOP's quick test: do the image projections of two spheres (radius, centres) overlap?"""
    if p1[2] <= 0 or p2[2] <= 0:
        return False
    dist = np.linalg.norm(p1[:2] / p1[2] - p2[:2] / p2[2])
    return bool(dist < radius * (1.0 / p1[2] + 1.0 / p2[2]))
