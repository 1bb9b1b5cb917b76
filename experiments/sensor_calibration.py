"""Calibrate the parameters of `autosynth.geometry.sensor.NoiseModel` against a real depth frame.

The estimators work on plain arrays, so the same code runs on the real YCB-Video frame and
on a synthetic frame made by ``NoiseModel.apply`` with known parameters (the tests check
that they recover them):

* ``measured``: (H, W) depth in metres, 0 = no return (as the sensor stored it);
* ``model``: (H, W) depth of the posed object model in metres, 0 where the model surface
  is not present (a ray cast for a mesh, `render_surfel_depth` for a point model);
* ``clean``: (H, W) proxy of the noise-free scene depth, used only to find the pixels the
  noise model calls edge pixels (see `proxy_clean_depth`);
* ``mask``: (H, W) bool, the pixels labelled as the object.

Statistics (all lengths in mm unless the key says otherwise):

1. `axial_residual_stats`: residual = measured - model on mask pixels with both depths;
   median (bias), 1.4826 * MAD (robust sigma), the depth-normalised spread
   ``sigma / (z / ref)^2`` (the ``depth_std_mm`` of the z^2 law), the fraction beyond
   3 robust sigma, with seeded percentile-bootstrap intervals over pixels; the storage
   step's share removed by `unquantised_sigma`. On the real frame it is measured at the
   GT pose and after `refine_pose` (ICP), and `local_plane_stats` (each pixel against a
   plane through its neighbours, no model at all) gives a lower bound.
2. `dropout_stats`: no-return fraction of the mask on edge and on interior pixels (the
   noise model's edge definition applied to ``clean``), turned into ``edge_dropout`` and
   ``dropout`` of the model, which drops an edge pixel with probability
   ``1 - (1 - edge_dropout) (1 - dropout)``.
3. `quantisation_stats`: the stored depth step (smallest non-zero difference of depth
   values) and `disparity_step`, the z^2-growing step of a disparity-quantising sensor,
   found as the period of the comb in the histogram of 1/z.
4. `mask_error_stats`: mask pixels whose depth lies far behind the model (background
   seen through the label: the mask is too big there) and unlabelled pixels where the
   model and the depth agree (the mask is too small there), with their distances to the
   mask boundary in pixels and the net offset per boundary pixel.

`recommend` maps the pooled numbers to parameters; `calibrate_ycbv` runs it all on the
real frame, `synthetic_frame` / `fit_synthetic` on a frame with known parameters.
docs/sensor.md has the method and the measured numbers.

Every random draw comes from a ``numpy.random.Generator`` made from an explicit seed.

Research code of `calibrate_sensor.py` (imported as ``sensor_calibration`` with this folder on
``sys.path``); not part of the library.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from autosynth.errors import InputError
from autosynth.geometry.render import Camera, render_depth
from autosynth.geometry.sensor import NoiseModel

#: 1.4826 * MAD estimates the standard deviation of a Gaussian
MAD_TO_SIGMA = 1.482602218505602


# --------------------------------------------------------------------------------------
# the real frame


@dataclasses.dataclass(frozen=True)
class YcbvFrame:
    """One YCB-Video (PoseCNN format) RGB-D frame with its object models.

    ``depth`` is metres (0 = no return), ``label`` the per-pixel class ids, ``K`` the
    3x3 intrinsics, ``poses[name]`` a 4x4 object->camera transform (metres) and
    ``points[name]`` the (N, 3) model points (metres, object frame). ``class_ids[name]``
    is the 1-based id of the object in ``label``. ``depth_unit_mm`` is one PNG unit in mm.
    """

    depth: np.ndarray
    label: np.ndarray
    K: np.ndarray
    poses: dict[str, np.ndarray]
    points: dict[str, np.ndarray]
    class_ids: dict[str, int]
    depth_unit_mm: float
    depth_path: Path


def load_ycbv_frame(data_dir: str | Path, frame: str = "000001") -> YcbvFrame:
    """Read ``data_dir/data/FRAME-{depth,label}.png``, ``FRAME-meta.mat`` and ``models/*/points.xyz``."""
    import scipy.io
    from PIL import Image

    root = Path(data_dir)
    models_dir = root / "models"
    paths = {k: root / "data" / f"{frame}-{k}" for k in ("depth.png", "label.png", "meta.mat")}
    for p in [*paths.values(), models_dir]:
        if not p.exists():
            raise InputError("YCB-Video frame file not found", p)
    depth_raw = np.asarray(Image.open(paths["depth.png"]))
    if depth_raw.dtype != np.uint16 or depth_raw.ndim != 2:
        raise InputError(f"expected a uint16 single-channel depth PNG, got {depth_raw.dtype} {depth_raw.shape}",
                         paths["depth.png"])
    label = np.asarray(Image.open(paths["label.png"]))
    if label.shape != depth_raw.shape:
        raise InputError(f"label is {label.shape}, depth is {depth_raw.shape}", paths["label.png"])
    meta = scipy.io.loadmat(paths["meta.mat"])
    for key in ("intrinsic_matrix", "factor_depth", "poses", "cls_indexes"):
        if key not in meta:
            raise InputError(f"meta.mat has no {key!r} (keys: {sorted(k for k in meta if not k.startswith('__'))})",
                             paths["meta.mat"])
    factor = float(np.asarray(meta["factor_depth"]).ravel()[0])
    if not factor > 0:
        raise InputError(f"factor_depth must be > 0, got {factor}", paths["meta.mat"])
    K = np.asarray(meta["intrinsic_matrix"], dtype=np.float64)
    poses_arr = np.asarray(meta["poses"], dtype=np.float64)
    if poses_arr.ndim == 2:
        poses_arr = poses_arr[:, :, None]
    cls = np.asarray(meta["cls_indexes"]).ravel().astype(int)
    if poses_arr.shape[:2] != (3, 4) or poses_arr.shape[2] != len(cls):
        raise InputError(f"poses must be 3x4xN for N={len(cls)} classes, got {poses_arr.shape}", paths["meta.mat"])
    names_all = sorted(p.name for p in models_dir.iterdir() if p.is_dir())
    poses, points, class_ids = {}, {}, {}
    for i, c in enumerate(cls):
        if not 1 <= c <= len(names_all):
            raise InputError(f"cls_indexes holds {c}, but {models_dir} has {len(names_all)} model folders",
                             paths["meta.mat"])
        name = names_all[c - 1]
        xyz_path = models_dir / name / "points.xyz"
        try:
            pts = np.loadtxt(xyz_path, dtype=np.float64, ndmin=2)
        except (OSError, ValueError) as e:
            raise InputError(f"cannot read model points: {e}", xyz_path) from e
        if pts.shape[1] != 3 or len(pts) < 10:
            raise InputError(f"expected at least 10 rows of x y z, got {pts.shape}", xyz_path)
        T = np.eye(4)
        T[:3] = poses_arr[:, :, i]
        poses[name], points[name], class_ids[name] = T, pts, int(c)
    return YcbvFrame(depth_raw.astype(np.float64) / factor, label.astype(np.int64), K, poses, points, class_ids,
                     1000.0 / factor, paths["depth.png"])


# --------------------------------------------------------------------------------------
# the model's depth from sparse points


def estimate_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """Unit normals (N, 3) of a point sample: the smallest principal axis of each point's k nearest."""
    p = np.asarray(points, dtype=np.float64)
    k = min(k, len(p))
    _, idx = cKDTree(p).query(p, k=k)
    nb = p[idx] - p[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vec = np.linalg.eigh(cov)
    return vec[:, :, 0]


def point_spacing(points: np.ndarray) -> float:
    """Median distance of a point to its nearest neighbour (the sample's spacing)."""
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))


def render_surfel_depth(points_cam: np.ndarray, normals_cam: np.ndarray, K: np.ndarray, shape: tuple[int, int],
                        radius_m: float, max_view_angle_deg: float = 80.0) -> np.ndarray:
    """z-buffer of a point model drawn as oriented discs (surfels).

    Each point is a disc of ``radius_m`` in its tangent plane (normal from
    `estimate_normals`). A pixel's depth is where its ray meets the disc's plane, kept
    if that hit lies within ``radius_m`` of the point and the disc is seen less
    obliquely than ``max_view_angle_deg``; the nearest hit wins. So the depth is exact
    on planar parts (no splat-size bias on tilted faces), back faces are hidden by the
    front ones, and a pixel gets no depth where no point is within ``radius_m`` of its
    ray's hit: the model surface is not really present there.

    Args:
        points_cam, normals_cam: (N, 3) points (metres) and normals, camera frame.
        K: 3x3 intrinsics; shape: (H, W).
    Returns:
        (H, W) float64 depth in metres, 0 where no disc is hit.
    """
    p = np.asarray(points_cam, dtype=np.float64)
    n = np.asarray(normals_cam, dtype=np.float64)
    h, w = shape
    if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape:
        raise InputError(f"points and normals must both be (N, 3), got {p.shape} and {n.shape}")
    front = p[:, 2] > 1e-6
    p, n = p[front], n[front]
    if len(p) == 0:
        return np.zeros((h, w))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = fx * p[:, 0] / p[:, 2] + cx
    v = fy * p[:, 1] / p[:, 2] + cy
    half = int(np.ceil(radius_m * max(fx, fy) / p[:, 2].min())) + 1
    off = np.arange(-half, half + 1)
    du, dv = np.meshgrid(off, off)
    pu = np.rint(u)[:, None].astype(np.int64) + du.ravel()[None]
    pv = np.rint(v)[:, None].astype(np.int64) + dv.ravel()[None]
    ray = np.stack([(pu - cx) / fx, (pv - cy) / fy, np.ones(pu.shape)], axis=-1)  # (N, M, 3), z = 1
    denom = np.einsum("nmi,ni->nm", ray, n)
    t = np.einsum("ni,ni->n", n, p)[:, None] / np.where(np.abs(denom) < 1e-12, np.nan, denom)
    hit = ray * t[..., None]
    dist = np.linalg.norm(hit - p[:, None, :], axis=-1)
    cos_view = np.abs(denom) / np.linalg.norm(ray, axis=-1)
    ok = ((pu >= 0) & (pu < w) & (pv >= 0) & (pv < h) & np.isfinite(t) & (t > 0) & (dist <= radius_m)
          & (cos_view >= np.cos(np.deg2rad(max_view_angle_deg))))
    flat = (pv * w + pu)[ok]
    z = t[ok]
    depth = np.full(h * w, np.inf)
    np.minimum.at(depth, flat, z)
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(h, w)


def hull_fit(points: np.ndarray, tol_m: float = 2e-3) -> float:
    """Fraction of ``points`` within ``tol_m`` of their convex hull's surface (1 for a convex object)."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(points).equations
    dist = np.min(-(points @ eq[:, :3].T + eq[:, 3]), axis=1)
    return float(np.mean(dist <= tol_m))


def render_model_depth(points: np.ndarray, pose: np.ndarray, K: np.ndarray, shape: tuple[int, int],
                       radius_factor: float = 2.0, hull_min_fit: float = 0.95) -> tuple[np.ndarray, str]:
    """The model's depth at ``pose`` (4x4, object->camera) from object-frame ``points``.

    A convex object (at least ``hull_min_fit`` of its points within 2 mm of the convex
    hull: boxes, bricks) is drawn as its convex hull mesh, ray-cast with
    `autosynth.geometry.render.render_depth` (exact faces, even where the point sample
    is sparse: mesh-vertex samples have few points inside flat faces). Any other object
    is drawn with `render_surfel_depth`, disc radius ``radius_factor`` times the
    sample's `point_spacing`. Returns the (H, W) depth (metres, 0 = model absent) and
    ``"hull"`` or ``"surfel"``.
    """
    import trimesh
    from scipy.spatial import ConvexHull

    pts = np.asarray(points, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    if hull_fit(pts) >= hull_min_fit:
        mesh = trimesh.Trimesh(pts, ConvexHull(pts).simplices, process=False)
        depth, _ = render_depth([mesh], [pose], Camera(K, shape[1], shape[0]))
        return depth.astype(np.float64), "hull"
    normals = estimate_normals(pts)
    R, t = pose[:3, :3], pose[:3, 3]
    return render_surfel_depth(pts @ R.T + t, normals @ R.T, K, shape, radius_factor * point_spacing(pts)), "surfel"


def backproject_pixels(depth: np.ndarray, K: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) of the pixels ``sel`` of ``depth`` (row-major order)."""
    v, u = np.nonzero(sel)
    z = depth[v, u]
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)


def refine_pose(measured: np.ndarray, model: np.ndarray, mask: np.ndarray, K: np.ndarray,
                max_distance_m: float = 0.01, robust_m: float = 0.003) -> np.ndarray:
    """Rigid correction (4x4, camera frame) that moves the model's visible surface onto the
    measured points of ``mask``: point-to-plane ICP (Open3D, Tukey loss ``robust_m``,
    correspondences within ``max_distance_m``), identity start. The refined pose is
    ``inv(correction) @ pose``. Deterministic (no random draws)."""
    from autosynth._o3d import o3d  # lazy: loads open3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        backproject_pixels(measured, K, mask.astype(bool) & (measured > 0))))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(backproject_pixels(model, K, model > 0)))
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
    tgt.orient_normals_towards_camera_location(np.zeros(3))
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=robust_m))
    res = reg.registration_icp(src, tgt, max_distance_m, np.eye(4), est,
                               reg.ICPConvergenceCriteria(max_iteration=50, relative_fitness=1e-9, relative_rmse=1e-9))
    return np.linalg.inv(np.asarray(res.transformation))


def proxy_clean_depth(measured: np.ndarray, models: dict[int, np.ndarray], label: np.ndarray) -> np.ndarray:
    """A stand-in for the (unknown) noise-free depth of the scene, for the edge definition.

    Inside the region labelled ``c`` it is ``models[c]`` (the model's z-buffer), with the
    labelled pixels the model does not cover filled from the nearest covered one; on the
    unlabelled pixels (``label == 0``) it is the measured depth with its holes filled
    from the nearest valid unlabelled pixel (the background behind a shadow).
    """
    out = np.zeros(measured.shape, dtype=np.float64)

    def fill(values: np.ndarray, have: np.ndarray, where: np.ndarray) -> None:
        if not have.any():
            return
        _, (iy, ix) = ndimage.distance_transform_edt(~have, return_indices=True)
        out[where] = values[iy[where], ix[where]]

    bg = label == 0
    fill(measured, bg & (measured > 0), bg)
    for c, m in models.items():
        region = label == c
        fill(m, region & (m > 0), region)
    return out


# --------------------------------------------------------------------------------------
# statistics


def _robust(x: np.ndarray) -> tuple[float, float]:
    med = float(np.median(x))
    return med, float(MAD_TO_SIGMA * np.median(np.abs(x - med)))


def _bootstrap(x: np.ndarray, rng: np.random.Generator, n_boot: int, level: float = 0.95,
               chunk: int = 50) -> dict[str, list[float]]:
    """Percentile bootstrap over the entries of ``x`` of (median, robust sigma, outlier fraction)."""
    stats = np.empty((n_boot, 3))
    n = len(x)
    for s in range(0, n_boot, chunk):
        b = min(chunk, n_boot - s)
        xs = x[rng.integers(0, n, size=(b, n))]
        med = np.median(xs, axis=1, keepdims=True)
        sig = MAD_TO_SIGMA * np.median(np.abs(xs - med), axis=1, keepdims=True)
        stats[s:s + b, 0] = med[:, 0]
        stats[s:s + b, 1] = sig[:, 0]
        stats[s:s + b, 2] = np.mean(np.abs(xs - med) > 3 * sig, axis=1)
    a = (1 - level) / 2
    lo, hi = np.quantile(stats, [a, 1 - a], axis=0)
    return {"median": [float(lo[0]), float(hi[0])], "sigma": [float(lo[1]), float(hi[1])],
            "outlier_fraction": [float(lo[2]), float(hi[2])]}


def axial_residual_stats(measured: np.ndarray, model: np.ndarray, mask: np.ndarray, ref_distance_m: float = 1.0,
                         quant_step_mm: float = 0.0, n_boot: int = 400, seed: int = 0) -> dict:
    """Residual ``measured - model`` on the mask pixels where both have a depth.

    Returns (mm): ``n``, ``median_z_m``, ``bias_mm`` (median), ``sigma_mm`` (1.4826 MAD)
    at the object's depth, ``depth_std_mm`` (1.4826 MAD of ``residual / (z / ref)^2``,
    the z^2 law's parameter at ``ref_distance_m``), ``outlier_fraction`` (|r - median| >
    3 robust sigma), and ``ci95`` for each (percentile bootstrap over pixels, ``n_boot``
    draws from ``seed``). With ``quant_step_mm`` > 0 the spreads are also given with the
    storage step's share removed (`unquantised_sigma`), as ``*_corrected``; for the
    depth-normalised one the step is taken at the median depth (``q / (z_med / ref)^2``).
    """
    measured, model, mask = _check_same_shape(measured=measured, model=model, mask=mask)
    sel = mask.astype(bool) & (measured > 0) & (model > 0)
    n = int(sel.sum())
    if n < 20:
        raise InputError(f"only {n} pixels have both a measured and a model depth inside the mask (need 20)")
    r_mm = (measured[sel] - model[sel]) * 1e3
    z = model[sel]
    rn = r_mm / (z / ref_distance_m) ** 2
    return _spread_summary(r_mm, rn, z, ref_distance_m, quant_step_mm, n_boot, seed)


def _robust_sigma_gauss_plus_uniform(sigma: np.ndarray | float, q: float = 1.0) -> np.ndarray:
    """1.4826 * MAD of N(0, sigma^2) + U(-q/2, q/2) (a Gaussian stored with rounding step q).

    Vectorised over ``sigma``; the MAD ``m`` solves ``P(|X| <= m) = 1/2``, found by bisection
    on the closed-form CDF ``(1/q) int Phi((x - u) / sigma) du``.
    """
    from scipy.special import ndtr

    sig = np.atleast_1d(np.asarray(sigma, dtype=np.float64))
    out = np.full(sig.shape, MAD_TO_SIGMA * q / 4)  # sigma = 0: the uniform's MAD is q/4
    pos = sig > 0
    sg = sig[pos]

    def antideriv(t: np.ndarray) -> np.ndarray:  # of Phi: t Phi(t) + phi(t)
        return t * ndtr(t) + np.exp(-0.5 * t * t) / np.sqrt(2 * np.pi)

    def cdf(x: np.ndarray) -> np.ndarray:
        return sg / q * (antideriv((x + q / 2) / sg) - antideriv((x - q / 2) / sg))

    lo, hi = np.zeros_like(sg), 10 * (sg + q)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = cdf(mid) - cdf(-mid) < 0.5
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    out[pos] = MAD_TO_SIGMA * 0.5 * (lo + hi)
    return out


@functools.lru_cache(maxsize=1)
def _quantised_sigma_table() -> tuple[np.ndarray, np.ndarray]:
    """(sigma / q, robust sigma / q) on a grid fine enough for linear interpolation (< 1e-5 relative)."""
    t = np.concatenate([np.linspace(0.0, 2.0, 2001)[:-1], np.geomspace(2.0, 50.0, 2000)])
    g = _robust_sigma_gauss_plus_uniform(t, 1.0)
    # below sigma ~ 0.03 q the MAD stays at the uniform's q/4 (such a sigma is not measurable):
    # keep the first point and the strictly increasing part, so the inverse is a function
    keep = np.concatenate([[True], g[1:] > g[0] * (1 + 1e-9)])
    return t[keep], g[keep]


def unquantised_sigma(robust_sigma_mm: float, q_mm: float) -> float:
    """The Gaussian sigma whose values, stored with rounding step ``q_mm`` (error uniform over
    the step, as for a depth continuous across pixels), have the measured 1.4826 * MAD.

    Inverts `_robust_sigma_gauss_plus_uniform` (Sheppard's ``q^2 / 12`` holds for the
    variance, not for the MAD); beyond 50 steps Sheppard's form is used, the two agree
    there. 0 when the spread is no more than the step's own (1.4826 q / 4).
    """
    if q_mm <= 0:
        return float(robust_sigma_mm)
    t, g = _quantised_sigma_table()
    x = robust_sigma_mm / q_mm
    if x <= g[0]:
        return 0.0
    if x >= g[-1]:
        return float(np.sqrt(robust_sigma_mm**2 - q_mm**2 / 12))
    return float(np.interp(x, g, t) * q_mm)


def _spread_summary(r_mm: np.ndarray, rn: np.ndarray, z: np.ndarray, ref_distance_m: float, quant_step_mm: float,
                    n_boot: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    bias, sigma = _robust(r_mm)
    out_frac = float(np.mean(np.abs(r_mm - bias) > 3 * sigma))
    _, nsigma = _robust(rn)
    ci_r = _bootstrap(r_mm, rng, n_boot)
    ci_n = _bootstrap(rn, rng, n_boot)
    zmed = float(np.median(z))
    res = {"n": int(len(r_mm)), "median_z_m": zmed, "z_range_m": [float(z.min()), float(z.max())], "bias_mm": bias,
           "sigma_mm": sigma, "outlier_fraction": out_frac, "depth_std_mm": nsigma, "ref_distance_m": ref_distance_m,
           "ci95": {"bias_mm": ci_r["median"], "sigma_mm": ci_r["sigma"], "outlier_fraction": ci_r["outlier_fraction"],
                    "depth_std_mm": ci_n["sigma"]}}
    if quant_step_mm > 0:
        qn = quant_step_mm / (zmed / ref_distance_m) ** 2  # the step in normalised units, at the median depth
        res["quant_step_mm"] = quant_step_mm
        res["sigma_mm_corrected"] = unquantised_sigma(sigma, quant_step_mm)
        res["depth_std_mm_corrected"] = unquantised_sigma(nsigma, qn)
        res["ci95"]["sigma_mm_corrected"] = [unquantised_sigma(x, quant_step_mm) for x in ci_r["sigma"]]
        res["ci95"]["depth_std_mm_corrected"] = [unquantised_sigma(x, qn) for x in ci_n["sigma"]]
    return res


def local_plane_stats(measured: np.ndarray, mask: np.ndarray, window: int = 7, ref_distance_m: float = 1.0,
                      quant_step_mm: float = 0.0, n_boot: int = 400, seed: int = 0, min_fill: float = 0.9) -> dict:
    r_mm, z = local_plane_residuals(measured, mask, window, min_fill)
    return _spread_summary(r_mm, r_mm / (z / ref_distance_m) ** 2, z, ref_distance_m, quant_step_mm, n_boot,
                           seed) | {"window": window}


def local_plane_residuals(measured: np.ndarray, mask: np.ndarray, window: int = 7,
                          min_fill: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """Sensor noise without the model: each pixel against a plane fitted to its neighbours.

    For each valid pixel of ``mask`` whose ``window`` x ``window`` neighbourhood is at
    least ``min_fill`` valid mask pixels, a least-squares plane ``1/z = a + b du + c dv``
    (exact for a 3D plane seen by a pinhole camera) is fitted to the neighbours (the
    pixel itself left out) and the residual ``z - 1/a`` is divided by ``sqrt(1 + h)``,
    ``h`` the leverage of the centre in that fit, so that for independent noise it has
    the noise's standard deviation. Pose and model errors
    cancel (they are smooth over a window); noise correlated over the window (a
    structured-light sensor's block matching) cancels too, so on real data this is a
    lower bound of the per-pixel noise and `axial_residual_stats` an upper bound.
    `local_plane_stats` summarises them with the keys of `axial_residual_stats`
    (``bias_mm`` is then the median residual, ~0). Returns the normalised residuals (mm)
    and the pixels' depths (m).
    """
    measured, mask = _check_same_shape(measured=measured, mask=mask)
    if window < 3 or window % 2 == 0:
        raise InputError(f"window must be odd and >= 3, got {window}")
    w = (mask.astype(bool) & (measured > 0)).astype(np.float64)
    z = np.where(w > 0, measured, 0.0)
    inv = np.where(w > 0, 1.0 / np.where(w > 0, measured, 1.0), 0.0)  # 1/z is affine in (u, v) on a plane
    half = window // 2
    off = np.arange(-half, half + 1, dtype=np.float64)
    dv, du = np.meshgrid(off, off, indexing="ij")
    kern = {"1": np.ones_like(du), "u": du, "v": dv, "uu": du * du, "vv": dv * dv, "uv": du * dv}

    def corr(img: np.ndarray, k: str) -> np.ndarray:
        return ndimage.correlate(img, kern[k], mode="constant", cval=0.0)

    s1, su, sv, suu, svv, suv = (corr(w, k) for k in ("1", "u", "v", "uu", "vv", "uv"))
    sz, suz, svz = corr(w * inv, "1"), corr(w * inv, "u"), corr(w * inv, "v")
    s1 = s1 - w  # leave the centre out (its du = dv = 0, so only these two sums change)
    sz = sz - w * inv
    sel = (w > 0) & (s1 >= min_fill * (window * window - 1))
    n = int(sel.sum())
    if n < 20:
        raise InputError(f"only {n} pixels have a {window}x{window} neighbourhood inside the mask (need 20)")
    A = np.stack([np.stack([s1[sel], su[sel], sv[sel]], -1), np.stack([su[sel], suu[sel], suv[sel]], -1),
                  np.stack([sv[sel], suv[sel], svv[sel]], -1)], axis=-2)
    rhs = np.stack([sz[sel], suz[sel], svz[sel]], -1)
    coef = np.linalg.solve(A, rhs[..., None])[..., 0]
    h = np.linalg.inv(A)[:, 0, 0]
    return (z[sel] - 1.0 / coef[:, 0]) / np.sqrt(1 + h) * 1e3, z[sel]


def edge_pixels(clean: np.ndarray, edge_jump_mm: float = 20.0) -> np.ndarray:
    """The noise model's edge pixels of a clean depth: valid pixels with a 4-neighbour whose
    depth differs by more than ``edge_jump_mm`` (a no-return neighbour, 0, counts as such)."""
    clean = np.asarray(clean, dtype=np.float64)
    jump = edge_jump_mm * 1e-3
    edge = np.zeros(clean.shape, dtype=bool)
    dy = np.abs(np.diff(clean, axis=0)) > jump
    dx = np.abs(np.diff(clean, axis=1)) > jump
    edge[1:] |= dy
    edge[:-1] |= dy
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    return edge & (clean > 0)


def _binom_ci(k: int, n: int, level: float = 0.95) -> list[float]:
    from scipy.stats import binomtest

    if n == 0:
        return [float("nan"), float("nan")]
    ci = binomtest(k, n).proportion_ci(confidence_level=level, method="exact")
    return [float(ci.low), float(ci.high)]


def dropout_stats(measured: np.ndarray, clean: np.ndarray, mask: np.ndarray, edge_jump_mm: float = 20.0,
                  max_profile_px: int = 6) -> dict:
    """No-return fractions of the mask on the noise model's edge and interior pixels.

    Edge pixels are `edge_pixels` of ``clean``. ``edge_dropout`` is what the model needs
    to reproduce both rates: ``1 - (1 - f_edge) / (1 - f_interior)``, and ``dropout`` is
    ``f_interior``. ``profile`` gives the no-return fraction by distance to the nearest
    edge pixel (0 = edge pixel, 1, 2, ..., ``max_profile_px`` and beyond), since a real
    sensor's shadow is wider than the model's one-pixel ring. Intervals: exact binomial
    (Clopper-Pearson) 95%; for ``edge_dropout`` the map of the two intervals' ends.
    """
    measured, clean, mask = _check_same_shape(measured=measured, clean=clean, mask=mask)
    mask = mask.astype(bool)
    edge = edge_pixels(clean, edge_jump_mm) & mask
    interior = mask & ~edge & (clean > 0)
    none = measured <= 0
    ke, ne = int((none & edge).sum()), int(edge.sum())
    ki, ni = int((none & interior).sum()), int(interior.sum())
    if ne == 0 or ni == 0:
        raise InputError(f"the mask has {ne} edge and {ni} interior pixels; both are needed")
    fe, fi = ke / ne, ki / ni
    ce, ci = _binom_ci(ke, ne), _binom_ci(ki, ni)

    def to_edge(e: float, i: float) -> float:
        return float(np.clip(1 - (1 - e) / (1 - i), 0.0, 1.0)) if i < 1 else float("nan")

    dist = ndimage.distance_transform_cdt(~edge, metric="taxicab") if edge.any() else np.full(edge.shape, 10**6)
    profile = []
    for d in range(max_profile_px + 1):
        sel = mask & (clean > 0) & ((dist == d) if d < max_profile_px else (dist >= d))
        k, nn = int((none & sel).sum()), int(sel.sum())
        profile.append({"distance_px": d if d < max_profile_px else f">={d}", "n": nn,
                        "no_return_fraction": k / nn if nn else float("nan"), "ci95": _binom_ci(k, nn)})
    return {"edge_jump_mm": edge_jump_mm, "n_edge": ne, "n_interior": ni, "no_return_edge": fe, "no_return_interior": fi,
            "edge_dropout": to_edge(fe, fi), "dropout": fi,
            "ci95": {"no_return_edge": ce, "no_return_interior": ci, "dropout": ci,
                     "edge_dropout": [to_edge(ce[0], ci[1]), to_edge(ce[1], ci[0])]},
            "profile": profile}


def disparity_step(measured: np.ndarray, z_min_m: float = 1.0, c_range: tuple[float, float] = (0.5e-3, 8e-3),
                   n_boot: int = 200, seed: int = 0, storage_step_m: float | None = None) -> dict:
    """The depth step ``c z^2`` of a sensor that quantises disparity (so 1/z) in steps of ``c`` (1/m).

    Such a sensor's depths, in 1/z, sit on a comb of period ``c``: ``c`` is the period
    that maximises the Rayleigh statistic ``R(c) = |mean exp(2 pi i / (z c))|`` over the
    pixels farther than ``z_min_m`` (near pixels are blurred by the storage step), ``c``
    searched from two storage steps at ``z_min_m`` (``2 q / z_min^2``; ``q`` is
    ``storage_step_m``, by default the smallest difference of the valid depths) up, on a grid
    fine enough not to step over the peak (relative step ``1 / (8 k_max)``, ``k_max``
    the largest comb index ``1 / (z_min c_min)``), then refined locally. Under no comb
    ``N R^2`` is ~Exp(1): ``p_value`` is ``exp(-N R^2)`` (not corrected for the search
    over ``c``). ``ci95``: percentile bootstrap over pixels (multinomial on the distinct
    depth values, ``seed``), each draw's peak searched near the point estimate.
    """
    d = np.asarray(measured, dtype=np.float64)
    z = d[(d > z_min_m)]
    if len(z) < 100:
        return {"z_min_m": z_min_m, "n": int(len(z)), "c_per_m": float("nan"), "note": "too few far pixels"}
    vals, counts = np.unique(z, return_counts=True)
    # a comb finer than two storage steps at the nearest pixel used is not resolvable (and the
    # storage step's own comb, period q / z^2 in 1/z, would be found instead)
    if storage_step_m is None:
        every = np.unique(d[d > 0])
        storage_step_m = float(np.min(np.diff(every))) if len(every) > 1 else 0.0
    q = float(storage_step_m)
    lo = max(c_range[0], 2 * q / z_min_m ** 2)
    if lo >= c_range[1]:
        return {"z_min_m": z_min_m, "n": int(len(z)), "c_per_m": float("nan"), "note": "empty search range"}
    w = 1.0 / vals
    k_max = 1.0 / (z_min_m * lo)
    rel = 1.0 / (8 * k_max)

    def rayleigh(grid: np.ndarray, cnt: np.ndarray) -> np.ndarray:
        out = np.empty(len(grid))
        for s in range(0, len(grid), 512):  # (512, U) complex blocks
            g = grid[s:s + 512]
            out[s:s + 512] = np.abs(np.exp(2j * np.pi * w[None, :] / g[:, None]) @ cnt)
        return out / cnt.sum()

    cnt = counts.astype(np.float64)
    coarse = np.geomspace(lo, c_range[1], int(np.ceil(np.log(c_range[1] / lo) / rel)) + 1)
    r0 = rayleigh(coarse, cnt)
    c0 = float(coarse[int(np.argmax(r0))])
    local = c0 * (1 + np.linspace(-2 * rel, 2 * rel, 201))
    r1 = rayleigh(local, cnt)
    i = int(np.argmax(r1))
    c, r = float(local[i]), float(r1[i])
    rng = np.random.default_rng(seed)
    near = c * (1 + np.linspace(-4 * rel, 4 * rel, 161))
    boots = [float(near[int(np.argmax(rayleigh(near, rng.multinomial(len(z), cnt / cnt.sum()).astype(np.float64))))])
             for _ in range(n_boot)]
    n = int(len(z))
    return {"z_min_m": z_min_m, "n": n, "c_per_m": c, "rayleigh_R": r, "p_value": float(np.exp(-n * r * r)),
            "ci95": {"c_per_m": [float(np.quantile(boots, 0.025)), float(np.quantile(boots, 0.975))] if boots
                     else [float("nan")] * 2},
            "step_mm_at_1m": c * 1e3, "c_searched_per_m": [float(lo), float(c_range[1])]}


def quantisation_stats(measured: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """Storage step: the smallest non-zero difference between depth values (whole frame) and
    the histogram of |4-neighbour differences| inside ``mask`` (in mm, both valid)."""
    d = np.asarray(measured, dtype=np.float64)
    vals = np.unique(d[d > 0])
    if len(vals) < 2:
        raise InputError("the depth has fewer than two distinct valid values")
    step = float(np.round(np.min(np.diff(vals)) * 1e3, 6))  # 1e-6 mm: the float noise of value / factor
    m = np.ones(d.shape, bool) if mask is None else np.asarray(mask, bool)
    diffs = []
    for a, b, ma, mb in ((d[:, 1:], d[:, :-1], m[:, 1:], m[:, :-1]), (d[1:], d[:-1], m[1:], m[:-1])):
        ok = ma & mb & (a > 0) & (b > 0)
        diffs.append(np.abs(a - b)[ok] * 1e3)
    diff = np.concatenate(diffs)
    nz = diff[diff > 1e-9]
    units = np.rint(nz / step).astype(np.int64)
    hist = np.bincount(np.minimum(units, 10), minlength=11)
    on_grid = float(np.mean(np.abs(nz / step - units) < 1e-6)) if len(nz) else float("nan")
    return {"storage_step_mm": step, "n_neighbour_pairs": int(len(diff)), "equal_fraction": float(np.mean(diff <= 1e-9)),
            "smallest_nonzero_neighbour_diff_mm": float(nz.min()) if len(nz) else float("nan"),
            "diff_fraction_on_storage_grid": on_grid,
            "neighbour_diff_hist_steps": {str(i) if i < 10 else ">=10": int(hist[i]) for i in range(1, 11)}}


def _mask_error_distances(measured, model, clean, mask, behind_mm, agree_mm, other_labels):
    mask = mask.astype(bool)
    big = mask & (measured > 0) & (clean > 0) & (measured - clean > behind_mm * 1e-3)
    free = ~mask if other_labels is None else ~mask & ~np.asarray(other_labels, bool)
    small = free & (measured > 0) & (model > 0) & (np.abs(measured - model) <= agree_mm * 1e-3)
    return ndimage.distance_transform_edt(mask)[big], ndimage.distance_transform_edt(~mask)[small]


def _describe_distances(dd: np.ndarray, n_mask: int) -> dict:
    n = int(len(dd))
    if n == 0:
        return {"n": 0, "fraction_of_mask": 0.0, "median_px": 0.0, "p90_px": 0.0, "max_px": 0.0,
                "hist_px": {str(i): 0 for i in range(1, 11)}}
    h = np.bincount(np.minimum(np.ceil(dd - 1e-9).astype(int), 11), minlength=12)
    return {"n": n, "fraction_of_mask": n / n_mask, "median_px": float(np.median(dd)),
            "p90_px": float(np.quantile(dd, 0.9)), "max_px": float(dd.max()),
            "hist_px": {str(i): int(h[i]) for i in range(1, 11)}}


def _boundary_count(mask: np.ndarray) -> int:
    """Mask pixels with a 4-neighbour outside the mask (the image border counts as outside)."""
    m = np.asarray(mask, bool)
    return int((m & ~ndimage.binary_erosion(m, ndimage.generate_binary_structure(2, 1), border_value=0)).sum())


def _mask_error_summary(d_big: np.ndarray, d_small: np.ndarray, n_mask: int, max_px: float, n_boundary: int) -> dict:
    big, small = int((d_big <= max_px).sum()), int((d_small <= max_px).sum())
    return {"max_px": max_px, "n_mask": n_mask, "n_boundary": n_boundary,
            "mean_offset_px": (big - small) / n_boundary if n_boundary else float("nan"),
            "disagreement_px": (big + small) / n_boundary if n_boundary else float("nan"),
            "too_big": _describe_distances(d_big[d_big <= max_px], n_mask),
            "too_small": _describe_distances(d_small[d_small <= max_px], n_mask),
            "far_inside": _describe_distances(d_big[d_big > max_px], n_mask)}


def mask_error_stats(measured: np.ndarray, model: np.ndarray, clean: np.ndarray, mask: np.ndarray,
                     behind_mm: float, agree_mm: float, other_labels: np.ndarray | None = None,
                     max_px: float = 10.0) -> dict:
    """How far the label mask's boundary sits from where the depth says the object is.

    * ``too_big``: mask pixels whose measured depth is more than ``behind_mm`` behind
      ``clean`` (the model depth, nearest-filled over the mask), within ``max_px`` of the
      boundary: the background bleeds into the mask.
    * ``far_inside``: the same kind of pixel farther inside than ``max_px``: not a mask
      error (a hole in the model, a wrong model depth, a sensor artefact), kept apart.
    * ``too_small``: pixels outside the mask (and not in ``other_labels``), within
      ``max_px`` of it, where the model surface is present and the measured depth agrees
      with it within ``agree_mm``: the object is there but not labelled.

    For each: count, fraction of the mask, and the distance in pixels to the other side
    of the mask boundary (Euclidean distance transform: 1 = touching it): median, 90th
    percentile, max and a histogram over 1..10 (pixels rounded up). Summaries over the
    boundary (``n_boundary`` mask pixels with a 4-neighbour outside): ``mean_offset_px``
    = (too big - too small) / n_boundary, the uniform dilation (+) or erosion (-) that
    leaves the same net area wrong, and ``disagreement_px`` = (too big + too small) /
    n_boundary, the width of the band where mask and depth disagree.
    """
    measured, model, clean, mask = _check_same_shape(measured=measured, model=model, clean=clean, mask=mask)
    d_big, d_small = _mask_error_distances(measured, model, clean, mask, behind_mm, agree_mm, other_labels)
    return {"behind_mm": behind_mm, "agree_mm": agree_mm} | _mask_error_summary(
        d_big, d_small, int(mask.sum()), max_px, _boundary_count(mask))


def _check_same_shape(**arrays: np.ndarray) -> list[np.ndarray]:
    out = [np.asarray(a) for a in arrays.values()]
    shapes = {k: a.shape for k, a in zip(arrays, out)}
    if len(set(shapes.values())) != 1 or out[0].ndim != 2:
        raise InputError(f"expected (H, W) images of one shape, got {shapes}")
    return out


# --------------------------------------------------------------------------------------
# whole frames


def frame_statistics(measured: np.ndarray, models: dict[str, np.ndarray], masks: dict[str, np.ndarray],
                     clean: np.ndarray, behind_mm: dict[str, float], edge_jump_mm: float = 20.0,
                     ref_distance_m: float = 1.0, n_boot: int = 400, seed: int = 0, z_min_disparity_m: float = 1.0,
                     agree_sigmas: float = 3.0, mask_max_px: float = 10.0) -> dict:
    """All statistics for each object of a frame and pooled over the objects.

    ``models[name]``/``masks[name]`` are each object's model z-buffer and label mask (the
    masks must not overlap); ``clean`` the scene's proxy clean depth; ``behind_mm[name]``
    the bleeding threshold. Pooled numbers use the pixels of all objects together.
    Bootstrap draws come from ``seed`` + a fixed offset per object and statistic. The
    mask-agreement tolerance is ``agree_sigmas`` robust sigmas of the object's residual
    (at least two storage steps).
    """
    names = list(models)
    if not names:
        raise InputError("no objects given")
    all_labels = np.logical_or.reduce([masks[n] for n in names])
    if sum(int(masks[n].sum()) for n in names) != int(all_labels.sum()):
        raise InputError("object masks overlap")
    quant = quantisation_stats(measured, all_labels)
    q = quant["storage_step_mm"]
    per, d_big, d_small, lps = {}, [], [], []
    pooled_model = np.zeros(measured.shape)
    for i, name in enumerate(names):
        ax = axial_residual_stats(measured, models[name], masks[name], ref_distance_m, q, n_boot, seed + 2 * i)
        r_lp, z_lp = local_plane_residuals(measured, masks[name], 7)
        lps.append((r_lp, z_lp))
        lp = _spread_summary(r_lp, r_lp / (z_lp / ref_distance_m) ** 2, z_lp, ref_distance_m, q, n_boot,
                             seed + 2 * i + 1) | {"window": 7}
        dr = dropout_stats(measured, clean, masks[name], edge_jump_mm)
        agree = max(agree_sigmas * ax["sigma_mm"], 2 * q)
        other = all_labels & ~masks[name]
        me = mask_error_stats(measured, models[name], clean, masks[name], behind_mm[name], agree, other, mask_max_px)
        db, ds = _mask_error_distances(measured, models[name], clean, masks[name], behind_mm[name], agree, other)
        d_big.append(db)
        d_small.append(ds)
        per[name] = {"axial": ax, "local_plane": lp, "dropout": dr, "mask_error": me,
                     "quantisation": quantisation_stats(measured, masks[name])}
        pooled_model = np.where(masks[name], models[name], pooled_model)
    k = 2 * len(names)
    pooled = {"axial": axial_residual_stats(measured, pooled_model, all_labels, ref_distance_m, q, n_boot, seed + k),
              "local_plane": _spread_summary(np.concatenate([r for r, _ in lps]),
                                             np.concatenate([r / (z / ref_distance_m) ** 2 for r, z in lps]),
                                             np.concatenate([z for _, z in lps]), ref_distance_m, q, n_boot,
                                             seed + k + 1) | {"window": 7},
              "dropout": dropout_stats(measured, clean, all_labels, edge_jump_mm),
              "mask_error": _mask_error_summary(np.concatenate(d_big), np.concatenate(d_small), int(all_labels.sum()),
                                                mask_max_px, sum(_boundary_count(masks[n]) for n in names)),
              "quantisation": quant,
              "disparity": disparity_step(measured, z_min_disparity_m, n_boot=min(n_boot, 200), seed=seed + k + 2,
                                         storage_step_m=q * 1e-3)}
    return {"objects": per, "pooled": pooled}


def _poisson_ci(k: int, level: float = 0.95) -> tuple[float, float]:
    from scipy.stats import chi2

    a = (1 - level) / 2
    lo = 0.0 if k == 0 else float(chi2.ppf(a, 2 * k) / 2)
    return lo, float(chi2.ppf(1 - a, 2 * k + 2) / 2)


def recommend(stats: dict, axial_key: str = "axial") -> dict:
    """Map pooled statistics to `NoiseModel` parameters plus ``depth_scale`` and ``mask_error_px``.

    * ``noise_std_mm``: the pooled depth-normalised robust spread of the model residual
      ``stats["pooled"][axial_key]`` (z^2 law at ``ref_distance_m``), corrected for the
      storage step; interval: its bootstrap interval. ``lower_bound`` is the same from
      the local-plane residual, ``at_gt_pose`` from ``axial`` when ``axial_key`` differs.
    * ``edge_dropout``, ``dropout``: pooled `dropout_stats` (binomial intervals), with the
      range over the objects.
    * ``depth_scale``: the storage step in mm. ``disparity_step_mm_at_object_depth`` is
      the z^2-growing step ``c z^2`` at the objects' median depth, when a comb was found.
    * ``mask_error_px``: signed, + means the real label mask is larger than the object
      (dilate a synthetic mask), - smaller (erode): the pooled ``mean_offset_px``. The
      ``ci95`` is a Poisson (exact, 95%) interval of the two pixel counts mapped the
      same way; ``band_px`` is the unsigned ``disagreement_px``, and
      ``median_px``/``p90_px`` how far from the boundary the too-big pixels lie.
    """
    p = stats["pooled"]
    ax, lp, dr, q, me = p[axial_key], p["local_plane"], p["dropout"], p["quantisation"], p["mask_error"]
    key = "depth_std_mm_corrected" if "depth_std_mm_corrected" in ax else "depth_std_mm"
    z = ax["median_z_m"]
    disp = p.get("disparity", {})
    found = disp.get("p_value", 1.0) < 1e-6
    disp_step = disp["c_per_m"] * z * z * 1e3 if found else None
    step = q["storage_step_mm"]
    big, small = me["too_big"], me["too_small"]
    nb = me["n_boundary"]
    (b_lo, b_hi), (s_lo, s_hi) = _poisson_ci(big["n"]), _poisson_ci(small["n"])
    objs = stats.get("objects", {})
    per_edge = [o["dropout"]["edge_dropout"] for o in objs.values()]
    per_drop = [o["dropout"]["dropout"] for o in objs.values()]
    per_std = [o[axial_key][key] for o in objs.values()]
    return {
        "noise_std_mm": {"value": ax[key], "ci95": ax["ci95"][key], "ref_distance_m": ax["ref_distance_m"],
                         "objects_range": [min(per_std), max(per_std)] if per_std else None,
                         "from": f"pooled.{axial_key}.{key}", "at_gt_pose": p["axial"][key],
                         "lower_bound": lp[key], "lower_bound_ci95": lp["ci95"][key],
                         "measured_at_z_m": ax["z_range_m"], "sigma_mm_at_median_z": ax.get("sigma_mm_corrected", ax["sigma_mm"])},
        "edge_dropout": {"value": dr["edge_dropout"], "ci95": dr["ci95"]["edge_dropout"], "edge_jump_mm": dr["edge_jump_mm"],
                         "objects_range": [min(per_edge), max(per_edge)] if per_edge else None},
        "dropout": {"value": dr["dropout"], "ci95": dr["ci95"]["dropout"],
                    "objects_range": [min(per_drop), max(per_drop)] if per_drop else None},
        "depth_scale": {"value": step, "ci95": [step, step], "unit": "mm per PNG unit",
                        "disparity_step_c_per_m": disp.get("c_per_m") if found else None,
                        "disparity_step_c_ci95": disp.get("ci95", {}).get("c_per_m") if found else None,
                        "disparity_step_mm_at_object_depth": disp_step, "object_depth_m": z},
        "mask_error_px": {"value": me["mean_offset_px"], "ci95": [(b_lo - s_hi) / nb, (b_hi - s_lo) / nb],
                          "band_px": me["disagreement_px"], "too_big_n": big["n"], "too_small_n": small["n"],
                          "n_boundary": nb, "too_big_median_px": big["median_px"], "too_big_p90_px": big["p90_px"]},
        "bias_mm": {"value": p["axial"]["bias_mm"], "ci95": p["axial"]["ci95"]["bias_mm"],
                    "note": "not a NoiseModel parameter: pose/model error and sensor offset together"},
    }


def calibrate_ycbv(data_dir: str | Path, frame: str = "000001", n_boot: int = 400, seed: int = 0,
                   edge_jump_mm: float = 20.0, radius_factor: float = 2.0) -> dict:
    """The statistics of the real YCB-Video frame and the recommended parameters.

    Model depths come from each object's ``points.xyz`` at its GT pose
    (`render_model_depth`: convex hull ray cast or surfels). The axial residual is
    measured twice: at the GT pose (``axial``: pose error included) and after a
    point-to-plane ICP correction of the pose (``axial_refined``, `refine_pose`: what
    is left is sensor noise and model-shape error). The recommendation uses the
    refined one. The bleeding threshold of an object is half its smallest
    bounding-box side, capped at 30 mm.
    """
    fr = load_ycbv_frame(data_dir, frame)
    shape = fr.depth.shape
    models, refined, masks, behind, how, corrections = {}, {}, {}, {}, {}, {}
    for name, pts in fr.points.items():
        masks[name] = fr.label == fr.class_ids[name]
        models[name], how[name] = render_model_depth(pts, fr.poses[name], fr.K, shape, radius_factor)
        C = refine_pose(fr.depth, models[name], masks[name], fr.K)
        refined[name], _ = render_model_depth(pts, C @ fr.poses[name], fr.K, shape, radius_factor)
        centre = fr.poses[name][:3, :3] @ pts.mean(axis=0) + fr.poses[name][:3, 3]
        angle = np.degrees(np.arccos(np.clip((np.trace(C[:3, :3]) - 1) / 2, -1.0, 1.0)))
        corrections[name] = {"rotation_deg": float(angle),
                             "centre_shift_mm": float(np.linalg.norm(C[:3, :3] @ centre + C[:3, 3] - centre) * 1e3)}
        ext = pts.max(axis=0) - pts.min(axis=0)
        behind[name] = float(min(30.0, 0.5 * ext.min() * 1e3))
    clean = proxy_clean_depth(fr.depth, {fr.class_ids[n]: models[n] for n in models}, fr.label)
    stats = frame_statistics(fr.depth, models, masks, clean, behind, edge_jump_mm, 1.0, n_boot, seed)
    q = stats["pooled"]["quantisation"]["storage_step_mm"]
    k = 100  # seeds of the refined residuals' bootstraps: seed + 100 + i, apart from frame_statistics' ones
    pooled_model = np.zeros(shape)
    for i, name in enumerate(models):
        stats["objects"][name]["axial_refined"] = axial_residual_stats(fr.depth, refined[name], masks[name], 1.0, q,
                                                                       n_boot, seed + k + i)
        stats["objects"][name]["pose_correction"] = corrections[name]
        pooled_model = np.where(masks[name], refined[name], pooled_model)
    stats["pooled"]["axial_refined"] = axial_residual_stats(fr.depth, pooled_model, np.logical_or.reduce(list(masks.values())),
                                                            1.0, q, n_boot, seed + k + len(models))
    stats["model_coverage_of_mask"] = {n: float(np.mean(models[n][masks[n]] > 0)) for n in models}
    stats["recommended"] = recommend(stats, axial_key="axial_refined")
    stats["method"] = {"frame": frame, "n_boot": n_boot, "seed": seed, "edge_jump_mm": edge_jump_mm,
                       "surfel_radius_factor": radius_factor, "behind_mm": behind, "model_depth": how,
                       "depth_unit_mm": fr.depth_unit_mm, "depth_png": f"data:ycbv/data/{frame}-depth.png"}
    return stats


# --------------------------------------------------------------------------------------
# synthetic frames with known parameters


@dataclasses.dataclass(frozen=True)
class SyntheticFrame:
    """A rendered scene, its noisy quantised depth and the truth it was made with."""

    clean: np.ndarray
    measured: np.ndarray
    ids: np.ndarray
    noise: NoiseModel
    depth_scale_mm: float


def synthetic_frame(noise: NoiseModel, seed: int, depth_scale_mm: float = 1.0, width: int = 320, height: int = 240,
                    plane_z_m: float = 0.9, tilt_deg: float = 30.0, box_side_m: float = 0.12,
                    box_z_m: float = 0.6) -> SyntheticFrame:
    """A tilted plane (id 0, filling most of the view) and a box in front of it (id 1).

    Rendered with `autosynth.geometry.render.render_depth`, then ``noise.apply`` with a
    Generator from ``seed``, then stored as the BOP writer does: rounded to units of
    ``depth_scale_mm``.
    """
    import trimesh

    cam = Camera.from_fov(width, height, 60.0)
    plane = trimesh.creation.box(extents=(1.2, 1.2, 0.002))
    from scipy.spatial.transform import Rotation

    Tp = np.eye(4)
    # tilted about a diagonal axis: depth changes along rows and columns, so the storage
    # rounding error is spread evenly over the step (no row of equal depths)
    Tp[:3, :3] = Rotation.from_rotvec(np.deg2rad(tilt_deg) * np.array([1.0, 0.6, 0.0]) / np.hypot(1.0, 0.6)).as_matrix()
    Tp[:3, 3] = [0.1, 0.0, plane_z_m]
    box = trimesh.creation.box(extents=(box_side_m, box_side_m, box_side_m))
    b = np.deg2rad(25.0)
    Tb = np.eye(4)
    Tb[:3, :3] = [[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]]
    Tb[:3, 3] = [-0.05, 0.02, box_z_m]
    clean, ids = render_depth([plane, box], [Tp, Tb], cam)
    noisy = noise.apply(clean, np.random.default_rng(seed))
    stored = np.round(noisy.astype(np.float64) / (depth_scale_mm * 1e-3)) * depth_scale_mm * 1e-3
    return SyntheticFrame(clean.astype(np.float64), stored, ids, noise, depth_scale_mm)


def fit_synthetic(frame: SyntheticFrame, n_boot: int = 200, seed: int = 0, mask_dilate_px: int = 0) -> dict:
    """`frame_statistics` on a `SyntheticFrame`, the way `calibrate_ycbv` treats the real frame.

    Objects ``plane`` (label 1) and ``box`` (label 2); the model depth of each is the
    clean render on its pixels, and the clean depth for the edge definition is
    `proxy_clean_depth` of the label image, as for the real frame. ``mask_dilate_px``
    grows the box's label by that many pixels (4-connected) to test the mask-error
    estimator. Returns the statistics and the `recommend` mapping, to compare with
    ``frame.noise`` and ``frame.depth_scale_mm``.
    """
    label = np.zeros(frame.ids.shape, dtype=np.int64)
    label[frame.ids == 0] = 1
    box = frame.ids == 1
    if mask_dilate_px:
        box = ndimage.binary_dilation(box, ndimage.generate_binary_structure(2, 1), iterations=mask_dilate_px)
    label[box] = 2
    models = {name: np.where(frame.ids == i, frame.clean, 0.0) for name, i in (("plane", 0), ("box", 1))}
    masks = {"plane": label == 1, "box": label == 2}
    clean = proxy_clean_depth(frame.measured, {1: models["plane"], 2: models["box"]}, label)
    stats = frame_statistics(frame.measured, models, masks, clean, {"plane": 30.0, "box": 30.0},
                             frame.noise.edge_jump_mm, frame.noise.ref_distance_m, n_boot, seed)
    stats["recommended"] = recommend(stats)
    return stats


def table_rows(stats: dict, names: Sequence[str] | None = None) -> list[list]:
    """One row per object and a pooled row (the columns of `TABLE_HEADER`), for printing."""

    def ci(d: dict, key: str, fmt: str) -> str:
        lo, hi = d["ci95"][key]
        return f"{d[key]:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"

    rows = []
    names = list(stats["objects"]) if names is None else list(names)
    for name, s in [*((n, stats["objects"][n]) for n in names), ("pooled", stats["pooled"])]:
        ax, dr, me = s["axial"], s["dropout"], s["mask_error"]
        ref = s.get("axial_refined", ax)
        key = "depth_std_mm_corrected" if "depth_std_mm_corrected" in ax else "depth_std_mm"
        skey = "sigma_mm_corrected" if "sigma_mm_corrected" in ax else "sigma_mm"
        rows.append([name, ax["n"], f"{ax['median_z_m']:.3f}", ci(ax, "bias_mm", "+.2f"), ci(ax, skey, ".2f"),
                     ci(ref, skey, ".2f"), ci(ref, key, ".2f"), f"{s['local_plane'][key]:.2f}",
                     f"{ref['outlier_fraction']:.3f}",
                     f"{dr['no_return_edge']:.3f} ({dr['n_edge']})", f"{dr['no_return_interior']:.4f} ({dr['n_interior']})",
                     ci(dr, "edge_dropout", ".3f"),
                     f"{me['too_big']['n']} / {me['too_big']['median_px']:.1f} / {me['too_big']['p90_px']:.1f}",
                     f"{me['too_small']['n']} / {me['too_small']['median_px']:.1f} / {me['too_small']['p90_px']:.1f}",
                     f"{me['mean_offset_px']:+.3f} ({me['n_boundary']})"])
    return rows


TABLE_HEADER = ["object", "n px", "median z (m)", "bias mm (GT pose)", "sigma mm (GT pose)", "sigma mm (refined)",
                "std@1m mm (refined)", "std@1m local plane", ">3 sigma (refined)", "no-return edge (n)",
                "no-return interior (n)", "edge_dropout", "too big: n / med px / p90", "too small: n / med px / p90",
                "mask offset px (boundary n)"]
