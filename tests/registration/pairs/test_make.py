"""Registration pairs: rendering, visibility, ground truth, determinism, caching, loading."""

import numpy as np
import pytest
import torch
import trimesh

from autosynth import seeding
from autosynth.errors import InputError
from autosynth.geometry.render import Camera, render_depth
from autosynth.geometry.rotations import random_rotation
from autosynth.registration.pairs.cache import read_pairs, write_pairs
from autosynth.registration.pairs.datasets import PairDataset
from autosynth.registration.pairs.make import PairConfig, make_pair
from autosynth.registration.pairs.meshes import load_training_meshes, normalise_mesh
from autosynth.registration.resampling import voxel_downsample

CFG = PairConfig(source_points=128, target_points=96, image_size=128, voxel=0.05, source_dense=1024)


def _meshes():
    return [
        normalise_mesh(trimesh.creation.box(extents=(1.0, 0.6, 0.3))),
        normalise_mesh(trimesh.creation.icosphere(subdivisions=2)),
        normalise_mesh(trimesh.creation.cylinder(radius=0.3, height=1.0, sections=24)),
        normalise_mesh(trimesh.creation.torus(1.0, 0.3)),
    ]


def test_render_plane_and_box_at_known_distance():
    cam = Camera.from_fov(64, 64, 60.0)
    T = np.eye(4)
    T[2, 3] = 1.5
    plane = trimesh.creation.box(extents=(20.0, 20.0, 0.002))
    depth, _ = render_depth([plane], [T], cam)
    np.testing.assert_allclose(depth, 1.5 - 0.001, atol=1e-5)
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    depth, _ = render_depth([box], [T], cam)
    hit = depth > 0
    np.testing.assert_allclose(depth[hit], 1.4, atol=1e-5)
    assert 0 < hit.mean() < 0.5 and depth[0, 0] == 0


def _posed(mesh, pair):
    m = trimesh.Trimesh(np.asarray(mesh.vertices) * pair.info["scale"], mesh.faces, process=False)
    return m.apply_transform(pair.pose)


@pytest.mark.parametrize("i", range(4))
def test_ground_truth_maps_source_onto_target_and_target_is_visible_side(i):
    mesh = _meshes()[i]
    pair = make_pair(mesh, seeding.rng(0, i), CFG, mesh_index=i)
    assert pair.source.shape == (128, 3) and pair.source.dtype == np.float32
    assert pair.target.shape == (96, 3) and pair.target.dtype == np.float32
    assert pair.pose.shape == (4, 4) and pair.pose.dtype == np.float64
    R = pair.pose[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    size = 2 * pair.info["scale"]
    assert 0.05 <= size <= 0.3
    posed = _posed(mesh, pair)
    closest, dist, tri = trimesh.proximity.closest_point(posed, pair.target.astype(np.float64))
    assert dist.mean() < 0.01 * size
    # the source lies on the (unposed, scaled) surface
    unposed = trimesh.Trimesh(np.asarray(mesh.vertices) * pair.info["scale"], mesh.faces, process=False)
    # (voxel centroids sit slightly inside curved surfaces)
    assert trimesh.proximity.closest_point(unposed, pair.source.astype(np.float64))[1].max() < 0.005 * size
    # visible side: the surface normal at each target point faces the camera (at the origin)
    normals = posed.face_normals[tri]
    view = pair.target / np.linalg.norm(pair.target, axis=1, keepdims=True)
    facing = (normals * view).sum(1)
    assert np.mean(facing < 1e-6) > 0.97
    # and the points are in front of the camera, inside the image
    assert (pair.target[:, 2] > 0).all()


def test_source_covers_whole_surface_target_only_part():
    mesh = _meshes()[1]  # sphere
    pair = make_pair(mesh, seeding.rng(3), CFG)
    src = pair.source @ pair.pose[:3, :3].T + pair.pose[:3, 3]
    centre = pair.pose[:3, 3]
    # direction from the centre to the camera (origin); the source has points on both
    # hemispheres, the target only on the near one
    toward = -centre / np.linalg.norm(centre)
    assert ((src - centre) @ toward < -0.5 * pair.info["scale"]).any()
    assert ((pair.target - centre) @ toward > -0.1 * pair.info["scale"]).all()


def test_deterministic_per_seed_and_index_and_across_workers():
    ds = PairDataset(_meshes(), CFG, seed=11, length=6)
    a = ds[3]
    b = PairDataset(_meshes(), CFG, seed=11, length=6)[3]
    for k in a:
        assert torch.equal(a[k], b[k])
    c = PairDataset(_meshes(), CFG, seed=12, length=6)[3]
    assert not torch.equal(a["target"], c["target"])
    # the same 6 pairs made in this process (0 workers) and by 2 worker processes: with
    # batch_size 2 each worker makes every other batch, so worker 1 makes pairs 2, 3 of its
    # own and any state that depends on the process or worker id shows up as a difference
    def batches(workers):
        loader = torch.utils.data.DataLoader(ds, batch_size=2, sampler=range(6), num_workers=workers)
        return list(loader)

    serial, parallel = batches(0), batches(2)
    assert len(serial) == len(parallel) == 3
    for j, (s, p) in enumerate(zip(serial, parallel)):
        assert s.keys() == p.keys() == a.keys()
        for k in s:
            assert s[k].dtype == p[k].dtype and s[k].shape == p[k].shape, (j, k)
            assert s[k].numpy().tobytes() == p[k].numpy().tobytes(), f"batch {j} {k}: 0 vs 2 workers differ"
            for r in range(2):  # and both equal the pair made directly
                assert torch.equal(s[k][r], ds[2 * j + r][k])


def test_noise_and_outliers():
    """Sensor noise and outliers at the rates configured, to what 2000 points can tell.

    A box (flat faces: a noisy point's distance to the surface is the normal component of
    its noise, N(0, sigma^2)) at a fixed size and fill, so the camera sees > 2000 pixels
    and the target is drawn without repeats. Noise: sum(d^2) / sigma^2 follows a
    chi-square law with n degrees of freedom; its two-sided 1e-6 interval at n = 2000 is
    sigma x [0.92, 1.08], so a noise of 0.8 or 1.2 sigma fails. Outliers: exactly
    round(0.25 x 2000) = 500 points are replaced by uniform points in the target's box
    (+20%); the inliers stay within 10 sigma of the surface, so at most 500 points are
    farther than that, and an outlier lands that close with a probability p measured
    here by Monte Carlo in the same box: the count is Binomial(500, 1 - p), checked at
    5 standard deviations. A ratio of 0.2 (400) or 0.3 (600) fails.
    """
    from scipy import stats

    mesh = normalise_mesh(trimesh.creation.box(extents=(1.0, 0.6, 0.3)))
    sigma, n = 1e-4, 2000
    base = dict(source_points=64, target_points=n, image_size=256, voxel=0.0, source_dense=256,
                object_size=(0.1, 0.1), image_fill=(0.6, 0.6), noise_std=sigma)

    def distances(pair):
        posed = _posed(mesh, pair)
        return posed, trimesh.proximity.closest_point(posed, pair.target.astype(np.float64))[1]

    pair = make_pair(mesh, seeding.rng(5, 0), PairConfig(**base, outlier_ratio=0.0))
    assert pair.info["visible"] > n  # no repeated points
    _, d = distances(pair)
    lo, hi = stats.chi2.ppf([0.5e-6, 1 - 0.5e-6], n)
    assert lo < (d ** 2).sum() / sigma ** 2 < hi, f"noise std {np.sqrt((d ** 2).mean()):.3g}, configured {sigma}"

    pair = make_pair(mesh, seeding.rng(5, 1), PairConfig(**base, outlier_ratio=0.25))
    posed, d = distances(pair)
    near = 10 * sigma
    far = int((d > near).sum())
    n_out = 500
    box = seeding.rng(0, "mc").uniform(pair.target.min(0), pair.target.max(0), size=(10000, 3))
    p = float((trimesh.proximity.closest_point(posed, box)[1] <= near).mean())
    assert 0 < p < 0.2
    sd = np.sqrt(n_out * p * (1 - p) + n_out ** 2 * p * (1 - p) / len(box))  # binomial + Monte Carlo
    assert far <= n_out, f"{far} points off the surface, only {n_out} outliers configured"
    assert abs(far - n_out * (1 - p)) < 5 * sd, (far, n_out * (1 - p), sd)


def test_rotation_bound_and_uniform():
    from scipy import stats

    from tests.support import so3_law

    rng = seeding.rng(0)
    # bounded (max_deg < 180): a uniform axis and an angle uniform on [0, max_deg]
    small = np.stack([random_rotation(rng, 30.0) for _ in range(1000)])
    a = np.degrees(so3_law.angles(small))
    assert a.max() <= 30.0 + 1e-6
    assert stats.kstest(a, stats.uniform(0, 30).cdf).pvalue > 1e-3
    assert min(so3_law.axis_ks_pvalues(small)) > 1e-3
    # full (max_deg = 180): the Haar measure, angle density (1 - cos a) / pi
    so3_law.assert_haar(np.stack([random_rotation(rng) for _ in range(2000)]))
    # the check rejects a sampler uniform in angle (which passed the old P(angle > 90) > 0.5)
    with pytest.raises(AssertionError, match="uniform-SO"):
        so3_law.assert_haar(so3_law.uniform_in_angle(2000, rng))


def test_voxel_downsample_is_sorted_and_deterministic():
    pts = np.random.default_rng(0).uniform(size=(2000, 3))
    a = voxel_downsample(pts, 0.1)
    b = voxel_downsample(pts[::-1].copy(), 0.1)
    assert len(a) <= 1000
    np.testing.assert_allclose(a, b, atol=1e-12)
    assert (np.diff(a[:, 0]) >= 0).all()


def test_hdf5_cache_roundtrip_and_corrupt(tmp_path):
    ds = PairDataset(_meshes(), CFG, seed=0)
    pairs = [ds.pair(i) for i in range(3)]
    path = write_pairs(tmp_path / "p.h5", pairs, {"seed": 0})
    back = read_pairs(path)
    for p, q in zip(pairs, back):
        np.testing.assert_array_equal(p.source, q.source)
        np.testing.assert_array_equal(p.target, q.target)
        np.testing.assert_array_equal(p.pose, q.pose)
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5 at all")
    with pytest.raises(InputError, match="bad.h5"):
        read_pairs(bad)
    with pytest.raises(InputError):
        read_pairs(tmp_path / "missing.h5")


def test_load_training_meshes_from_folder_and_bad_inputs(tmp_path):
    d = tmp_path / "meshes" / "sub"
    d.mkdir(parents=True)
    trimesh.creation.box().export(d / "a.obj")
    trimesh.creation.icosphere().export(d / "b.off")
    trimesh.creation.cone(0.5, 1.0).export(d / "c.stl")
    (d / "notes.txt").write_text("not a mesh")
    meshes = load_training_meshes(tmp_path / "meshes", 10, 0)
    assert len(meshes) == 3
    for m in meshes:
        _assert_normalised(m)
    assert len(load_training_meshes(tmp_path / "meshes", 2, 0)) == 2
    with pytest.raises(InputError, match="not found"):
        load_training_meshes(tmp_path / "nope", 10, 0)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no mesh files"):
        load_training_meshes(empty, 10, 0)
    with pytest.raises(InputError, match="unsupported"):
        load_training_meshes(d / "notes.txt", 10, 0)
    broken = tmp_path / "broken.obj"
    broken.write_text("v 0 0 0\nv nan 0 0\n")
    with pytest.raises(InputError, match="broken.obj"):
        load_training_meshes(broken, 10, 0)


def _assert_pair_of(mesh, pair):
    """The pair is of this mesh: the target on the posed (scaled) surface, the source on
    the unposed one, on average within 1% and 0.5% of the object's size (voxel centroids
    sit slightly inside curved surfaces: at most 2% on a real, coarse mesh)."""
    size = 2 * pair.info["scale"]
    d_tgt = trimesh.proximity.closest_point(_posed(mesh, pair), pair.target.astype(np.float64))[1]
    assert d_tgt.mean() < 0.01 * size, (d_tgt.mean(), size)
    unposed = trimesh.Trimesh(np.asarray(mesh.vertices) * pair.info["scale"], mesh.faces, process=False)
    d_src = trimesh.proximity.closest_point(unposed, pair.source.astype(np.float64))[1]
    assert d_src.mean() < 0.005 * size and d_src.max() < 0.02 * size, (d_src.mean(), d_src.max(), size)


def _assert_normalised(m):
    """Centred on its bounding-box centre and scaled so the farthest vertex is at 1
    (the shape engine's normalisation), worked out from the vertices."""
    v = np.asarray(m.vertices)
    np.testing.assert_allclose((v.min(0) + v.max(0)) / 2, 0.0, atol=1e-9)
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(1.0)


def test_real_mesh_folder(data_dir):
    meshes = load_training_meshes(data_dir / "modelnet40_subset", 2, 0)
    assert len(meshes) == 2 and all(len(m.faces) <= 20000 for m in meshes)
    for i, m in enumerate(meshes):
        _assert_normalised(m)
        _assert_pair_of(m, make_pair(m, seeding.rng(0, i), CFG))


def test_config_validation():
    with pytest.raises(InputError):
        PairConfig.from_config({"source_points": 0})
    with pytest.raises(InputError, match="unknown registration.pairs key.*sauce_points; valid: .*source_points"):
        PairConfig.from_config({"sauce_points": 10})
    with pytest.raises(InputError):
        PairConfig.from_config({"object_size": [0.3, 0.1]})
    assert PairConfig.from_config({"object_size": [0.1, 0.2]}).object_size == (0.1, 0.2)


def test_load_training_meshes_from_dataset_and_policy(tmp_path):
    from autosynth.policy import Policy
    from autosynth.synth import generate_dataset, write_generated

    pol = Policy.from_labels("2,2,2,2,2,2,2,2,2,2,2")
    pol.save(tmp_path / "policy.json")
    from_policy = load_training_meshes(tmp_path / "policy.json", 3, 0)
    write_generated(tmp_path / "d.h5", generate_dataset(pol, 3, 64, 0), pol, 0)
    from_h5 = load_training_meshes(tmp_path / "d.h5", 3, 0)
    assert len(from_policy) == len(from_h5) == 3
    for a, b in zip(from_policy, from_h5):  # the dataset's specs rebuild the same shapes
        np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-9)
        assert np.linalg.norm(a.vertices, axis=1).max() == pytest.approx(1.0)
    _assert_normalised(from_h5[0])
    _assert_pair_of(from_h5[0], make_pair(from_h5[0], seeding.rng(0), CFG))
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError):
        load_training_meshes(tmp_path / "bad.json", 3, 0)
