"""The validated object loader: every format, normalisation, every bad-input case."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from autosynth._o3d import o3d
from autosynth.errors import InputError
from autosynth.geometry.meshio import load_object, normalise_unit_sphere


def _check_normalised(o):
    lo, hi = o.points.min(0), o.points.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-9)
    assert np.linalg.norm(o.points, axis=1).max() == pytest.approx(1.0)


@pytest.mark.parametrize("rel,is_mesh", [
    ("stanford_bunny/bun_zipper_res4.ply", True),
    ("common_meshes/suzanne.obj", True),
    ("ycbv/models/025_mug/points.xyz", False),
])
def test_real_files(data_dir, rel, is_mesh):
    o = load_object(data_dir / rel)
    assert o.is_mesh == is_mesh and o.points.dtype == np.float64
    _check_normalised(o)
    if is_mesh:
        np.testing.assert_allclose(o.mesh.vertices, o.points)
    raw = load_object(data_dir / rel, normalise=False)
    np.testing.assert_allclose(raw.points, o.points * o.scale + o.centre, atol=1e-9)
    assert load_object(f"data:{rel}").points.shape == o.points.shape


@pytest.fixture(scope="module")
def box_mesh():
    m = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    m.apply_translation((3.0, -1.0, 2.0))
    return m


@pytest.mark.parametrize("ext", ["off", "stl", "ply", "obj"])
def test_mesh_formats(tmp_path, box_mesh, ext):
    f = tmp_path / f"box.{ext}"
    box_mesh.export(f)
    o = load_object(f)
    assert o.is_mesh and len(o.mesh.faces) == 12
    _check_normalised(o)
    np.testing.assert_allclose(o.centre, [3.0, -1.0, 2.0], atol=1e-6)
    assert o.scale == pytest.approx(np.linalg.norm([1.0, 0.5, 0.25]), rel=1e-6)


def test_cloud_formats(tmp_path):
    x = np.random.default_rng(0).normal(size=(300, 3)) * [1, 2, 3] + 5
    ref = normalise_unit_sphere(x)
    f_npy = tmp_path / "c.npy"
    np.save(f_npy, x)
    f_xyz = tmp_path / "c.xyz"
    np.savetxt(f_xyz, np.c_[x, np.ones(len(x))])  # extra column ignored
    f_ply = tmp_path / "c.ply"
    trimesh.PointCloud(x).export(f_ply)
    f_pcd = tmp_path / "c.pcd"
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(x)
    o3d.io.write_point_cloud(str(f_pcd), pc)
    for f in (f_npy, f_xyz, f_ply, f_pcd):
        o = load_object(f)
        assert not o.is_mesh and o.points.shape == (300, 3), f
        np.testing.assert_allclose(o.centre, ref[0], atol=1e-5)
        _check_normalised(o)


def _write(tmp_path, name, content):
    p = tmp_path / name
    (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
    return p


@pytest.mark.parametrize("name,content,match", [
    ("empty.ply", b"", "empty"),
    ("garbage.ply", b"\x00\x01garbage\xff" * 20, "cannot parse"),
    ("garbage.stl", b"solid x\nfacet oops\n", "cannot parse|no points|no vertices"),
    ("noverts.ply", "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n",
     "no vertices|no points|cannot parse"),
    ("nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN"),
    ("nan.xyz", "0 0 0\n1 nan 0\n1 1 1\n", "NaN"),
    ("two.xyz", "0 0\n1 1\n", "3 columns"),
    ("words.xyz", "a b c\n", "cannot parse"),
    ("one.xyz", "1 2 3\n", "degenerate"),
    ("thing.gltf2", "{}", "unsupported extension"),
    ("bad.pcd", "hello\n", "PCD"),
])
def test_bad_files(tmp_path, name, content, match):
    p = _write(tmp_path, name, content)
    with pytest.raises(InputError, match=match) as e:
        load_object(p)
    assert name in str(e.value)


def test_bad_npy(tmp_path):
    p = tmp_path / "obj.npy"
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="pickled|corrupt"):
        load_object(p)
    q = tmp_path / "shape.npy"
    np.save(q, np.zeros((5, 2)))
    with pytest.raises(InputError, match="shape"):
        load_object(q)
    r = tmp_path / "inf.npy"
    np.save(r, np.array([[0, 0, 0], [np.inf, 0, 0.0]]))
    with pytest.raises(InputError, match="infinite"):
        load_object(r)


def test_missing_and_folder(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_object(tmp_path / "nope.ply")
    d = tmp_path / "dir.ply"
    d.mkdir()
    with pytest.raises(InputError, match="folder"):
        load_object(d)
