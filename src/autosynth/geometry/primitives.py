"""The nine shape primitives of the paper, as a registry a user can extend.

Every primitive has

* a closed, consistently (outward) wound triangle mesh of **unit size**: centred at the
  origin (bounding-box centre) with its longest bounding-box side equal to 1, so it
  fits in ``[-0.5, 0.5]^3``; the mesh is built once per process and reused;
* an exact signed distance function ``sdf(u) -> (n,)``, negative inside, zero on the
  surface, positive outside (the paper's implicit F), in the same unit frame. For the
  curved primitives (sphere, cylinder, cone, torus) the SDF is the analytic surface, of
  which the mesh is an inscribed tessellation; the distance of a point to the mesh and to
  the analytic surface differ by at most (unit frame) 2.3e-3 (sphere), 1.9e-3 (torus),
  6.1e-4 (cylinder), 6.1e-4 (cone: its base rim, a circle of 64 sections).

The built-in shapes (units of the unit frame):

============ ===================================================================
sphere        radius 0.5 (icosphere, 3 subdivisions: 642 vertices)
cuboid        cube of side 1
cone          base radius 0.5 at z = -0.5, apex at z = +0.5
cylinder      radius 0.5, axis z, z in [-0.5, 0.5]
torus         major radius 0.35, minor radius 0.15, axis z
tetrahedron   regular, vertices at the alternate corners of the cube [-0.5, 0.5]^3
octahedron    regular, vertices at +-0.5 e_i
icosahedron   regular, scaled so its bounding box is a unit cube
dodecahedron  regular, scaled so its bounding box is a unit cube
============ ===================================================================

Add your own with `register_primitive(name, make_mesh, sdf)`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import trimesh

from ..errors import InputError

SdfFn = Callable[[np.ndarray], np.ndarray]

_PHI = (1.0 + 5.0 ** 0.5) / 2.0


# --------------------------------------------------------------------------- SDFs
def sdf_sphere(u: np.ndarray, radius: float = 0.5) -> np.ndarray:
    """Exact SDF of a sphere at the origin. ``u`` (n, 3) -> (n,)."""
    return np.linalg.norm(u, axis=-1) - radius


def sdf_box(u: np.ndarray, half: np.ndarray | float = 0.5) -> np.ndarray:
    """Exact SDF of an axis-aligned box with half-extents ``half``; works in 2D or 3D."""
    q = np.abs(u) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside


def sdf_convex_polygon_2d(q: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Exact SDF of a convex polygon (vertices counter-clockwise, (k, 2)). ``q`` (n, 2) -> (n,)."""
    a = verts
    b = np.roll(verts, -1, axis=0)
    e = b - a  # (k, 2)
    w = q[:, None, :] - a[None]  # (n, k, 2)
    t = np.clip((w * e).sum(-1) / (e * e).sum(-1), 0.0, 1.0)
    d2 = ((w - t[..., None] * e) ** 2).sum(-1).min(axis=1)
    # outward normal of a CCW edge (ex, ey) is (ey, -ex)
    cross = e[None, :, 0] * w[..., 1] - e[None, :, 1] * w[..., 0]  # >0 left of edge (inside)
    inside = np.all(cross >= 0.0, axis=1)
    d = np.sqrt(d2)
    return np.where(inside, -d, d)


def _rho_z(u: np.ndarray) -> np.ndarray:
    return np.stack([np.hypot(u[:, 0], u[:, 1]), u[:, 2]], axis=1)


def sdf_cylinder(u: np.ndarray, radius: float = 0.5, half_height: float = 0.5) -> np.ndarray:
    """Exact SDF of a capped cylinder (axis z, centred): a 2D box in (rho, z)."""
    return sdf_box(_rho_z(u), np.array([radius, half_height]))


_CONE_PROFILE = np.array([[-0.5, -0.5], [0.5, -0.5], [0.0, 0.5]])  # CCW in (rho, z)


def sdf_cone(u: np.ndarray) -> np.ndarray:
    """Exact SDF of the unit cone (base radius 0.5 at z=-0.5, apex z=+0.5).

    A solid of revolution: the distance in the meridian half-plane (rho >= 0, z) to the
    profile triangle mirrored about the axis equals the 3D distance.
    """
    return sdf_convex_polygon_2d(_rho_z(u), _CONE_PROFILE)


def sdf_torus(u: np.ndarray, major: float = 0.35, minor: float = 0.15) -> np.ndarray:
    """Exact SDF of a torus with axis z."""
    q = _rho_z(u)
    return np.hypot(q[:, 0] - major, q[:, 1]) - minor


def point_triangle_distance(p: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Unsigned distance from points to the closest of a set of triangles.

    Args:
        p: (n, 3) points.
        tris: (f, 3, 3) triangle corners.
    Returns:
        (n,) distance to the nearest triangle (closed, including its interior).
    """
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]  # (f, 3)
    nrm = np.cross(b - a, c - a)
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    w = p[:, None, :] - a[None]  # (n, f, 3)
    h = (w * nrm[None]).sum(-1)  # signed height above the plane (n, f)
    proj = p[:, None, :] - h[..., None] * nrm[None]  # foot point (n, f, 3)
    # inside test of the foot point: same side of every edge
    ins = np.ones(h.shape, dtype=bool)
    for s, e in ((a, b), (b, c), (c, a)):
        ins &= (np.cross(e - s, proj - s[None]) * nrm[None]).sum(-1) >= -1e-12
    d2 = np.where(ins, h * h, np.inf)
    for s, e in ((a, b), (b, c), (c, a)):
        ed = e - s
        t = np.clip(((p[:, None, :] - s[None]) * ed[None]).sum(-1) / (ed * ed).sum(-1)[None], 0.0, 1.0)
        diff = p[:, None, :] - (s[None] + t[..., None] * ed[None])
        d2 = np.minimum(d2, (diff * diff).sum(-1))
    return np.sqrt(d2.min(axis=1))


def convex_polytope_sdf(mesh: trimesh.Trimesh) -> SdfFn:
    """Exact SDF of a convex polytope given as an outward-wound convex mesh.

    Inside, the distance to the boundary is the smallest distance to a facet plane;
    outside it is the distance to the nearest triangle.
    """
    normals = np.asarray(mesh.face_normals, dtype=float)
    offsets = (normals * mesh.triangles[:, 0]).sum(1)
    # merge coplanar triangles into unique planes for the inside test
    key = np.round(np.c_[normals, offsets], 9)
    _, idx = np.unique(key, axis=0, return_index=True)
    pn, po = normals[idx], offsets[idx]
    tris = np.asarray(mesh.triangles, dtype=float)

    def sdf(u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float).reshape(-1, 3)
        plane = u @ pn.T - po  # (n, planes)
        m = plane.max(axis=1)
        out = np.empty(len(u))
        inside = m <= 0
        out[inside] = m[inside]
        if np.any(~inside):
            out[~inside] = point_triangle_distance(u[~inside], tris)
        return out

    sdf.planes = (pn, po)
    return sdf


# ------------------------------------------------------------------------- meshes
def to_unit_size(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Centre at the bounding-box centre and scale the longest bounding-box side to 1."""
    m = mesh.copy()
    lo, hi = m.bounds
    m.apply_translation(-(lo + hi) / 2.0)
    m.apply_scale(1.0 / float((hi - lo).max()))
    return m


def _hull(points: np.ndarray) -> trimesh.Trimesh:
    return to_unit_size(trimesh.convex.convex_hull(np.asarray(points, dtype=float)))


def _sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=0.5)


def _cuboid() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(1.0, 1.0, 1.0))


def _cone() -> trimesh.Trimesh:
    m = trimesh.creation.cone(radius=0.5, height=1.0, sections=64)
    m.apply_translation((0.0, 0.0, -0.5))
    return m


def _cylinder() -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=0.5, height=1.0, sections=64)


def _torus() -> trimesh.Trimesh:
    return trimesh.creation.torus(major_radius=0.35, minor_radius=0.15, major_sections=64, minor_sections=24)


def _tetrahedron() -> trimesh.Trimesh:
    return _hull(np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]))


def _octahedron() -> trimesh.Trimesh:
    return _hull(np.vstack([np.eye(3), -np.eye(3)]))


def _icosahedron() -> trimesh.Trimesh:
    return _hull(trimesh.creation.icosahedron().vertices)


def _dodecahedron() -> trimesh.Trimesh:
    p, ip = _PHI, 1.0 / _PHI
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    rest = []
    for s1 in (-1, 1):
        for s2 in (-1, 1):
            rest += [[0, s1 * ip, s2 * p], [s1 * ip, s2 * p, 0], [s1 * p, 0, s2 * ip]]
    return _hull(np.vstack([cube, np.array(rest)]))


# ----------------------------------------------------------------------- registry
@dataclass(frozen=True)
class PrimitiveData:
    """Cached arrays of a unit primitive's mesh, for fast transformed sampling.

    Attributes:
        vertices (v, 3) float64, faces (f, 3) int64, edges (e, 2) int64 unique edges,
        triangles (f, 3, 3) float64.
    """

    vertices: np.ndarray
    faces: np.ndarray
    edges: np.ndarray
    triangles: np.ndarray
    #: (f, 3) cross products (b - a) x (c - a): twice the area times the unit normal
    face_cross: np.ndarray


class Primitive:
    """A registered primitive: a name, a unit-size mesh (built lazily, once) and an SDF."""

    def __init__(self, name: str, make_mesh: Callable[[], trimesh.Trimesh], sdf: SdfFn | None = None,
                 exact_mesh: bool = False, inside: Callable[[np.ndarray], np.ndarray] | None = None):
        self.name = name
        self._make_mesh = make_mesh
        self._sdf = sdf
        self._inside = inside
        #: True when the mesh *is* the shape (polytopes); False for tessellated curved shapes
        self.exact_mesh = exact_mesh

    @cached_property
    def mesh(self) -> trimesh.Trimesh:
        """The unit-size, closed, outward-wound mesh (do not modify; copy it)."""
        m = self._make_mesh()
        if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
            raise InputError(f"primitive {self.name!r}: make_mesh must return a non-empty trimesh.Trimesh")
        m = trimesh.Trimesh(vertices=np.asarray(m.vertices, float), faces=np.asarray(m.faces), process=True)
        if not m.is_watertight or not m.is_winding_consistent:
            raise InputError(f"primitive {self.name!r}: mesh must be closed and consistently wound")
        if m.volume < 0:
            m.invert()
        lo, hi = m.bounds
        if not (np.allclose((lo + hi) / 2, 0, atol=1e-6) and abs((hi - lo).max() - 1.0) < 1e-6):
            m = to_unit_size(m)
        m.vertices.flags.writeable = False
        m.faces.flags.writeable = False
        return m

    @cached_property
    def data(self) -> PrimitiveData:
        m = self.mesh
        return PrimitiveData(
            vertices=np.ascontiguousarray(m.vertices, dtype=float),
            faces=np.ascontiguousarray(m.faces, dtype=np.int64),
            edges=np.ascontiguousarray(m.edges_unique, dtype=np.int64),
            triangles=np.ascontiguousarray(m.triangles, dtype=float),
            face_cross=np.ascontiguousarray(m.triangles_cross, dtype=float),
        )

    @cached_property
    def _mesh_sdf(self) -> SdfFn:
        m = self.mesh

        def sdf(u: np.ndarray) -> np.ndarray:
            return -trimesh.proximity.signed_distance(m, np.asarray(u, float).reshape(-1, 3))

        return sdf

    def sdf(self, u: np.ndarray) -> np.ndarray:
        """Signed distance of points ``u`` (n, 3) in the unit frame; < 0 inside. Returns (n,)."""
        u = np.asarray(u, dtype=float).reshape(-1, 3)
        return (self._sdf or self._mesh_sdf)(u)

    def inside(self, u: np.ndarray) -> np.ndarray:
        """Boolean inside test ``sdf(u) < 0`` for (n, 3) points (a faster path when given)."""
        u = np.asarray(u, dtype=float).reshape(-1, 3)
        if self._inside is not None:
            return self._inside(u)
        return self.sdf(u) < 0

    def __repr__(self) -> str:
        return f"Primitive({self.name!r})"


_REGISTRY: dict[str, Primitive] = {}


def register_primitive(name: str, make_mesh: Callable[[], trimesh.Trimesh], sdf: SdfFn | None = None,
                       overwrite: bool = False, exact_mesh: bool = False,
                       inside: Callable[[np.ndarray], np.ndarray] | None = None) -> Primitive:
    """Add a primitive to the registry.

    Args:
        name: registry key (used in search-space YAML ``primitives:`` and shape specs).
        make_mesh: builds a closed, consistently wound mesh; it is recentred and scaled to
            unit size (longest bounding-box side 1) if it is not already.
        sdf: exact signed distance in the unit frame, (n, 3) -> (n,), < 0 inside. When
            omitted, the (slower) mesh signed distance of trimesh is used.
        exact_mesh: the mesh is the exact shape (polytope), not a tessellation.
        inside: optional fast boolean test equal to ``sdf(u) < 0``.
    """
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"primitive {name!r} is already registered")
    p = Primitive(name, make_mesh, sdf, exact_mesh=exact_mesh, inside=inside)
    _REGISTRY[name] = p
    return p


def get_primitive(name: str) -> Primitive:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise InputError(f"unknown primitive {name!r}; registered: {', '.join(_REGISTRY)}") from None


def available_primitives() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def _register_polytope(name: str, make: Callable[[], trimesh.Trimesh]) -> None:
    holder: dict[str, Any] = {}

    def _init() -> None:
        if "f" not in holder:
            holder["f"] = convex_polytope_sdf(_REGISTRY[name].mesh)
            holder["planes"] = holder["f"].planes

    def sdf(u: np.ndarray) -> np.ndarray:
        _init()
        return holder["f"](u)

    def inside(u: np.ndarray) -> np.ndarray:
        _init()
        pn, po = holder["planes"]
        return np.all(u @ pn.T < po, axis=1)

    register_primitive(name, make, sdf, exact_mesh=True, inside=inside)


register_primitive("sphere", _sphere, sdf_sphere)
register_primitive("cuboid", _cuboid, lambda u: sdf_box(u, 0.5), exact_mesh=True,
                   inside=lambda u: np.all(np.abs(u) < 0.5, axis=1))
register_primitive("cone", _cone, sdf_cone)
register_primitive("cylinder", _cylinder, sdf_cylinder)
register_primitive("torus", _torus, sdf_torus)
_register_polytope("tetrahedron", _tetrahedron)
_register_polytope("octahedron", _octahedron)
_register_polytope("icosahedron", _icosahedron)
_register_polytope("dodecahedron", _dodecahedron)

#: the built-in primitive names (every process has them; user ones are shipped to workers)
BUILTIN = tuple(_REGISTRY)


def user_primitive_entries(names) -> list[tuple]:
    """``(name, make_mesh, sdf, exact_mesh, inside)`` of the non-built-in primitives in ``names``,
    for re-registering them in worker processes (the callables must be picklable)."""
    out = []
    for n in dict.fromkeys(names):
        if n not in BUILTIN:
            p = get_primitive(n)
            out.append((n, p._make_mesh, p._sdf, p.exact_mesh, p._inside))
    return out


def install_primitives(entries) -> None:
    """Register primitives received from a parent process (worker initializer)."""
    for name, make_mesh, sdf, exact, inside in entries:
        register_primitive(name, make_mesh, sdf, overwrite=True, exact_mesh=exact, inside=inside)
