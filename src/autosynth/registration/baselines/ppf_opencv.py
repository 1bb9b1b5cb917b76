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
import hashlib

import numpy as np

from ...array_checks import check_shape
from ...errors import InputError
from ..base import RegistrationResult, Timer, params_factory, register_method
from .clouds import prepare
from .parts import as_float, check_count, most_explained
from .ppf import Voting, VotingPair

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
class PPFOpenCV(Voting):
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

    icp_iterations: int = 100
    icp_tolerance: float = 0.005
    icp_rejection_scale: float = 2.5
    icp_levels: int = 4
    name: str = "ppf-opencv"

    def __post_init__(self) -> None:
        super().__post_init__()
        for k in ("icp_tolerance", "icp_rejection_scale"):
            setattr(self, k, as_float(f"ppf-opencv.{k}", getattr(self, k)))
        check_count("ppf-opencv.icp_levels", self.icp_levels)
        self._cv2 = load_cv2()

    def _detector(self, model_pc: np.ndarray, rel: float):
        """A trained detector for this model, reused while the same model comes again
        (an evaluation registers many instances of one object)."""
        key = (hashlib.sha1(model_pc.tobytes()).hexdigest(), float(rel), int(self.angle_bins))
        cache = self.__dict__.setdefault("_trained", {})
        if key not in cache:
            det = self._cv2.ppf_match_3d.PPF3DDetector(float(rel), float(rel), float(int(self.angle_bins)))
            det.trainModel(model_pc)
            if len(cache) >= 4:
                cache.pop(next(iter(cache)))
            cache[key] = det
        return cache[key]

    def _match(self, pair: VotingPair, timer: Timer) -> RegistrationResult:
        """Vote, cluster, refine and verify on a checked pair (see the module docstring)."""
        src, tgt, d, step, orient = pair
        with timer("model"):
            # the model is sampled as `ppf` samples it (voxel of one step, thinned to one
            # step): OpenCV's own grid is per axis and finer (846 instead of 318 points on
            # the LM-O ape at 0.05 d), and its training slows down steeply with the count
            # (95 s for those 846 points); its grid then keeps nearly every point
            mod = prepare(src, step, self.normal_ratio * step, orient="outward", min_distance=step)
            rel = step / bbox_diagonal(mod.points)
            # OpenCV clusters poses within `rel` in absolute units (setSearchParams is not in
            # the Python binding): work in units where that is cluster_ratio x diameter
            scale = rel / (self.cluster_ratio * d)
            det = self._detector(_oriented(scale, mod), rel)
        with timer("scene"):
            scn = prepare(tgt, step, self.normal_ratio * step, orient=orient, min_distance=step)
        with timer("vote"):
            results = det.match(_oriented(scale, scn), float(self.ref_fraction),
                                min(1.0, step / max(bbox_diagonal(scn.points), 1e-12)))
        info = {"diameter": d, "target_normals": orient, "clusters": len(results)}
        if not results:
            info["reason"] = "OpenCV's detector returned no pose"
            return RegistrationResult.failure(timer, info)
        top = list(results[: int(self.refine_top)])
        info["best_votes"] = float(top[0].numVotes)
        if self.refinement.enabled:
            with timer("refine"):
                top = self._refine(src, tgt, orient, step, scale, top)
        with timer("verify"):
            poses = [np.asarray(p.pose, dtype=np.float64).copy() for p in top]
            for T in poses:
                T[:3, 3] /= scale
            k, explained = most_explained(poses, src, scn.points, self.refinement.ratio * d)
        info.update(cluster_votes=float(top[k].numVotes), cluster_rank=k)
        return self.verification.result(timer, poses[k], explained, info)

    def _refine(self, src: np.ndarray, tgt: np.ndarray, orient: str, step: float, scale: float, top: list) -> list:
        """OpenCV's ICP of the poses ``top`` on the full clouds (normals as for voting)."""
        icp = self._cv2.ppf_match_3d.ICP(self.refinement.iterations, float(self.icp_tolerance),
                                         float(self.icp_rejection_scale), int(self.icp_levels))
        full_m = prepare(src, 0.0, self.normal_ratio * step, orient="outward")
        full_s = prepare(tgt, 0.0, self.normal_ratio * step, orient=orient)
        return icp.registerModelToScene(_oriented(scale, full_m), _oriented(scale, full_s), top)[1]


def _oriented(scale: float, cloud) -> np.ndarray:
    """OpenCV's oriented cloud (N, 6) float32: ``scale`` x points, then normals, of a `Prepared`."""
    return np.ascontiguousarray(np.hstack([scale * cloud.points, cloud.normals]), dtype=np.float32)


@register_method("ppf-opencv")
def make_ppf_opencv(arg: str | None = None, **kwargs) -> PPFOpenCV:
    """Factory for ``get_method("ppf-opencv", **params)``; see `PPFOpenCV` for the parameters."""
    return params_factory(PPFOpenCV, "ppf-opencv", arg, kwargs)
