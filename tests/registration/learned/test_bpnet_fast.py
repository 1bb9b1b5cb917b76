"""BPNet's fast forms against their reference twins, rotation invariance of the FPFH
input, the robust pose head, and full-rotation training at the smoke preset."""

import copy

import numpy as np
import pytest
import torch
from scipy import stats
from scipy.spatial.transform import Rotation

from autosynth import seeding
from autosynth.geometry.rotations import random_rotation
from autosynth.nn import assignment
from autosynth.registration.learned import bpnet, matchnorm, models, poses

SMALL = {"k": 6, "widths": [8, 8, 16, 16], "embedding": 16, "heads": 2, "ff": 32, "sinkhorn_iters": 10,
         "match_radius": 0.2}


@pytest.mark.parametrize("B,N,M,iters", [(1, 5, 4, 1), (3, 7, 5, 20), (2, 30, 12, 10)])
def test_scaled_sinkhorn_matches_log_domain_values_and_gradients(B, N, M, iters):
    g = torch.Generator().manual_seed(B * 100 + N)
    scores = (4 * torch.randn(B, N, M, generator=g, dtype=torch.float64)).requires_grad_()
    dustbin = torch.tensor(0.3, dtype=torch.float64)
    w = torch.randn(B, N + 1, M + 1, generator=g, dtype=torch.float64)
    ref = assignment.sinkhorn_log(scores, dustbin, iters)
    (g_ref,) = torch.autograd.grad((ref * w).sum(), scores)
    out = assignment.sinkhorn_scaled(scores, dustbin, iters)
    (g_out,) = torch.autograd.grad((out * w).sum(), scores)
    torch.testing.assert_close(out, ref, atol=1e-10, rtol=0)
    torch.testing.assert_close(g_out, g_ref, atol=1e-10, rtol=0)


def test_scaled_sinkhorn_falls_back_when_the_kernel_underflows():
    scores = torch.zeros(1, 4, 3, dtype=torch.float32)
    scores[0, :, 0] = 200.0  # every other column is exp(-200) = 0 in float32 after row stabilisation
    out = assignment.sinkhorn_scaled(scores, torch.tensor(0.01), 20)
    ref = assignment.sinkhorn_log(scores, torch.tensor(0.01), 20)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, ref)


@pytest.mark.parametrize("features", ["xyz", "fpfh"])
def test_fast_model_equals_reference_form(features):
    """Whole network, float64: outputs (train and eval mode), every gradient and the
    BatchNorm running statistics agree between the fast and the reference form."""
    torch.manual_seed(0)
    cfg = models.net_config("bpnet", SMALL | {"features": features})
    fast = bpnet.build(cfg).double()
    ref = copy.deepcopy(fast)
    ref.set_naive(True)
    g = torch.Generator().manual_seed(1)
    src = torch.randn(3, 40, 3, generator=g, dtype=torch.float64)
    tgt = torch.randn(3, 30, 3, generator=g, dtype=torch.float64)
    w = torch.randn(3, 41, 31, generator=g, dtype=torch.float64)
    res = []
    for net in (ref, fast):
        net.train()
        out = net(src, tgt)
        (out * w).sum().backward()
        net.eval()
        res.append((out.detach(), net(src, tgt).detach(), {k: p.grad for k, p in net.named_parameters()},
                    net.state_dict()))
    (o1, e1, g1, s1), (o2, e2, g2, s2) = res
    torch.testing.assert_close(o2, o1, atol=1e-9, rtol=0)
    torch.testing.assert_close(e2, e1, atol=1e-9, rtol=0)
    for k in g1:
        torch.testing.assert_close(g2[k], g1[k], atol=1e-8, rtol=1e-7, msg=k)
    for k in s1:
        torch.testing.assert_close(s2[k].double(), s1[k].double(), atol=1e-10, rtol=0, msg=k)


def test_linear_moments_match_direct_statistics():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(2, 50, 5, generator=g, dtype=torch.float64) + 3.0
    W = torch.randn(7, 5, generator=g, dtype=torch.float64)
    mean, var = matchnorm.linear_moments(x, W)
    z = x @ W.T
    torch.testing.assert_close(mean, z.mean(dim=1))
    torch.testing.assert_close(var, z.var(dim=1, unbiased=False))


def test_fpfh_network_is_rotation_invariant():
    """features: fpfh: rotating either cloud leaves the assignment unchanged."""
    torch.manual_seed(0)
    net = bpnet.build(SMALL | {"features": "fpfh", "fpfh_radius": [0.5, 1.0]}).eval()
    import trimesh

    # curved surface samples: PCA normals are well defined there (an isotropic blob has none),
    # and no angle sits exactly on a histogram bin edge (as on the flat faces of a box)
    pts = [trimesh.sample.sample_surface(m, n, seed=i)[0] for i, (m, n) in
           enumerate(((trimesh.creation.torus(1.0, 0.35), 60), (trimesh.creation.capsule(1.0, 0.5), 40)))]
    src, tgt = (torch.tensor(p - p.mean(0), dtype=torch.float32)[None] for p in pts)
    Ra, Rb = (torch.tensor(Rotation.random(random_state=s).as_matrix(), dtype=torch.float32) for s in (1, 2))
    with torch.no_grad():
        a = net(src, tgt)
        b = net(src @ Ra.T, tgt @ Rb.T)
        xyz = bpnet.build(SMALL).eval()
        c, d = xyz(src, tgt), xyz(src @ Ra.T, tgt @ Rb.T)
    torch.testing.assert_close(b, a, atol=2e-3, rtol=0)
    assert (c - d).abs().max() > 1e-2  # the coordinate network is not invariant: the test can tell


def test_ransac_head_recovers_pose_with_half_outliers():
    rng = np.random.default_rng(3)
    src = rng.uniform(-1, 1, size=(200, 3))
    R = Rotation.random(random_state=4).as_matrix()
    t = np.array([0.3, -0.2, 0.5])
    tgt = src @ R.T + t + rng.normal(0, 0.005, size=src.shape)
    bad = rng.permutation(200)[:100]
    tgt[bad] = rng.uniform(-2, 2, size=(100, 3))  # 50% wrong correspondences
    pose, n_in = poses.ransac_from_correspondences(src, tgt, np.ones(200), 0.05, 5000, seed=0)
    ang = np.degrees(Rotation.from_matrix(pose[:3, :3] @ R.T).magnitude())
    assert ang < 1.0 and np.linalg.norm(pose[:3, 3] - t) < 0.02
    assert 95 <= n_in <= 110
    # plain least squares on the same correspondences is far off: the head is what helps
    from autosynth.registration.baselines.features import kabsch

    ls = kabsch(src, tgt)
    assert np.degrees(Rotation.from_matrix(ls[:3, :3] @ R.T).magnitude()) > 5.0
    # repeatable: same seed, same pose
    again, _ = poses.ransac_from_correspondences(src, tgt, np.ones(200), 0.05, 5000, seed=0)
    np.testing.assert_array_equal(again, pose)
    # too few usable correspondences: identity, zero inliers
    eye, n0 = poses.ransac_from_correspondences(src, tgt, np.r_[1.0, 1.0, np.zeros(198)], 0.05, 100)
    assert n0 == 0 and np.array_equal(eye, np.eye(4))


def test_ransac_pose_head_from_a_perfect_assignment():
    rng = np.random.default_rng(5)
    src = torch.tensor(rng.normal(size=(2, 20, 3)))
    R = torch.tensor(Rotation.random(2, random_state=6).as_matrix())
    t = torch.tensor(rng.normal(size=(2, 3)))
    tgt = src @ R.transpose(1, 2) + t[:, None]
    log_p = torch.full((2, 21, 21), -50.0, dtype=torch.float64)
    log_p[:, torch.arange(20), torch.arange(20)] = 0.0
    Rp, tp, conf = poses.pose_ransac(log_p, src, tgt, 0.02, 0.05, 1000)
    torch.testing.assert_close(Rp, R, atol=1e-6, rtol=0)
    torch.testing.assert_close(tp, t, atol=1e-6, rtol=0)
    assert (conf == 1).all()


def _angles(Rs):
    return np.arccos(np.clip((np.trace(Rs, axis1=1, axis2=2) - 1) / 2, -1, 1))


def _so3_chi2_pvalue(angles, bins=24):
    """Chi-square p-value of rotation angles against the uniform-SO(3) angle law:
    density (1 - cos a) / pi = (2/pi) sin^2(a/2) on [0, pi], CDF (a - sin a) / pi."""
    edges = np.linspace(0, np.pi, bins + 1)
    cdf = (edges - np.sin(edges)) / np.pi
    expected = np.diff(cdf) * len(angles)
    observed = np.histogram(angles, bins=edges)[0]
    return stats.chisquare(observed, expected).pvalue


def test_full_rotation_sampler_follows_the_so3_angle_law_and_axes_are_uniform():
    rng = seeding.rng(0, "so3-test")
    Rs = np.stack([random_rotation(rng, 180.0) for _ in range(6000)])
    assert _so3_chi2_pvalue(_angles(Rs)) > 1e-3
    axes = Rotation.from_matrix(Rs).as_rotvec()
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    # a uniform axis has each coordinate uniform on [-1, 1] (Archimedes)
    for c in range(3):
        assert stats.kstest(axes[:, c], stats.uniform(-1, 2).cdf).pvalue > 1e-3
    # the test can fail: a sampler uniform in angle (uniform axis, angle ~ U[0, pi]) is rejected
    bad = np.stack([random_rotation(rng, 179.999) for _ in range(6000)])
    assert _so3_chi2_pvalue(_angles(bad)) < 1e-6


@pytest.mark.slow
def test_smoke_training_with_full_rotations_lowers_the_loss(tmp_path):
    import csv

    import trimesh

    from autosynth.config import load_preset
    from autosynth.registration.learned.train import train
    from autosynth.registration.pairs.meshes import normalise_mesh

    cfg = load_preset("smoke", ["registration.pairs.max_rotation_deg=180", "registration.train.iterations=120",
                                "registration.train.log_every=10", "registration.train.val_every=120",
                                "registration.train.workers=0", "registration.bpnet.features=fpfh"])
    meshes = [normalise_mesh(m) for m in (trimesh.creation.box(extents=(1.0, 0.6, 0.3)),
                                          trimesh.creation.cone(0.5, 1.0), trimesh.creation.torus(1.0, 0.3))]
    out = train("bpnet", "meshes", cfg, tmp_path / "run", seed=0, progress=False, meshes=meshes)
    with open(out / "log.csv") as fh:
        losses = [float(r["loss"]) for r in csv.DictReader(fh) if r["loss"]]
    first, last = np.mean(losses[:3]), np.mean(losses[-3:])
    assert last < 0.9 * first, (first, last)
