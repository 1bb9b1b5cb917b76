"""Point descriptors of the learned networks: FPFH of the clouds, oriented and dense.

`fpfh_features` gives rotation-invariant FPFH of the clouds a network sees (BPNet's and
IDAM's ``features: fpfh``); `dense_fpfh` computes FPFH on a dense cloud and reads it at
a network's few points (``features: fpfh_dense``, made with each pair by
`DenseFeatures`). Normals, their orientation and the histograms come from the FPFH
service `autosynth.geometry.fpfh`; ``impl`` names its histogram implementation
(``"numba"``, the default, or ``"open3d"``, the reference: the same numbers to ~1e-13,
about three times slower; for benchmarks and tests).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ...array_checks import check_shape
from ...errors import InputError
from ...geometry.fpfh import estimate_normals, fpfh, orient_normals
from ..resampling import voxel_downsample


def _oriented_fpfh(pts: np.ndarray, r_n: float, r_f: float, centre: np.ndarray, impl: str = "numba") -> np.ndarray:
    """(N, 33) float32 FPFH (Open3D's definition) of one cloud (N, 3), normals oriented away from ``centre``.

    Points with fewer than 4 neighbours in the normal ball take the normal of their 8
    nearest points (Open3D gives them a fixed (0, 0, 1), which no rotation moves), and
    every normal is flipped to point away from ``centre``, because the eigen-solver's
    sign is not rotation invariant. For a whole object that is the outward side; for a
    depth view the centroid lies behind the visible surface, so its normals also point
    outward (to the camera). Normals by Open3D's ``estimate_normals`` (radius ``r_n``, at
    most 30 neighbours); histograms by `autosynth.geometry.fpfh.fpfh` (hybrid search,
    radius ``r_f``, at most 100 neighbours; ``impl`` its implementation by name).
    """
    pts = np.asarray(pts, dtype=np.float64)
    n = orient_normals(pts, estimate_normals(pts, float(r_n), 30, sparse_knn=8), "outward", centre=centre)
    return fpfh(pts, n, float(r_f), 100, impl=impl).astype(np.float32)


def fpfh_features(x, radii=(0.1, 0.2), impl: str = "numba") -> Any:
    """(B, N, 33) float32 FPFH descriptors (Open3D's) of clouds x (B, N, 3), no gradient.

    Invariant to rotations of x about its origin, so networks fed with them see the
    same input under any pose: neighbourhoods are radius balls and normals are oriented
    away from the origin (the clouds' centroid in the Match-Normalised frame), see
    `_oriented_fpfh`. ``radii`` = (normal radius, feature radius) in the units of x;
    ``impl``: the histograms' implementation (`autosynth.geometry.fpfh.fpfh`).
    """
    check_shape(x, "B N 3", "x")
    import torch

    pts = x.detach().cpu().double().numpy()
    out = np.stack([_oriented_fpfh(p, radii[0], radii[1], np.zeros(3), impl) for p in pts])
    return torch.from_numpy(out).to(x.device)


def dense_fpfh(dense: np.ndarray, points: np.ndarray, radius: float, radii=(0.12, 0.3), impl: str = "numba") -> np.ndarray:
    """(len(points), 33) float32 FPFH computed on the *dense* cloud, read at ``points``.

    The network sees a few hundred points, too sparse for stable normals and
    histograms; the classical RANSAC(FPFH) baseline computes them on a fine voxel grid.
    Here ``dense`` (D, 3) (metres: the model's surface samples, or the observed points) is
    thinned with a voxel of half the normal radius, FPFH is computed there
    (`_oriented_fpfh`, normals away from the dense cloud's centroid) and every point of
    ``points`` (P, 3) takes the descriptor of its nearest dense point. ``radii`` =
    (normal, feature) radius as fractions of ``radius`` (the object radius: 0.12 / 0.3
    are the RANSAC baseline's 0.06 / 0.15 of the diameter). Rotating both clouds changes
    the result only through the voxel grid's alignment, as for the baseline. ``impl``: the
    histograms' implementation (`autosynth.geometry.fpfh.fpfh`).
    """
    check_shape(points, "P 3", "points")
    return read_fpfh(dense_fpfh_table(dense, radius, radii, impl), points)


def dense_fpfh_table(dense: np.ndarray, radius: float, radii=(0.12, 0.3), impl: str = "numba"):
    """(kd-tree of the thinned dense cloud, its (T, 33) FPFH): the part of `dense_fpfh`
    that depends on the dense cloud only, for callers that read one cloud many times."""
    from scipy.spatial import cKDTree

    check_shape(dense, "D 3", "dense")
    r_n, r_f = float(radii[0]) * float(radius), float(radii[1]) * float(radius)
    dense = np.asarray(dense, dtype=np.float64)
    thin = voxel_downsample(dense, 0.5 * r_n)
    thin = thin if len(thin) >= 16 else dense
    return cKDTree(thin), _oriented_fpfh(thin, r_n, r_f, thin.mean(0), impl)


def read_fpfh(table, points: np.ndarray) -> np.ndarray:
    """Descriptors of a `dense_fpfh_table` at ``points`` (P, 3): each its nearest dense point's."""
    tree, f = table
    return f[tree.query(np.asarray(points, dtype=np.float64))[1]]


@dataclasses.dataclass(frozen=True)
class DenseFeatures:
    """Per-pair dense FPFH for networks with ``features: fpfh_dense`` (`dense_fpfh` on both
    clouds; picklable, so DataLoader workers compute them beside the pair rendering).

    ``scales`` (BPNet's ``fpfh_scales``): one 33-bin histogram per scale, concatenated in
    that order; scale ``s`` multiplies both radii (and so the thinning voxel) by ``s``. The
    first scale is the base histogram every FPFH score starts from; ``(1.0,)`` (the
    default) gives exactly `dense_fpfh`. ``impl``: the histograms' implementation
    (`autosynth.geometry.fpfh.fpfh`: ``"numba"`` or ``"open3d"``).
    """

    radii: tuple[float, float] = (0.12, 0.3)
    scales: tuple[float, ...] = (1.0,)
    impl: str = "numba"

    def tables(self, dense: np.ndarray, radius: float) -> list:
        """One `dense_fpfh_table` of ``dense`` per scale (for a cloud read many times)."""
        return [dense_fpfh_table(dense, radius, (s * self.radii[0], s * self.radii[1]), self.impl) for s in self.scales]

    @staticmethod
    def read(tables: list, points: np.ndarray) -> np.ndarray:
        """(P, 33 * scales) descriptors of `tables` at ``points``."""
        return np.concatenate([read_fpfh(t, points) for t in tables], axis=1)

    def at(self, dense: np.ndarray, points: np.ndarray, radius: float) -> np.ndarray:
        """(P, 33 * scales) descriptors of the dense cloud ``dense`` read at ``points``."""
        return self.read(self.tables(dense, radius), points)

    def __call__(self, source_dense, target_dense, source, target, radius: float):
        return self.at(source_dense, source, radius), self.at(target_dense, target, radius)


def check_scales(scales) -> tuple[float, ...]:
    """``registration.bpnet.fpfh_scales`` as a tuple of floats: a non-empty list of finite
    positive numbers, or an InputError naming the key."""
    ok = isinstance(scales, (list, tuple)) and len(scales) > 0 and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0 for x in scales)
    if not ok:
        raise InputError(f"registration.bpnet.fpfh_scales must be a non-empty list of finite positive numbers, got {scales!r}")
    return tuple(float(x) for x in scales)


def dense_features_for(net_cfg: dict) -> DenseFeatures | None:
    """The `DenseFeatures` a network config asks for (``features: fpfh_dense``), or None."""
    if net_cfg.get("features") != "fpfh_dense":
        return None
    r = net_cfg.get("fpfh_radius", (0.12, 0.3))
    return DenseFeatures((float(r[0]), float(r[1])), check_scales(net_cfg.get("fpfh_scales", (1.0,))))
