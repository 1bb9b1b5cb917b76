"""The target dataset D_tgt: one real object under many random rotations.

`make_target(path, rotations, points, seed)` loads a mesh or point cloud through the
shape engine's validated loader, normalises it exactly like synthetic shapes
(bounding-box centre at the origin, farthest point at distance 1), and returns
``rotations`` copies, each rotated by a uniformly random rotation (Haar measure on SO(3))
about the origin and sampled with ``points`` points: area-uniform on the surface of a
mesh (fresh points for every copy), or a random subset of a point cloud (without
replacement when the cloud is large enough).

The target may also be a folder of objects (every mesh or cloud file below it, sorted):
copy ``r`` then shows object ``r mod K``, so D_tgt spreads its rotations over a set of
objects (the paper's ablation with a designed set as target, Table 5).

Results are cached per process on (resolved path, file size and mtime, rotations,
points, seed): every trial of a search uses the same target.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from . import seeding
from .errors import InputError
from .geometry.meshio import CLOUD_EXTS, MESH_EXTS, load_object
from .geometry.rotations import random_rotations
from .geometry.surface_sampling import sample_triangles
from .paths import resolve_data_path

#: a cloud whose smallest principal extent is below this fraction of its largest is flat
FLATNESS_TOL = 1e-6


def check_not_degenerate(points: np.ndarray, path: str | os.PathLike) -> None:
    """Raise `InputError` when points (n, 3) are all equal, collinear or coplanar."""
    x = np.asarray(points, dtype=np.float64)
    if len(x) < 4:
        raise InputError(f"degenerate object: {len(x)} points cannot span a 3-D shape", path)
    sv = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    if not sv[0] > 0:
        raise InputError("degenerate object: all points are equal", path)
    if sv[2] <= FLATNESS_TOL * sv[0]:
        kind = "collinear" if sv[1] <= FLATNESS_TOL * sv[0] else "coplanar (a flat plane)"
        raise InputError(f"degenerate object: all points are {kind}; a target must be a 3-D shape", path)


def load_target_points(path: str | os.PathLike, points: int, rng: np.random.Generator,
                       _obj=None) -> np.ndarray:
    """One normalised sample of ``points`` points (points, 3) float64 of the object."""
    obj = _obj if _obj is not None else load_object(path, normalise=True)
    if obj.mesh is not None:
        tris = np.asarray(obj.mesh.vertices, dtype=np.float64)[np.asarray(obj.mesh.faces)]
        try:
            pts, _ = sample_triangles(tris, points, rng)
        except ValueError as e:
            raise InputError(f"cannot sample the mesh surface: {e}", obj.path) from None
        return pts
    cloud = obj.points
    idx = rng.choice(len(cloud), size=points, replace=len(cloud) < points)
    return cloud[idx]


def make_target(path: str | os.PathLike, rotations: int = 100, points: int = 512, seed: int = 0) -> np.ndarray:
    """D_tgt: (rotations, points, 3) float32, normalised object under random rotations.

    Args:
        path: mesh (PLY/OBJ/OFF/STL) or point cloud (PLY/PCD/XYZ/NPY); ``data:`` paths
            resolve into the shared data folder.
        rotations: number of rotated copies (the paper uses 100).
        points: points per copy.
        seed: seed of the rotations and the point sampling.

    Raises:
        InputError: missing, empty, unparsable, non-finite or degenerate (all points
            equal, collinear, flat) object; non-positive sizes.
    The returned array is read-only (it is shared through the per-process cache).
    """
    rotations, points, seed = int(rotations), int(points), int(seed)
    if rotations < 1:
        raise InputError(f"target.rotations must be >= 1, got {rotations}")
    if points < 1:
        raise InputError(f"target.points must be >= 1, got {points}")
    if seed < 0:
        raise InputError(f"target seed must be >= 0, got {seed}")
    p = resolve_data_path(path)
    try:
        if p.is_dir():
            stamp = tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in object_files(p))
        else:
            st = p.stat()
            stamp = (st.st_size, st.st_mtime_ns)
    except OSError:
        stamp = None  # load_object raises the proper InputError
    return _make_target_cached(str(p.resolve() if stamp else p), stamp, rotations, points, seed)


def object_files(folder: str | os.PathLike) -> list[Path]:
    """Every mesh or point-cloud file below ``folder``, sorted (the objects of a folder target)."""
    exts = set(MESH_EXTS) | set(CLOUD_EXTS)
    return sorted(f for f in Path(folder).rglob("*") if f.is_file() and f.suffix.lower() in exts)


@functools.lru_cache(maxsize=8)
def _make_target_cached(path: str, stamp, rotations: int, points: int, seed: int) -> np.ndarray:
    if Path(path).is_dir():
        files = object_files(path)
        if not files:
            raise InputError("target folder holds no mesh or point-cloud file", path)
        objs = [load_object(f, normalise=True) for f in files]
    else:
        objs = [load_object(path, normalise=True)]
    for obj in objs:
        check_not_degenerate(obj.points if obj.mesh is None else obj.mesh.vertices, obj.path)
    rot = random_rotations(rotations, seeding.rng(seed, "target", "rotations"))
    out = np.empty((rotations, points, 3), dtype=np.float32)
    for r in range(rotations):
        obj = objs[r % len(objs)]
        pts = load_target_points(obj.path, points, seeding.rng(seed, "target", "points", r), _obj=obj)
        out[r] = pts @ rot[r].T
    out.setflags(write=False)
    return out


def check_target(path: str | os.PathLike) -> None:
    """Load the target object (or every object of a target folder) and refuse a
    non-finite or degenerate one (`InputError` naming the file), without sampling D_tgt:
    what a search checks before its first trial."""
    p = resolve_data_path(path)
    if Path(p).is_dir():
        files = object_files(p)
        if not files:
            raise InputError("target folder holds no mesh or point-cloud file", p)
    else:
        files = [Path(p)]
    for f in files:
        obj = load_object(f, normalise=True)
        check_not_degenerate(obj.points if obj.mesh is None else obj.mesh.vertices, obj.path)


def clear_cache() -> None:
    """Forget cached target datasets (tests, long-lived processes)."""
    _make_target_cached.cache_clear()
