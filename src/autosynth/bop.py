# long because: one reader of the whole official BOP layout (models, camera, scene ground truth, masks, depth, targets), each part checked with the file and field named; split, its checks would be repeated
"""Reader for datasets in the official BOP format (LM, LM-O, TUD-L, or any other).

Shared by the evaluation (`autosynth.eval`: test splits) and the registration training
(`autosynth.registration.pairs.bop_items`: training splits), so it belongs to neither.

Layout read (``ROOT/NAME``)::

    models/models_info.json, models/obj_XXXXXX.ply        (millimetres)
    models_eval/...                                       (optional: points for MSSD/MSPD)
    camera.json                                           (optional)
    test_targets_bop19.json                               (optional: the BOP'19 targets)
    <split>/<scene:06d>/scene_camera.json                 cam_K, depth_scale (cam_R_w2c, cam_t_w2c)
    <split>/<scene:06d>/scene_gt.json                     cam_R_m2c, cam_t_m2c (mm), obj_id
    <split>/<scene:06d>/scene_gt_info.json                visib_fract, ... (optional)
    <split>/<scene:06d>/depth/<im:06d>.png                16-bit, depth mm = value * depth_scale
    <split>/<scene:06d>/mask_visib/<im:06d>_<gt:06d>.png  visible mask of one GT instance

Everything is converted to metres at this reader. For each target instance, the
observed cloud is the measured depth inside the visible mask, back-projected with
``cam_K``; points further than the object's diameter (in depth) from the median depth
of the mask are dropped as outliers (mask bleeding onto the background). Every
malformed or missing file raises `InputError` naming it.

Conventions of the files as BOP ships them, and what this reader does with them:

* Rotations (``cam_R_m2c``, ``cam_R_w2c``, and ``R`` of a results CSV) are stored rounded
  and are often not exactly orthonormal (real LM-O scene 2: max |R R^T - I| = 2.0e-3,
  det R = 1.0029). A matrix with max |R R^T - I| <= `ROTATION_TOL` and det R > 0 is
  projected onto SO(3) (the nearest rotation, by SVD) before use; anything further from a
  rotation, or a reflection (det <= 0), is refused naming the file, image and annotation.
* Targets follow the BOP toolkit's rule for BOP'19 (``visib_gt_min = -1``): in an image,
  the ``inst_count`` most visible annotated instances of a target object are its targets
  (an annotation can be fully occluded, ``visib_fract`` 0, and still be one of them when
  the targets file says so); the other annotations of that object are not scored.
* Every ``obj_id`` of ``scene_gt.json`` must have its model (``models_info.json`` entry and
  ``obj_XXXXXX.ply``): BOP ships every object's model, so a missing one means an
  incomplete download or an edited file, and is an error rather than a silent skip
  (skipping would change ``n`` and make the recalls incomparable with the BOP server's).
* Depth PNGs must be 16-bit (BOP's format); an 8-bit or colour depth image is refused.
* Visible masks come from ``mask_visib/`` (``masks="file"``, BOP ships them with the test
  splits); a copy without them is refused naming the folder, unless ``masks="render"``:
  then each visible mask is rendered from the ground-truth pose and the model and
  compared with the measured depth by BOP's own z-buffer test (``calc_gt_masks.py``):
  a model pixel is visible where its distance to the camera is at most
  `MASK_DELTA_MM` (15 mm) behind the measured distance, or where the depth is missing.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from . import seeding
from .errors import InputError
from .geometry.raycast import ModelRenderer
from .geometry.render import Camera, backproject, depth_to_dist
from .io import read_json

MM = 1e-3  # BOP lengths are millimetres

#: largest max |R R^T - I| of a stored rotation accepted (then projected onto SO(3)).
ROTATION_TOL = 1e-2

#: visibility tolerance of rendered visible masks (``masks="render"``), mm: BOP's
#: ``calc_gt_masks.py`` delta.
MASK_DELTA_MM = 15.0

MASK_MODES = ("file", "render")

#: PIL modes of a 16-bit (or float TIFF) depth image.
_DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I", "F")


def symmetry_transforms(model_info: dict, max_sym_disc_step: float = 0.01, unit: float = 1e-3) -> np.ndarray:
    """Symmetry transformations of a model, (S, 4, 4) float64, the identity first.

    Args:
        model_info: one object's entry of BOP ``models_info.json``; reads
            ``symmetries_discrete`` (row-major 4x4, translation in the file's units) and
            ``symmetries_continuous`` (``axis``, ``offset``).
        max_sym_disc_step: continuous symmetries are discretised into
            ``ceil(pi / max_sym_disc_step)`` rotations (BOP's rule: the model point
            furthest from the axis moves at most this fraction of the diameter per step).
        unit: factor converting the file's lengths to metres (BOP files are mm: 1e-3).
    """
    disc = [np.eye(4)]
    for s in model_info.get("symmetries_discrete", []) or []:
        S = np.asarray(s, dtype=np.float64).reshape(4, 4).copy()
        S[:3, 3] *= unit
        disc.append(S)
    cont = []
    for s in model_info.get("symmetries_continuous", []) or []:
        axis = np.asarray(s["axis"], dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(s.get("offset", [0, 0, 0]), dtype=np.float64) * unit
        n = int(math.ceil(math.pi / max_sym_disc_step))
        from scipy.spatial.transform import Rotation

        for i in range(n):
            R = Rotation.from_rotvec(axis * (2.0 * math.pi * i / n)).as_matrix()
            C = np.eye(4)
            C[:3, :3] = R
            C[:3, 3] = offset - R @ offset
            cont.append(C)
    if not cont:
        return np.stack(disc)
    return np.stack([C @ D for D in disc for C in cont])




@dataclasses.dataclass
class ObjectModel:
    """One object of the dataset, in metres.

    Attributes:
        obj_id: BOP object id.
        vertices: (V, 3) float64 mesh vertices (model frame, metres); ``faces`` (F, 3).
        eval_points: (M, 3) float64 points used by ADD/MSSD/MSPD (vertices of
            ``models_eval`` when present, else of ``models``).
        diameter: metres (``models_info.json``).
        symmetries: (S, 4, 4) float64 symmetry transforms, identity first.
        path: the mesh file.
    """

    obj_id: int
    vertices: np.ndarray
    faces: np.ndarray
    eval_points: np.ndarray
    diameter: float
    symmetries: np.ndarray
    path: Path
    info: dict

    @property
    def symmetric(self) -> bool:
        """True when models_info.json lists any symmetry (ADD-S is used then)."""
        return len(self.symmetries) > 1

    @functools.cached_property
    def mesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @functools.cached_property
    def kdtree(self):
        """cKDTree of ``eval_points`` (for ADD-S)."""
        from scipy.spatial import cKDTree

        return cKDTree(self.eval_points)

    @functools.cached_property
    def renderer(self):
        return ModelRenderer(self.vertices, self.faces)

    def sample_points(self, n: int, seed: int) -> np.ndarray:
        """(n, 3) float64 points sampled uniformly on the surface (seeded, metres)."""
        import trimesh

        pts, _ = trimesh.sample.sample_surface(self.mesh, int(n), seed=seeding.rng(seed, "model", self.obj_id))
        return np.asarray(pts, dtype=np.float64)


@dataclasses.dataclass
class GroundTruth:
    """One annotated instance: ``pose`` 4x4 T_cam_from_model (metres)."""

    gt_id: int
    obj_id: int
    pose: np.ndarray
    visib_fract: float


@dataclasses.dataclass
class Instance:
    """One target instance, ready for registration (metres, camera frame for observed)."""

    scene_id: int
    im_id: int
    obj_id: int
    gt_id: int
    observed: np.ndarray
    model_points: np.ndarray
    pose_gt: np.ndarray
    K: np.ndarray
    camera: Camera
    visib_fract: float
    depth_scale: float


def _ply_path(models_dir: Path, obj_id: int) -> Path:
    return models_dir / f"obj_{obj_id:06d}.ply"


def _finite_list(v, n: int, what: str, path: Path) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be {n} numbers, got {v!r}", path) from None
    if a.size != n or not np.all(np.isfinite(a)):
        raise InputError(f"{what} must be {n} finite numbers, got {v!r}", path)
    return a


def rotation_from_file(values, what: str, path: Path) -> np.ndarray:
    """A stored row-major 3x3 rotation as the nearest exact rotation (3, 3) float64.

    Accepts what BOP files hold (rounded, max |R R^T - I| <= `ROTATION_TOL`, det > 0) and
    projects it onto SO(3) by SVD; refuses (`InputError` naming ``what`` and ``path``) a
    reflection, a singular matrix, or one further from a rotation.
    """
    R = _finite_list(values, 9, what, path).reshape(3, 3)
    det = float(np.linalg.det(R))
    if det <= 0:
        raise InputError(f"{what} is not a rotation: det R = {det:.4g} (a reflection or singular matrix)", path)
    dev = float(np.abs(R @ R.T - np.eye(3)).max())
    if dev > ROTATION_TOL:
        raise InputError(f"{what} is not a rotation: max |R R^T - I| = {dev:.3g} (at most {ROTATION_TOL:g} "
                         f"accepted, as rounding in BOP files), det R = {det:.4g}", path)
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt  # det(U Vt) = +1 since det R > 0


def _obj_id(v, what: str, path: Path) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer():
        raise InputError(f"{what} must be an integer, got {v!r}", path)
    return int(v)


def read_models_info(path: Path) -> dict[int, dict]:
    """``models_info.json`` -> {obj_id: info}, validated (positive finite diameter)."""
    data = read_json(path, "models_info.json")
    if not isinstance(data, dict) or not data:
        raise InputError("models_info.json must be a non-empty object mapping obj ids to info", path)
    out = {}
    for k, v in data.items():
        try:
            oid = int(k)
        except ValueError:
            raise InputError(f"object id {k!r} is not an integer", path) from None
        if not isinstance(v, dict) or "diameter" not in v:
            raise InputError(f"object {k}: missing 'diameter'", path)
        d = v["diameter"]
        if not isinstance(d, (int, float)) or not math.isfinite(d) or d <= 0:
            raise InputError(f"object {k}: diameter must be a positive number, got {d!r}", path)
        for s in v.get("symmetries_discrete", []) or []:
            _finite_list(s, 16, f"object {k}: symmetries_discrete entry", path)
        for s in v.get("symmetries_continuous", []) or []:
            if not isinstance(s, dict) or "axis" not in s:
                raise InputError(f"object {k}: symmetries_continuous entries need 'axis'", path)
            ax = _finite_list(s["axis"], 3, f"object {k}: symmetry axis", path)
            if np.linalg.norm(ax) == 0:
                raise InputError(f"object {k}: symmetry axis is zero", path)
        out[oid] = v
    return out


def load_ply_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64 in the file's units, faces (F, 3) int64) of a mesh file.

    Read and validated by the one loader, `autosynth.geometry.meshio.load_object` (not
    normalised); `InputError` naming the file also when it holds no triangles.
    """
    # lazy: meshio imports trimesh (about 2 s), which this module keeps off its own import
    from .geometry.meshio import load_object

    obj = load_object(path, normalise=False)
    v = obj.points
    if obj.mesh is None or len(v) < 3:
        raise InputError(f"mesh has no triangles ({len(v)} vertices, 0 faces)", obj.path)
    return v, np.asarray(obj.mesh.faces, dtype=np.int64)


def _open_image(path: Path, what: str) -> tuple[np.ndarray, str]:
    from PIL import Image, UnidentifiedImageError

    if not path.exists():
        raise InputError(f"{what} not found", path)
    try:
        with Image.open(path) as im:
            return np.asarray(im), im.mode
    except (UnidentifiedImageError, OSError) as e:
        raise InputError(f"cannot read {what}: {e}", path) from None


def read_png(path: Path, what: str) -> np.ndarray:
    """A single-channel image (a colour image: the max over its channels), any bit depth."""
    a, _ = _open_image(path, what)
    if a.ndim == 3:  # a colour mask: any channel
        a = a.max(axis=2)
    if a.ndim != 2:
        raise InputError(f"{what} must be a single-channel image, got shape {a.shape}", path)
    return a


def read_depth_image(path: Path) -> np.ndarray:
    """The raw values of a BOP depth image: a 16-bit PNG (or a float/16-bit TIFF).

    An 8-bit, 1-bit, palette or colour image is refused: BOP depth is 16-bit (value x
    ``depth_scale`` = mm), and reading 8 bits as depth would score silently wrong depth.
    """
    a, mode = _open_image(path, "depth image")
    if mode not in _DEPTH_MODES or a.ndim != 2:
        bits = {"1": "1-bit", "L": "8-bit", "P": "8-bit palette", "LA": "8-bit with alpha"}.get(mode, f"mode {mode}")
        raise InputError(f"depth image is {bits} ({mode}, shape {a.shape}): BOP depth images are single-channel "
                         "16-bit PNGs (depth mm = value x depth_scale)", path)
    return a


def check_bop_root(root: str | Path, dataset: str, split: str = "test") -> Path:
    """Fail early (`InputError`) unless ``root/dataset`` has models_info.json and ``split/``."""
    d = Path(root) / dataset
    if not dataset:
        raise InputError("a BOP root needs a dataset name (--dataset)", root)
    if not d.is_dir():
        raise InputError(f"BOP dataset folder not found (expected ROOT/{dataset})", d)
    read_models_info(d / "models" / "models_info.json")
    if not (d / split).is_dir():
        raise InputError(f"split folder {split!r} not found", d / split)
    return d


class BopDataset:
    """A BOP dataset split: ``BopDataset(root, "lmo", "test")``.

    Args:
        root: the BOP root folder holding ``NAME/``.
        dataset: dataset folder name (lm, lmo, tudl, or any other).
        split: split folder (``test``, ``test_primesense``, ...).
        model_points: points sampled on each model for the ``source`` cloud.
        max_observed: observed points kept per instance (seeded random subset; 0 = all).
        seed: seed for both samplings.
        targets: ``"auto"`` (``test_targets_bop19.json`` when present and the split is a
            test split, ``test*``; else every annotated instance with a visible pixel),
            ``"bop19"`` or ``"all"``.
        masks: ``"file"`` (``mask_visib/`` PNGs, as BOP ships them) or ``"render"`` (visible
            masks rendered from the ground truth and the models, BOP's z-buffer test with
            `MASK_DELTA_MM`).
    """

    def __init__(
        self,
        root: str | Path,
        dataset: str,
        split: str = "test",
        model_points: int = 2048,
        max_observed: int = 2048,
        seed: int = 0,
        targets: str = "auto",
        masks: str = "file",
    ):
        self.root = Path(root)
        self.name = dataset
        self.path = self.root / dataset
        if not self.path.is_dir():
            raise InputError(f"BOP dataset folder not found (expected ROOT/{dataset})", self.path)
        self.models_dir = self.path / "models"
        if not self.models_dir.is_dir():
            raise InputError("BOP models folder not found", self.models_dir)
        self.split_dir = self.path / split
        if not self.split_dir.is_dir():
            raise InputError(f"split folder {split!r} not found", self.split_dir)
        self.split = split
        self.n_model_points = int(model_points)
        self.max_observed = int(max_observed)
        self.seed = int(seed)
        self.models_info = read_models_info(self.models_dir / "models_info.json")
        eval_dir = self.path / "models_eval"
        self.eval_dir = eval_dir if (eval_dir / "models_info.json").exists() else None
        self.scene_ids = sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and re.fullmatch(r"\d+", p.name))
        if not self.scene_ids:
            raise InputError("split folder holds no scene folders (NNNNNN/)", self.split_dir)
        self._targets_mode = targets
        if masks not in MASK_MODES:
            raise InputError(f"masks must be one of {', '.join(MASK_MODES)} (eval.masks), got {masks!r}")
        self.masks = masks
        self._models: dict[int, ObjectModel] = {}
        self._has_mesh: dict[int, bool] = {}
        self._model_pts: dict[int, np.ndarray] = {}

    # ---- per-scene files -------------------------------------------------------------
    def scene_dir(self, scene_id: int) -> Path:
        return self.split_dir / f"{scene_id:06d}"

    @functools.lru_cache(maxsize=64)
    def _camera_entries(self, scene_id: int) -> dict[int, tuple[np.ndarray, float, np.ndarray | None]]:
        p = self.scene_dir(scene_id) / "scene_camera.json"
        data = read_json(p, "scene_camera.json")
        if not isinstance(data, dict):
            raise InputError("scene_camera.json must map image ids to camera entries", p)
        out = {}
        for k, v in data.items():
            if not isinstance(v, dict) or "cam_K" not in v:
                raise InputError(f"image {k}: missing cam_K", p)
            K = _finite_list(v["cam_K"], 9, f"image {k}: cam_K", p).reshape(3, 3)
            if K[0, 0] <= 0 or K[1, 1] <= 0:
                raise InputError(f"image {k}: cam_K focal lengths must be positive", p)
            if "depth_scale" not in v:  # no silent default: a wrong scale scores every depth wrong
                raise InputError(f"image {k}: missing depth_scale (mm per unit of the depth PNG, as BOP writes it)", p)
            ds = v["depth_scale"]
            if isinstance(ds, bool) or not isinstance(ds, (int, float)) or not math.isfinite(ds) or ds <= 0:
                raise InputError(f"image {k}: depth_scale must be a positive number, got {ds!r}", p)
            T = None
            if "cam_R_w2c" in v or "cam_t_w2c" in v:
                if not {"cam_R_w2c", "cam_t_w2c"} <= set(v):
                    raise InputError(f"image {k}: cam_R_w2c and cam_t_w2c come together", p)
                T = np.eye(4)
                T[:3, :3] = rotation_from_file(v["cam_R_w2c"], f"image {k}: cam_R_w2c", p)
                T[:3, 3] = _finite_list(v["cam_t_w2c"], 3, f"image {k}: cam_t_w2c", p) * MM
            try:
                im = int(k)
            except ValueError:
                raise InputError(f"image id {k!r} is not an integer", p) from None
            out[im] = (K, float(ds), T)
        return out

    def scene_camera(self, scene_id: int) -> dict[int, tuple[np.ndarray, float]]:
        """{im_id: (K 3x3, depth_scale)} from ``scene_camera.json``."""
        return {im: (K, ds) for im, (K, ds, _) in self._camera_entries(scene_id).items()}

    def camera_pose(self, scene_id: int, im_id: int) -> np.ndarray | None:
        """4x4 ``T_cam_from_world`` (metres) from ``cam_R_w2c``/``cam_t_w2c``, None when absent."""
        e = self._camera_entries(scene_id).get(im_id)
        return None if e is None or e[2] is None else e[2].copy()

    @functools.lru_cache(maxsize=64)
    def scene_gt(self, scene_id: int) -> dict[int, list[GroundTruth]]:
        """{im_id: [GroundTruth, ...]} from ``scene_gt.json`` (+ ``scene_gt_info.json``)."""
        p = self.scene_dir(scene_id) / "scene_gt.json"
        data = read_json(p, "scene_gt.json")
        if not isinstance(data, dict):
            raise InputError("scene_gt.json must map image ids to lists of annotations", p)
        pi = self.scene_dir(scene_id) / "scene_gt_info.json"
        info = read_json(pi, "scene_gt_info.json") if pi.exists() else {}
        out = {}
        for k, lst in data.items():
            if not isinstance(lst, list):
                raise InputError(f"image {k}: expected a list of annotations", p)
            gts = []
            inf = info.get(k, []) if isinstance(info, dict) else []
            if pi.exists() and (not isinstance(inf, list) or len(inf) != len(lst)):
                raise InputError(f"image {k}: {len(lst)} annotations in scene_gt.json but not as many entries here", pi)
            for g, a in enumerate(lst):
                where = f"image {k}, annotation {g}"
                if not isinstance(a, dict) or not {"cam_R_m2c", "cam_t_m2c", "obj_id"} <= set(a):
                    raise InputError(f"{where}: needs cam_R_m2c, cam_t_m2c, obj_id", p)
                oid = _obj_id(a["obj_id"], f"{where}: obj_id", p)
                self._check_has_model(oid, where, p)
                T = np.eye(4)
                T[:3, :3] = rotation_from_file(a["cam_R_m2c"], f"{where}: cam_R_m2c", p)
                T[:3, 3] = _finite_list(a["cam_t_m2c"], 3, f"{where}: cam_t_m2c", p) * MM
                vf = float("nan")
                if inf:
                    e = inf[g]
                    vf = e.get("visib_fract", float("nan")) if isinstance(e, dict) else None
                    if isinstance(vf, bool) or not isinstance(vf, (int, float)) or not (math.isnan(vf) or 0 <= vf <= 1):
                        raise InputError(f"{where}: visib_fract must be a number in [0, 1], got {vf!r}", pi)
                gts.append(GroundTruth(g, oid, T, float(vf)))
            try:
                out[int(k)] = gts
            except ValueError:
                raise InputError(f"image id {k!r} is not an integer", p) from None
        return out

    def _check_has_model(self, obj_id: int, where: str, path: Path) -> None:
        """An annotated object must have its model (BOP ships every one; see the module doc)."""
        if obj_id not in self.models_info:
            raise InputError(f"{where}: obj_id {obj_id} has no model: it is not listed in "
                             f"{self.models_dir / 'models_info.json'}", path)
        ply = _ply_path(self.models_dir, obj_id)
        if obj_id not in self._has_mesh:
            self._has_mesh[obj_id] = ply.is_file()
        if not self._has_mesh[obj_id]:
            raise InputError(f"{where}: obj_id {obj_id} has no model: {ply} not found", path)

    def camera(self, scene_id: int, im_id: int) -> tuple[Camera, float]:
        """(Camera, depth_scale) of an image; the image size comes from its depth PNG."""
        cams = self.scene_camera(scene_id)
        if im_id not in cams:
            raise InputError(f"image {im_id} has no camera entry", self.scene_dir(scene_id) / "scene_camera.json")
        K, ds = cams[im_id]
        h, w = self._image_size(scene_id, im_id)
        return Camera(K, w, h), ds

    def _depth_path(self, scene_id: int, im_id: int) -> Path:
        d = self.scene_dir(scene_id) / "depth"
        p = d / f"{im_id:06d}.png"
        if not p.exists() and (d / f"{im_id:06d}.tif").exists():
            p = d / f"{im_id:06d}.tif"
        return p

    @functools.lru_cache(maxsize=256)
    def _image_size(self, scene_id: int, im_id: int) -> tuple[int, int]:
        return self.depth(scene_id, im_id).shape

    @functools.lru_cache(maxsize=4)
    def depth(self, scene_id: int, im_id: int) -> np.ndarray:
        """(H, W) float32 measured z-depth in metres (0 = missing). Cached (last 4 images):
        treat the array as read-only."""
        p = self._depth_path(scene_id, im_id)
        raw = read_depth_image(p)
        cams = self.scene_camera(scene_id)
        if im_id not in cams:
            raise InputError(f"image {im_id} has no camera entry (depth_scale)",
                             self.scene_dir(scene_id) / "scene_camera.json")
        _, ds = cams[im_id]
        d = raw.astype(np.float64) * ds * MM
        if not np.all(np.isfinite(d)) or (d < 0).any():
            raise InputError("depth image has negative or non-finite values", p)
        return d.astype(np.float32)

    def mask_visib(self, scene_id: int, im_id: int, gt_id: int) -> np.ndarray:
        """(H, W) bool visible mask of annotation ``gt_id``: the ``mask_visib/`` PNG, or
        rendered (``masks="render"``, see `render_mask_visib`)."""
        if self.masks == "render":
            gts = self.scene_gt(scene_id).get(im_id, [])
            if not 0 <= gt_id < len(gts):
                raise InputError(f"image {im_id} has no annotation {gt_id}", self.scene_dir(scene_id) / "scene_gt.json")
            return self.render_mask_visib(scene_id, im_id, gts[gt_id])
        d = self.scene_dir(scene_id) / "mask_visib"
        hint = ("BOP ships mask_visib/ with its test splits; add the masks, or pass --set eval.masks=render to "
                "render visible masks from the ground-truth poses and the models")
        if not d.is_dir():
            raise InputError(f"visible masks folder not found ({hint})", d)
        p = d / f"{im_id:06d}_{gt_id:06d}.png"
        if not p.exists():
            raise InputError(f"visible mask not found ({hint})", p)
        return read_png(p, "visible mask") > 0

    def render_mask_visib(self, scene_id: int, im_id: int, gt: GroundTruth) -> np.ndarray:
        """Visible mask of one annotation rendered as BOP's ``calc_gt_masks.py`` does it.

        The model alone is ray-cast at the ground-truth pose (the renderer VSD uses); a
        pixel it covers is visible where its distance to the camera centre is at most
        `MASK_DELTA_MM` behind the measured distance, or where the depth is missing (0).
        """
        cam, _ = self.camera(scene_id, im_id)
        depth = self.depth(scene_id, im_id)
        crop = self.model(gt.obj_id).renderer.render(gt.pose[None], cam)[0]
        h, w = crop.depth.shape
        mask = np.zeros(depth.shape, dtype=bool)
        if h and w:
            u0, v0 = crop.u0, crop.v0
            d_model = depth_to_dist(crop.depth, cam.K, (u0, v0))
            d_test = depth_to_dist(depth[v0:v0 + h, u0:u0 + w], cam.K, (u0, v0))
            mask[v0:v0 + h, u0:u0 + w] = (((d_model - d_test) <= MASK_DELTA_MM * MM) | (d_test == 0)) & (d_model > 0)
        return mask

    # ---- models ---------------------------------------------------------------------
    def model(self, obj_id: int) -> ObjectModel:
        """The object's model (loaded once), metres."""
        if obj_id not in self._models:
            if obj_id not in self.models_info:
                raise InputError(f"object {obj_id} is not listed", self.models_dir / "models_info.json")
            v, f = load_ply_mesh(_ply_path(self.models_dir, obj_id))
            pts = v
            if self.eval_dir is not None and _ply_path(self.eval_dir, obj_id).exists():
                pts, _ = load_ply_mesh(_ply_path(self.eval_dir, obj_id))
            info = self.models_info[obj_id]
            self._models[obj_id] = ObjectModel(
                obj_id, v * MM, f, pts * MM, float(info["diameter"]) * MM,
                symmetry_transforms(info, unit=MM), _ply_path(self.models_dir, obj_id), info,
            )
        return self._models[obj_id]

    def model_points(self, obj_id: int) -> np.ndarray:
        """(model_points, 3) float64 points sampled on the model surface (seeded, metres)."""
        if obj_id not in self._model_pts:
            self._model_pts[obj_id] = self.model(obj_id).sample_points(self.n_model_points, self.seed)
        return self._model_pts[obj_id]

    # ---- targets --------------------------------------------------------------------
    @functools.cached_property
    def targets(self) -> list[tuple[int, int, int, int]]:
        """BOP targets ``(scene_id, im_id, obj_id, inst_count)``, sorted."""
        p = self.path / "test_targets_bop19.json"
        mode = self._targets_mode
        if mode not in ("auto", "bop19", "all"):
            raise InputError(f"targets must be auto, bop19 or all, got {mode!r}")
        # the BOP'19 targets list the test split's instances: a training split has none
        if mode == "bop19" or (mode == "auto" and p.exists() and self.split.startswith("test")):
            data = read_json(p, "test_targets_bop19.json")
            if not isinstance(data, list):
                raise InputError("test_targets_bop19.json must be a list of targets", p)
            out = {}
            scenes = set(self.scene_ids)
            for i, t in enumerate(data):
                if not isinstance(t, dict) or not {"scene_id", "im_id", "obj_id", "inst_count"} <= set(t):
                    raise InputError(f"target {i}: needs scene_id, im_id, obj_id, inst_count", p)
                key = tuple(_obj_id(t[f], f"target {i}: {f}", p) for f in ("scene_id", "im_id", "obj_id"))
                n = _obj_id(t["inst_count"], f"target {i}: inst_count", p)
                if n < 1:
                    raise InputError(f"target {i}: inst_count must be at least 1, got {n}", p)
                if key in out:
                    raise InputError(f"target {i}: scene {key[0]}, image {key[1]}, object {key[2]} is listed twice", p)
                if key[0] not in scenes:  # a missing image of an existing scene is an error too
                    raise InputError(f"target {i}: scene {key[0]} has no folder {self.split_dir / f'{key[0]:06d}'}", p)
                out[key] = n
            return sorted((s, im, o, n) for (s, im, o), n in out.items())
        counts: dict[tuple[int, int, int], int] = {}
        for s in self.scene_ids:
            for im, gts in sorted(self.scene_gt(s).items()):
                for g in gts:
                    if not (g.visib_fract == 0.0):  # nan (no info) or visible
                        counts[(s, im, g.obj_id)] = counts.get((s, im, g.obj_id), 0) + 1
        return sorted((s, im, o, n) for (s, im, o), n in counts.items())

    def images(self) -> list[tuple[int, int]]:
        """(scene_id, im_id) of every image holding a target, sorted."""
        return sorted({(s, im) for s, im, _, _ in self.targets})

    @functools.cached_property
    def _targets_by_image(self) -> dict[tuple[int, int], dict[int, int]]:
        out: dict[tuple[int, int], dict[int, int]] = {}
        for s, im, o, n in self.targets:
            out.setdefault((s, im), {})[o] = n
        return out

    def target_gts(self, scene_id: int, im_id: int) -> list[GroundTruth]:
        """The target instances of an image, by gt_id: for each target object, its
        ``inst_count`` most visible annotations (ties: lower gt_id first; the BOP toolkit's
        rule, see the module doc). `InputError` when an image has fewer annotations of a
        target object than its ``inst_count``."""
        want = self._targets_by_image.get((scene_id, im_id), {})
        gts = self.scene_gt(scene_id)
        p_gt = self.scene_dir(scene_id) / "scene_gt.json"
        if im_id not in gts:
            raise InputError(f"target image {im_id} has no annotations", p_gt)
        out = []
        for o, n in sorted(want.items()):
            cand = [g for g in gts[im_id] if g.obj_id == o]
            if len(cand) < n:
                raise InputError(f"scene {scene_id}, image {im_id}, object {o}: inst_count {n} but {p_gt} annotates "
                                 f"{len(cand)} such instance(s)", self.path / "test_targets_bop19.json")
            cand.sort(key=lambda g: -g.visib_fract if math.isfinite(g.visib_fract) else 0.0)
            out += cand[:n]
        return sorted(out, key=lambda g: g.gt_id)

    def instance(self, scene_id: int, im_id: int, gt: GroundTruth) -> Instance:
        """Observed cloud, model points, GT pose of one annotated instance."""
        cam, ds = self.camera(scene_id, im_id)
        depth = self.depth(scene_id, im_id)
        mask = self.mask_visib(scene_id, im_id, gt.gt_id)
        if mask.shape != depth.shape:
            raise InputError(f"visible mask is {mask.shape}, depth is {depth.shape}",
                             self.scene_dir(scene_id) / "mask_visib" / f"{im_id:06d}_{gt.gt_id:06d}.png")
        model = self.model(gt.obj_id)
        pts = backproject(depth, cam, mask)
        if len(pts):
            med = np.median(pts[:, 2])
            pts = pts[np.abs(pts[:, 2] - med) <= model.diameter]
        if self.max_observed and len(pts) > self.max_observed:
            r = seeding.rng(self.seed, "observed", scene_id, im_id, gt.gt_id)
            pts = pts[np.sort(r.choice(len(pts), self.max_observed, replace=False))]
        return Instance(scene_id, im_id, gt.obj_id, gt.gt_id, pts, self.model_points(gt.obj_id),
                        gt.pose, cam.K, cam, gt.visib_fract, ds)

    def __iter__(self) -> Iterator[Instance]:
        for s, im in self.images():
            for g in self.target_gts(s, im):
                yield self.instance(s, im, g)

    def __len__(self) -> int:
        return sum(len(self.target_gts(s, im)) for s, im in self.images())
