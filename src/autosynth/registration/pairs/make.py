"""Registration training pairs: full model cloud, rendered partial view, ground-truth pose.

A pair is made from one mesh (a synthetic shape, a ModelNet-style mesh, a real object
model) the way BPNet makes its training data:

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
* **pose** = ``T_target_from_source`` = ``T_cam_from_obj`` (4x4 float64, metres).

Intrinsics: a square ``image_size`` x ``image_size`` image (default 320 x 320 as in
the reference pipeline) with horizontal field of view ``fov_deg`` (default 50 deg:
fx = fy = 160 / tan(25 deg) = 343.1 px, cx = cy = 159.5 for 320 px).

Everything random comes from one `numpy.random.Generator`; `PairDataset` derives it
from ``(seed, split, index)``, so pair ``i`` is the same in any DataLoader worker.
Voxel sizes are fractions of the object radius, so the point density on the object
does not depend on its metric size.

**Pairs from a BOP split** (``bop:ROOT/DATASET/SPLIT``, e.g. a training split written by
``autosynth render-bop --split train`` or a real ``train_real`` / ``train_primesense``
folder): `BopPairDataset`. Each annotated instance at least ``min_visib_fract`` visible
(``scene_gt_info.json``; instances without that file are kept) with at least
``min_visible`` observed points is one item: target = the measured depth inside its
visible mask back-projected with ``cam_K`` (`autosynth.bop.BopDataset.instance`, the
reader the evaluation uses), source = ``source_dense`` points sampled on the object model
(mm -> metres, the model's own frame), pose = the GT ``T_cam_from_model`` in metres. Both
clouds are resampled to ``source_points`` / ``target_points`` exactly as the Registrar
does at test time (`models.resample_pair`: voxel = ``voxel`` x object radius), with a
seed derived from ``(seed, split, index)``. Real objects keep their real size and pose:
``object_size``, ``image_fill``, ``max_rotation_deg``, ``noise_std`` and
``outlier_ratio`` do not apply.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ... import seeding
from ...errors import InputError
from ...geometry.render import Camera, backproject
from ...geometry.render import render_depth as _render_scene

MESH_EXTENSIONS = (".off", ".obj", ".ply", ".stl")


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
        if not (0 <= self.max_rotation_deg <= 180):
            raise InputError(f"registration.pairs.max_rotation_deg must be in [0, 180], got {self.max_rotation_deg}")

    @classmethod
    def from_config(cls, section: dict[str, Any] | None) -> PairConfig:
        """Build from the ``registration.pairs`` dict (unknown keys are an error)."""
        section = dict(section or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(section) - names)
        if unknown:
            raise InputError(f"registration.pairs: unknown keys {unknown}; valid: {sorted(names)}")
        for k in ("object_size", "image_fill"):
            if k in section:
                v = section[k]
                if not (isinstance(v, (list, tuple)) and len(v) == 2):
                    raise InputError(f"registration.pairs.{k} must be [min, max], got {v!r}")
                section[k] = (float(v[0]), float(v[1]))
        return cls(**section)

    def camera(self) -> Camera:
        return Camera.from_fov(self.image_size, self.image_size, self.fov_deg)


@dataclasses.dataclass
class Pair:
    """One registration example.

    Attributes:
        source: (N, 3) float32 model points in the object frame, metres.
        target: (M, 3) float32 observed points in the camera frame, metres.
        pose: (4, 4) float64 ``T_target_from_source`` (= ``T_cam_from_obj``).
        info: scalars: ``scale`` (object radius, m), ``visible`` (back-projected pixels),
            ``mesh_index``.
    """

    source: np.ndarray
    target: np.ndarray
    pose: np.ndarray
    info: dict[str, Any] = dataclasses.field(default_factory=dict)


# --------------------------------------------------------------------------- meshes
def normalize_mesh(mesh, what: str = "mesh"):
    """A copy of ``mesh`` centred on its bounding-box centre and scaled into the unit sphere."""
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        raise InputError(f"{what}: expected a triangle mesh, got {type(mesh).__name__}")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    if len(v) < 3 or len(f) < 1:
        raise InputError(f"{what}: mesh has {len(v)} vertices and {len(f)} faces, need a surface")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{what}: mesh has non-finite vertex coordinates")
    from ...geometry.sampling import normalize_unit_sphere

    try:
        centre, r = normalize_unit_sphere(v)  # the same normalisation as synthetic shapes
    except ValueError:
        raise InputError(f"{what}: mesh is degenerate (all vertices coincide)") from None
    m = trimesh.Trimesh(vertices=(v - centre) / r, faces=f, process=False)
    if not float(m.area) > 0:
        raise InputError(f"{what}: mesh has zero surface area")
    return m


def simplify_mesh(mesh, max_faces: int):
    """Quadric decimation (Open3D) of meshes with more than ``max_faces`` faces.

    Ray casting cost grows with the face count; real object models (100k+ faces) are
    reduced so pair generation stays fast. Meshes at or under the limit are returned as is.
    """
    import trimesh

    from ..._o3d import o3d

    if max_faces <= 0 or len(mesh.faces) <= max_faces:
        return mesh
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
                                  o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)))
    m = m.simplify_quadric_decimation(target_number_of_triangles=int(max_faces))
    out = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.triangles), process=False)
    return out if len(out.faces) and float(out.area) > 0 else mesh


def load_mesh_file(path: str | os.PathLike, max_faces: int = 20000):
    """Load one mesh file (OFF/OBJ/PLY/STL) as a single normalised `trimesh.Trimesh`
    (decimated to at most ``max_faces`` faces, 0 = keep all)."""
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise InputError("mesh file not found", p)
    try:
        mesh = trimesh.load(p, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types on malformed files
        raise InputError(f"cannot read mesh: {type(e).__name__}: {e}", p) from None
    return simplify_mesh(normalize_mesh(mesh, what=str(p)), max_faces)


def mesh_files(folder: str | os.PathLike) -> list[Path]:
    """Every *.off/*.obj/*.ply/*.stl below ``folder``, sorted (deterministic order)."""
    d = Path(folder)
    return sorted(p for p in d.rglob("*") if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS)


def load_training_meshes(data: str | os.PathLike, num_shapes: int, seed: int) -> list:
    """Meshes (normalised to the unit sphere) for pair generation from ``data``.

    ``data`` is one of: a dataset file ``D.h5`` written by `autosynth generate` (its
    shape specs are rebuilt into meshes; the first ``num_shapes``), a folder of mesh
    files (ModelNet style, searched recursively; at most ``num_shapes``, evenly spread
    over the sorted list), or a ``POLICY.json`` (``num_shapes`` shapes generated with
    ``seed``).
    """
    p = Path(data)
    if not p.exists():
        raise InputError("training data not found (expected D.h5, a mesh folder or POLICY.json)", p)
    if int(num_shapes) <= 0:
        raise InputError(f"num_shapes must be positive, got {num_shapes}")
    if p.is_dir():
        files = mesh_files(p)
        if not files:
            raise InputError(f"no mesh files ({', '.join(MESH_EXTENSIONS)}) below this folder, and it is not a BOP "
                             "split (NNNNNN/scene_gt.json scene folders beside ../models/models_info.json; "
                             "bop:ROOT/DATASET/SPLIT says why not)", p)
        if len(files) > num_shapes:
            pick = np.linspace(0, len(files) - 1, int(num_shapes)).round().astype(int)
            files = [files[i] for i in pick]
        meshes, skipped = [], []
        for f in files:
            try:
                meshes.append(load_mesh_file(f))
            except InputError as e:  # e.g. a point-cloud PLY or triangle strips trimesh cannot read
                skipped.append(str(e))
        if skipped:
            import warnings

            warnings.warn(f"skipped {len(skipped)} of {len(files)} files that hold no readable triangle mesh: "
                          + "; ".join(skipped[:5]), stacklevel=2)
        if not meshes:
            raise InputError(f"none of the {len(files)} mesh files below this folder holds a readable triangle mesh", p)
        return meshes
    suffix = p.suffix.lower()
    if suffix in (".h5", ".hdf5"):
        from ...synth import build_mesh, read_dataset

        ds = read_dataset(p)
        specs = getattr(ds, "specs", None)
        if not specs:
            raise InputError("dataset holds no shape specs, so its meshes cannot be rebuilt "
                             "(regenerate it with autosynth generate)", p)
        union = str(ds.attrs.get("union", "fast"))  # rebuild the shapes the way they were generated
        return [normalize_mesh(build_mesh(s, union=union), what=f"{p} shape {i}")
                for i, s in enumerate(list(specs)[: int(num_shapes)])]
    if suffix == ".json":
        from ...policy import Policy
        from ...synth import generate_meshes

        policy = Policy.load(p)
        return [normalize_mesh(m, what=f"{p} shape {i}") for i, m in enumerate(generate_meshes(policy, int(num_shapes), int(seed)))]
    if suffix in MESH_EXTENSIONS:
        return [load_mesh_file(p)]
    raise InputError(f"unsupported training data {p.suffix!r}: expected D.h5, a mesh folder or POLICY.json", p)


# ----------------------------------------------------------------------- geometry
def random_rotation(rng: np.random.Generator, max_deg: float = 180.0) -> np.ndarray:
    """(3, 3) rotation: uniform on SO(3) when ``max_deg >= 180``, else a uniform axis and
    an angle uniform in [0, max_deg]."""
    from scipy.spatial.transform import Rotation

    if max_deg >= 180.0:
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        return Rotation.from_quat(q).as_matrix()
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(0.0, max_deg))
    return Rotation.from_rotvec(axis * angle).as_matrix()


def render_depth(mesh, K: np.ndarray, width: int, height: int, T_cam_from_obj: np.ndarray) -> np.ndarray:
    """(H, W) float32 depth (camera z, mesh units; 0 = no hit) of one mesh posed in a camera."""
    depth, _ = _render_scene([mesh], [np.asarray(T_cam_from_obj, dtype=np.float64)], Camera(K, width, height))
    return depth


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Open3D voxel-grid downsampling (voxel centroids), returned in sorted (x, y, z) order
    so the result does not depend on hash-map iteration order."""
    from ..._o3d import o3d

    pts = np.asarray(points, dtype=np.float64)
    if voxel <= 0 or len(pts) == 0:
        return pts
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    out = np.asarray(pcd.voxel_down_sample(voxel_size=float(voxel)).points)
    order = np.lexsort((out[:, 2], out[:, 1], out[:, 0]))
    return out[order]


def subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of ``points`` chosen at random (with replacement only when too few)."""
    idx = rng.choice(len(points), size=n, replace=len(points) < n)
    return points[idx]


def sample_source(mesh, n: int, dense: int, voxel: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float64 points uniform on the whole surface of ``mesh``."""
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, max(int(dense), n), seed=rng)
    pts = np.asarray(pts, dtype=np.float64)
    down = voxel_downsample(pts, voxel)
    return subsample(down if len(down) >= n else pts, n, rng)


def make_pair(mesh, rng: np.random.Generator, cfg: PairConfig, max_tries: int = 20, mesh_index: int = -1) -> Pair:
    """One pair (full source, rendered partial target, pose) from a unit-sphere mesh.

    Args:
        mesh: `trimesh.Trimesh`, centred and inside the unit sphere (`normalize_mesh`).
        rng: the only source of randomness.
        cfg: sizes and ranges.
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
        depth = render_depth(scaled, cam.K, cam.width, cam.height, T)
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
    source = sample_source(scaled, cfg.source_points, cfg.source_dense, cfg.voxel * r, rng)
    return Pair(
        source=source.astype(np.float32),
        target=target.astype(np.float32),
        pose=T,
        info={"scale": float(r), "visible": int(visible), "mesh_index": int(mesh_index)},
    )


# ------------------------------------------------------------------------ datasets
class _PairStream:
    """A map-style dataset of pairs made on the fly: subclasses define ``pair(i)``.

    Items are dicts of tensors: ``source`` (N,3) float32, ``target`` (M,3) float32,
    ``pose`` (4,4) float64, ``scale`` () float64.
    """

    length: int

    def _init_stream(self, sources: Sequence, what: str, cfg: PairConfig, seed: int, split: str,
                     length: int) -> list:
        """Common state: the pair config, the (seed, split) stream and the exposed length;
        returns ``sources`` as a list, refusing an empty one."""
        if len(sources) == 0:
            raise InputError(f"no {what} to make registration pairs from")
        self.cfg = cfg
        self.seed = int(seed)
        self.split = split
        self.length = int(length)
        return list(sources)

    def __len__(self) -> int:
        return self.length

    def pair(self, i: int) -> Pair:  # pragma: no cover - abstract
        raise NotImplementedError

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        p = self.pair(i)
        return {
            "source": torch.from_numpy(p.source),
            "target": torch.from_numpy(p.target),
            "pose": torch.from_numpy(p.pose),
            "scale": torch.tensor(p.info["scale"], dtype=torch.float64),
        }


class PairDataset(_PairStream):
    """Pairs made on the fly, deterministic per ``(seed, split, index)``.

    Pair ``i`` uses mesh ``i % len(meshes)`` and the generator ``seeding.rng(seed,
    split, i)``, so it is identical whichever DataLoader worker makes it. ``length``
    is the number of distinct indices exposed (the training loop asks for fresh
    indices at every step).
    """

    def __init__(self, meshes: Sequence, cfg: PairConfig, seed: int, split: str = "train", length: int = 10**9):
        self.meshes = self._init_stream(meshes, "meshes", cfg, seed, split, length)

    def pair(self, i: int) -> Pair:
        m = int(i) % len(self.meshes)
        return make_pair(self.meshes[m], seeding.rng(self.seed, self.split, int(i)), self.cfg, mesh_index=m)


# ---------------------------------------------------------------- BOP training splits
BOP_PREFIX = "bop:"


@dataclasses.dataclass(frozen=True)
class BopSplit:
    """A BOP split folder ``root/dataset/split``."""

    root: Path
    dataset: str
    split: str

    @property
    def path(self) -> Path:
        return self.root / self.dataset / self.split

    def __str__(self) -> str:
        return f"{BOP_PREFIX}{self.path}"


def _scene_folders(p: Path) -> list[Path]:
    return sorted(c for c in p.iterdir() if c.is_dir() and c.name.isdigit())


def is_bop_split(p: str | os.PathLike) -> bool:
    """Does folder ``p`` look like a BOP split (``../models/models_info.json`` and scene
    folders ``NNNNNN/`` holding ``scene_gt.json``)?"""
    p = Path(p)
    return (p.is_dir() and (p.parent / "models" / "models_info.json").is_file()
            and any((c / "scene_gt.json").is_file() for c in _scene_folders(p)))


def parse_bop_split(data: str | os.PathLike) -> BopSplit | None:
    """The BOP split named by ``data``, or None when ``data`` is other training data.

    ``bop:ROOT/DATASET/SPLIT`` (``bop:data:REL`` for the shared data folder) must name a
    BOP split: anything else is an `InputError` saying what is missing. A plain path is
    taken as a BOP split when it unambiguously is one (`is_bop_split`: a split folder
    holds no mesh files, only depth and masks).
    """
    from ...paths import resolve_data_path

    s = str(data)
    if not s.startswith(BOP_PREFIX):
        p = Path(s)
        return BopSplit(p.parent.parent, p.parent.name, p.name) if is_bop_split(p) else None
    p = resolve_data_path(s[len(BOP_PREFIX):])
    what = "bop: training data must name a BOP split folder ROOT/DATASET/SPLIT"
    if not p.is_dir():
        raise InputError(f"{what}; this folder does not exist", p)
    if (p / "models" / "models_info.json").is_file():
        splits = sorted(c.name for c in p.iterdir() if c.is_dir() and not c.name.startswith(".")
                        and c.name not in ("models", "models_eval"))
        raise InputError(f"{what}; this is a BOP dataset folder, name one of its splits "
                         f"({', '.join(splits) or 'none found'}), e.g. bop:{p}/train", p)
    if not (p.parent / "models" / "models_info.json").is_file():
        raise InputError(f"{what}; {p.parent / 'models' / 'models_info.json'} (the dataset's object models) "
                         "is missing", p)
    scenes = _scene_folders(p)
    if not scenes:
        raise InputError(f"{what}; it holds no scene folders (NNNNNN/ with scene_gt.json, scene_camera.json, "
                         "depth/, mask_visib/)", p)
    for sc in scenes:
        for name in ("scene_gt.json", "scene_camera.json"):
            if not (sc / name).is_file():
                raise InputError(f"{what}; scene folder lacks {name}", sc)
    from ...bop import check_bop_root

    check_bop_root(p.parent.parent, p.parent.name, p.name)
    return BopSplit(p.parent.parent, p.parent.name, p.name)


@dataclasses.dataclass
class BopItem:
    """One annotated instance of a BOP split, kept in memory for pair making (metres)."""

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    observed: np.ndarray
    pose: np.ndarray
    visib_fract: float


def load_bop_items(split: BopSplit, cfg: PairConfig, seed: int, progress: bool = False):
    """(items, model points {obj_id: (source_dense, 3) metres}) of every usable instance.

    An instance is used when its ``visib_fract`` is at least ``cfg.min_visib_fract`` (or
    unknown: no ``scene_gt_info.json``) and at least ``cfg.min_visible`` observed points
    remain after `BopDataset.instance`'s depth-outlier cut; at most ``source_dense``
    observed points are kept (seeded subset).
    """
    from ...bop import BopDataset

    ds = BopDataset(split.root, split.dataset, split.split, model_points=cfg.source_dense,
                    max_observed=cfg.source_dense, seed=seed, targets="all")
    todo = []
    for s in ds.scene_ids:
        for im, gts in sorted(ds.scene_gt(s).items()):
            todo += [(s, im, g) for g in gts if not (g.visib_fract < cfg.min_visib_fract)]  # nan = unknown: kept
    items: list[BopItem] = []
    from rich.console import Console
    from rich.progress import Progress

    with Progress(transient=True, disable=not progress, console=Console(stderr=True)) as bar:
        task = bar.add_task(f"reading {split.dataset}/{split.split}", total=len(todo))
        for s, im, g in todo:
            inst = ds.instance(s, im, g)
            if len(inst.observed) >= cfg.min_visible:
                items.append(BopItem(s, im, g.gt_id, g.obj_id, inst.observed, g.pose, g.visib_fract))
            bar.advance(task)
    if not items:
        raise InputError(f"no instance of this split is at least {cfg.min_visib_fract} visible with "
                         f"{cfg.min_visible} observed points (registration.pairs.min_visib_fract, min_visible)",
                         split.path)
    return items, {o: ds.model_points(o) for o in sorted({it.obj_id for it in items})}


class BopPairDataset(_PairStream):
    """Pairs from the instances of a BOP split, deterministic per ``(seed, split, index)``.

    Pair ``i`` is instance ``i % len(items)``: its model points and observed cloud
    resampled with `models.resample_pair` (the Registrar's test-time resampling) under a
    seed derived from ``(seed, split, i)``; the pose is the instance's ground truth.
    """

    def __init__(self, items: Sequence[BopItem], model_points: dict[int, np.ndarray], cfg: PairConfig, seed: int,
                 split: str = "train", length: int = 10**9):
        self.items = self._init_stream(items, "BOP instances", cfg, seed, split, length)
        self.model_points = dict(model_points)

    def pair(self, i: int) -> Pair:
        from ..learned.models import resample_pair

        it = self.items[int(i) % len(self.items)]
        src, tgt, radius = resample_pair(self.model_points[it.obj_id], it.observed, self.cfg.source_points,
                                         self.cfg.target_points, self.cfg.voxel,
                                         seed=seeding.derive_int(self.seed, self.split, int(i)))
        return Pair(source=src, target=tgt, pose=np.array(it.pose, dtype=np.float64),
                    info={"scale": float(radius), "visible": int(len(it.observed)), "mesh_index": int(it.obj_id),
                          "scene_id": it.scene_id, "im_id": it.im_id, "gt_id": it.gt_id})


def write_pairs(path: str | os.PathLike, pairs: Iterable[Pair], attrs: dict[str, Any] | None = None) -> Path:
    """Cache pairs to HDF5 (datasets ``source`` (P,N,3), ``target`` (P,M,3), ``pose`` (P,4,4),
    ``scale`` (P,)) atomically, with ``attrs`` (JSON text) as provenance."""
    import h5py

    from ...io import atomic_path, dumps_json, provenance

    pairs = list(pairs)
    if not pairs:
        raise InputError("no pairs to write", path)
    with atomic_path(path, suffix=".h5") as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("source", data=np.stack([p.source for p in pairs]).astype(np.float32))
            f.create_dataset("target", data=np.stack([p.target for p in pairs]).astype(np.float32))
            f.create_dataset("pose", data=np.stack([p.pose for p in pairs]).astype(np.float64))
            f.create_dataset("scale", data=np.array([p.info.get("scale", 1.0) for p in pairs], dtype=np.float64))
            f.attrs["provenance"] = dumps_json(provenance(kind="registration_pairs", **(attrs or {})))
    return Path(path)


def read_pairs(path: str | os.PathLike) -> list[Pair]:
    """Read pairs written by `write_pairs`, validating shapes, dtypes and finiteness."""
    import h5py

    p = Path(path)
    if not p.is_file():
        raise InputError("pairs file not found", p)
    try:
        with h5py.File(p, "r") as f:
            missing = [k for k in ("source", "target", "pose", "scale") if k not in f]
            if missing:
                raise InputError(f"pairs file lacks datasets {missing}", p)
            src, tgt, pose, scale = (np.asarray(f[k]) for k in ("source", "target", "pose", "scale"))
    except OSError as e:
        raise InputError(f"not a readable HDF5 pairs file: {e}", p) from None
    P = len(src)
    if src.ndim != 3 or src.shape[2] != 3 or tgt.ndim != 3 or tgt.shape[2] != 3 or len(tgt) != P:
        raise InputError(f"pairs file: source {src.shape} / target {tgt.shape} must be (P, N, 3)", p)
    if pose.shape != (P, 4, 4) or scale.shape != (P,):
        raise InputError(f"pairs file: pose {pose.shape} must be ({P}, 4, 4), scale {scale.shape} ({P},)", p)
    for name, a in (("source", src), ("target", tgt), ("pose", pose), ("scale", scale)):
        if not np.issubdtype(a.dtype, np.floating) or not np.all(np.isfinite(a)):
            raise InputError(f"pairs file: {name} must be finite floats", p)
    return [Pair(src[i].astype(np.float32), tgt[i].astype(np.float32), pose[i].astype(np.float64), {"scale": float(scale[i])}) for i in range(P)]
