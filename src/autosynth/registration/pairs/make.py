"""One registration training pair: full model cloud, rendered partial view, ground-truth pose.

A pair is made from one mesh (a synthetic shape, a ModelNet-style mesh, a real object
model, normalised by `meshes.normalise_mesh`) the way BPNet makes its training data:

* the mesh is centred (bounding-box centre) and scaled to the unit sphere, then scaled
  to an object size drawn from ``object_size`` (diameter in metres, default 0.05-0.3 m,
  the range of BOP objects);
* **source** = points sampled uniformly on the whole surface (area-weighted, trimesh),
  voxel-downsampled (Open3D) and subsampled to ``source_points``, in the object frame;
* the object is placed in front of a pinhole camera with a random orientation
  (uniform on SO(3) up to ``max_rotation_deg``) at a distance where its projected
  diameter covers ``image_fill`` of the image width, plus a random lateral offset that
  keeps it in view;
* **target** = the depth map ray-cast by Open3D (`autosynth.geometry.render`),
  back-projected to camera-frame points (what a depth camera sees: the visible side
  only), optional Gaussian sensor noise (``noise_std`` metres, isotropic), voxel
  downsampling, subsampling to ``target_points``, and optional outliers (a fraction
  ``outlier_ratio`` of the target points replaced by uniform points in the target's
  bounding box enlarged by 20%);
* **the sensor of the evaluation scenes** (`autosynth.geometry.sensor`, the keys and
  code `render-bop` uses, calibrated in docs/sensor.md), when any of its keys is set:
  ``occluders`` random boxes (sides 0.2-0.5 of the object diameter) between the camera and
  the object, hiding part of it; depth noise growing with z^2 (``noise_std_mm`` at 1 m),
  dropout at depth edges (``edge_dropout``) and anywhere (``dropout``), quantisation to
  ``depth_scale`` mm; and a segmentation mask that is the object's visible pixels grown
  or shrunk by up to ``mask_error_px`` pixels (a grown mask takes in occluder and
  flying-pixel depth, as real masks rendered from slightly wrong poses do);
* **pose** = ``T_target_from_source`` = ``T_cam_from_obj`` (4x4 float64, metres).

Intrinsics: a square ``image_size`` x ``image_size`` image (default 320 x 320 as in
the reference pipeline) with horizontal field of view ``fov_deg`` (default 50 deg:
fx = fy = 160 / tan(25 deg) = 343.1 px, cx = cy = 159.5 for 320 px).

Everything random comes from one `numpy.random.Generator`; `datasets.PairDataset`
derives it from ``(seed, split, index)``, so pair ``i`` is the same in any DataLoader worker.
Voxel sizes are fractions of the object radius, so the point density on the object
does not depend on its metric size.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ...errors import InputError
from ...geometry.render import Camera, backproject, render_depth
from ...geometry.rotations import random_rotation
from ...geometry.sensor import NoiseModel, quantise
from ..base import dataclass_from_kwargs
from ..resampling import subsample, voxel_downsample


@dataclasses.dataclass(frozen=True)
class PairConfig:
    """Sizes and ranges of pair generation (the ``registration.pairs`` preset section).

    Attributes:
        source_points: points in the source (model) cloud.
        target_points: points in the target (observed) cloud.
        image_size: width = height of the rendered depth image, pixels.
        fov_deg: horizontal field of view of the camera, degrees.
        object_size: (min, max) object diameter in metres, drawn uniformly.
        image_fill: (min, max) fraction of the image width covered by the object diameter.
        max_rotation_deg: bound on the rotation angle of the object in the camera frame
            (180 = uniform on SO(3)).
        voxel: voxel size for downsampling, as a fraction of the object radius (0 = off).
        source_dense: surface samples drawn before downsampling the source (>= source_points).
        noise_std: standard deviation of Gaussian sensor noise on target points, metres.
        outlier_ratio: fraction of target points replaced by uniform outliers.
        min_visible: fewest back-projected pixels accepted; otherwise the pose is redrawn
            (BOP pairs: instances with fewer observed points are skipped).
        min_visib_fract: BOP pairs only: instances less visible than this
            (``visib_fract`` of ``scene_gt_info.json``) are skipped.
        noise_std_mm, edge_dropout, dropout: the depth sensor model
            (`autosynth.geometry.sensor.NoiseModel`, the keys of ``eval.render``); 0 = off.
        depth_scale: depth quantisation step, mm (0 = off; BOP's LM/TUD-L PNGs: 1.0 / 0.1).
        occluders: random boxes between the camera and the object.
        mask_error_px: the object mask is dilated or eroded (equally likely) by a uniform
            0..mask_error_px pixels before back-projection.
    """

    source_points: int = 1024
    target_points: int = 768
    image_size: int = 320
    fov_deg: float = 50.0
    object_size: tuple[float, float] = (0.05, 0.3)
    image_fill: tuple[float, float] = (0.3, 0.6)
    max_rotation_deg: float = 180.0
    voxel: float = 0.035
    source_dense: int = 8192
    noise_std: float = 0.0
    outlier_ratio: float = 0.0
    min_visible: int = 64
    min_visib_fract: float = 0.1
    noise_std_mm: float = 0.0
    edge_dropout: float = 0.0
    dropout: float = 0.0
    depth_scale: float = 0.0
    occluders: int = 0
    mask_error_px: int = 0

    def __post_init__(self) -> None:
        for name in ("source_points", "target_points", "image_size", "source_dense", "min_visible"):
            if int(getattr(self, name)) <= 0:
                raise InputError(f"registration.pairs.{name} must be positive, got {getattr(self, name)}")
        if self.source_points < 8 or self.target_points < 8:
            raise InputError("registration.pairs.source_points and target_points must be >= 8")
        for name in ("object_size", "image_fill"):
            lo, hi = getattr(self, name)
            if not (0 < lo <= hi):
                raise InputError(f"registration.pairs.{name} must be 0 < min <= max, got {[lo, hi]}")
        if not (0 < self.fov_deg < 170):
            raise InputError(f"registration.pairs.fov_deg must be in (0, 170), got {self.fov_deg}")
        if not (0 <= self.outlier_ratio < 1) or self.noise_std < 0 or self.voxel < 0:
            raise InputError("registration.pairs: need 0 <= outlier_ratio < 1, noise_std >= 0, voxel >= 0")
        if not (0 <= self.min_visib_fract <= 1):
            raise InputError(f"registration.pairs.min_visib_fract must be in [0, 1], got {self.min_visib_fract}")
        if not (self.noise_std_mm >= 0 and 0 <= self.edge_dropout <= 1 and 0 <= self.dropout < 1
                and self.depth_scale >= 0 and int(self.occluders) >= 0 and int(self.mask_error_px) >= 0):
            raise InputError("registration.pairs sensor keys: need noise_std_mm >= 0, 0 <= edge_dropout <= 1, "
                             "0 <= dropout < 1, depth_scale >= 0, occluders >= 0, mask_error_px >= 0")
        if not (0 <= self.max_rotation_deg <= 180):
            raise InputError(f"registration.pairs.max_rotation_deg must be in [0, 180], got {self.max_rotation_deg}")

    @classmethod
    def from_config(cls, section: dict[str, Any] | None) -> PairConfig:
        """Build from the ``registration.pairs`` dict (unknown keys are an error)."""
        section = dict(section or {})
        for k in ("object_size", "image_fill"):
            if k in section:
                v = section[k]
                if not (isinstance(v, (list, tuple)) and len(v) == 2):
                    raise InputError(f"registration.pairs.{k} must be [min, max], got {v!r}")
                section[k] = (float(v[0]), float(v[1]))
        return dataclass_from_kwargs(cls, section, "registration.pairs key")

    def camera(self) -> Camera:
        return Camera.from_fov(self.image_size, self.image_size, self.fov_deg)

    @property
    def noise(self) -> NoiseModel:
        return NoiseModel.from_config(vars(self), NoiseModel.none())

    @property
    def sensor(self) -> bool:
        """Is any part of the sensor model on? (Off, pairs are made exactly as before it existed.)"""
        return self.noise.active or self.depth_scale > 0 or int(self.occluders) > 0 or int(self.mask_error_px) > 0


@dataclasses.dataclass
class Pair:
    """One registration example.

    Attributes:
        source: (N, 3) float32 model points in the object frame, metres.
        target: (M, 3) float32 observed points in the camera frame, metres.
        pose: (4, 4) float64 ``T_target_from_source`` (= ``T_cam_from_obj``).
        info: scalars: ``scale`` (object radius, m), ``visible`` (back-projected pixels),
            ``mesh_index``.
        features: None, or (source (N, F), target (M, F)) float32 point features computed
            on the dense clouds (networks with ``features: fpfh_dense``, `models.DenseFeatures`).
    """

    source: np.ndarray
    target: np.ndarray
    pose: np.ndarray
    info: dict[str, Any] = dataclasses.field(default_factory=dict)
    features: tuple[np.ndarray, np.ndarray] | None = None


def sample_source(mesh, n: int, dense: int, voxel: float, rng: np.random.Generator, with_dense: bool = False):
    """(n, 3) float64 points uniform on the whole surface of ``mesh`` (and, with
    ``with_dense``, the ``dense`` surface samples they were thinned from)."""
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, max(int(dense), n), seed=rng)
    pts = np.asarray(pts, dtype=np.float64)
    down = voxel_downsample(pts, voxel)
    out = subsample(down if len(down) >= n else pts, n, rng)
    return (out, pts) if with_dense else out


def _occluder_boxes(T: np.ndarray, r: float, count: int, rng: np.random.Generator):
    """``count`` boxes (sides 0.2-0.5 of the diameter 2r, random orientation) between the camera
    and the object at ``T``: each centred 0.1-0.5 of the object's distance in front of its
    near side, laterally within 1.2 r of its centre line, so it hides part of the view."""
    import trimesh

    boxes, poses = [], []
    z = float(T[2, 3])
    for _ in range(count):
        side = rng.uniform(0.2, 0.5, 3) * 2.0 * r
        gap = rng.uniform(0.1, 0.5) * max(z - r, 1e-3)
        zc = max(z - r - gap, 0.5 * (z - r))  # never behind the object's near side nor at the camera
        P = np.eye(4)
        P[:3, :3] = random_rotation(rng)
        P[:3, 3] = [T[0, 3] * zc / z + rng.uniform(-1.2, 1.2) * r, T[1, 3] * zc / z + rng.uniform(-1.2, 1.2) * r, zc]
        boxes.append(trimesh.creation.box(extents=side))
        poses.append(P)
    return boxes, poses


def _grow_or_shrink(mask: np.ndarray, px: int, rng: np.random.Generator) -> np.ndarray:
    """``mask`` dilated or eroded (equally likely) by a uniform 0..px pixels (square structuring element)."""
    from scipy import ndimage

    k = int(rng.integers(0, px + 1)) if px > 0 else 0
    grow = bool(rng.random() < 0.5)
    if k == 0:
        return mask
    op = ndimage.binary_dilation if grow else ndimage.binary_erosion
    return op(mask, structure=np.ones((3, 3), bool), iterations=k)


def _sensed_view(scaled, T: np.ndarray, r: float, cam: Camera, cfg: PairConfig, rng: np.random.Generator) -> np.ndarray:
    """Observed points of the object at ``T`` through the sensor model: occluders, noise,
    edge and random dropout, quantisation, an imperfect mask (see the module docstring)."""
    boxes, poses = _occluder_boxes(T, r, int(cfg.occluders), rng)
    depth, ids = render_depth([scaled, *boxes], [T, *poses], cam)
    depth = quantise(cfg.noise.apply(depth, rng), cfg.depth_scale)
    mask = _grow_or_shrink(ids == 0, int(cfg.mask_error_px), rng)
    return backproject(depth, cam, mask & (depth > 0))


def make_pair(mesh, rng: np.random.Generator, cfg: PairConfig, max_tries: int = 20, mesh_index: int = -1,
              features=None) -> Pair:
    """One pair (full source, rendered partial target, pose) from a unit-sphere mesh.

    Args:
        mesh: `trimesh.Trimesh`, centred and inside the unit sphere (`normalise_mesh`).
        rng: the only source of randomness.
        cfg: sizes and ranges.
        features: None, or a callable ``(source_dense, target_dense, source, target,
            radius) -> (fs, ft)`` (`models.DenseFeatures`) filling `Pair.features` from the
            dense clouds: the ``source_dense`` surface samples and at most as many of the
            noisy observed points (a seeded subset, as `autosynth.bop.BopDataset` keeps at test time).
    Raises:
        InputError when no pose in ``max_tries`` shows ``cfg.min_visible`` pixels.
    """
    import trimesh

    size = rng.uniform(*cfg.object_size)  # diameter, m
    r = 0.5 * size
    scaled = trimesh.Trimesh(vertices=np.asarray(mesh.vertices) * r, faces=mesh.faces, process=False)
    cam = cfg.camera()
    f = cam.K[0, 0]
    half = 0.5 * cfg.image_size
    for _ in range(max_tries):
        R = random_rotation(rng, cfg.max_rotation_deg)
        fill = rng.uniform(*cfg.image_fill)
        z = f * size / (fill * cfg.image_size)  # projected diameter = fill * width
        # lateral offset that keeps the bounding sphere inside the image
        slack = max(half - 0.5 * fill * cfg.image_size, 0.0) * z / f
        xy = rng.uniform(-slack, slack, size=2)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = [xy[0], xy[1], z]
        if cfg.sensor:
            pts = _sensed_view(scaled, T, r, cam, cfg, rng)
        else:
            depth, _ = render_depth([scaled], [T], cam)
            pts = backproject(depth, cam)
        if len(pts) >= cfg.min_visible:
            break
    else:
        raise InputError(f"mesh {mesh_index}: fewer than {cfg.min_visible} visible pixels in {max_tries} random views")
    visible = len(pts)
    if cfg.noise_std > 0:
        pts = pts + rng.normal(0.0, cfg.noise_std, size=pts.shape)
    down = voxel_downsample(pts, cfg.voxel * r)
    target = subsample(down if len(down) >= min(cfg.target_points, cfg.min_visible) else pts, cfg.target_points, rng)
    n_out = int(round(cfg.outlier_ratio * cfg.target_points))
    if n_out:
        lo, hi = target.min(0), target.max(0)
        pad = 0.1 * (hi - lo) + 1e-6
        idx = rng.choice(cfg.target_points, size=n_out, replace=False)
        target[idx] = rng.uniform(lo - pad, hi + pad, size=(n_out, 3))
    if features is None:
        source = sample_source(scaled, cfg.source_points, cfg.source_dense, cfg.voxel * r, rng)
        feats = None
    else:
        source, source_dense = sample_source(scaled, cfg.source_points, cfg.source_dense, cfg.voxel * r, rng, with_dense=True)
        target_dense = subsample(pts, min(len(pts), cfg.source_dense), rng)
        feats = tuple(f.astype(np.float32) for f in features(source_dense, target_dense, source, target, r))
    return Pair(
        source=source.astype(np.float32),
        target=target.astype(np.float32),
        pose=T,
        info={"scale": float(r), "visible": int(visible), "mesh_index": int(mesh_index)},
        features=feats,
    )
