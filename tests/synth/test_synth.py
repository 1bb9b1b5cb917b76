"""Shape specs, the mesh and point paths, sampling statistics, datasets and their files."""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.stats import chisquare

from autosynth.errors import InputError
from autosynth.geometry.primitives import get_primitive, point_triangle_distance
from autosynth.geometry.surface_sampling import normalise_unit_sphere, sample_triangles, sample_triangles_naive, triangle_areas
from autosynth.geometry.transforms import Transform, transform_plane
from autosynth.policy import Policy, SearchSpace
from autosynth.seeding import rng
from autosynth.synth import (
    build_mesh,
    generate_dataset,
    generate_meshes,
    generate_points,
    read_dataset,
    sample_points,
    sample_points_mesh,
    sample_shape_spec,
    write_dataset,
    write_generated,
)

MID = Policy.from_labels("4,4,4,4,4,4,4,4,4,2,4")


def _spec(prims):
    base = {"alpha": 1.0, "rotvec": [0, 0, 0], "shear": [0, 0, 0], "stretch": [1, 1, 1],
            "translation": [0, 0, 0], "truncation": None}
    return {"version": 1, "primitives": [{**base, **p} for p in prims]}


def chamfer(a, b):
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return 0.5 * (np.mean(da ** 2) + np.mean(db ** 2))


# -------------------------------------------------------------------- specs
def test_spec_is_serialisable_and_deterministic():
    s1 = sample_shape_spec(Policy.full_range(), rng(0, 5))
    s2 = sample_shape_spec(Policy.full_range(), rng(0, 5))
    assert s1 == s2
    assert json.loads(json.dumps(s1)) == s1
    assert sample_shape_spec(Policy.full_range(), rng(0, 6)) != s1


def test_label_zero_gives_untransformed_single_primitive():
    for i in range(20):
        s = sample_shape_spec(Policy((0,) * 11), rng(1, i))
        assert len(s["primitives"]) == 1
        p = s["primitives"][0]
        assert p["alpha"] == 1.0 and p["truncation"] is None
        assert p["rotvec"] == [0, 0, 0] or np.allclose(p["rotvec"], 0)
        assert np.allclose(p["shear"], 0) and np.allclose(p["stretch"], 1) and np.allclose(p["translation"], 0)


@pytest.mark.parametrize("labels", ["8,8,8,8,8,8,8,8,8,8,8", "1,2,3,4,5,6,7,8,0,3,5", "4,4,4,4,4,4,4,4,4,2,4"])
def test_spec_parameters_within_magnitudes(labels):
    pol = Policy.from_labels(labels)
    mag = SearchSpace.default().magnitudes(pol)
    counts, cut = [], 0
    kinds = set()
    for i in range(200):
        s = sample_shape_spec(pol, rng(2, i))
        counts.append(len(s["primitives"]))
        for p in s["primitives"]:
            kinds.add(p["type"])
            assert np.linalg.norm(p["rotvec"]) <= mag["rotation"] + 1e-12
            assert np.all(np.abs(p["translation"]) <= mag["translation"])
            assert abs(math.log(p["alpha"])) <= mag["scale"] + 1e-12
            for k, a in enumerate("xyz"):
                assert abs(p["shear"][k]) <= mag[f"shear_{a}"]
                assert abs(math.log(p["stretch"][k])) <= mag[f"stretch_{a}"] + 1e-12
            if p["truncation"]:
                cut += 1
                assert np.linalg.norm(p["truncation"]["normal"]) == pytest.approx(1.0)
                assert 0 <= p["truncation"]["offset"] <= 0.5
    assert min(counts) >= 1 and max(counts) == mag["num_primitives"]
    n_prims = sum(counts)
    assert abs(cut / n_prims - mag["truncation"]) < 4 * math.sqrt(0.25 / n_prims) + 1e-9
    assert len(kinds) == 9


def test_bad_spec():
    with pytest.raises(InputError, match="unknown primitive"):
        build_mesh(_spec([{"type": "blob"}]))
    with pytest.raises(InputError, match="non-positive|non-finite"):
        build_mesh(_spec([{"type": "sphere", "alpha": float("nan")}]))
    with pytest.raises(InputError, match="primitives"):
        sample_points({"version": 1, "primitives": []}, 10, rng(0))
    with pytest.raises(InputError, match="malformed"):
        build_mesh("{oops")


# ---------------------------------------------------------------- mesh path
def test_spec_replay_gives_identical_mesh():
    for i in range(5):
        spec = sample_shape_spec(Policy.full_range(), rng(3, i))
        a, b = build_mesh(spec), build_mesh(json.dumps(spec))
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
        assert json.loads(a.metadata["autosynth_spec"]) == spec
        assert np.linalg.norm(a.vertices, axis=1).max() == pytest.approx(1.0, abs=1e-9)


def test_boolean_union_mesh_is_closed_outer_surface():
    spec = _spec([{"type": "cuboid"}, {"type": "sphere", "translation": [-0.4, 0, 0]}])
    m = build_mesh(spec, union="boolean")
    assert m.is_watertight and m.is_winding_consistent
    fast = build_mesh(spec, union="fast")
    assert len(fast.faces) == 12 + len(get_primitive("sphere").mesh.faces)
    # boolean surface points are not inside either primitive
    pts = sample_points(spec, 2000, rng(4), union="boolean")
    assert pts.shape == (2000, 3)
    c, s = normalise_unit_sphere(np.vstack([get_primitive("cuboid").mesh.vertices,
                                            get_primitive("sphere").mesh.vertices + [0.4, 0, 0]]))
    world = pts * s + c
    inner = np.minimum(get_primitive("cuboid").sdf(world), get_primitive("sphere").sdf(world - [0.4, 0, 0]))
    assert inner.min() > -5e-3  # tessellation tolerance of the sphere
    # the fast union keeps the interior surfaces: many points lie inside the other primitive
    fp = sample_points(spec, 2000, rng(4)) * s + c
    inner_f = np.minimum(get_primitive("cuboid").sdf(fp), get_primitive("sphere").sdf(fp - [0.4, 0, 0]))
    assert np.mean(inner_f < -0.02) > 0.1


# ------------------------------------------------------------ area sampling
@pytest.mark.parametrize("f,n", [(1, 50), (6, 600), (40, 4000), (200, 20000)])
def test_sample_triangles_area_uniform(f, n):
    r = rng(5, f)
    tris = r.normal(size=(f, 3, 3)) * r.uniform(0.1, 2.0, size=(f, 1, 1))
    a = triangle_areas(tris)
    for sampler in (sample_triangles, sample_triangles_naive):
        if sampler is sample_triangles_naive and n > 4000:
            continue
        pts, idx = sampler(tris, n, rng(6, f))
        assert pts.shape == (n, 3)
        counts = np.bincount(idx, minlength=f)
        if f > 1:
            assert chisquare(counts, a / a.sum() * n).pvalue > 1e-3
        # every point lies in the triangle it was drawn from
        d = [point_triangle_distance(pts[k:k + 1], tris[idx[k]][None])[0] for k in range(0, n, max(1, n // 50))]
        assert max(d) < 1e-9


def test_point_path_area_uniform_on_stretched_cube():
    """Faces of a stretched box get points in proportion to their (transformed) areas."""
    st = [2.0, 1.0, 0.5]
    spec = _spec([{"type": "cuboid", "stretch": st}])
    n = 20000
    pts = sample_points(spec, n, rng(7))
    c, s = normalise_unit_sphere(get_primitive("cuboid").mesh.vertices * st)
    w = pts * s + c
    half = np.array(st) / 2
    face_axis = np.argmax(np.abs(w) / half, axis=1)
    counts = np.bincount(face_axis, minlength=3)
    areas = np.array([st[1] * st[2], st[0] * st[2], st[0] * st[1]]) * 2
    assert chisquare(counts, areas / areas.sum() * n).pvalue > 1e-3
    # within a face, uniform: x-coordinates on the z faces uniform on [-1, 1]
    on_z = w[face_axis == 2]
    hist = np.histogram(on_z[:, 0], bins=10, range=(-1, 1))[0]
    assert chisquare(hist).pvalue > 1e-3


@pytest.mark.parametrize("name", ["sphere", "cuboid", "cone", "cylinder", "torus", "tetrahedron", "dodecahedron"])
def test_truncated_point_path_matches_mesh_path(name):
    """Point path and mesh path sample the same surface: small Chamfer, same cap fraction,
    and no point beyond the cutting plane."""
    n_l = np.array([0.3, 0.5, -0.8])
    n_l /= np.linalg.norm(n_l)
    p = {"type": name, "alpha": 1.2, "rotvec": [0.3, -0.2, 0.5], "shear": [0.3, -0.2, 0.1],
         "stretch": [1.3, 0.8, 1.1], "translation": [0.1, 0.2, -0.1],
         "truncation": {"normal": n_l.tolist(), "offset": 0.12}}
    spec = _spec([p])
    N = 6000
    pts, nrm = sample_points(spec, N, rng(8, name), normals=True)
    ref = sample_points_mesh(spec, N, rng(9, name))
    ref2 = sample_points_mesh(spec, N, rng(10, name))
    assert chamfer(pts, ref) < 1.5 * chamfer(ref, ref2) + 1e-5
    # the cutting plane in the normalised frame
    mesh = build_mesh(spec, normalise=False)
    c, s = normalise_unit_sphere(mesh.vertices)
    tr = Transform.from_dict(p)
    nw, ow = transform_plane(tr.linear, tr.t, n_l, 0.12)
    on = (ow - nw @ c) / s
    assert (pts @ nw - on).max() <= 1e-5
    cap = np.abs(pts @ nw - on) < 1e-6  # float32 rounding of cap points is ~1e-7
    cap_ref = np.abs(ref @ nw - on) < 1e-6
    f, fr = cap.mean(), cap_ref.mean()
    assert 0.02 < f < 0.7
    assert abs(f - fr) < 4 * math.sqrt(fr * (1 - fr) * 2 / N)
    # cap normals are the plane normal (a side point may fall within 1e-6 of the plane by chance)
    assert np.sum(np.abs(nrm[cap] - nw).max(axis=1) > 1e-6) <= 2
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1, atol=1e-5)


def test_multi_primitive_point_path_matches_mesh_path():
    for i in range(4):
        spec = sample_shape_spec(Policy.full_range(), rng(11, i))
        a = sample_points(spec, 4000, rng(12, i))
        b = sample_points_mesh(spec, 4000, rng(13, i))
        b2 = sample_points_mesh(spec, 4000, rng(14, i))
        assert chamfer(a, b) < 1.5 * chamfer(b, b2) + 1e-5


def test_normalised_to_unit_sphere():
    pts = generate_points(Policy.full_range(), 12, 512, seed=3)
    assert pts.shape == (12, 512, 3) and pts.dtype == np.float32
    r = np.linalg.norm(pts, axis=2)
    assert r.max() <= 1 + 1e-5 and r.max(axis=1).min() > 0.8


# ----------------------------------------------------------------- datasets
def test_determinism_across_worker_counts():
    a = generate_dataset(MID, 10, 256, seed=9, workers=1, normals=True)
    b = generate_dataset(MID, 10, 256, seed=9, workers=2, normals=True)
    assert a.points.tobytes() == b.points.tobytes()
    assert a.normals.tobytes() == b.normals.tobytes()
    assert a.specs == b.specs
    # the normals flag does not change the points; another seed does
    assert generate_points(MID, 10, 256, seed=9).tobytes() == a.points.tobytes()
    assert generate_points(MID, 10, 256, seed=10).tobytes() != a.points.tobytes()


def test_generate_meshes_match_dataset_shapes():
    d = generate_dataset(MID, 4, 64, seed=2)
    for i, m in enumerate(generate_meshes(MID, 4, seed=2)):
        assert json.loads(m.metadata["autosynth_spec"]) == json.loads(d.specs[i])


def test_generate_argument_errors():
    with pytest.raises(InputError):
        generate_points(MID, 0, 10, 0)
    with pytest.raises(InputError):
        generate_points(MID, 3, 0, 0)
    with pytest.raises(InputError, match="unknown union"):
        generate_points(MID, 3, 10, 0, union="nope")


def test_dataset_round_trip(tmp_path):
    d = generate_dataset(MID, 5, 128, seed=4, normals=True)
    f = write_generated(tmp_path / "d.h5", d, MID, 4, config={"synth": {"points": 128}})
    ds = read_dataset(f)
    assert np.array_equal(ds.points, d.points) and np.array_equal(ds.normals, d.normals)
    assert ds.attrs["policy"] == MID.to_dict() and ds.attrs["seed"] == 4 and ds.policy == MID
    assert ds.attrs["format"] == "autosynth.dsyn/1" and ds.attrs["autosynth_version"]
    assert ds.attrs["provenance"]["autosynth_version"]
    assert ds.attrs["config"] == {"synth": {"points": 128}}
    m = ds.mesh(2)
    assert np.array_equal(m.vertices, build_mesh(json.loads(d.specs[2])).vertices)
    assert list(tmp_path.iterdir()) == [f]  # no temp files left


def _h5(path, **arrays):
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
    return path


def test_read_dataset_errors(tmp_path):
    good = np.zeros((2, 4, 3), np.float32)
    cases = {
        "missing.h5": ("not found", None),
        "text.h5": ("not an HDF5", "text"),
        "nopoints.h5": ("no 'points'", {"other": good}),
        "f64.h5": ("float32", {"points": good.astype(np.float64)}),
        "shape.h5": ("shape", {"points": np.zeros((2, 4, 2), np.float32)}),
        "nan.h5": ("non-finite", {"points": np.full((2, 4, 3), np.nan, np.float32)}),
        "normals.h5": ("normals", {"points": good, "normals": np.zeros((2, 3, 3), np.float32)}),
    }
    for name, (match, content) in cases.items():
        p = tmp_path / name
        if content == "text":
            p.write_text("hello")
        elif content is not None:
            _h5(p, **content)
        with pytest.raises(InputError, match=match) as e:
            read_dataset(p)
        assert name in str(e.value)


def test_write_dataset_bad_input_leaves_no_file(tmp_path):
    bad = np.zeros((2, 4, 3), np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        write_dataset(tmp_path / "x.h5", bad)
    with pytest.raises(InputError, match="specs"):
        write_dataset(tmp_path / "x.h5", np.zeros((2, 4, 3), np.float32), specs=["{}"])
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- galleries
def test_render_mesh_and_gallery(tmp_path):
    from autosynth.viz import gallery, render_mesh

    sphere = build_mesh(_spec([{"type": "sphere"}]))  # radius 1 after normalisation
    img = render_mesh(sphere, size=200, extent=1.1)
    hit = ~np.all(img == 1.0, axis=2)
    assert hit.mean() == pytest.approx(np.pi / (4 * 1.1 ** 2), abs=0.01)
    assert img[100, 100].std() > 0 or img[100, 100].max() < 1  # shaded, not background
    out = gallery([sphere, generate_points(MID, 1, 256, 0)[0]], tmp_path / "g.png", title="t", labels=["a", "b"])
    assert out.read_bytes()[:4] == b"\x89PNG" and out.stat().st_size > 5000
    with pytest.raises(ValueError):
        gallery([], tmp_path / "e.png")


def test_user_primitive_in_worker_processes():
    import functools

    import trimesh

    from autosynth.geometry import primitives as prim_mod
    from autosynth.geometry.primitives import register_primitive, sdf_box

    try:
        register_primitive("test_slab2", functools.partial(trimesh.creation.box, extents=(2.0, 1.0, 0.5)),
                           functools.partial(sdf_box, half=np.array([0.5, 0.25, 0.125])), exact_mesh=True)
        sp = SearchSpace(primitives=("test_slab2", "sphere"))
        a = generate_points(Policy.full_range(), 6, 128, 0, space=sp)
        b = generate_points(Policy.full_range(), 6, 128, 0, space=sp, workers=2)
        assert a.tobytes() == b.tobytes()
        register_primitive("test_lambda", lambda: trimesh.creation.box())
        with pytest.raises(InputError, match="worker processes"):
            generate_points(Policy.full_range(), 2, 16, 0, space=SearchSpace(primitives=("test_lambda",)), workers=2)
    finally:
        prim_mod._REGISTRY.pop("test_slab2", None)
        prim_mod._REGISTRY.pop("test_lambda", None)


def test_boolean_union_dataset():
    pts = generate_points(MID, 3, 256, seed=1, union="boolean")
    assert pts.shape == (3, 256, 3) and np.linalg.norm(pts, axis=2).max() <= 1 + 1e-5
    assert pts.tobytes() == generate_points(MID, 3, 256, seed=1, union="boolean").tobytes()


def test_area_fractions_per_primitive_match_mesh_path():
    """Each primitive (and cap) gets the same share of points on both paths."""
    n_l = np.array([1.0, 0.2, -0.3])
    n_l /= np.linalg.norm(n_l)
    prims = [
        {"type": "cuboid", "stretch": [2.0, 0.6, 0.8], "translation": [0.9, 0.0, 0.0]},
        {"type": "sphere", "alpha": 0.7, "translation": [-0.6, 0.5, 0.0]},
        {"type": "cone", "rotvec": [0.4, 0.0, 0.0], "translation": [-0.5, -0.6, 0.2],
         "truncation": {"normal": n_l.tolist(), "offset": 0.1}},
    ]
    spec = _spec(prims)
    mesh = build_mesh(spec, normalise=False)
    c, s = normalise_unit_sphere(mesh.vertices)

    def label(pts):
        world = pts.astype(float) * s + c
        d = []
        for p in spec["primitives"]:
            tr = Transform.from_dict(p)
            d.append(np.abs(get_primitive(p["type"]).sdf(tr.inverse_apply(world))))
        return np.argmin(np.stack(d, axis=1), axis=1)

    N = 8000
    a = np.bincount(label(sample_points(spec, N, rng(20))), minlength=3)
    b = np.bincount(label(sample_points_mesh(spec, N, rng(21))), minlength=3)
    # two-sample chi-square on the 3 x 2 table
    tab = np.stack([a, b])
    exp = tab.sum(1, keepdims=True) * tab.sum(0, keepdims=True) / tab.sum()
    stat = float(((tab - exp) ** 2 / exp).sum())
    assert stat < 13.8  # chi2(2) at p = 0.001
    assert np.all(a > 500)


def test_surface_normals_are_outward():
    spec = _spec([{"type": "sphere", "stretch": [1.5, 1.0, 0.7], "rotvec": [0.3, 0.2, 0.1]}])
    pts, nrm = sample_points(spec, 3000, rng(30), normals=True)
    tr = Transform.from_dict(spec["primitives"][0])
    mesh = build_mesh(spec, normalise=False)
    c, s = normalise_unit_sphere(mesh.vertices)
    world = pts.astype(float) * s + c
    # moving along the normal leaves the (ellipsoid) primitive
    f = get_primitive("sphere").sdf
    out = f(tr.inverse_apply(world + 1e-3 * nrm))
    inn = f(tr.inverse_apply(world - 1e-3 * nrm))
    assert np.all(out > inn)
    # and agrees with the gradient direction of the implicit function
    eps = 1e-5
    grad = np.stack([(f(tr.inverse_apply(world + eps * e)) - f(tr.inverse_apply(world - eps * e))) / (2 * eps)
                     for e in np.eye(3)], axis=1)
    grad /= np.linalg.norm(grad, axis=1, keepdims=True)
    assert np.median(np.einsum("ij,ij->i", grad, nrm)) > 0.999
