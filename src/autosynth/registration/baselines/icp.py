"""Open3D ICP (point-to-point or point-to-plane) from a given pose."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ...array_checks import check_shape
from .clouds import to_pcd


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
    from ..._o3d import o3d  # lazy: Open3D is heavy

    reg = o3d.pipelines.registration
    src = source if isinstance(source, o3d.geometry.PointCloud) else (check_shape(source, "N 3", "source") and to_pcd(source))
    tgt = target if isinstance(target, o3d.geometry.PointCloud) else (check_shape(target, "M 3", "target") and to_pcd(target))
    est = reg.TransformationEstimationPointToPlane() if point_to_plane else reg.TransformationEstimationPointToPoint()
    res = reg.registration_icp(src, tgt, float(max_distance), np.asarray(init, dtype=np.float64), est,
                               reg.ICPConvergenceCriteria(max_iteration=int(iterations)))
    return IcpResult(np.array(res.transformation, dtype=np.float64), float(res.fitness), float(res.inlier_rmse),
                     len(res.correspondence_set))
