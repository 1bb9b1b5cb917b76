"""Truncation by a plane and union of primitives (paper eqs. 3-4), on meshes and SDFs.

Truncation keeps ``{x : normal . x <= offset}`` of a closed mesh and closes the cut with
a cap, ``F_trunc = max(F, F_plane)`` with ``F_plane(x) = normal . x - offset``.

Union has two engines behind one switch (`UNIONS` registry):

* ``"fast"`` (default, the paper's): concatenate the vertices and faces of the parts.
  Surfaces of overlapping parts that lie inside another part are *kept*, exactly as the
  paper's merged meshes; the result is a closed (possibly self-intersecting) surface.
* ``"boolean"``: the true union ``min(F_1, ..., F_m)`` computed by manifold3d
  (``trimesh.boolean.union(engine="manifold")``); interior surfaces are removed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import trimesh

from ..errors import InputError


def sdf_truncate(f: np.ndarray, f_plane: np.ndarray) -> np.ndarray:
    """``max(F, F_plane)`` elementwise."""
    return np.maximum(f, f_plane)


def sdf_union(*fs: np.ndarray) -> np.ndarray:
    """``min(F_1, ..., F_m)`` elementwise."""
    return np.minimum.reduce(fs)


def _manifold_trim(mesh: trimesh.Trimesh, normal: np.ndarray, offset: float) -> trimesh.Trimesh:
    import manifold3d

    m = manifold3d.Manifold(
        manifold3d.Mesh(
            vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
            tri_verts=np.asarray(mesh.faces, dtype=np.uint32),
        )
    )
    # trim_by_plane keeps the side the normal points to: {x : n' . x >= o'}
    kept = m.trim_by_plane((-normal).tolist(), -float(offset))
    out = kept.to_mesh()
    return trimesh.Trimesh(vertices=np.asarray(out.vert_properties)[:, :3], faces=np.asarray(out.tri_verts), process=True)


def truncate_mesh(mesh: trimesh.Trimesh, normal: np.ndarray, offset: float) -> trimesh.Trimesh:
    """Cut a closed mesh by a plane, keeping ``normal . x <= offset``, and cap the cut.

    Uses trimesh's capped plane slice; when that result is not watertight (it happens,
    e.g. for some torus cuts whose section has several loops), the cut is redone with
    manifold3d's plane trim, which always returns a closed manifold. An empty result
    (plane beyond the whole mesh) is returned as an empty mesh.

    Args:
        mesh: closed, outward-wound mesh.
        normal: (3,) plane normal (any length > 0).
        offset: plane offset, in units of ``normal / |normal|``.
    """
    n = np.asarray(normal, dtype=float).reshape(3)
    ln = float(np.linalg.norm(n))
    if not ln > 0:
        raise ValueError("truncation normal must be non-zero")
    n, offset = n / ln, float(offset) / ln
    s = mesh.vertices @ n - offset
    if np.all(s <= 0):
        return mesh.copy()
    if np.all(s >= 0):
        return trimesh.Trimesh()
    try:
        cut = trimesh.intersections.slice_mesh_plane(mesh, plane_normal=-n, plane_origin=n * offset, cap=True)
        ok = cut.is_watertight and cut.is_winding_consistent and cut.volume > 0
    except (ValueError, IndexError):  # triangulation failures on odd sections
        ok = False
    if not ok:
        cut = _manifold_trim(mesh, n, offset)
    return cut


def union_fast(meshes: Sequence[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Merge vertices and faces (no boolean): the paper's fast union."""
    parts = [m for m in meshes if len(m.faces)]
    if not parts:
        return trimesh.Trimesh()
    if len(parts) == 1:
        return parts[0].copy()
    return trimesh.util.concatenate(parts)


def union_boolean(meshes: Sequence[trimesh.Trimesh]) -> trimesh.Trimesh:
    """True boolean union by manifold3d."""
    parts = [m for m in meshes if len(m.faces)]
    if not parts:
        return trimesh.Trimesh()
    if len(parts) == 1:
        return parts[0].copy()
    return trimesh.boolean.union(parts, engine="manifold")


#: union engines: name -> function(list of meshes) -> mesh; add your own here
UNIONS: dict[str, Callable[[Sequence[trimesh.Trimesh]], trimesh.Trimesh]] = {
    "fast": union_fast,
    "boolean": union_boolean,
}


def union(meshes: Sequence[trimesh.Trimesh], method: str = "fast") -> trimesh.Trimesh:
    """Union of meshes with the engine ``method`` (``"fast"`` or ``"boolean"``)."""
    try:
        fn = UNIONS[method]
    except KeyError:
        raise InputError(f"unknown union {method!r}; valid: {', '.join(UNIONS)}") from None
    return fn(meshes)
