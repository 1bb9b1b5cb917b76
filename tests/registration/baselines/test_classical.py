"""Classical baselines recover known poses on clean synthetic pairs of a real asymmetric object."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from autosynth import seeding
from autosynth.bop import load_ply_mesh
from autosynth.errors import InputError
from autosynth.eval.metrics import pose_errors
from autosynth.registration.base import RegistrationResult, available_methods, get_method
from autosynth.registration.baselines.classical import ClassicalParams
from autosynth.registration.baselines.features import diameter


@pytest.fixture(scope="module")
def duck(data_dir):
    import trimesh

    v, f = load_ply_mesh(data_dir / "bop_lmo" / "models" / "obj_000009.ply")
    return trimesh.Trimesh(v * 1e-3, f, process=False)


def _pair(mesh, seed, partial=False, angle=None, same_points=False):
    """(source model points, target = transformed [resampled] [front half], T_target_from_source)."""
    import trimesh

    r = seeding.rng(seed)
    src, _ = trimesh.sample.sample_surface(mesh, 2048, seed=seeding.rng(seed, "src"))
    tgt = src if same_points else trimesh.sample.sample_surface(mesh, 3000, seed=seeding.rng(seed, "tgt"))[0]
    T = np.eye(4)
    T[:3, :3] = (Rotation.random(random_state=r) if angle is None else
                 Rotation.from_rotvec(r.normal(size=3) / np.linalg.norm(r.normal(size=3)) * np.radians(angle))).as_matrix()
    T[:3, 3] = r.uniform(-0.05, 0.05, 3) + [0, 0, 0.7]
    tc = tgt @ T[:3, :3].T + T[:3, 3]
    if partial:
        tc = tc[tc[:, 2] < np.median(tc[:, 2])]
    return np.asarray(src), tc, T


def test_each_registered_name_builds_its_own_working_method(duck):
    """Listing a name is not enough (a lazy name is listed before its module is imported,
    even when that import fails): each name must build a method that registers a pair,
    and a different one for each name. ICP times one ``icp`` step, the feature methods
    ``features`` / ``match`` / ``refine``; FGR and RANSAC are different algorithms, so
    their coarse poses (no refinement) on a partial view differ."""
    import time

    assert {"icp", "fgr", "ransac"} <= set(available_methods())
    src, tgt, T = _pair(duck, 3, angle=5.0, same_points=True)
    steps = {"icp": {"icp"}, "fgr": {"features", "match", "refine"}, "ransac": {"features", "match", "refine"}}
    for name, want in steps.items():
        t0 = time.perf_counter()
        res = get_method(name).register(src, tgt)
        wall = time.perf_counter() - t0
        assert set(res.timings) == want, (name, res.timings)
        assert pose_errors(res.pose, T)[0] < 1.0, name
        # seconds is the whole call: at least its timed steps, at most the caller's wall time
        assert sum(res.timings.values()) <= res.seconds <= wall, (name, res.seconds, res.timings, wall)
    psrc, ptgt, _ = _pair(duck, 9, partial=True)
    coarse = {m: get_method(m, refine=False).register(psrc, ptgt).pose for m in ("fgr", "ransac")}
    assert not np.allclose(coarse["fgr"], coarse["ransac"], atol=1e-6)


@pytest.mark.parametrize("method", ["fgr", "ransac"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_global_methods_recover_clean_pairs(duck, method, seed):
    """Clean pair: the target is the source cloud under a random rigid transform."""
    src, tgt, T = _pair(duck, seed, same_points=True)
    res = get_method(method).register(src, tgt)
    assert isinstance(res, RegistrationResult) and not res.failed
    re_, te_ = pose_errors(res.pose, T)
    assert re_ < 2.0 and te_ < 0.005
    assert {"features", "match", "refine"} <= set(res.timings)
    assert sum(res.timings.values()) <= res.seconds  # the whole call, not one of its steps


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("partial", [False, True])
def test_ransac_recovers_resampled_and_partial_views(duck, seed, partial):
    """Harder: the target is sampled anew on the surface (and cut to its front half)."""
    src, tgt, T = _pair(duck, seed, partial=partial)
    re_, te_ = pose_errors(get_method("ransac").register(src, tgt).pose, T)
    assert re_ < 2.0 and te_ < 0.005


def test_icp_from_a_small_perturbation(duck):
    src, tgt, T = _pair(duck, 4, angle=8.0)
    res = get_method("icp").register(src, tgt)
    re_, te_ = pose_errors(res.pose, T)
    assert re_ < 2.0 and te_ < 0.005
    # and it is a local method: from a large rotation it does not get there
    src, tgt, T = _pair(duck, 5, angle=150.0)
    assert pose_errors(get_method("icp").register(src, tgt).pose, T)[0] > 20


def test_ransac_is_seeded(duck):
    src, tgt, _ = _pair(duck, 6, partial=True)
    a = get_method("ransac", seed=3, refine=False, ransac_iterations=20000).register(src, tgt).pose
    b = get_method("ransac", seed=3, refine=False, ransac_iterations=20000).register(src, tgt).pose
    assert np.array_equal(a, b)


def test_fgr_does_not_depend_on_earlier_draws(duck):
    """FGR's tuple test draws from Open3D's global generator: the method seeds it, so an
    earlier consumer of that generator (here an unseeded FGR run) changes nothing."""
    from autosynth._o3d import o3d

    src, tgt, _ = _pair(duck, 8, partial=True)
    a = get_method("fgr", seed=3, refine=False).register(src, tgt).pose
    o3d.utility.random.seed(12345)
    get_method("fgr", seed=4, refine=False).register(tgt, src)
    b = get_method("fgr", seed=3, refine=False).register(src, tgt).pose
    assert np.array_equal(a, b)


def test_parameters_scale_with_the_object(duck):
    """The same relative parameters work when the pair is scaled 4x (a bigger object)."""
    src, tgt, T = _pair(duck, 0, partial=True)
    T4 = T.copy()
    T4[:3, 3] *= 4
    res = get_method("ransac").register(src * 4, tgt * 4)
    assert pose_errors(res.pose, T4)[0] < 2.0
    assert res.info["voxel"] == pytest.approx(0.03 * diameter(src * 4))


def test_cloud_diameter_matches_brute_force():
    r = seeding.rng(7)
    for n in (2, 5, 50, 300):
        p = r.normal(size=(n, 3))
        brute = max(np.linalg.norm(a - b) for a in p for b in p)
        assert diameter(p) == pytest.approx(brute)


def test_bad_parameters_and_inputs():
    with pytest.raises(InputError, match="unknown fgr parameter.*voxle; valid: .*voxel"):
        get_method("fgr", voxle=0.1)
    with pytest.raises(InputError, match="voxel"):
        get_method("ransac", voxel=-1)
    with pytest.raises(InputError, match="takes no argument"):
        get_method("icp:foo")
    with pytest.raises(InputError, match="source"):
        get_method("icp").register(np.full((10, 3), np.nan), np.zeros((10, 3)))
    assert ClassicalParams.from_kwargs("icp", icp_distance=0.2).icp_distance == 0.2
