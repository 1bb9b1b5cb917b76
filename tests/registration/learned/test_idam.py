"""IDAM: shapes, hard elimination, losses and gradients, FPFH option, Registrar contract."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from autosynth import seeding
from autosynth.errors import InputError
from autosynth.registration.base import get_method
from autosynth.registration.learned import descriptors, idam, models

SMALL = {"k": 6, "embedding": 16, "iterations": 3, "keep_ratio": 0.25, "match_radius": 0.2}


def _pair(B=2, N=48, M=40, seed=0):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(B, N, 3))
    R = Rotation.random(B, random_state=seed).as_matrix()
    t = rng.normal(size=(B, 3))
    tgt = np.einsum("bij,bnj->bni", R, src[:, :M]) + t[:, None]
    f = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return f(src), f(tgt), f(R), f(t)


def test_training_losses_and_gradients_reach_every_parameter():
    torch.manual_seed(0)
    net = idam.build(SMALL).train()
    src, tgt, R, t = _pair()
    n = models.normalise(src, tgt)
    loss, stats = idam.loss(net, n.src, n.tgt, R, models.normalise_pose(R, t, n), seeding.torch_generator(0, "t"))
    assert torch.isfinite(loss)
    for k in ("sig", "match0", "match2", "weight0", "weight2"):
        assert np.isfinite(stats[k]), k
    loss.backward()
    # The similarity head's output bias adds one constant to every logit of a row, and the
    # logits reach the loss only through log_softmax over that row (and an argmax): its
    # gradient is exactly 0 in exact arithmetic, rounding noise otherwise (0.0 with one
    # thread). It is kept for the reference architecture and its checkpoints.
    shift_invariant = {f"sim2.{i}.lins.{len(net.sim2[i].lins) - 1}.bias" for i in range(len(net.sim2))}
    scale = max(float(p.grad.abs().max()) for _, p in net.named_parameters())
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        if name in shift_invariant:
            assert float(p.grad.abs().max()) <= 1e-5 * scale, name
        else:
            assert p.grad.abs().sum() > 0, name


def test_training_sampling_is_seeded_and_needs_ground_truth():
    src, tgt, R, t = _pair()
    n = models.normalise(src, tgt)
    tn = models.normalise_pose(R, t, n)
    torch.manual_seed(0)
    net = idam.build(SMALL).train()
    a = idam.loss(net, n.src, n.tgt, R, tn, seeding.torch_generator(0, "x"))[1]
    b = idam.loss(net, n.src, n.tgt, R, tn, seeding.torch_generator(0, "x"))[1]
    assert a == b
    with pytest.raises(ValueError, match="ground truth"):
        net(n.src, n.tgt)


def test_eval_keeps_the_most_significant_points_and_returns_rigid_pose():
    torch.manual_seed(0)
    net = idam.build(SMALL).eval()
    src, tgt, _, _ = _pair(B=3)
    n = models.normalise(src, tgt)
    with torch.no_grad():
        R, t, loss, stats, conf = net(n.src, n.tgt)
    assert R.shape == (3, 3, 3) and t.shape == (3, 3) and conf.shape == (3,)
    np.testing.assert_allclose((R @ R.transpose(1, 2)).numpy(), np.tile(np.eye(3), (3, 1, 1)), atol=1e-5)
    np.testing.assert_allclose(torch.linalg.det(R).numpy(), 1.0, atol=1e-5)
    # batch independence in eval mode (running BatchNorm statistics); float64 so that
    # rounding differences between batch sizes cannot flip the discrete choices
    net = net.double()
    s64, t64 = n.src.double(), n.tgt.double()
    with torch.no_grad():
        Rb, *_ = net(s64, t64)
        R1, *_ = net(s64[1:2], t64[1:2])
    torch.testing.assert_close(R1, Rb[1:2], atol=1e-9, rtol=1e-9)


def _ellipsoid(n=256, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return torch.tensor((p / np.linalg.norm(p, axis=1, keepdims=True) * [1.0, 0.6, 0.3])[None])


def test_fpfh_features_are_open3d_fpfh_with_rotation_invariant_normals():
    """Three properties worked out from the definition, not from the output:
    - Open3D's FPFH: 3 histograms of 11 bins, each the point's SPFH (normalised to 100)
      plus the distance-weighted mean of its neighbours' SPFH, so each sums to 200, and
      the histograms equal Open3D's ``compute_fpfh_feature`` (``impl="open3d"``) for the
      same normals;
    - a function of the cloud as a set: permuting the points permutes the rows;
    - invariant to a rotation about the origin (normals oriented away from it): on a
      smooth surface (an ellipsoid) a rotated copy changes each 600-mass descriptor by
      well under 1% on average (measured 0.19-0.24 in L1; only eigen-solver rounding
      moves a neighbour across a bin edge), where unoriented normals change it by ~250."""
    from scipy.spatial.transform import Rotation

    x = _ellipsoid()
    f = descriptors.fpfh_features(x, (0.3, 0.6)).double()
    assert f.shape == (1, 256, 33)
    torch.testing.assert_close(f[0].reshape(256, 3, 11).sum(-1), torch.full((256, 3), 200.0, dtype=torch.float64),
                               rtol=0, atol=1e-3)
    ref = descriptors.fpfh_features(x, (0.3, 0.6), impl="open3d").double()
    torch.testing.assert_close(f, ref, rtol=1e-5, atol=1e-3)
    perm = torch.randperm(256, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(descriptors.fpfh_features(x[:, perm], (0.3, 0.6)).double(), f[:, perm])
    for s in range(2):
        R = torch.tensor(Rotation.random(random_state=s).as_matrix())
        moved = (descriptors.fpfh_features(x @ R.T, (0.3, 0.6)).double() - f).abs().sum(-1)
        assert float(moved.mean()) < 2.0, float(moved.mean())


def test_fpfh_features_option():
    src, tgt, R, t = _pair(B=1, N=64, M=64)
    net = idam.build(SMALL | {"features": "fpfh", "fpfh_radius": [0.3, 0.6]}).train()
    n = models.normalise(src, tgt)
    loss, _ = idam.loss(net, n.src, n.tgt, R, models.normalise_pose(R, t, n), seeding.torch_generator(1))
    loss.backward()
    assert torch.isfinite(loss)
    with pytest.raises(InputError, match="gnn or fpfh"):
        idam.build({"features": "sift"})


def test_registrar_and_checkpoint_roundtrip(tmp_path):
    torch.manual_seed(3)
    net = idam.build(SMALL)
    path = models.save_checkpoint(tmp_path / "i.pt", net="idam", net_cfg=models.net_config("idam", SMALL),
                                  pair_cfg={"source_points": 48, "target_points": 40, "voxel": 0.05}, model=net)
    reg = get_method(f"idam:{path}", device="cpu")
    rng = np.random.default_rng(0)
    src = rng.normal(scale=0.05, size=(333, 3))
    tgt = src[:120] + [0.0, 0.1, 0.7]
    res = reg.register(src, tgt)
    assert res.pose.shape == (4, 4) and np.isfinite(res.pose).all()
    np.testing.assert_array_equal(res.pose, models.load_model(path, device="cpu").register(src, tgt).pose)
    with pytest.raises(InputError, match="holds a 'idam'"):
        get_method(f"bpnet:{path}")
    with pytest.raises(InputError):
        reg.register(np.full((50, 3), np.nan), tgt)
    with pytest.raises(InputError, match="unknown key"):
        models.net_config("idam", {"embeding": 3})
