"""Helpers shared by the global registration baselines (TEASER++, Super4PCS, PPF).

Everything works on float64 arrays of shape (N, 3) in metres. Open3D (through
`autosynth._o3d`) does what it does well: voxel down-sampling, normals, FPFH, ICP.
The small kernels written here (Kabsch/weighted Procrustes, mutual nearest neighbours,
diameter) have naive twins in the tests.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from ...errors import InputError
from ...shapes import check_shape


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


def transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    check_shape(points, "N 3", "points")
    check_shape(T, "4 4", "T")
    return points @ T[:3, :3].T + T[:3, 3]


@dataclasses.dataclass
class Prepared:
    """A down-sampled cloud with normals (and FPFH when asked).

    Attributes:
        points: (M, 3) float64 metres.
        normals: (M, 3) float64 unit normals.
        fpfh: (M, 33) float64 or None.
        pcd: the Open3D ``PointCloud`` (points + normals), for ICP.
    """

    points: np.ndarray
    normals: np.ndarray
    fpfh: np.ndarray | None
    pcd: object


def to_pcd(points: np.ndarray, normals: np.ndarray | None = None):
    """An Open3D ``PointCloud`` of ``points`` (N, 3) (and ``normals`` (N, 3)), float64."""
    from ..._o3d import o3d

    dims = check_shape(points, "N 3", "points")
    if normals is not None:
        check_shape(normals, "N 3", "normals", dims)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pcd


def prepare(
    points: np.ndarray,
    voxel: float,
    normal_radius: float,
    fpfh_radius: float | None = None,
    orient: str = "outward",
    viewpoint: np.ndarray | None = None,
    max_nn: int = 30,
    min_distance: float = 0.0,
) -> Prepared:
    """Voxel down-sample (``voxel`` metres, 0 = keep all), estimate normals, optional FPFH.

    ``min_distance`` > 0 then thins the points (after normals are estimated on the voxel
    cloud) so that no two are closer than it (`thin`).

    Normal orientation ``orient``: ``"outward"`` (away from the centroid, for a whole
    model), ``"camera"`` (towards ``viewpoint``, default the origin, for a depth view in
    the camera frame) or ``"none"``.
    """
    check_shape(points, "N 3", "points")
    from ..._o3d import o3d

    pcd = to_pcd(points)
    if voxel > 0:
        pcd = pcd.voxel_down_sample(voxel)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=max_nn))
    pts = np.asarray(pcd.points)
    nrm = np.asarray(pcd.normals).copy()
    if orient == "outward":
        away = pts - pts.mean(axis=0)
        flip = np.einsum("ij,ij->i", nrm, away) < 0
        nrm[flip] *= -1
    elif orient == "camera":
        vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
        flip = np.einsum("ij,ij->i", nrm, vp - pts) < 0
        nrm[flip] *= -1
    elif orient != "none":
        raise InputError(f"normal orientation must be outward, camera or none, got {orient!r}")
    if min_distance > 0:
        keep = thin(pts, min_distance)
        pts, nrm = pts[keep], nrm[keep]
        pcd = to_pcd(pts, nrm)
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    feat = None
    if fpfh_radius is not None:
        f = o3d.pipelines.registration.compute_fpfh_feature(
            pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=fpfh_radius, max_nn=100)
        )
        feat = np.asarray(f.data).T.copy()
    return Prepared(pts.copy(), nrm, feat, pcd)


def thin(points: np.ndarray, radius: float) -> np.ndarray:
    """Indices (sorted) of a subset of ``points`` (N, 3) with pairwise distances >= ``radius``.

    Greedy in index order (a point is kept unless an already kept point is closer than
    ``radius``), so the result is deterministic; every dropped point has a kept one within
    ``radius``.
    """
    check_shape(points, "N 3", "points")
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0 or radius <= 0:
        return np.arange(len(p))
    nbrs = cKDTree(p).query_ball_point(p, r=radius * (1 - 1e-9))
    kept = np.zeros(len(p), dtype=bool)
    blocked = np.zeros(len(p), dtype=bool)
    for i in range(len(p)):
        if not blocked[i]:
            kept[i] = True
            blocked[nbrs[i]] = True
    return np.nonzero(kept)[0]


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


def target_nearest(feat_a: np.ndarray, feat_b: np.ndarray) -> np.ndarray:
    """Index pairs (Nb, 2) ``(i, j)``: for every ``b_j`` its nearest ``a_i`` in feature space."""
    dims = check_shape(feat_a, "Na D", "feat_a")
    check_shape(feat_b, "Nb D", "feat_b", dims)
    if len(feat_a) == 0 or len(feat_b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    _, ba = cKDTree(feat_a).query(feat_b, k=1)
    return np.stack([ba, np.arange(len(feat_b))], axis=1).astype(np.int64)


class IcpResult(NamedTuple):
    """What `icp` returns: ``pose`` (4, 4) float64 ``T_target_from_source``, ``fitness``
    (fraction of source points with a correspondence, [0, 1]), ``inlier_rmse`` (metres)
    and ``correspondences`` (their count)."""

    pose: np.ndarray
    fitness: float
    inlier_rmse: float
    correspondences: int


def icp(
    source,
    target,
    init: np.ndarray,
    max_distance: float,
    iterations: int = 30,
    point_to_plane: bool = False,
) -> IcpResult:
    """Open3D ICP of ``source`` onto ``target`` from the pose ``init`` (4, 4).

    ``source`` and ``target`` are (N, 3) / (M, 3) arrays (metres) or Open3D point clouds;
    point-to-plane needs a ``target`` cloud that carries normals. ``max_distance`` is the
    correspondence distance (metres), ``iterations`` the ICP iteration limit.
    """
    from ..._o3d import o3d

    reg = o3d.pipelines.registration
    src = source if isinstance(source, o3d.geometry.PointCloud) else (check_shape(source, "N 3", "source") and to_pcd(source))
    tgt = target if isinstance(target, o3d.geometry.PointCloud) else (check_shape(target, "M 3", "target") and to_pcd(target))
    est = reg.TransformationEstimationPointToPlane() if point_to_plane else reg.TransformationEstimationPointToPoint()
    res = reg.registration_icp(src, tgt, float(max_distance), np.asarray(init, dtype=np.float64), est,
                               reg.ICPConvergenceCriteria(max_iteration=int(iterations)))
    return IcpResult(np.array(res.transformation, dtype=np.float64), float(res.fitness), float(res.inlier_rmse),
                     len(res.correspondence_set))


def explained_fraction(T: np.ndarray, source: np.ndarray, target: np.ndarray, tol: float) -> float:
    """Fraction of ``target`` points (M, 3) with a point of ``T @ source`` within ``tol`` metres."""
    check_shape(T, "4 4", "T")
    dims = check_shape(source, "N 3", "source")
    check_shape(target, "M 3", "target", dims)
    if len(target) == 0:
        return 0.0
    d, _ = cKDTree(transform(source, T)).query(target, k=1, distance_upper_bound=tol)
    return float(np.isfinite(d).mean())


def as_float(name: str, value, low: float = 0.0, low_open: bool = True, high: float | None = None) -> float:
    """Validate a numeric parameter; raise `InputError` naming it."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"parameter {name} must be a number, got {value!r}") from None
    if not np.isfinite(v) or (v <= low if low_open else v < low) or (high is not None and v > high):
        rng = f"{'(' if low_open else '['}{low}, {high if high is not None else 'inf'}]"
        raise InputError(f"parameter {name} must be in {rng}, got {value!r}")
    return v


def explained_result(timer, T: np.ndarray, explained: float, min_score: float, info: dict):
    """The `RegistrationResult` of a global method whose best pose ``T`` explains the
    fraction ``explained`` of the target: failed (with a ``reason``) below ``min_score``."""
    from ..base import RegistrationResult

    info["explained"] = explained
    failed = explained < min_score
    if failed:
        info["reason"] = f"refined pose explains {explained:.3f} of the target, min_score {min_score}"
    return RegistrationResult.timed(timer, pose=T, score=explained, failed=failed, info=info)
