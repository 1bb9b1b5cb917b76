"""Primitives, equation 2, truncation and union: invariants over the whole registry."""

from __future__ import annotations

import numpy as np
import pytest
import shapely.geometry
import trimesh
from scipy.spatial.transform import Rotation

from autosynth.errors import InputError
from autosynth.geometry import primitives as prim_mod
from autosynth.geometry.compose import _manifold_trim, sdf_truncate, sdf_union, truncate_mesh, union
from autosynth.geometry.primitives import available_primitives, get_primitive, point_triangle_distance, register_primitive, sdf_convex_polygon_2d
from autosynth.geometry.transforms import Transform, transform_plane
from autosynth.seeding import rng

ALL = available_primitives()
#: bound on |distance to the mesh - distance to the analytic surface| (the Hausdorff
#: distance of the two), as the module docstring states it; test_sdf_sign_agrees_with_mesh
#: checks it at random points, test_tessellation_error_is_what_the_docstring_says that
#: it is tight
TESS_TOL = {"sphere": 2.3e-3, "cone": 6.1e-4, "cylinder": 6.1e-4, "torus": 1.9e-3}


def test_tessellation_error_is_what_the_docstring_says():
    """The module docstring's bounds are the ones the tests use, and they are tight: the
    largest |sdf| over a dense barycentric grid of every mesh face (how far the mesh is
    from the analytic surface) is at most the bound and at least 0.8 of it (sphere,
    cylinder, torus: 0.98; cone: 0.84, its bound is set by the base rim, where the
    analytic circle lies outside the mesh's polygon)."""
    import re

    import autosynth.geometry.primitives as prim

    text = " ".join(prim.__doc__.split())
    doc = {name: float(v) for v, name in re.findall(r"(\d\.\de-\d) \((\w+)[:)]", text)}
    assert doc == TESS_TOL, f"the module docstring states {doc}"
    k = 24
    ij = np.array([(i, j) for i in range(k + 1) for j in range(k + 1 - i)]) / k
    bary = np.c_[ij, 1 - ij.sum(1)]
    for name, bound in TESS_TOL.items():
        p = get_primitive(name)
        pts = np.einsum("bk,fkd->fbd", bary, p.mesh.triangles).reshape(-1, 3)
        dev = float(np.abs(p.sdf(pts)).max())
        assert 0.8 * bound <= dev <= bound, f"{name}: the mesh deviates {dev:.3e}, documented {bound:.1e}"


def test_nine_paper_primitives_registered():
    assert set(ALL) >= {"sphere", "cuboid", "cone", "cylinder", "torus", "tetrahedron", "octahedron",
                        "icosahedron", "dodecahedron"}


@pytest.mark.parametrize("name", ALL)
def test_mesh_invariants(name):
    p = get_primitive(name)
    m = p.mesh
    assert m is get_primitive(name).mesh  # built once, reused
    assert m.is_watertight and m.is_winding_consistent and m.is_volume
    assert m.volume > 0  # outward winding
    lo, hi = m.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-9)
    assert (hi - lo).max() == pytest.approx(1.0, abs=1e-9)
    assert m.euler_number == (0 if name == "torus" else 2)
    # every face normal points away from the interior
    c = m.triangles_center
    assert np.all(p.sdf(c + 1e-3 * m.face_normals) > p.sdf(c - 1e-3 * m.face_normals))


@pytest.mark.parametrize("name", ALL)
def test_sdf_sign_agrees_with_mesh(name):
    p = get_primitive(name)
    u = rng(1, name).uniform(-0.7, 0.7, size=(4000, 3))
    d_mesh = -trimesh.proximity.signed_distance(p.mesh, u)  # trimesh: positive inside
    sdf = p.sdf(u)
    tol = TESS_TOL.get(name, 1e-9)
    far = np.abs(d_mesh) > 2 * tol
    assert far.sum() > 3000
    assert np.array_equal(sdf[far] < 0, d_mesh[far] < 0)
    assert np.array_equal(p.inside(u)[far], d_mesh[far] < 0)
    # exact distance: equal to the mesh distance up to the tessellation error
    np.testing.assert_allclose(sdf, d_mesh, atol=tol)
    # the mesh vertices lie on the implicit surface
    np.testing.assert_allclose(p.sdf(p.mesh.vertices), 0, atol=1e-9)


@pytest.mark.parametrize("n,f", [(1, 1), (7, 4), (50, 36), (300, 12)])
def test_point_triangle_distance_vs_trimesh(n, f):
    r = rng(2, n, f)
    tris = r.normal(size=(f, 3, 3))
    p = r.normal(size=(n, 3)) * 1.5
    mesh = trimesh.Trimesh(vertices=tris.reshape(-1, 3), faces=np.arange(3 * f).reshape(f, 3), process=False)
    _, ref, _ = trimesh.proximity.closest_point(mesh, p)
    np.testing.assert_allclose(point_triangle_distance(p, tris), ref, atol=1e-9)


@pytest.mark.parametrize("k", [3, 4, 7])
def test_convex_polygon_sdf_vs_shapely(k):
    ang = np.sort(rng(3, k).uniform(0, 2 * np.pi, k))
    verts = np.c_[np.cos(ang), 0.7 * np.sin(ang)]
    poly = shapely.geometry.Polygon(verts)
    q = rng(4, k).uniform(-1.5, 1.5, size=(500, 2))
    ref = np.array([(-1 if poly.contains(shapely.geometry.Point(x)) else 1) * poly.exterior.distance(shapely.geometry.Point(x))
                    for x in q])
    np.testing.assert_allclose(sdf_convex_polygon_2d(q, verts), ref, atol=1e-9)


def test_user_primitive_registry():
    name = "test_slab"
    try:
        p = register_primitive(name, lambda: trimesh.creation.box(extents=(4.0, 2.0, 1.0)))
        assert name in available_primitives()
        np.testing.assert_allclose(np.ptp(p.mesh.bounds, axis=0), [1.0, 0.5, 0.25], atol=1e-9)
        # no SDF given: the mesh signed distance is used
        assert p.inside(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.2]])).tolist() == [True, False]
        with pytest.raises(ValueError, match="already registered"):
            register_primitive(name, lambda: trimesh.creation.box())
        bad = register_primitive("test_open", lambda: trimesh.Trimesh(*trimesh.creation.box().vertices[None],
                                                                      faces=trimesh.creation.box().faces[:10]))
        with pytest.raises(InputError, match="closed"):
            _ = bad.mesh
    finally:
        prim_mod._REGISTRY.pop(name, None)
        prim_mod._REGISTRY.pop("test_open", None)
    with pytest.raises(InputError, match="unknown primitive"):
        get_primitive("test_slab")


# --------------------------------------------------------------- equation 2
def _direct(alpha, rotvec, shear, stretch, t, x):
    sx, sy, sz = shear
    ax, ay, az = stretch
    Sx = np.array([[1, sx, 0], [0, 1, 0], [0, 0, 1]], float)
    Sy = np.array([[1, 0, 0], [0, 1, sy], [0, 0, 1]], float)
    Sz = np.array([[1, 0, 0], [0, 1, 0], [sz, 0, 1]], float)
    Ax, Ay, Az = np.diag([ax, 1, 1]), np.diag([1, ay, 1]), np.diag([1, 1, az])
    R = Rotation.from_rotvec(rotvec).as_matrix()
    return np.stack([alpha * R @ Sx @ Sy @ Sz @ Ax @ Ay @ Az @ xi - t for xi in x])


@pytest.mark.parametrize("i", range(6))
def test_equation_2_against_direct_product(i):
    r = rng(5, i)
    alpha = float(np.exp(r.uniform(-0.8, 0.8)))
    rotvec, shear = r.normal(size=3), r.uniform(-0.8, 0.8, 3)
    stretch, t = np.exp(r.uniform(-1, 1, 3)), r.uniform(-1, 1, 3)
    tr = Transform(alpha, tuple(rotvec), tuple(shear), tuple(stretch), tuple(t))
    x = r.normal(size=(20, 3))
    np.testing.assert_allclose(tr.apply(x), _direct(alpha, rotvec, shear, stretch, t, x), atol=1e-12)
    h = np.c_[x, np.ones(len(x))] @ tr.matrix.T
    np.testing.assert_allclose(h[:, :3], tr.apply(x), atol=1e-12)
    np.testing.assert_allclose(tr.inverse_apply(tr.apply(x)), x, atol=1e-10)
    assert Transform.from_dict(tr.to_dict()) == tr
    assert np.linalg.det(tr.linear) == pytest.approx(alpha ** 3 * np.prod(stretch))
    # a local half-space maps to the world half-space of transform_plane
    n = r.normal(size=3)
    n /= np.linalg.norm(n)
    off = 0.2
    nw, ow = transform_plane(tr.linear, tr.t, n, off)
    u = r.uniform(-1, 1, (500, 3))
    assert np.array_equal(u @ n <= off, tr.apply(u) @ nw <= ow)


# ---------------------------------------------------------------- truncation
@pytest.mark.parametrize("name", ALL)
def test_truncation_is_capped_and_closed(name):
    m = get_primitive(name).mesh
    r = rng(6, name)
    for _ in range(6):
        n = r.normal(size=3)
        n /= np.linalg.norm(n)
        off = float(r.uniform(0, 0.5))
        cut = truncate_mesh(m, n, off)
        assert cut.is_watertight and cut.is_winding_consistent and cut.volume > 0
        assert (cut.vertices @ n - off).max() <= 1e-9  # nothing beyond the plane
        ref = _manifold_trim(m, n, off)
        assert cut.volume == pytest.approx(ref.volume, rel=1e-4)
        assert cut.volume <= m.volume + 1e-12


def test_torus_annulus_cut_is_repaired():
    """A cut across the torus below its equator has an annulus section; trimesh's capped
    slice is not watertight there, the fallback must be."""
    m = get_primitive("torus").mesh
    n = np.array([0.0, 0.0, 1.0])
    cut = truncate_mesh(m, n, -0.1)
    assert cut.is_watertight and cut.is_winding_consistent
    assert (cut.vertices[:, 2]).max() <= -0.1 + 1e-9
    # annulus cap: the exact volume of the lower torus slab is close to the tessellated one
    assert cut.volume == pytest.approx(_manifold_trim(m, n, -0.1).volume, rel=1e-6)
    assert len(cut.split(only_watertight=False)) == 1


def test_truncation_sphere_volume_matches_spherical_cap():
    m = get_primitive("sphere").mesh
    n = np.array([0.3, -0.2, 0.9])
    n /= np.linalg.norm(n)
    h = 0.5 - 0.2  # removed cap height
    cut = truncate_mesh(m, n, 0.2)
    exact = 4 / 3 * np.pi * 0.5 ** 3 - np.pi * h * h * (3 * 0.5 - h) / 3
    assert cut.volume == pytest.approx(exact, rel=0.01)


def test_truncation_edge_cases():
    m = get_primitive("cuboid").mesh
    assert truncate_mesh(m, [0, 0, 1], 0.9).volume == pytest.approx(1.0)  # plane misses
    assert len(truncate_mesh(m, [0, 0, 1], -0.9).faces) == 0  # everything cut away
    with pytest.raises(ValueError):
        truncate_mesh(m, [0, 0, 0], 0.1)


def test_sdf_ops():
    a, b = np.array([-1.0, 0.5, 2.0]), np.array([0.0, -1.0, 1.0])
    assert sdf_truncate(a, b).tolist() == [0.0, 0.5, 2.0]
    assert sdf_union(a, b).tolist() == [-1.0, -1.0, 1.0]


# --------------------------------------------------------------------- union
def test_fast_and_boolean_union():
    a = get_primitive("cuboid").mesh.copy()
    b = a.copy()
    b.apply_translation((0.5, 0.0, 0.0))
    fast = union([a, b], "fast")
    assert len(fast.faces) == 24 and len(fast.vertices) == 16  # merged, interior faces kept
    boo = union([a, b], "boolean")
    assert boo.is_watertight and boo.volume == pytest.approx(1.5, rel=1e-9)
    from autosynth.geometry.primitives import sdf_box

    def union_sdf(x):
        return sdf_union(sdf_box(x, 0.5), sdf_box(x - [0.5, 0, 0], 0.5))

    # boolean: only the outer boundary is left; fast: faces inside the other box are kept
    assert np.all(union_sdf(boo.triangles_center) > -1e-9)
    assert np.sum(union_sdf(fast.triangles_center) < -0.1) == 4
    with pytest.raises(InputError, match="unknown union"):
        union([a, b], "smooth")
