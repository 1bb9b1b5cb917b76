"""Write BOP-format scenes (a test or a training split) rendered from real object models.

Each scene is a fixed arrangement of objects resting on a table (world frame, z up),
optionally with box occluders; each image of the scene is a camera on a sphere around
the arrangement looking at its centre. Depth is ray-cast (Open3D), the noise model of
`autosynth.geometry.sensor` is applied, and the image is stored as a uint16 PNG with
``depth_scale`` (mm per unit). Masks come from the per-pixel object ids of the render.

Output (``out_root/dataset_name``), the official BOP layout::

    camera.json, test_targets_bop19.json, autosynth_provenance.json
    models/ (the PLYs, models_info.json for the objects present), models_eval/ (if the
            source folder has a sibling models_eval/)
    test/<scene:06d>/scene_camera.json   cam_K, depth_scale, cam_R_w2c, cam_t_w2c (mm)
                    scene_gt.json       cam_R_m2c, cam_t_m2c (mm), obj_id
                    scene_gt_info.json  bbox_obj, bbox_visib, px_count_all,
                                        px_count_valid, px_count_visib, visib_fract
                    depth/<im:06d>.png, mask/<im>_<gt>.png, mask_visib/<im>_<gt>.png

The split folder is ``test`` by default; any other BOP split name (``train``,
``train_real``, ``train_pbr``, ``train_primesense``, ``val``, ...) writes the same layout
under that name. Only the ``test`` split gets ``test_targets_bop19.json``: a training
split needs no targets file. Each split folder also holds its own
``autosynth_provenance.json`` (seed, split, sizes).

**Train / test disjointness.** Scene and image draws come from
``seeding.rng(seed, "scene", s)`` / ``rng(seed, "image", s, im)`` for ``test`` (as
before) and from ``rng(seed, SPLIT, "scene", s)`` / ``rng(seed, SPLIT, "image", s, im)``
for every other split, so a training split never repeats the arrangements, viewpoints or
noise of the test split, even with the same seed (and experiments use different seeds
as well).

A new dataset is written to a temporary folder and renamed into place when complete.
A split added to an existing dataset folder (whose ``models/`` must hold the same
object files) is written to a temporary folder inside it and renamed into place; with
``overwrite`` it replaces that split only, never the other splits.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .. import seeding
from ..bop import MM, load_ply_mesh, read_models_info
from ..errors import InputError
from ..geometry.raycast import ModelRenderer
from ..geometry.render import Camera, render_depth
from ..geometry.rotations import random_rotation
from ..geometry.sensor import NoiseModel
from ..io import dumps_json, provenance, write_text
from ..paths import resolve_data_path

#: LM / LM-O intrinsics (BOP camera.json), 640 x 480.
LM_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
#: TUD-L intrinsics, 640 x 480.
TUDL_K = np.array([[515.0, 0.0, 321.566], [0.0, 515.0, 214.08], [0.0, 0.0, 1.0]])


def named_camera(name: str = "lm", scale: float = 1.0) -> Camera:
    """The LM (``lm``) or TUD-L (``tudl``) camera, optionally scaled (0.5 = 320 x 240)."""
    K = {"lm": LM_K, "lmo": LM_K, "tudl": TUDL_K}.get(name)
    if K is None:
        raise InputError(f"unknown camera {name!r}; valid: lm, tudl")
    K = K.copy()
    K[:2] *= scale
    return Camera(K, int(round(640 * scale)), int(round(480 * scale)))


@dataclasses.dataclass(frozen=True)
class SceneOptions:
    """Scene content.

    Attributes:
        objects_per_scene: objects in each scene (distinct ids; None = all available).
        distance_m: (min, max) camera distance to the scene centre, metres.
        elevation_deg: (min, max) camera elevation above the table, degrees.
        table: put a 2 m square table under the objects (background clutter in depth).
        occluders: boxes placed among the objects (sides 0.2-0.5 of the mean diameter).
        depth_scale: mm per PNG unit (0.1 = 0.1 mm resolution, max 6.5 m).
        min_visib_fract: instances at least this visible become BOP'19 targets.
    """

    objects_per_scene: int | None = None
    distance_m: tuple[float, float] = (0.6, 1.0)
    elevation_deg: tuple[float, float] = (25.0, 65.0)
    table: bool = True
    occluders: int = 0
    depth_scale: float = 0.1
    min_visib_fract: float = 0.1


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_cam_from_world for a camera at ``eye`` looking at ``target`` (world z up)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    if np.linalg.norm(x) < 1e-8:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def _bbox(mask: np.ndarray) -> list[int]:
    v, u = np.nonzero(mask)
    if len(u) == 0:
        return [-1, -1, -1, -1]
    return [int(u.min()), int(v.min()), int(u.max() - u.min() + 1), int(v.max() - v.min() + 1)]


def _save_png(path: Path, arr: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(arr).save(path)


def _place_objects(models: list[tuple[int, np.ndarray, float]], r: np.random.Generator) -> list[np.ndarray]:
    """T_world_from_model of each (obj_id, vertices, diameter), resting on z = 0, apart."""
    placed: list[tuple[np.ndarray, float]] = []
    poses = []
    spread = 0.6 * sum(d for _, _, d in models)
    for _, v, d in models:
        R = random_rotation(r)
        rv = v @ R.T
        for _ in range(200):
            xy = r.uniform(-spread, spread, 2)
            if all(np.linalg.norm(xy - p) > 0.55 * (d + dd) for p, dd in placed):
                break
            spread *= 1.02
        c = rv.mean(0)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = [xy[0] - c[0], xy[1] - c[1], -rv[:, 2].min()]
        placed.append((xy, d))
        poses.append(T)
    return poses


def write_scenes(
    out_root: str | os.PathLike,
    dataset_name: str,
    models_dir: str | os.PathLike,
    num_scenes: int,
    images_per_scene: int,
    seed: int,
    noise: NoiseModel | None = None,
    camera: Camera | None = None,
    options: SceneOptions | None = None,
    obj_ids: list[int] | None = None,
    overwrite: bool = False,
    progress=None,
    noise_std_mm: float | None = None,
    split: str = "test",
) -> Path:
    """Render a BOP split (default ``test``) of ``num_scenes`` x ``images_per_scene`` images.

    Args:
        out_root: BOP root folder; the dataset goes to ``out_root/dataset_name``.
        models_dir: a BOP ``models/`` folder (``models_info.json``, ``obj_XXXXXX.ply``,
            millimetres); objects listed there without a mesh file are skipped.
        seed: every random choice (placements, viewpoints, noise) derives from it.
        noise: depth noise (default `NoiseModel()`; `NoiseModel.none()` for exact depth).
        camera: intrinsics and image size (default: the LM camera, 640 x 480).
        options: scene content (`SceneOptions`).
        obj_ids: objects to use (default: every object with a mesh).
        overwrite: replace an existing split folder ``out_root/dataset_name/split``
            (other splits of the dataset are kept).
        progress: optional callable ``progress(done, total)`` called after each image.
        noise_std_mm: shorthand overriding ``noise.depth_std_mm`` (depth noise std at 1 m).
        split: split folder name (``test``, ``train``, ``train_real``, ``train_pbr``, ...);
            only ``test`` gets ``test_targets_bop19.json``.

    Returns:
        The dataset folder ``out_root/dataset_name``.
    """
    check_dataset_name(dataset_name)  # also a pipeline.render key of a preset file: never outside out_root
    noise = NoiseModel() if noise is None else noise
    if noise_std_mm is not None:
        noise = dataclasses.replace(noise, depth_std_mm=float(noise_std_mm))
    camera = named_camera("lm") if camera is None else camera
    opt = SceneOptions() if options is None else options
    if num_scenes < 1 or images_per_scene < 1:
        raise InputError(f"need at least one scene and one image, got {num_scenes} x {images_per_scene}")
    if not (0 < opt.depth_scale) or opt.distance_m[0] <= 0 or opt.distance_m[1] < opt.distance_m[0]:
        raise InputError(f"bad scene options: {opt}")
    models_dir = Path(models_dir)
    info = read_models_info(models_dir / "models_info.json")
    available = _scene_objects(models_dir, info, obj_ids)
    check_split_name(split)
    dest = Path(out_root) / dataset_name
    if dest.exists():
        _check_same_models(dest, models_dir, available)
        if (dest / split).exists() and not overwrite:
            raise InputError(f"split folder {split!r} exists (pass overwrite / --overwrite)", dest / split)
    Path(out_root).mkdir(parents=True, exist_ok=True)
    meshes = _load_meshes(models_dir, available)
    prov = provenance(
        kind="bop_scenes", seed=seed, split=split, models_dir=str(models_dir), obj_ids=available,
        num_scenes=num_scenes, images_per_scene=images_per_scene, noise=noise.to_dict(),
        options=dataclasses.asdict(opt), cam_K=camera.K.tolist(), width=camera.width, height=camera.height,
    )
    new_dataset = not dest.exists()
    parent = Path(out_root) if new_dataset else dest
    tmp = Path(tempfile.mkdtemp(prefix=f".{dataset_name}.{split}.", dir=parent))
    try:
        split_dir = tmp / split if new_dataset else tmp
        if new_dataset:
            _write_models(tmp, models_dir, info, available, camera, opt)
        targets = _write_split(split_dir, split, available, info, meshes, num_scenes, images_per_scene, seed,
                               noise, camera, opt, progress)
        (split_dir / "autosynth_provenance.json").write_text(dumps_json(prov) + "\n")
        _publish(tmp, dest, split, new_dataset, prov, targets)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def _scene_objects(models_dir: Path, info: dict, obj_ids: list[int] | None) -> list[int]:
    """The objects to place: ``obj_ids`` (each must have a mesh), default every object of
    ``models_info.json`` with an ``obj_XXXXXX.ply``; `InputError` when there is none."""
    available = [o for o in sorted(info) if (models_dir / f"obj_{o:06d}.ply").exists()]
    if obj_ids:
        missing = [o for o in obj_ids if o not in available]
        if missing:
            raise InputError(f"objects {missing} have no mesh here; available: {available}", models_dir)
        available = list(obj_ids)
    if not available:
        raise InputError("no object meshes (obj_XXXXXX.ply listed in models_info.json) found", models_dir)
    return available


def _load_meshes(models_dir: Path, available: list[int]) -> dict:
    """``{obj_id: trimesh.Trimesh}`` of the object meshes, in metres."""
    import trimesh

    meshes = {}
    for o in available:
        v, f = load_ply_mesh(models_dir / f"obj_{o:06d}.ply")
        meshes[o] = trimesh.Trimesh(v * MM, f, process=False)
    return meshes


def _publish(tmp: Path, dest: Path, split: str, new_dataset: bool, prov: dict, targets: list) -> None:
    """Move the staged folder ``tmp`` into place: the whole dataset ``dest`` when it is new
    (with its provenance and, for ``test``, ``test_targets_bop19.json``), else its split
    folder, replacing an old one."""
    if new_dataset:
        (tmp / "autosynth_provenance.json").write_text(dumps_json(prov) + "\n")
        if split == "test":
            (tmp / "test_targets_bop19.json").write_text(json.dumps(targets, indent=1) + "\n")
        os.replace(tmp, dest)
    else:
        old = dest / split
        if old.exists():
            shutil.rmtree(old)
        os.replace(tmp, old)
        if split == "test":
            write_text(dest / "test_targets_bop19.json", json.dumps(targets, indent=1) + "\n")


#: a split folder name: lower-case letters, digits, underscores (test, train_pbr, ...)
_SPLIT_RE = re.compile(r"[a-z][a-z0-9_]*")


def check_split_name(split: str) -> str:
    """``split`` if it can name a BOP split folder (``test``, ``train``, ``train_real``,
    ``train_pbr``, ``train_primesense``, ``val``, ...), else `InputError`."""
    if not isinstance(split, str) or not _SPLIT_RE.fullmatch(split) or split in ("models", "models_eval"):
        raise InputError(f"bad split name {split!r}: expected a BOP split folder name such as test, train, "
                         "train_real, train_pbr or train_primesense (lower-case letters, digits, _)")
    return split


def check_dataset_name(name: str) -> str:
    """``name`` if it can name one dataset folder under the BOP root (lm, lmo, tudl, ycbv,
    my set), else `InputError`: ``../esc``, an absolute path or ``a/b`` would write outside
    ``OUT/DATASET``, and a hidden name (``.x``) beside the writers' temporary folders."""
    ok = (isinstance(name, str) and name.strip() == name and name not in ("", ".", "..") and "/" not in name
          and os.sep not in name and "\0" not in name and not name.startswith("."))
    if not ok:
        raise InputError(f"bad dataset name {name!r}: expected one folder name such as lm, lmo or tudl "
                         "(no '/', not '..', not hidden)")
    return name


def _check_same_models(dest: Path, models_dir: Path, available: list[int]) -> None:
    """A split may only be added to a dataset whose ``models/`` holds the same object files."""
    have = dest / "models"
    for o in available:
        name = f"obj_{o:06d}.ply"
        if not (have / name).is_file() or (have / name).read_bytes() != (models_dir / name).read_bytes():
            raise InputError(f"dataset folder exists with other object models ({have / name} differs from "
                             f"{models_dir / name} or is missing); use another output root or dataset name", dest)


def _write_models(tmp, models_dir, info, available, camera, opt):
    """``models/`` (+ ``models_eval/`` when the source has one) and ``camera.json``."""
    for sub, src in (("models", models_dir), ("models_eval", models_dir.parent / "models_eval")):
        if sub == "models_eval" and not (src / "models_info.json").exists():
            continue
        (tmp / sub).mkdir()
        src_info = read_models_info(src / "models_info.json")
        for o in available:
            if (src / f"obj_{o:06d}.ply").exists():
                shutil.copyfile(src / f"obj_{o:06d}.ply", tmp / sub / f"obj_{o:06d}.ply")
        (tmp / sub / "models_info.json").write_text(
            json.dumps({str(o): src_info.get(o, info[o]) for o in available}, indent=2) + "\n")
    K = camera.K
    (tmp / "camera.json").write_text(json.dumps({
        "cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1],
        "width": camera.width, "height": camera.height, "depth_scale": opt.depth_scale}, indent=2) + "\n")


def _write_split(split_dir, split, available, info, meshes, num_scenes, images_per_scene, seed, noise, camera, opt,
                 progress):
    """The scene folders of one split; returns the BOP'19 targets (instances visible enough)."""
    import trimesh

    K = camera.K
    keys = () if split == "test" else (split,)  # test keeps its historical streams; other splits their own
    renderers = {o: ModelRenderer(meshes[o].vertices, meshes[o].faces) for o in available}
    targets = []
    total, done = num_scenes * images_per_scene, 0
    for s in range(1, num_scenes + 1):
        r = seeding.rng(seed, *keys, "scene", s)
        n_obj = len(available) if opt.objects_per_scene is None else min(opt.objects_per_scene, len(available))
        objs = sorted(r.choice(available, n_obj, replace=False).tolist())
        diam = [info[o]["diameter"] * MM for o in objs]
        world = _place_objects([(o, meshes[o].vertices, d) for o, d in zip(objs, diam)], r)
        extra_meshes, extra_poses = [], []
        if opt.table:
            table = trimesh.creation.box(extents=(2.0, 2.0, 0.02))
            extra_meshes.append(table)
            extra_poses.append(np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.0101], [0, 0, 0, 1.0]]))
        centre = np.mean([T[:3, 3] for T in world], axis=0)
        for _ in range(opt.occluders):
            side = r.uniform(0.2, 0.5, 3) * float(np.mean(diam))
            box = trimesh.creation.box(extents=side)
            T = np.eye(4)
            T[:3, :3] = random_rotation(r)
            T[:3, 3] = [*(centre[:2] + r.uniform(-1, 1, 2) * float(np.mean(diam))), side.max() / 2]
            extra_meshes.append(box)
            extra_poses.append(T)
        sd = split_dir / f"{s:06d}"
        for sub in ("depth", "mask", "mask_visib"):
            (sd / sub).mkdir(parents=True)
        scene_camera, scene_gt, scene_gt_info = {}, {}, {}
        for im in range(images_per_scene):
            ri = seeding.rng(seed, *keys, "image", s, im)
            dist = ri.uniform(*opt.distance_m)
            elev = math.radians(ri.uniform(*opt.elevation_deg))
            azim = ri.uniform(0, 2 * math.pi)
            eye = centre + dist * np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)])
            look = centre + ri.normal(0, 0.1 * float(np.mean(diam)), 3)
            T_cw = _look_at(eye, look)
            poses = [T_cw @ T for T in world]
            depth, ids = render_depth([meshes[o] for o in objs] + extra_meshes,
                                      poses + [T_cw @ T for T in extra_poses], camera)
            noisy = noise.apply(depth, ri)
            png = np.round(noisy / (MM * opt.depth_scale))
            png = np.clip(png, 0, 65535).astype(np.uint16)
            _save_png(sd / "depth" / f"{im:06d}.png", png)
            valid = png > 0
            scene_camera[str(im)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": opt.depth_scale,
                                     "cam_R_w2c": T_cw[:3, :3].reshape(-1).tolist(),
                                     "cam_t_w2c": (T_cw[:3, 3] / MM).tolist()}
            gts, gt_infos = [], []
            for g, (o, T) in enumerate(zip(objs, poses)):
                full = renderers[o].render(T[None], camera)[0].full(camera) > 0
                # BOP: the visible mask is part of the full one (visib_fract <= 1). The scene's z-buffer
                # and the object's own render can disagree on an edge pixel; such a pixel is not visible
                visib = (ids == g) & full
                _save_png(sd / "mask" / f"{im:06d}_{g:06d}.png", (full * 255).astype(np.uint8))
                _save_png(sd / "mask_visib" / f"{im:06d}_{g:06d}.png", (visib * 255).astype(np.uint8))
                n_all, n_vis = int(full.sum()), int(visib.sum())
                vf = n_vis / n_all if n_all else 0.0
                gts.append({"cam_R_m2c": T[:3, :3].reshape(-1).tolist(), "cam_t_m2c": (T[:3, 3] / MM).tolist(), "obj_id": int(o)})
                gt_infos.append({"bbox_obj": _bbox(full), "bbox_visib": _bbox(visib), "px_count_all": n_all,
                                 "px_count_valid": int((full & valid).sum()), "px_count_visib": n_vis,
                                 "visib_fract": vf})
                if vf >= opt.min_visib_fract and n_vis > 0:
                    targets.append({"im_id": im, "inst_count": 1, "obj_id": int(o), "scene_id": s})
            scene_gt[str(im)] = gts
            scene_gt_info[str(im)] = gt_infos
            done += 1
            if progress is not None:
                progress(done, total)
        for name, obj in (("scene_camera", scene_camera), ("scene_gt", scene_gt), ("scene_gt_info", scene_gt_info)):
            (sd / f"{name}.json").write_text(json.dumps(obj, indent=1) + "\n")
    return targets


#: object diameters (metres) given to meshes of arbitrary units turned into BOP models (BOP objects: 0.05-0.3 m)
MESH_DIAMETER_M = (0.08, 0.25)


def models_from_meshes(mesh_dir: str | os.PathLike, out_dir: str | os.PathLike, seed: int,
                       diameter_m: tuple[float, float] = MESH_DIAMETER_M) -> Path:
    """A BOP ``models/`` folder made from a folder of meshes in arbitrary units.

    Each mesh file below ``mesh_dir`` that holds a triangle mesh (sorted order; point clouds
    are skipped with a warning) is read by the training loader (`load_mesh_file`: centred,
    unit sphere, decimated to 20,000 faces), scaled to a diameter drawn uniformly from
    ``diameter_m`` (seeded by ``seed`` and its position), and written as
    ``obj_{i:06d}.ply`` in millimetres with a ``models_info.json`` (``diameter`` = largest
    vertex distance, bounding box) and ``source_files.json`` (obj id -> file name), so
    `render-bop` can render validation scenes of any shape set, e.g. the shared common meshes.
    """
    import warnings

    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    # lazy: pairs.meshes imports trimesh (about 2 s) through geometry.meshio
    from ..registration.pairs.meshes import load_mesh_file, mesh_files

    files = mesh_files(mesh_dir)
    if not files:
        raise InputError("no models_info.json and no mesh files (.off .obj .ply .stl) in this folder", mesh_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    info, names, skipped = {}, {}, []
    for f in files:
        try:
            m = load_mesh_file(f)
        except InputError as e:
            skipped.append(str(e))
            continue
        oid = len(info) + 1
        d_mm = 1000.0 * seeding.rng(seed, "mesh-model", oid).uniform(*diameter_m)
        v = np.asarray(m.vertices, dtype=np.float64)
        hull = v[ConvexHull(v).vertices] if len(v) > 4 else v
        v = v * (d_mm / float(pdist(hull).max()))
        m.vertices = v
        m.export(out / f"obj_{oid:06d}.ply", encoding="ascii")
        lo, hi = v.min(0), v.max(0)
        info[str(oid)] = {"diameter": d_mm, "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
                          "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2]}
        names[str(oid)] = f.name
    if skipped:
        warnings.warn(f"skipped {len(skipped)} files without a triangle mesh: " + "; ".join(skipped[:5]), stacklevel=2)
    if not info:
        raise InputError("none of the mesh files in this folder holds a triangle mesh", mesh_dir)
    (out / "models_info.json").write_text(json.dumps(info, indent=2) + "\n")
    (out / "source_files.json").write_text(json.dumps(names, indent=2) + "\n")
    return out


def dataset_name_for(models_dir: str | os.PathLike) -> str:
    """Dataset name from a models folder: ``.../bop_lmo/models`` -> ``lmo``."""
    parent = Path(models_dir).resolve().parent.name if Path(models_dir).name in ("models", "models_eval") else Path(models_dir).name
    return re.sub(r"^bop_", "", parent) or "dataset"


def scene_kwargs(cfg: dict, dataset_name: str) -> dict:
    """``noise``, ``camera`` and ``options`` for `write_scenes` from the preset's ``eval.render``."""
    rc = dict(cfg.get("eval", {}).get("render", {}) or {})
    noise = NoiseModel.from_config(rc)
    opt = SceneOptions(objects_per_scene=rc.get("objects_per_scene"), occluders=int(rc.get("occluders", 0)),
                       table=bool(rc.get("table", True)), depth_scale=float(rc.get("depth_scale", 0.1)),
                       min_visib_fract=float(rc.get("min_visib_fract", 0.1)))
    cam_name = str(rc.get("camera", "auto"))
    if cam_name == "auto":
        cam_name = "tudl" if dataset_name == "tudl" else "lm"
    return {"noise": noise, "camera": named_camera(cam_name, float(rc.get("image_scale", 1.0))), "options": opt}


def render_from_config(cfg: dict, out_root, models=None, dataset=None, scenes=None, images_per_scene=None,
                       seed=None, overwrite=False, progress=True, split="test") -> list[Path]:
    """`write_scenes` driven by the preset's ``eval.render`` section (CLI ``render-bop``);
    ``split`` names the split folder written (``test``, ``train``, ``train_pbr``, ...).

    ``eval.render`` keys: ``objects`` (models folders, ``data:`` paths allowed), ``scenes``,
    ``images_per_scene``, ``camera`` (lm | tudl), ``image_scale``, ``objects_per_scene``,
    ``occluders``, ``table``, ``depth_scale``, ``min_visib_fract``, ``noise_std_mm``,
    ``edge_dropout``, ``dropout``.
    """
    check_split_name(split)
    if dataset is not None:
        check_dataset_name(dataset)
    rc = dict(cfg.get("eval", {}).get("render", {}) or {})
    folders = [Path(models)] if models is not None else [resolve_data_path(p) for p in rc.get("objects", [])]
    if not folders:
        raise InputError("no models folder: pass --models or set eval.render.objects")
    if dataset is not None and len(folders) > 1:
        raise InputError("--dataset names one dataset; pass --models too")
    seed = int(cfg.get("seed", 0) if seed is None else seed)
    out = []
    for f in folders:
        name = dataset or dataset_name_for(f)
        made = None
        if not (f / "models_info.json").is_file() and f.is_dir():
            # a folder of meshes in arbitrary units (not a BOP models/ folder): BOP models first, in a
            # temporary folder (seeded: the same bytes every time, so a later split can be added)
            Path(out_root).mkdir(parents=True, exist_ok=True)
            made = Path(tempfile.mkdtemp(prefix=f".models-{name}.", dir=out_root))
            f = models_from_meshes(f, made, seed)
        n_sc = int(rc.get("scenes", 2) if scenes is None else scenes)
        n_im = int(rc.get("images_per_scene", 4) if images_per_scene is None else images_per_scene)
        bar = None
        if progress:
            from rich.progress import Progress

            bar = Progress(transient=True)
            bar.start()
            task = bar.add_task(f"rendering {name}/{split}", total=n_sc * n_im)
        try:
            out.append(write_scenes(out_root, name, f, n_sc, n_im, seed, **scene_kwargs(cfg, name),
                                    overwrite=overwrite, split=split,
                                    progress=(lambda d, t: bar.update(task, completed=d)) if bar else None))
        finally:
            if bar:
                bar.stop()
            if made is not None:
                shutil.rmtree(made, ignore_errors=True)
    return out


def evaluation_model_folders(cfg: dict) -> list[Path]:
    """The object folders a preset evaluates on (``eval.render.objects`` and ``pipeline.render``)."""
    folders = list((cfg.get("eval", {}).get("render", {}) or {}).get("objects", []) or [])
    folders += list(((cfg.get("pipeline", {}) or {}).get("render", {}) or {}).values())
    return [resolve_data_path(f).resolve() for f in folders if f]


def validation_scene_renderer(cfg: dict, seed: int, progress: bool = True):
    """The ``val_scenes`` callable of `registration.learned.train.train`: renders
    ``registration.train.val_scenes`` x ``val_images`` BOP-format scenes of the objects of
    ``val_data`` (a mesh folder such as ``data:common_meshes``, or a BOP models folder) with
    the preset's ``eval.render`` sensor into ``FOLDER/val/test`` (once; a resumed run reuses
    them) and returns ``bop:FOLDER/val/test``. Validation objects must not be evaluation
    objects: a ``val_data`` that is one of the preset's evaluation model folders is refused."""
    tc = (cfg.get("registration", {}) or {}).get("train", {}) or {}

    def render(folder: Path, val_data) -> str:
        src = resolve_data_path(str(val_data)).resolve()
        if not src.is_dir():
            raise InputError("registration.train.val_data: not a folder of meshes or BOP models", src)
        if src in evaluation_model_folders(cfg) or (src.name == "models" and src.parent / "models" in evaluation_model_folders(cfg)):
            raise InputError("registration.train.val_data names the evaluation objects: the checkpoint would be chosen "
                             "on the objects it is tested on; use other shapes (e.g. data:common_meshes)", src)
        split = Path(folder) / "val" / "test"
        if not (split.is_dir() and any(split.iterdir())):
            render_from_config(cfg, folder, models=src, dataset="val", scenes=int(tc.get("val_scenes", 3)),
                               images_per_scene=int(tc.get("val_images", 4)),
                               seed=seeding.derive_int(int(seed), "val-scenes"), progress=progress)
        return f"bop:{split}"

    return render
