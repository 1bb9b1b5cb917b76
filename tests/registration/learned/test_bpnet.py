"""BPNet: Sinkhorn, labels, Match Normalization, gradients, pose recovery, Registrar contract."""


import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from autosynth.errors import InputError
from autosynth.nn import assignment
from autosynth.registration.base import RegistrationResult, get_method
from autosynth.registration.learned import bpnet, matchnorm, models, poses

SMALL = {"k": 6, "widths": [8, 8, 16, 16], "embedding": 16, "heads": 4, "ff": 32, "sinkhorn_iters": 10, "match_radius": 0.15}


@pytest.mark.parametrize("B,N,M", [(1, 1, 1), (1, 3, 5), (2, 8, 6), (3, 20, 33)])
def test_sinkhorn_matches_naive_and_marginals(B, N, M):
    g = torch.Generator().manual_seed(N * 100 + M)
    scores = torch.randn(B, N, M, generator=g, dtype=torch.float64) * 2
    out = assignment.sinkhorn_log(scores, torch.tensor(0.3, dtype=torch.float64), 30)
    ref = assignment.sinkhorn_naive(scores.numpy(), 0.3, 30)
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-8)
    P = assignment.sinkhorn_log(scores, torch.tensor(0.3, dtype=torch.float64), 500).exp()
    np.testing.assert_allclose(P[:, :N].sum(2).numpy(), 1.0, atol=1e-6)  # real rows
    np.testing.assert_allclose(P[:, :, :M].sum(1).numpy(), 1.0, atol=1e-6)  # real columns
    np.testing.assert_allclose(P[:, N].sum(1).numpy(), M, atol=1e-5)  # dustbin row mass


@pytest.mark.parametrize("B,N,M,r", [(1, 4, 4, 0.5), (2, 30, 20, 0.2), (2, 50, 70, 0.1)])
def test_match_labels_match_naive(B, N, M, r):
    g = torch.Generator().manual_seed(B + N + M)
    src = torch.rand(B, N, 3, generator=g, dtype=torch.float64)
    tgt = torch.cat([src[:, : M // 2] + 0.01 * torch.randn(B, M // 2, 3, generator=g, dtype=torch.float64),
                     torch.rand(B, M - M // 2, 3, generator=g, dtype=torch.float64)], dim=1)
    lab = bpnet.match_labels(src, tgt, r)
    ref = bpnet.match_labels_naive(src.numpy(), tgt.numpy(), r)
    np.testing.assert_array_equal(lab.numpy(), ref)
    assert lab[:, :N].sum(2).max() == 1 and lab[:, :, :M].sum(1).max() == 1  # bijective
    assert (lab[:, N, M] == 0).all()


def test_match_norm_invariances():
    g = torch.Generator().manual_seed(0)
    fs = torch.randn(2, 10, 5, 4, generator=g)
    ft = torch.randn(2, 7, 5, 4, generator=g)
    a_s, a_t = matchnorm.match_norm(fs, ft)
    b_s, b_t = matchnorm.match_norm(3.0 * fs + 0.0, 3.0 * ft)
    torch.testing.assert_close(a_s, b_s)
    torch.testing.assert_close(a_t, b_t)
    c_s, c_t = matchnorm.match_norm(fs, ft + 5.0)  # target offset: removed by centring (scale from source)
    torch.testing.assert_close(a_t, c_t, atol=1e-5, rtol=1e-5)
    # centred per channel over points and neighbours
    torch.testing.assert_close(a_s.mean(dim=(1, 2)), torch.zeros(2, 4), atol=1e-6, rtol=0)
    # the target is measured with the source's scale, not its own
    d_s, d_t = matchnorm.match_norm(fs, 2.0 * ft)
    torch.testing.assert_close(d_t, 2.0 * a_t, atol=1e-5, rtol=1e-5)


def _pair(B=2, N=40, M=30, seed=0):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(B, N, 3))
    R = Rotation.random(B, random_state=seed).as_matrix()
    t = rng.normal(size=(B, 3))
    tgt = np.einsum("bij,bnj->bni", R, src[:, :M]) + t[:, None]
    return (torch.tensor(src, dtype=torch.float32), torch.tensor(tgt, dtype=torch.float32),
            torch.tensor(R, dtype=torch.float32), torch.tensor(t, dtype=torch.float32))


def test_forward_shapes_and_gradients_reach_every_parameter():
    torch.manual_seed(0)
    net = bpnet.build(SMALL)
    src, tgt, R, t = _pair()
    n = models.normalise(src, tgt)
    log_p = net(n.src, n.tgt)
    assert log_p.shape == (2, 41, 31) and torch.isfinite(log_p).all()
    loss, stats = bpnet.loss(net, n.src, n.tgt, R, models.normalise_pose(R, t, n))
    loss.backward()
    assert np.isfinite(stats["loss"]) and stats["labels"] > 0
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_pose_from_perfect_assignment_is_exact():
    src, tgt, R, t = _pair(B=2, N=20, M=20)
    big = torch.full((2, 21, 21), -50.0)
    big[:, torch.arange(20), torch.arange(20)] = 0.0
    Rp, tp, conf = poses.pose_from_assignment(big, src, tgt, 0.02)
    torch.testing.assert_close(Rp, R, atol=1e-4, rtol=0)
    torch.testing.assert_close(tp, t, atol=1e-4, rtol=0)
    assert (conf == 1).all()
    # everything in the dustbin: the most likely real matches are used, confidence 0
    lowconf = big.clone()
    lowconf[:, 20, :] = 10.0
    Rp, tp, conf = poses.pose_from_assignment(lowconf, src, tgt, 0.02)
    assert (conf == 0).all()
    torch.testing.assert_close(Rp, R, atol=1e-4, rtol=0)


def _registrar(tmp_path):
    torch.manual_seed(1)
    net = bpnet.build(SMALL)
    path = models.save_checkpoint(tmp_path / "b.pt", net="bpnet", net_cfg=models.net_config("bpnet", SMALL),
                                  pair_cfg={"source_points": 48, "target_points": 32, "voxel": 0.05}, model=net)
    return path, get_method(f"bpnet:{path}", device="cpu")


def test_registrar_any_point_counts_deterministic_metric_frame(tmp_path):
    _, reg = _registrar(tmp_path)
    rng = np.random.default_rng(0)
    src = rng.normal(scale=0.05, size=(537, 3))
    tgt = src[:200] @ Rotation.from_euler("z", 30, degrees=True).as_matrix().T + [0.1, 0.2, 0.8]
    res = reg.register(src, tgt)
    assert isinstance(res, RegistrationResult) and res.pose.shape == (4, 4)
    assert np.isfinite(res.pose).all() and "network" in res.timings
    np.testing.assert_allclose(res.pose[:3, :3] @ res.pose[:3, :3].T, np.eye(3), atol=1e-5)
    again = reg.register(src, tgt)
    np.testing.assert_array_equal(res.pose, again.pose)
    # moving the target by d moves the pose by d (metric frame, translation equivariance)
    d = np.array([0.3, -0.2, 0.5])
    moved = reg.register(src, tgt + d)
    np.testing.assert_allclose(moved.pose[:3, :3], res.pose[:3, :3], atol=1e-4)
    np.testing.assert_allclose(moved.pose[:3, 3], res.pose[:3, 3] + d, atol=1e-4)
    tiny = reg.register(src[:9], tgt[:12])  # fewer points than the network's sizes: resampled
    assert np.isfinite(tiny.pose).all()


@pytest.mark.parametrize("bad", ["empty", "tiny", "nan", "dims"])
def test_registrar_bad_input(tmp_path, bad):
    _, reg = _registrar(tmp_path)
    good = np.random.default_rng(0).normal(size=(100, 3))
    arr = {"empty": np.zeros((0, 3)), "tiny": good[:3], "nan": np.where(np.arange(300).reshape(100, 3) == 7, np.nan, good),
           "dims": good[:, :2]}[bad]
    with pytest.raises(InputError):
        reg.register(arr, good)
    with pytest.raises(InputError):
        reg.register(good, arr)


def test_checkpoint_reload_identical_and_type_checks(tmp_path):
    path, reg = _registrar(tmp_path)
    rng = np.random.default_rng(4)
    src = rng.normal(size=(300, 3))
    tgt = src[:150] + 1.0
    reg2 = models.load_model(path, device="cpu")
    np.testing.assert_array_equal(reg.register(src, tgt).pose, reg2.register(src, tgt).pose)
    with pytest.raises(InputError, match="holds a 'bpnet'"):
        get_method(f"idam:{path}")
    with pytest.raises(InputError, match="needs a checkpoint"):
        get_method("bpnet")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(path.read_bytes()[:200])
    with pytest.raises(InputError, match="corrupt.pt"):
        models.load_model(corrupt)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(InputError, match="not an autosynth"):
        models.load_model(other)
    with pytest.raises(InputError, match="not found"):
        models.load_model(tmp_path / "nope.pt")
    # weights that do not fit the stored config
    ck = torch.load(path, weights_only=True)
    ck["net_config"]["embedding"] = 32
    torch.save(ck, tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="do not fit"):
        models.load_model(tmp_path / "mismatch.pt")


def test_batchnorm_eval_is_independent_of_the_batch():
    torch.manual_seed(0)
    net = bpnet.build(SMALL).eval()
    src, tgt, _, _ = _pair(B=3)
    n = models.normalise(src, tgt)
    with torch.no_grad():
        full = net(n.src, n.tgt)
        one = net(n.src[:1], n.tgt[:1])
    torch.testing.assert_close(full[:1], one, atol=1e-5, rtol=1e-5)
