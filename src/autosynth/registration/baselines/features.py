"""The point-cloud kernels the registration baselines share, importable from one place.

Each job has its module: `measure` (diameter, median spacing, degeneracy, explained
fraction), `clouds` (Open3D down-sampling, normals, FPFH, thinning), `procrustes`
(Kabsch / weighted Procrustes), `matching` (nearest-neighbour correspondences), `icp`
(Open3D ICP), and `autosynth.geometry.rigid` (applying a 4x4 transform). The method
parts (refinement, verification, parameter checks) are in `parts`.

Everything works on float64 arrays of shape (N, 3) in metres.
"""

from __future__ import annotations

from ...geometry.rigid import transform
from .clouds import Prepared, prepare, target_orientation, thin, to_pcd
from .icp import IcpResult, icp
from .matching import mutual_nearest, source_nearest
from .measure import degeneracy, degenerate_pair, diameter, explained_fraction, median_spacing
from .procrustes import kabsch, rotation_from_cross_covariance

__all__ = [
    "IcpResult", "Prepared", "degeneracy", "degenerate_pair", "diameter", "explained_fraction", "icp", "kabsch",
    "median_spacing", "mutual_nearest", "prepare", "rotation_from_cross_covariance", "source_nearest",
    "target_orientation", "thin", "to_pcd", "transform",
]
