"""OpenCV's point pair feature detector as a registration method (``ppf-opencv``).

A reference next to the project's own `autosynth.registration.baselines.ppf`: OpenCV's
``cv2.ppf_match_3d.PPF3DDetector`` (Drost et al. CVPR 2010, contrib module
``surface_matching``) votes and clusters poses, ``cv2.ppf_match_3d.ICP`` (Picky ICP
with a coarse-to-fine pyramid) refines the best clusters. It needs the optional extra
``opencv`` (``pip install 'autosynth[opencv]'``, i.e. ``opencv-contrib-python-headless``);
without it, building the method raises `InputError` naming the extra.

The parameters are those of ``ppf`` with the same meaning, so the two can be compared
with one setting (``eval.ppf-opencv`` in the presets mirrors ``eval.ppf``):

* normals are estimated the same way (Open3D, radius ``normal_ratio`` x step, oriented
  outward on the model and towards the camera / outward on the target);
* OpenCV states its steps relative to the bounding-box diagonal of each cloud, so the
  distance step ``dist_ratio`` x diameter is converted to that scale (OpenCV then
  samples each cloud on a grid of that relative size per axis);
* ``ref_fraction`` becomes OpenCV's scene sample step (every ``1 / ref_fraction``-th
  sampled scene point is a reference point, not a random subset);
* pose clustering: OpenCV's position threshold is ``relativeSamplingStep`` in the
  clouds' *absolute* units and ``setSearchParams`` is not in the Python binding, so both
  clouds are scaled for OpenCV so that this threshold is ``cluster_ratio`` x diameter
  (poses are scaled back); its rotation threshold is 30 *radians* (no rotation test:
  ``cluster_angle_deg`` cannot be passed and is not a parameter here);
* the best ``refine_top`` clusters are refined by OpenCV's ICP and the one explaining most
  target points (within ``icp_ratio`` x diameter) wins, as in ``ppf``; the result is
  ``failed=True`` below ``min_score``.

Differences that stay (OpenCV's design): every sampled scene point pairs with every
other (no diameter limit), votes go to the exact angle bin, and the scene grid is
relative to the scene's own bounding box.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ...errors import InputError
from ...shapes import check_shape
from ..base import RegistrationResult, Timer, check_cloud, params_factory, register_method
from . import features as F

EXTRA_HINT = ("ppf-opencv needs OpenCV's contrib module ppf_match_3d: install the optional extra "
              "with pip install 'autosynth[opencv]' (package opencv-contrib-python-headless)")


def load_cv2():
    """``cv2`` with the ``ppf_match_3d`` module, or `InputError` naming the ``opencv`` extra."""
    try:
        import cv2
    except ImportError as e:
        raise InputError(f"{EXTRA_HINT}; import cv2 failed: {e}") from None
    if not hasattr(cv2, "ppf_match_3d"):
        raise InputError(f"{EXTRA_HINT}; the installed cv2 {getattr(cv2, '__version__', '?')} has no "
                         "ppf_match_3d (plain opencv-python lacks the contrib modules)")
    return cv2


def bbox_diagonal(points: np.ndarray) -> float:
    """Diagonal of the axis-aligned bounding box of ``points`` (N, 3): OpenCV's "diameter"."""
    check_shape(points, "N 3", "points")
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


@dataclasses.dataclass
class PPFOpenCV:
    """OpenCV PPF3DDetector + ICP. Lengths are fractions of the source (model) diameter.

    Parameters (as `autosynth.registration.baselines.ppf.PPF` unless said):
        diameter: model diameter (metres); None = largest pairwise distance of the source.
        dist_ratio: sampling and distance step (x diameter), default 0.05.
        angle_bins: number of angle bins (30: 12 degrees).
        ref_fraction: fraction of the sampled scene used as reference points (0.2).
        normal_ratio: normal estimation radius in steps (2.0).
        target_normals: ``"auto"`` | ``"camera"`` | ``"outward"``.
        cluster_ratio: pose-clustering position threshold (0.1 x diameter).
        refine_top: clusters refined by ICP (3).
        icp: refine with OpenCV's ICP (default True). icp_iterations (100),
            icp_tolerance (0.005), icp_rejection_scale (2.5), icp_levels (4): its parameters.
        icp_ratio: tolerance (x diameter) of the explained fraction that picks the best
            refined cluster and sets ``failed`` (0.03).
        min_score: explained fraction below which the result is ``failed=True`` (0.6).
    """

    diameter: float | None = None
    dist_ratio: float = 0.05
    angle_bins: int = 30
    ref_fraction: float = 0.2
    normal_ratio: float = 2.0
    target_normals: str = "auto"
    cluster_ratio: float = 0.1
    refine_top: int = 3
    icp: bool = True
    icp_iterations: int = 100
    icp_tolerance: float = 0.005
    icp_rejection_scale: float = 2.5
    icp_levels: int = 4
    icp_ratio: float = 0.03
    min_score: float = 0.6
    name: str = "ppf-opencv"

    def __post_init__(self) -> None:
        if self.diameter is not None:
            self.diameter = F.as_float("ppf-opencv.diameter", self.diameter)
        for k in ("dist_ratio", "normal_ratio", "cluster_ratio", "icp_ratio",
                  "icp_tolerance", "icp_rejection_scale"):
            setattr(self, k, F.as_float(f"ppf-opencv.{k}", getattr(self, k)))
        self.ref_fraction = F.as_float("ppf-opencv.ref_fraction", self.ref_fraction, high=1.0)
        self.min_score = F.as_float("ppf-opencv.min_score", self.min_score, low=0.0, low_open=False, high=1.0)
        if int(self.angle_bins) < 4 or int(self.refine_top) < 1:
            raise InputError("ppf-opencv.angle_bins must be >= 4 and ppf-opencv.refine_top >= 1")
        if int(self.icp_iterations) < 1 or int(self.icp_levels) < 1:
            raise InputError("ppf-opencv.icp_iterations and ppf-opencv.icp_levels must be >= 1")
        if self.target_normals not in ("auto", "camera", "outward"):
            raise InputError(f"ppf-opencv.target_normals must be auto, camera or outward, got {self.target_normals!r}")
        self._cv2 = load_cv2()

    def _detector(self, model_pc: np.ndarray, rel: float):
        """A trained detector for this model, reused while the same model comes again
        (an evaluation registers many instances of one object)."""
        import hashlib

        key = (hashlib.sha1(model_pc.tobytes()).hexdigest(), float(rel), int(self.angle_bins))
        cache = self.__dict__.setdefault("_trained", {})
        if key not in cache:
            det = self._cv2.ppf_match_3d.PPF3DDetector(float(rel), float(rel), float(int(self.angle_bins)))
            det.trainModel(model_pc)
            if len(cache) >= 4:
                cache.pop(next(iter(cache)))
            cache[key] = det
        return cache[key]

    def _orient(self, tgt: np.ndarray, d: float) -> str:
        if self.target_normals != "auto":
            return self.target_normals
        return "camera" if (tgt[:, 2] > 0).all() and np.linalg.norm(tgt.mean(axis=0)) > d else "outward"

    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult:
        """Register ``source`` (model, N x 3) to ``target`` (M x 3), metres; see the module docstring."""
        cv2 = self._cv2
        timer = Timer()
        src = check_cloud(source, "ppf-opencv source", min_points=3)
        tgt = check_cloud(target, "ppf-opencv target", min_points=3)
        why = F.degenerate_pair(src, tgt)
        if why:
            return RegistrationResult.failure(timer, {"reason": why})
        d = self.diameter or F.diameter(src)
        step = self.dist_ratio * d
        orient = self._orient(tgt, d)
        with timer("model"):
            # the model is sampled as `ppf` samples it (voxel of one step, thinned to one
            # step): OpenCV's own grid is per axis and finer (846 instead of 318 points on
            # the LM-O ape at 0.05 d), and its training slows down steeply with the count
            # (95 s for those 846 points); its grid then keeps nearly every point
            mod = F.prepare(src, step, self.normal_ratio * step, orient="outward", min_distance=step)
            rel = step / bbox_diagonal(mod.points)
            # OpenCV clusters poses within `rel` in absolute units (setSearchParams is not in
            # the Python binding): work in units where that is cluster_ratio x diameter
            scale = rel / (self.cluster_ratio * d)
            model_pc = np.ascontiguousarray(np.hstack([scale * mod.points, mod.normals]), dtype=np.float32)
            det = self._detector(model_pc, rel)
        with timer("scene"):
            scn = F.prepare(tgt, step, self.normal_ratio * step, orient=orient, min_distance=step)
            scene_pc = np.ascontiguousarray(np.hstack([scale * scn.points, scn.normals]), dtype=np.float32)
        with timer("vote"):
            results = det.match(scene_pc, float(self.ref_fraction),
                                min(1.0, step / max(bbox_diagonal(scn.points), 1e-12)))
        info = {"diameter": d, "target_normals": orient, "clusters": len(results)}
        if not results:
            info["reason"] = "OpenCV's detector returned no pose"
            return RegistrationResult.failure(timer, info)
        top = list(results[: int(self.refine_top)])
        info["best_votes"] = float(top[0].numVotes)
        if self.icp:
            with timer("refine"):
                icp = cv2.ppf_match_3d.ICP(int(self.icp_iterations), float(self.icp_tolerance),
                                           float(self.icp_rejection_scale), int(self.icp_levels))
                # on the full clouds (normals as above), not the voting samples
                full_m = F.prepare(src, 0.0, self.normal_ratio * step, orient="outward")
                full_s = F.prepare(tgt, 0.0, self.normal_ratio * step, orient=orient)
                _, top = icp.registerModelToScene(
                    np.ascontiguousarray(np.hstack([scale * full_m.points, full_m.normals]), dtype=np.float32),
                    np.ascontiguousarray(np.hstack([scale * full_s.points, full_s.normals]), dtype=np.float32), top)
        tol = self.icp_ratio * d
        best = None
        with timer("verify"):
            for k, p in enumerate(top):
                T = np.asarray(p.pose, dtype=np.float64).copy()
                T[:3, 3] /= scale
                explained = F.explained_fraction(T, src, scn.points, tol)
                if best is None or explained > best[0]:
                    best = (explained, T, float(p.numVotes), k)
        explained, T, votes, k = best
        info.update(cluster_votes=votes, cluster_rank=k)
        return F.explained_result(timer, T, explained, self.min_score, info)


@register_method("ppf-opencv")
def make_ppf_opencv(arg: str | None = None, **kwargs) -> PPFOpenCV:
    """Factory for ``get_method("ppf-opencv", **params)``; see `PPFOpenCV` for the parameters."""
    return params_factory(PPFOpenCV, "ppf-opencv", arg, kwargs)
