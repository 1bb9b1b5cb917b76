"""Classical registration baselines through Open3D: ICP, FGR (FPFH), RANSAC (FPFH).

Normals and FPFH come from the FPFH service `autosynth.geometry.fpfh` (Open3D's
implementation, as Open3D's own pipelines compute them).

Every length parameter is a *fraction of the object's diameter* ``d``, measured on the
source (model) cloud for each call (largest distance between convex-hull vertices), so
one setting works for a 5 cm duck and a 40 cm watering can:

=================  =====================================================  =========
parameter          meaning                                                default
=================  =====================================================  =========
``voxel``          voxel size for downsampling, x d                        0.03
``normal_radius``  normal-estimation radius, x voxel                      2.0
``feature_radius`` FPFH radius, x voxel                                    5.0
``max_nn_normal``  neighbours for normals                                  30
``max_nn_feature`` neighbours for FPFH                                     100
``distance``       inlier / correspondence distance, x voxel               1.5
``icp_distance``   ICP max correspondence distance, x d                    0.1
``icp_iterations`` ICP iterations                                          50
``refine``         ICP refinement after FGR / RANSAC (point-to-point)      True
``refine_distance`` refinement correspondence distance, x voxel            1.0
``refine_method``  ``point_to_plane`` (target normals estimated) or        point_to_plane
                   ``point_to_point``
``ransac_iterations`` RANSAC max iterations                                100000
``ransac_confidence`` RANSAC confidence                                    0.999
``ransac_n``       points per RANSAC hypothesis                            3
``mutual``         mutual filter on feature matches (RANSAC)               False
``fgr_iterations`` FGR iterations                                          64
``seed``           seed of Open3D's sampler (RANSAC, FGR tuple test)        0
=================  =====================================================  =========

Convention (`autosynth.registration.base`): ``register(source, target)`` returns
``T_target_from_source``. ICP starts from the centroid-aligned identity (rotation I,
translation = centroid(target) - centroid(source)).
Config: ``eval.icp``, ``eval.fgr``, ``eval.ransac`` sections of the presets (``--set
eval.fgr.voxel=0.04``) are passed as keyword arguments.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ...errors import InputError
from ...geometry.fpfh import estimate_normals, fpfh, orient_normals
from ..base import RegistrationResult, Timer, check_cloud, dataclass_from_kwargs, register_method
from .clouds import BASELINE_FPFH, o3d_feature, to_pcd
from .icp import icp
from .measure import diameter
from .parts import Refinement, check_count


@dataclasses.dataclass
class ClassicalParams:
    """See the module docstring for each parameter (lengths relative to the diameter)."""

    voxel: float = 0.03
    normal_radius: float = 2.0
    feature_radius: float = 5.0
    max_nn_normal: int = 30
    max_nn_feature: int = 100
    distance: float = 1.5
    icp_distance: float = 0.1
    icp_iterations: int = 50
    refine: bool = True
    refine_distance: float = 1.0
    refine_method: str = "point_to_plane"
    ransac_iterations: int = 100000
    ransac_confidence: float = 0.999
    ransac_n: int = 3
    mutual: bool = False
    fgr_iterations: int = 64
    seed: int = 0
    #: the refinement part built from ``refine``, ``refine_distance``, ``icp_iterations``
    #: and ``refine_method`` (not a parameter itself)
    refinement: Refinement | None = dataclasses.field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def from_kwargs(cls, method: str, **kw: Any) -> ClassicalParams:
        """The checked parameters of ``method`` from its keyword arguments (`InputError`
        naming a bad or unknown key)."""
        p = dataclass_from_kwargs(cls, kw, f"{method} parameter", exclude=("refinement",))
        for f in ("voxel", "normal_radius", "feature_radius", "distance", "icp_distance"):
            v = getattr(p, f)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise InputError(f"{method}.{f} must be a positive number, got {v!r}")
        for f in ("max_nn_normal", "max_nn_feature", "ransac_iterations", "ransac_n", "fgr_iterations"):
            check_count(f"{method}.{f}", getattr(p, f))
        p.refinement = Refinement.parse(method, p.refine, p.refine_distance, p.icp_iterations, p.refine_method,
                                        ratio_key="refine_distance")
        return p


def _features(pc, voxel: float, p: ClassicalParams):
    """The voxel-downsampled cloud (an Open3D ``PointCloud`` with its unoriented normals) and
    its FPFH as an Open3D ``Feature`` (normals and histograms by the FPFH service,
    Open3D's implementation)."""
    from ..._o3d import o3d  # lazy: Open3D is heavy

    down = pc.voxel_down_sample(voxel)
    pts = np.asarray(down.points)
    nrm = estimate_normals(pts, p.normal_radius * voxel, p.max_nn_normal)
    down.normals = o3d.utility.Vector3dVector(nrm)
    return down, o3d_feature(fpfh(pts, nrm, p.feature_radius * voxel, p.max_nn_feature, impl=BASELINE_FPFH))


class _Classical:
    """Shared body of the three baselines."""

    name = "classical"

    def __init__(self, arg: str | None = None, **kw: Any):
        if arg is not None:
            raise InputError(f"{self.name} takes no argument (got {self.name}:{arg}); set parameters with kwargs")
        self.params = ClassicalParams.from_kwargs(self.name, **kw)

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult:
        source = check_cloud(source, "source")
        target = check_cloud(target, "target")
        timer = Timer()
        d = diameter(source)
        if d <= 0:
            raise InputError("source cloud has zero extent")
        src, tgt = to_pcd(source), to_pcd(target)
        pose, score, info, failed = self._solve(src, tgt, d, timer)
        return RegistrationResult.timed(timer, pose=pose, score=score, failed=failed, info=info)

    def _refine(self, src, tgt, pose, voxel, timer):
        p, ref = self.params, self.params.refinement
        if not ref.enabled:
            return pose, None
        from ..._o3d import o3d  # lazy: Open3D is heavy

        with timer("refine"):
            if ref.point_to_plane and not tgt.has_normals():
                pts = np.asarray(tgt.points)
                nrm = orient_normals(pts, estimate_normals(pts, p.normal_radius * voxel, p.max_nn_normal), "camera")
                tgt.normals = o3d.utility.Vector3dVector(nrm)
            r = ref.run(src, tgt, pose, ref.ratio * voxel)
        return r.pose, r

    def _solve(self, src, tgt, d, timer):  # pragma: no cover - abstract
        raise NotImplementedError


@register_method("icp")
class ICP(_Classical):
    """Point-to-point ICP from the centroid-aligned identity (``icp_distance`` x d)."""

    name = "icp"

    def _solve(self, src, tgt, d, timer):
        p = self.params
        init = np.eye(4)
        init[:3, 3] = np.asarray(tgt.get_center()) - np.asarray(src.get_center())
        with timer("icp"):
            r = icp(src, tgt, init, p.icp_distance * d, p.icp_iterations)
        failed = r.correspondences < 3
        return r.pose, r.fitness, {
            "fitness": float(r.fitness), "inlier_rmse": float(r.inlier_rmse), "diameter": d}, failed


class _FeatureMatching(_Classical):
    """FPFH features on voxel-downsampled clouds, a global match, then ICP refinement."""

    def _min_points(self) -> int:
        return 3

    def _match(self, sd, td, sf, tf, voxel):  # pragma: no cover - abstract
        raise NotImplementedError

    def _solve(self, src, tgt, d, timer):
        p = self.params
        voxel = p.voxel * d
        with timer("features"):
            sd, sf = _features(src, voxel, p)
            td, tf = _features(tgt, voxel, p)
        if len(sd.points) < self._min_points() or len(td.points) < self._min_points():
            return np.eye(4), 0.0, {"reason": "too few points after downsampling"}, True
        with timer("match"):
            r = self._match(sd, td, sf, tf, voxel)
        pose, rr = self._refine(src, tgt, np.asarray(r.transformation), voxel, timer)
        fit = float((rr or r).fitness)
        return pose, fit, {"fitness": fit, "coarse_fitness": float(r.fitness), "diameter": d, "voxel": voxel}, fit == 0.0


@register_method("fgr")
class FGR(_FeatureMatching):
    """Fast Global Registration on FPFH matches, then ICP refinement."""

    name = "fgr"

    def _match(self, sd, td, sf, tf, voxel):
        from ..._o3d import o3d  # lazy: Open3D is heavy

        p, reg = self.params, o3d.pipelines.registration
        # FGR's tuple test samples from Open3D's global generator: seed it, or the result
        # depends on whatever drew from it before (seen: AR 0.185 vs 0.246 on the same scenes)
        o3d.utility.random.seed(int(p.seed))
        return reg.registration_fgr_based_on_feature_matching(
            sd, td, sf, tf, reg.FastGlobalRegistrationOption(
                maximum_correspondence_distance=p.distance * voxel, iteration_number=int(p.fgr_iterations)))


@register_method("ransac")
class RANSAC(_FeatureMatching):
    """RANSAC on FPFH matches (edge-length and distance checkers), then ICP refinement."""

    name = "ransac"

    def _min_points(self) -> int:
        return int(self.params.ransac_n)

    def _match(self, sd, td, sf, tf, voxel):
        from ..._o3d import o3d  # lazy: Open3D is heavy

        p, reg = self.params, o3d.pipelines.registration
        dist = p.distance * voxel
        o3d.utility.random.seed(int(p.seed))
        return reg.registration_ransac_based_on_feature_matching(
            sd, td, sf, tf, bool(p.mutual), dist, reg.TransformationEstimationPointToPoint(False),
            int(p.ransac_n),
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
            reg.RANSACConvergenceCriteria(int(p.ransac_iterations), float(p.ransac_confidence)))
