"""Training meshes for pair making: read mesh files, a generated dataset or a policy, and
normalise every mesh to the unit sphere (bounding-box centre, as synthetic shapes are)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...geometry.meshio import MESH_EXTS, load_object
from ...geometry.surface_sampling import normalise_unit_sphere


def normalise_mesh(mesh, what: str = "mesh"):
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

    try:
        centre, r = normalise_unit_sphere(v)  # the same normalisation as synthetic shapes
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

    from ..._o3d import o3d  # lazy: loads open3d

    if max_faces <= 0 or len(mesh.faces) <= max_faces:
        return mesh
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
                                  o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)))
    m = m.simplify_quadric_decimation(target_number_of_triangles=int(max_faces))
    out = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.triangles), process=False)
    return out if len(out.faces) and float(out.area) > 0 else mesh


def load_mesh_file(path: str | os.PathLike, max_faces: int = 20000):
    """Load one mesh file (OFF/OBJ/PLY/STL) as a single normalised `trimesh.Trimesh`
    (decimated to at most ``max_faces`` faces, 0 = keep all).

    Read by the one validated loader, `autosynth.geometry.meshio.load_object`; a file that
    holds a point cloud and no faces is an `InputError`.
    """
    obj = load_object(path, normalise=False)
    if obj.mesh is None:
        raise InputError("holds a point cloud without faces, not a triangle mesh", obj.path)
    return simplify_mesh(normalise_mesh(obj.mesh, what=str(obj.path)), max_faces)


def mesh_files(folder: str | os.PathLike) -> list[Path]:
    """Every *.off/*.obj/*.ply/*.stl below ``folder``, sorted (deterministic order)."""
    d = Path(folder)
    return sorted(p for p in d.rglob("*") if p.is_file() and p.suffix.lower() in MESH_EXTS)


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
            raise InputError(f"no mesh files ({', '.join(MESH_EXTS)}) below this folder, and it is not a BOP "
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
        from ...synth import build_mesh, read_dataset  # lazy: loads trimesh

        ds = read_dataset(p)
        specs = getattr(ds, "specs", None)
        if not specs:
            raise InputError("dataset holds no shape specs, so its meshes cannot be rebuilt "
                             "(regenerate it with autosynth generate)", p)
        union = str(ds.attrs.get("union", "fast"))  # rebuild the shapes the way they were generated
        return [normalise_mesh(build_mesh(s, union=union), what=f"{p} shape {i}")
                for i, s in enumerate(list(specs)[: int(num_shapes)])]
    if suffix == ".json":
        from ...policy import Policy  # lazy: loads trimesh
        from ...synth import generate_meshes  # lazy: loads trimesh

        policy = Policy.load(p)
        return [normalise_mesh(m, what=f"{p} shape {i}") for i, m in enumerate(generate_meshes(policy, int(num_shapes), int(seed)))]
    if suffix in MESH_EXTS:
        return [load_mesh_file(p)]
    raise InputError(f"unsupported training data {p.suffix!r}: expected D.h5, a mesh folder or POLICY.json", p)
