"""Cloud preparation for the classical baselines: voxel down-sampling (Open3D), normals
(oriented) and FPFH from the FPFH service `autosynth.geometry.fpfh`, minimum-distance
thinning, and the Open3D ``PointCloud`` / ``Feature`` of an array.

The baselines' FPFH is Open3D's ``compute_fpfh_feature`` (``impl="open3d"`` of the
service), as Open3D's own RANSAC / FGR pipelines compute it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from ...array_checks import check_shape
from ...errors import InputError
from ...geometry.fpfh import ORIENTATIONS, estimate_normals, fpfh, orient_normals

#: the FPFH implementation of the baselines (`autosynth.geometry.fpfh.fpfh`): Open3D's own
BASELINE_FPFH = "open3d"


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
    from ..._o3d import o3d  # lazy: Open3D is heavy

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
    if orient not in ORIENTATIONS:
        raise InputError(f"normal orientation must be outward, camera or none, got {orient!r}")
    pcd = to_pcd(points)
    if voxel > 0:
        pcd = pcd.voxel_down_sample(voxel)
    pts = np.asarray(pcd.points)
    nrm = orient_normals(pts, estimate_normals(pts, normal_radius, max_nn), orient, viewpoint=viewpoint)
    if min_distance > 0:
        keep = thin(pts, min_distance)
        pts, nrm = pts[keep], nrm[keep]
    feat = None if fpfh_radius is None else fpfh(pts, nrm, fpfh_radius, 100, impl=BASELINE_FPFH)
    return Prepared(pts.copy(), nrm, feat, to_pcd(pts, nrm))


def o3d_feature(f: np.ndarray):
    """The Open3D registration ``Feature`` holding descriptors ``f`` (N, D) (for Open3D's
    RANSAC / FGR on feature matches)."""
    from ..._o3d import o3d  # lazy: Open3D is heavy

    check_shape(f, "N D", "features")
    feat = o3d.pipelines.registration.Feature()
    feat.data = np.asarray(f, dtype=np.float64).T
    return feat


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


def target_orientation(mode: str, points: np.ndarray, diameter: float) -> str:
    """Normal orientation (`prepare`'s ``orient``) of a target cloud ``points`` (N, 3): ``mode``
    itself unless it is ``"auto"``, which is ``"camera"`` when every point has z > 0 and the
    centroid is farther from the origin than ``diameter`` (a depth view in the camera frame),
    else ``"outward"`` (a whole object)."""
    if mode != "auto":
        return mode
    check_shape(points, "N 3", "points")
    c = points.mean(axis=0)
    return "camera" if (points[:, 2] > 0).all() and np.linalg.norm(c) > diameter else "outward"
