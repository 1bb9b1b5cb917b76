"""One validated loader for real objects: meshes and point clouds.

Meshes: PLY, OBJ, OFF, STL (trimesh). Point clouds: PLY without faces, PCD and PTS
(Open3D), XYZ (text, first three columns), NPY ((n, 3) or (n, >=3) array, no pickle).
Every problem (missing file, unknown extension, unparsable content, no vertices,
NaN/inf coordinates, degenerate extent) raises `InputError` naming the file.
With ``normalise=True`` the object is centred and scaled into the unit sphere exactly
as synthetic shapes are (bounding-box centre, largest distance -> 1).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from ..errors import InputError
from ..paths import resolve_data_path
from .surface_sampling import normalise_unit_sphere as _normalise

MESH_EXTS = (".ply", ".obj", ".off", ".stl")
CLOUD_EXTS = (".ply", ".pcd", ".xyz", ".pts", ".npy")


@dataclass
class LoadedObject:
    """A loaded real object.

    Attributes:
        points: (N, 3) float64 vertices (mesh) or points (cloud), normalised if requested.
        mesh: the triangle mesh, or None for a point cloud (same frame as ``points``).
        path: the file.
        centre: (3,) the centre subtracted (original units; zeros when not normalised).
        scale: the scale divided by (1.0 when not normalised).
    """

    points: np.ndarray
    mesh: trimesh.Trimesh | None
    path: Path
    centre: np.ndarray
    scale: float

    @property
    def is_mesh(self) -> bool:
        return self.mesh is not None


def normalise_unit_sphere(x: np.ndarray) -> tuple[np.ndarray, float]:
    """``(centre, scale)`` so that ``(x - centre) / scale`` fits the unit sphere (max norm 1)."""
    return _normalise(x)


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _ply_header(p: Path) -> tuple[str, list[tuple[str, int, list[tuple]]], int]:
    """``(format, [(element, count, properties)], header bytes)`` of a PLY file.

    A property is ``("scalar", type)`` or ``("list", count type, item type)``.
    """
    with open(p, "rb") as fh:
        head = fh.read(1 << 16)
    if not head.startswith(b"ply"):
        raise InputError("cannot parse PLY file: it does not start with 'ply' (not a PLY file)", p)
    end = head.find(b"end_header")
    if end < 0:
        raise InputError("truncated or malformed PLY header (no 'end_header' line)", p)
    nl = head.find(b"\n", end)
    header_len = len(head) if nl < 0 else nl + 1
    fmt, elements = "", []
    for raw in head[:end].decode("ascii", "replace").splitlines():
        parts = raw.split()
        if not parts:
            continue
        if parts[0] == "format" and len(parts) > 1:
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3:
            try:
                elements.append((parts[1], int(parts[2]), []))
            except ValueError:
                raise InputError(f"malformed PLY header line {raw.strip()!r}", p) from None
        elif parts[0] == "property" and elements:
            if len(parts) >= 5 and parts[1] == "list":
                elements[-1][2].append(("list", parts[2], parts[3]))
            elif len(parts) >= 3:
                elements[-1][2].append(("scalar", parts[1]))
    return fmt, elements, header_len


def _row_complete(tokens: list[str], props: list[tuple]) -> bool:
    """Whether an ASCII PLY row holds every property its element declares."""
    i = 0
    for prop in props:
        if prop[0] == "list":
            if i >= len(tokens):
                return False
            try:
                i += 1 + int(float(tokens[i]))
            except ValueError:
                return False
        else:
            i += 1
        if i > len(tokens):
            return False
    return True


def check_ply(p: Path) -> None:
    """Raise `InputError` saying "truncated" when a PLY file ends before the data its
    header declares (a cut-off download or copy), instead of a parser's generic error."""
    fmt, elements, header_len = _ply_header(p)
    declared = ", ".join(f"element {name} {n}" for name, n, _ in elements)
    if fmt == "ascii":
        with open(p, "rb") as fh:
            fh.seek(header_len)
            rows = [r for r in fh.read().split(b"\n") if r.strip()]
        need = sum(n for _, n, _ in elements)
        if len(rows) < need:
            raise InputError(f"truncated PLY file: the header declares {declared} ({need} data rows), "
                             f"the file ends after {len(rows)}", p)
        if elements and need:
            last = [e for e in elements if e[1] > 0][-1]
            if not _row_complete(rows[need - 1].split(), last[2]):
                raise InputError(f"truncated PLY file: its last {last[0]} row is cut off", p)
    elif fmt.startswith("binary") and all(prop[0] == "scalar" for _, _, props in elements for prop in props):
        try:
            need = sum(n * sum(_PLY_SIZES[prop[1]] for prop in props) for _, n, props in elements)
        except KeyError:
            return  # unknown type: trimesh reports it
        have = p.stat().st_size - header_len
        if have < need:
            raise InputError(f"truncated PLY file: the header declares {declared} ({need} bytes of data), "
                             f"the file holds {have}", p)


def _load_mesh_or_ply_cloud(p: Path):
    if p.suffix.lower() == ".ply":
        check_ply(p)
    try:
        obj = trimesh.load(p, process=False)
    except Exception as e:  # trimesh raises many types on corrupt input
        if p.suffix.lower() == ".ply" and "unexpected length" in str(e):
            raise InputError("truncated or corrupt binary PLY file: its data does not match the sizes "
                             "its header declares", p) from None
        raise InputError(f"cannot parse {p.suffix[1:].upper()} file: {type(e).__name__}: {e}", p) from None
    if isinstance(obj, trimesh.Scene):
        geoms = list(obj.dump()) if obj.geometry else []
        meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if meshes:
            obj = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
        elif geoms:
            obj = trimesh.PointCloud(np.vstack([np.asarray(g.vertices) for g in geoms]))
        else:
            raise InputError("file holds no vertices (empty mesh)", p)
    if isinstance(obj, trimesh.Trimesh):
        if len(obj.faces) == 0:
            if len(obj.vertices) == 0:
                raise InputError("file holds no vertices (empty mesh)", p)
            return np.asarray(obj.vertices, dtype=float), None
        return np.asarray(obj.vertices, dtype=float), obj
    if isinstance(obj, trimesh.PointCloud):
        return np.asarray(obj.vertices, dtype=float), None
    raise InputError(f"file holds no mesh or point cloud (found {type(obj).__name__})", p)


def _load_pcd(p: Path) -> np.ndarray:
    from .._o3d import o3d  # lazy: Open3D is heavy

    head = p.read_bytes()[:11]
    if not head.startswith(b"#") and not head.startswith(b"VERSION") and not head.startswith(b"FIELDS"):
        raise InputError("not a PCD file (no PCD header)", p)
    pc = o3d.io.read_point_cloud(str(p), format="pcd")
    return np.asarray(pc.points, dtype=float)


def _load_pts(p: Path) -> np.ndarray:
    from .._o3d import o3d  # lazy: Open3D is heavy

    return np.asarray(o3d.io.read_point_cloud(str(p), format="pts").points, dtype=float)


def _load_xyz(p: Path) -> np.ndarray:
    try:
        a = np.loadtxt(p, dtype=float, ndmin=2)
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"cannot parse XYZ text: {e}", p) from None
    if a.size == 0:
        return np.zeros((0, 3))
    if a.shape[1] < 3:
        raise InputError(f"XYZ rows need at least 3 columns, found {a.shape[1]}", p)
    return a[:, :3]


def _load_npy(p: Path) -> np.ndarray:
    try:
        a = np.load(p, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise InputError(f"cannot read NPY array (pickled or corrupt): {e}", p) from None
    if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] < 3:
        raise InputError(f"NPY point cloud must have shape (n, 3), found {getattr(a, 'shape', None)}", p)
    if not np.issubdtype(a.dtype, np.number):
        raise InputError(f"NPY point cloud must be numeric, found {a.dtype}", p)
    return a[:, :3].astype(float)


def check_input_file(p: Path, what: str = "file") -> None:
    """Raise `InputError` naming ``p`` unless it is a readable regular file: says which of
    missing, broken symbolic link, symbolic-link loop, folder or unreadable it is."""
    import errno

    try:
        st = p.stat()
    except FileNotFoundError:
        if p.is_symlink():
            raise InputError(f"{what} not found: broken symbolic link to {os.readlink(p)}", p) from None
        raise InputError(f"{what} not found", p) from None
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise InputError(f"{what} is a symbolic link loop (the links point at each other)", p) from None
        raise InputError(f"cannot access {what}: {e.strerror}", p) from None
    import stat as _stat

    if _stat.S_ISDIR(st.st_mode):
        raise InputError(f"{what} expected, found a folder", p)
    if not _stat.S_ISREG(st.st_mode):
        raise InputError(f"{what} is not a regular file", p)
    if not os.access(p, os.R_OK):
        raise InputError(f"{what} is not readable (permission denied)", p)


def load_object(path: str | os.PathLike, normalise: bool = True) -> LoadedObject:
    """Load a mesh (PLY, OBJ, OFF, STL) or a point cloud (PLY, PCD, XYZ, PTS, NPY), validated.

    Args:
        path: the file; ``data:REL`` paths resolve into the shared data folder.
        normalise: centre (bounding-box centre) and scale into the unit sphere.
    Raises:
        InputError: missing/unreadable/corrupt file, unknown extension, no points, NaN or
            inf coordinates, all points equal.
    """
    p = resolve_data_path(path)
    check_input_file(p, "object file")
    ext = p.suffix.lower()
    if ext not in MESH_EXTS + CLOUD_EXTS:
        raise InputError(
            f"unsupported extension {ext or '(none)'!r}; meshes: {', '.join(MESH_EXTS)}; "
            f"point clouds: {', '.join(CLOUD_EXTS)}", p)
    if p.stat().st_size == 0:
        raise InputError("file is empty (0 bytes)", p)
    mesh = None
    if ext in MESH_EXTS:
        pts, mesh = _load_mesh_or_ply_cloud(p)
    elif ext == ".pcd":
        pts = _load_pcd(p)
    elif ext == ".xyz":
        pts = _load_xyz(p)
    elif ext == ".pts":
        pts = _load_pts(p)
    else:
        pts = _load_npy(p)
    if len(pts) == 0:
        raise InputError("file holds no points (empty mesh or cloud)", p)
    if not np.all(np.isfinite(pts)):
        bad = int((~np.isfinite(pts)).any(axis=1).sum())
        raise InputError(f"{bad} of {len(pts)} points have NaN or infinite coordinates", p)
    if mesh is not None:
        faces = np.asarray(mesh.faces)
        if faces.min() < 0 or faces.max() >= len(pts):
            raise InputError("face indices out of range", p)
    centre, scale = np.zeros(3), 1.0
    if normalise:
        try:
            centre, scale = normalise_unit_sphere(pts if mesh is None else pts[np.unique(mesh.faces)])
        except ValueError as e:
            raise InputError(f"cannot normalise: {e}", p) from None
        pts = (pts - centre) / scale
        if mesh is not None:
            mesh = trimesh.Trimesh(vertices=pts, faces=np.asarray(mesh.faces), process=False)
    return LoadedObject(points=np.asarray(pts, dtype=float), mesh=mesh, path=p, centre=np.asarray(centre), scale=float(scale))
