"""BPNet with ``features: fpfh_dense``: FPFH of the dense clouds read at the network's
points, the residual FPFH score, pairs and checkpoints that carry the features, and a
registrar that recovers an arbitrary pose of a real scanned object."""

import copy

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from autosynth.nn import assignment
from autosynth.registration.learned import bpnet, models
from autosynth.registration.learned.fpfh_metric import FPFHMetricNet
from autosynth.registration.pairs.cache import read_pairs, write_pairs
from autosynth.registration.pairs.datasets import PairDataset
from autosynth.registration.pairs.make import PairConfig

SMALL = {"k": 6, "widths": [8, 8, 16, 16], "embedding": 16, "heads": 2, "ff": 32, "sinkhorn_iters": 10,
         "match_radius": 0.2, "features": "fpfh_dense", "fpfh_radius": [0.12, 0.3]}


def _surface(n, seed):
    import trimesh

    return np.asarray(trimesh.sample.sample_surface(trimesh.creation.torus(1.0, 0.4), n, seed=seed)[0])


def test_dense_fpfh_is_read_off_the_dense_cloud_and_rotation_invariant():
    dense = _surface(2000, 0)
    pts = dense[::10]
    f = models.dense_fpfh(dense, pts, 1.4, (0.12, 0.3))
    assert f.shape == (200, 33) and f.dtype == np.float32
    # the 200 points alone give other (sparser, noisier) histograms: the dense cloud is used
    assert np.abs(f - models.dense_fpfh(pts, pts, 1.4, (0.12, 0.3))).max() > 5.0
    # rotation changes a descriptor far less than descriptors differ between points (only the
    # axis-aligned thinning grid moves with the pose; the classical baseline thins the same way)
    spread = np.linalg.norm(f[:, None] - f[None], axis=2).mean()
    for seed in range(3):
        R = Rotation.random(random_state=seed).as_matrix()
        g = models.dense_fpfh(dense @ R.T, pts @ R.T, 1.4, (0.12, 0.3))
        assert np.linalg.norm(f - g, axis=1).mean() < 0.4 * spread
    np.testing.assert_array_equal(models.dense_fpfh(dense, pts, 1.4, (0.12, 0.3)), f)


def test_untrained_network_scores_by_fpfh_alone_and_needs_the_features():
    torch.manual_seed(0)
    net = bpnet.build(SMALL).double().eval()
    g = torch.Generator().manual_seed(1)
    src = torch.randn(2, 30, 3, generator=g, dtype=torch.float64)
    tgt = torch.randn(2, 20, 3, generator=g, dtype=torch.float64)
    feats = (torch.rand(2, 30, 33, generator=g, dtype=torch.float64), torch.rand(2, 20, 33, generator=g, dtype=torch.float64))
    with torch.no_grad():
        a = net(src, tgt, feats)
        other = copy.deepcopy(net)
        for name, p in other.named_parameters():
            if name not in ("gain", "log_beta"):
                p.add_(torch.randn_like(p))
        b = other(src, tgt, feats)
        net.gain.fill_(1.0)
        c = net(src, tgt, feats)
    torch.testing.assert_close(b, a)  # gain 0: the learned path does not move the scores yet
    assert (c - a).abs().max() > 1e-3  # ... and it does once the gain is non-zero
    with pytest.raises(ValueError, match="fpfh_dense needs the point features"):
        net(src, tgt)


def test_fast_form_equals_reference_with_dense_features():
    torch.manual_seed(0)
    fast = bpnet.build(SMALL).double()
    with torch.no_grad():
        fast.gain.fill_(0.7)
    ref = copy.deepcopy(fast)
    ref.set_naive(True)
    g = torch.Generator().manual_seed(2)
    src = torch.randn(2, 25, 3, generator=g, dtype=torch.float64)
    tgt = torch.randn(2, 18, 3, generator=g, dtype=torch.float64)
    feats = (torch.rand(2, 25, 33, generator=g, dtype=torch.float64) * 50, torch.rand(2, 18, 33, generator=g, dtype=torch.float64) * 50)
    w = torch.randn(2, 26, 19, generator=g, dtype=torch.float64)
    outs = []
    for net in (ref, fast):
        out = net(src, tgt, feats)
        (out * w).sum().backward()
        outs.append((out.detach(), {k: p.grad for k, p in net.named_parameters()}))
    torch.testing.assert_close(outs[1][0], outs[0][0], atol=1e-9, rtol=0)
    for k in outs[0][1]:
        torch.testing.assert_close(outs[1][1][k], outs[0][1][k], atol=1e-8, rtol=1e-7, msg=k)


def test_pairs_carry_features_deterministically_and_through_the_cache(tmp_path):
    import trimesh

    mesh = trimesh.creation.icosphere(2)
    mesh.vertices *= 0.9
    cfg = PairConfig(source_points=64, target_points=48, source_dense=512, image_size=96, min_visible=32)
    dense = models.DenseFeatures((0.12, 0.3))
    ds = PairDataset([mesh, trimesh.creation.capsule(1.0, 0.4).apply_scale(0.6)], cfg, seed=3, features=dense)
    a, b = ds[1], ds[1]
    assert a["source_features"].shape == (64, 33) and a["target_features"].shape == (48, 33)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    plain = PairDataset([mesh], cfg, seed=3)[0]
    assert "source_features" not in plain
    pairs = [ds.pair(i) for i in range(3)]
    back = read_pairs(write_pairs(tmp_path / "p.h5", pairs))
    for p, q in zip(pairs, back):
        np.testing.assert_array_equal(p.features[0], q.features[0])
        np.testing.assert_array_equal(p.features[1], q.features[1])


def test_registrar_with_dense_features_recovers_an_arbitrary_pose_of_a_real_scan(tmp_path, data_dir):
    """The untrained residual network is FPFH matching + Sinkhorn + RANSAC + ICP: on the
    real LM-O ape model under a large rotation it must find the pose."""
    from autosynth.geometry.meshio import load_object

    obj = load_object(data_dir / "bop_lmo" / "models" / "obj_000001.ply", normalise=False)  # millimetres
    import trimesh

    pts = np.asarray(trimesh.sample.sample_surface(obj.mesh, 4000, seed=0)[0]) / 1000.0
    rng = np.random.default_rng(0)
    source = pts[rng.choice(len(pts), 1024, replace=False)]
    R = Rotation.from_rotvec([0.0, 2.5, 1.0]).as_matrix()  # 155 degrees
    t = np.array([0.05, -0.02, 0.6])
    seen = pts[pts @ np.array([0.0, 0.0, 1.0]) > np.median(pts[:, 2])]  # one half: a partial view
    target = seen[rng.choice(len(seen), 900, replace=False)] @ R.T + t
    cfg = models.net_config("bpnet", {"k": 10, "widths": [16, 16, 32, 32], "embedding": 32, "heads": 2, "ff": 64,
                                      "features": "fpfh_dense", "fpfh_radius": [0.12, 0.3], "pose": "ransac",
                                      "icp_refine": True})
    torch.manual_seed(0)
    net = bpnet.build(cfg)
    ck = tmp_path / "net.pt"
    models.save_checkpoint(ck, net="bpnet", net_cfg=cfg, pair_cfg={"source_points": 256, "target_points": 192, "voxel": 0.08},
                           model=net)
    reg = models.load_registrar(ck, expect="bpnet", device="cpu")
    res = reg.register(source, target)
    T = res.pose
    ang = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ R) - 1) / 2, -1, 1)))
    assert ang < 5.0 and np.linalg.norm(T[:3, 3] - t) < 0.01, (ang, T[:3, 3] - t)
    assert "features" in res.timings


def test_registrar_keeps_the_source_work_and_gives_the_same_poses(tmp_path, data_dir, monkeypatch):
    """The registrar computes a source cloud's dense FPFH tables once (an evaluation
    registers every instance of an object from the same model points): a second target
    with the same source reuses them, and every pose equals that of a registrar that
    computes everything again; a different source (by content) gets its own."""
    from autosynth.geometry.meshio import load_object

    obj = load_object(data_dir / "bop_lmo" / "models" / "obj_000005.ply", normalise=False)
    import trimesh

    pts = np.asarray(trimesh.sample.sample_surface(obj.mesh, 3000, seed=1)[0]) / 1000.0
    rng = np.random.default_rng(2)
    source = pts[rng.choice(len(pts), 800, replace=False)]
    targets = []
    for rv in ([0.3, 2.0, 0.5], [1.5, -0.4, 0.9]):
        R = Rotation.from_rotvec(rv).as_matrix()
        targets.append(pts[rng.choice(len(pts), 600, replace=False)] @ R.T + np.array([0.0, 0.1, 0.7]))
    cfg = models.net_config("bpnet", {"features": "fpfh_dense", "learned": "fpfh_metric", "fpfh_scales": [1.0, 2.0],
                                      "pose": "ransac", "icp_refine": True})
    net = models.init_weights(bpnet.build(cfg), 0)
    ck = tmp_path / "net.pt"
    models.save_checkpoint(ck, net="bpnet", net_cfg=cfg, pair_cfg={"source_points": 256, "target_points": 192, "voxel": 0.08},
                           model=net)
    calls = []
    real = models.DenseFeatures.tables
    monkeypatch.setattr(models.DenseFeatures, "tables", lambda self, dense, radius: calls.append(len(dense)) or real(self, dense, radius))
    kept = models.load_registrar(ck, expect="bpnet", device="cpu")
    poses = [kept.register(source, tg).pose for tg in targets]
    assert calls == [len(source), len(targets[0]), len(targets[1])]  # the source once, each target once
    for tg, pose in zip(targets, poses):
        fresh = models.load_registrar(ck, expect="bpnet", device="cpu")
        np.testing.assert_array_equal(fresh.register(source, tg).pose, pose)
    other = source[::-1].copy()  # the same points in another order: another cloud, another entry
    kept.register(other, targets[0])
    assert calls.count(len(source)) == 1 + 2 + 1  # kept, the two fresh registrars, the reordered cloud


def test_context_false_drops_the_attention_and_keeps_the_untrained_scores():
    """``context: false``: no transformer (fewer parameters, none of its weights in the
    state), the same untrained scores (gain 0), and, trained, scores made from the DGCNN
    embeddings directly: worked out here from ``emb`` and the residual FPFH formula."""
    import math

    g = torch.Generator().manual_seed(3)
    src = torch.randn(2, 30, 3, generator=g, dtype=torch.float64)
    tgt = torch.randn(2, 20, 3, generator=g, dtype=torch.float64)
    feats = (torch.rand(2, 30, 33, generator=g, dtype=torch.float64), torch.rand(2, 20, 33, generator=g, dtype=torch.float64))
    full = models.init_weights(bpnet.build(SMALL), 0).double().eval()
    local = models.init_weights(bpnet.build({**SMALL, "context": False}), 0).double().eval()
    assert full.cfg["context"] is True  # the default: BPNet's attention
    assert local.pointer is None and not any(k.startswith("pointer.") for k in local.state_dict())
    assert sum(p.numel() for p in local.parameters()) < sum(p.numel() for p in full.parameters())
    with torch.no_grad():
        torch.testing.assert_close(local(src, tgt, feats), full(src, tgt, feats))  # gain 0: FPFH only
        for net in (full, local):
            net.gain.fill_(0.7)
        fs, ft = local.emb(src, tgt, feats)
        a = torch.nn.functional.normalize(feats[0], dim=-1)
        b = torch.nn.functional.normalize(feats[1], dim=-1)
        cos = a @ b.transpose(1, 2)
        scores = 0.7 * (fs @ ft.transpose(1, 2)) / math.sqrt(fs.shape[-1]) \
            + local.log_beta.exp() * (cos - cos.mean(dim=(1, 2), keepdim=True))
        want = assignment.sinkhorn_log(scores / SMALL.get("lam", 0.5), local.dustbin, SMALL["sinkhorn_iters"])
        torch.testing.assert_close(local(src, tgt, feats), want)
        assert not torch.allclose(full(src, tgt, feats), local(src, tgt, feats))  # the attention changes them
    with pytest.raises(Exception, match="context"):
        bpnet.build({**SMALL, "context": "no"})


def test_fpfh_metric_is_the_identity_untrained_and_the_worked_formula_trained():
    """``learned: fpfh_metric``: only a per-point residual MLP on the FPFH (no DGCNN, no
    attention, no gain). Untrained (zero residual) it scores exactly as the dense-FPFH prior
    of the default network; with the residual set it scores by the formula worked here; a
    point's metric output depends on that point's histogram only."""
    g = torch.Generator().manual_seed(5)
    src = torch.randn(2, 30, 3, generator=g, dtype=torch.float64)
    tgt = torch.randn(2, 20, 3, generator=g, dtype=torch.float64)
    feats = (torch.rand(2, 30, 33, generator=g, dtype=torch.float64), torch.rand(2, 20, 33, generator=g, dtype=torch.float64))
    full = models.init_weights(bpnet.build(SMALL), 0).double().eval()
    met = models.init_weights(bpnet.build({**SMALL, "learned": "fpfh_metric", "metric_hidden": 8}), 0).double().eval()
    assert isinstance(met, FPFHMetricNet)  # its own network class: no DGCNN, no attention, no gain
    assert not any(hasattr(met, a) for a in ("emb", "pointer", "gain"))
    assert sorted(met.state_dict()) == ["dustbin", "log_beta", "metric.inner.bias", "metric.inner.weight", "metric.outer"]
    assert float(met.metric.inner.weight.detach().abs().sum()) > 0  # drawn from the seed, not left at zero
    with torch.no_grad():
        torch.testing.assert_close(met(src, tgt, feats), full(src, tgt, feats))  # identity metric = the prior
        met.metric.outer.copy_(torch.randn(met.metric.outer.shape, generator=g, dtype=torch.float64))
        W1, b1, W2 = met.metric.inner.weight, met.metric.inner.bias, met.metric.outer

        def m(a):
            return a + np.maximum(a @ W1.numpy().T + b1.numpy(), 0) @ W2.numpy().T

        a = m(feats[0].numpy())
        b = m(feats[1].numpy())
        a /= np.linalg.norm(a, axis=-1, keepdims=True)
        b /= np.linalg.norm(b, axis=-1, keepdims=True)
        cos = a @ b.transpose(0, 2, 1)
        scores = 10.0 * (cos - cos.mean(axis=(1, 2), keepdims=True))
        want = assignment.sinkhorn_log(torch.from_numpy(scores) / 0.5, met.dustbin, SMALL["sinkhorn_iters"])
        torch.testing.assert_close(met(src, tgt, feats), want)
        assert not torch.allclose(met(src, tgt, feats), full(src, tgt, feats))
        # per point: changing one source histogram changes that source row of m only
        f2 = feats[0].clone()
        f2[0, 3] += 1.0
        d = (met.metric(f2) - met.metric(feats[0])).abs().sum(dim=-1)
        assert d[0, 3] > 0 and float(d.sum() - d[0, 3]) == 0.0
    with pytest.raises(Exception, match="learned"):
        bpnet.build({**SMALL, "learned": "mlp"})
    with pytest.raises(Exception, match="fpfh_dense"):
        bpnet.build({**SMALL, "features": "xyz", "learned": "fpfh_metric"})


def test_dense_features_scales_concatenate_the_base_and_wider_histograms():
    """``fpfh_scales``: one histogram per scale, the base first; scale s is `dense_fpfh` with
    both radii times s (so its own, coarser thinning voxel); (1.0,) is `dense_fpfh` itself."""
    dense = _surface(3000, 1)
    pts = dense[::15]
    one = models.DenseFeatures((0.12, 0.3))
    two = models.DenseFeatures((0.12, 0.3), (1.0, 2.0))
    fs1, ft1 = one(dense, dense[:1500], pts, pts[:50], 1.4)
    np.testing.assert_array_equal(fs1, models.dense_fpfh(dense, pts, 1.4, (0.12, 0.3)))
    fs2, ft2 = two(dense, dense[:1500], pts, pts[:50], 1.4)
    assert fs2.shape == (len(pts), 66) and ft2.shape == (50, 66)
    np.testing.assert_array_equal(fs2[:, :33], fs1)
    np.testing.assert_array_equal(ft2[:, :33], ft1)
    np.testing.assert_array_equal(fs2[:, 33:], models.dense_fpfh(dense, pts, 1.4, (0.24, 0.6)))
    assert np.abs(fs2[:, 33:] - fs1).max() > 5.0  # the wider neighbourhood gives other histograms
    assert models.dense_features_for({"features": "fpfh_dense", "fpfh_radius": [0.12, 0.3],
                                      "fpfh_scales": [1, 2]}) == two
    assert models.dense_features_for({"features": "fpfh_dense", "fpfh_radius": [0.12, 0.3]}) == one


def test_fpfh_metric_with_scales_starts_at_the_base_prior_and_mixes_the_wider_histogram_trained():
    """With two scales the untrained metric returns the base histogram, so the network scores
    exactly as the one-scale prior does on the base features; trained, the residual reads
    both scales (worked formula) and the output keeps 33 bins."""
    g = torch.Generator().manual_seed(7)
    src = torch.randn(2, 30, 3, generator=g, dtype=torch.float64)
    tgt = torch.randn(2, 20, 3, generator=g, dtype=torch.float64)
    f2 = (torch.rand(2, 30, 66, generator=g, dtype=torch.float64), torch.rand(2, 20, 66, generator=g, dtype=torch.float64))
    base = tuple(f[..., :33] for f in f2)
    cfg = {**SMALL, "learned": "fpfh_metric", "metric_hidden": 8}
    one = models.init_weights(bpnet.build(cfg), 0).double().eval()
    two = models.init_weights(bpnet.build({**cfg, "fpfh_scales": [1.0, 2.0]}), 0).double().eval()
    assert two.metric.inner.weight.shape == (8, 66) and two.metric.outer.shape == (33, 8)
    with torch.no_grad():
        torch.testing.assert_close(two(src, tgt, f2), one(src, tgt, base), rtol=0, atol=0)
        two.metric.outer.copy_(torch.randn(two.metric.outer.shape, generator=g, dtype=torch.float64))
        W1, b1, W2 = (x.numpy() for x in (two.metric.inner.weight, two.metric.inner.bias, two.metric.outer))
        for f in f2:
            a = f.numpy()
            want = a[..., :33] + np.maximum(a @ W1.T + b1, 0) @ W2.T
            np.testing.assert_allclose(two.metric(f).numpy(), want, rtol=1e-12, atol=1e-12)
        wider = f2[0].clone()
        wider[0, 4, 40] += 1.0  # a change in the wider histogram alone moves that point's metric
        d = (two.metric(wider) - two.metric(f2[0])).abs().sum(dim=-1)
        assert d[0, 4] > 0 and float(d.sum() - d[0, 4]) == 0.0
    for bad in ([], [0.0, 1.0], "2", [True], [1.0, float("inf")], ["a"]):
        with pytest.raises(Exception, match="fpfh_scales"):
            bpnet.build({**cfg, "fpfh_scales": bad})
    with pytest.raises(Exception, match="fpfh_metric"):
        bpnet.build({**SMALL, "fpfh_scales": [1.0, 2.0]})
    for bad in ("2", ["a"], [1.0, -2.0]):  # the pair maker's features refuse them too, naming the key
        with pytest.raises(Exception, match="fpfh_scales"):
            models.dense_features_for({"features": "fpfh_dense", "fpfh_radius": [0.12, 0.3], "fpfh_scales": bad})
