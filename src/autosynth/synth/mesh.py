"""The mesh path: a spec's mesh (truncate, transform, union, normalise), and its samples.

Union semantics (``union=``): ``"fast"`` (default) is the paper's merge of vertices
and faces, so the surfaces of overlapping primitives that lie inside another primitive
are kept and sampled (as in the paper's datasets); ``"boolean"`` is the true union
(manifold3d), whose surface is only the outer boundary.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np
import trimesh

from ..errors import InputError
from ..geometry.compose import UNIONS, truncate_mesh
from ..geometry.compose import union as union_meshes
from ..geometry.primitives import get_primitive
from ..geometry.surface_sampling import normalise_unit_sphere
from ..geometry.transforms import Transform
from .spec import as_spec


def build_mesh(spec: Mapping[str, Any] | str, union: str = "fast", normalise: bool = True) -> trimesh.Trimesh:
    """The mesh of a spec: truncate (capped), transform (eq. 2), union, normalise.

    Deterministic: the same spec always gives the same mesh. The spec is stored in
    ``mesh.metadata["autosynth_spec"]``.

    Args:
        spec: a shape spec (dict or JSON text).
        union: ``"fast"`` (merge, the paper's) or ``"boolean"`` (manifold3d).
        normalise: centre and scale into the unit sphere.
    """
    spec = as_spec(spec)
    if union not in UNIONS:
        raise InputError(f"unknown union {union!r}; valid: {', '.join(UNIONS)}")
    parts = []
    for p in spec["primitives"]:
        mesh = get_primitive(p["type"]).mesh
        tr = p.get("truncation")
        mesh = truncate_mesh(mesh, np.asarray(tr["normal"]), tr["offset"]) if tr else mesh.copy()
        if len(mesh.faces) == 0:
            continue
        mesh.apply_transform(Transform.from_dict(p).matrix)
        parts.append(mesh)
    if not parts:
        raise InputError("shape spec yields an empty shape (every primitive cut away)")
    out = union_meshes(parts, union)
    if normalise:
        used = np.unique(out.faces)
        c, s = normalise_unit_sphere(out.vertices[used])
        out.apply_translation(-c)
        out.apply_scale(1.0 / s)
    out.metadata["autosynth_spec"] = json.dumps(spec)
    return out


def sample_points_mesh(spec: Mapping[str, Any] | str, n: int, rng: np.random.Generator, union: str = "fast",
                       normals: bool = False):
    """Reference path: build the mesh, then ``trimesh.sample.sample_surface`` it.

    Returns ``(n, 3) float32`` points, or ``(points, normals)`` when ``normals``.
    """
    mesh = build_mesh(spec, union=union)
    pts, fid = trimesh.sample.sample_surface(mesh, int(n), seed=rng)
    pts = np.asarray(pts, dtype=np.float32)
    if normals:
        return pts, np.asarray(mesh.face_normals[fid], dtype=np.float32)
    return pts

