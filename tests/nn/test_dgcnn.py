"""kNN and EdgeConv: fast forms against the naive references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from autosynth.nn.compiled.ops import neighbor_max_sum
from autosynth.nn.dgcnn import DGCNN, EdgeConv
from autosynth.nn.knn import gather_neighbors, knn, knn_naive, knn_public
from autosynth.nn.surrogate import init_parameters


def _x(b, n, c, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, c, generator=g, dtype=torch.float64).to(dtype)


@pytest.mark.parametrize("method", ["kdtree", "matmul", "brute", "auto"])
@pytest.mark.parametrize("b,n,c,k", [(1, 1, 3, 1), (2, 20, 3, 5), (3, 97, 3, 10), (2, 300, 3, 20),
                                      (2, 64, 16, 8), (1, 130, 64, 20)])
def test_knn_matches_naive(b, n, c, k, method):
    x = _x(b, n, c, seed=n + c + k)
    got = knn(x, k, method=method)
    ref = knn_naive(x, k)
    assert got.shape == (b, n, k) and got.dtype == torch.long
    assert torch.equal(got.sort(dim=2).values, ref.sort(dim=2).values)
    # the point itself is always among its neighbours
    assert (got == torch.arange(n).view(1, n, 1)).any(dim=2).all()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("b,n,k", [(1, 1, 1), (2, 20, 5), (3, 97, 10), (8, 256, 10), (2, 362, 20), (1, 40, 40)])
def test_knn_brute_equals_kdtree_in_order(b, n, k, dtype):
    """The exhaustive 3-D search (auto's choice below BRUTE_PAIRS) returns the kd-tree's
    neighbours in the kd-tree's order (ascending distance), so sums over neighbours and
    every layer after them are the same to the last bit."""
    x = _x(b, n, 3, seed=n + k, dtype=dtype)
    assert torch.equal(knn(x, k, method="brute"), knn(x, k, method="kdtree"))


def test_knn_public_form_matches_naive():
    x = _x(2, 120, 16, seed=21)
    assert torch.equal(knn_public(x, 9).sort(dim=2).values, knn_naive(x, 9).sort(dim=2).values)


def test_knn_chunked_and_channels_first():
    x = _x(2, 150, 8, seed=5)
    a = knn(x, 7, method="matmul")
    b = knn(x, 7, method="matmul", chunk_elems=2 * 150 * 11)
    c = knn(x.transpose(1, 2).contiguous(), 7, channels_first=True, method="matmul")
    for other in (b, c):
        assert torch.equal(a.sort(dim=2).values, other.sort(dim=2).values)


def test_knn_bad_input():
    with pytest.raises(ValueError):
        knn(torch.zeros(4, 3), 2)
    with pytest.raises(ValueError):
        knn(torch.zeros(1, 4, 3), 5)


@pytest.mark.parametrize("impl", ["cpu", "torch"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_neighbor_max_sum_matches_autograd_reference(impl, dtype):
    p = _x(2, 40, 6, seed=2, dtype=dtype).requires_grad_()
    idx = knn(_x(2, 40, 3, seed=3), 5)
    wm = _x(2, 40, 6, seed=4, dtype=dtype)
    ws = _x(2, 40, 6, seed=6, dtype=dtype)
    pmax, psum = neighbor_max_sum(p, idx, impl=impl)
    assert pmax.dtype == psum.dtype == dtype
    (gp,) = torch.autograd.grad((pmax * wm).sum() + (psum * ws).sum(), p)
    g = gather_neighbors(p, idx)
    rmax, rsum = g.max(dim=2).values, g.sum(dim=2)
    (rp,) = torch.autograd.grad((rmax * wm).sum() + (rsum * ws).sum(), p)
    torch.testing.assert_close(pmax, rmax)
    torch.testing.assert_close(psum, rsum)
    torch.testing.assert_close(gp, rp)


def _pair_edgeconv(cin, cout, k, seed):
    fast = init_parameters(EdgeConv(cin, cout, k), torch.Generator().manual_seed(seed)).double()
    with torch.no_grad():
        g = torch.Generator().manual_seed(seed)
        fast.bn.weight.copy_(torch.randn(cout, generator=g, dtype=torch.float64))  # mixed signs
        fast.bn.bias.copy_(torch.randn(cout, generator=g, dtype=torch.float64))
    naive = EdgeConv(cin, cout, k, naive=True).double()
    naive.load_state_dict(fast.state_dict())
    return fast, naive


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 2e-4)])
@pytest.mark.parametrize("b,n,cin,cout,k", [(2, 16, 3, 8, 4), (3, 100, 3, 32, 10), (2, 64, 24, 16, 20)])
def test_edgeconv_fast_equals_naive(b, n, cin, cout, k, dtype, tol):
    fast, naive = _pair_edgeconv(cin, cout, k, seed=b + n + cin)
    fast, naive = fast.to(dtype), naive.to(dtype)
    x1 = _x(b, n, cin, seed=1, dtype=dtype).requires_grad_()
    x2 = x1.detach().clone().requires_grad_()
    idx = knn(x1, k)
    w = _x(b, n, cout, seed=9, dtype=dtype)
    for mode in ("train", "eval"):
        fast.train(mode == "train")
        naive.train(mode == "train")
        y1 = fast(x1, idx)
        y2 = naive(x2, idx)
        torch.testing.assert_close(y1, y2, rtol=tol, atol=tol)
        g1 = torch.autograd.grad((y1 * w).sum(), [x1, fast.weight, fast.bn.weight, fast.bn.bias])
        g2 = torch.autograd.grad((y2 * w).sum(), [x2, naive.weight, naive.bn.weight, naive.bn.bias])
        for a, r in zip(g1, g2):
            torch.testing.assert_close(a, r, rtol=tol * 10, atol=tol * 10)
        torch.testing.assert_close(fast.bn.running_mean, naive.bn.running_mean, rtol=tol, atol=tol)
        torch.testing.assert_close(fast.bn.running_var, naive.bn.running_var, rtol=tol, atol=tol)


@pytest.mark.parametrize("dynamic", [True, False])
def test_dgcnn_fast_equals_naive(dynamic):
    net = DGCNN(widths=(16, 16, 32), k=8, embedding=48, dynamic=dynamic)
    net = init_parameters(net, torch.Generator().manual_seed(0)).double()
    ref = DGCNN(widths=(16, 16, 32), k=8, embedding=48, dynamic=dynamic, naive=True).double()
    ref.load_state_dict(net.state_dict())
    x = _x(2, 90, 3, seed=4)
    y1, y2 = net(x), ref(x)
    assert y1.shape == (2, 90, 48)
    torch.testing.assert_close(y1, y2, rtol=1e-8, atol=1e-8)
    g1 = torch.autograd.grad(y1.square().sum(), list(net.parameters()))
    g2 = torch.autograd.grad(y2.square().sum(), list(ref.parameters()))
    for a, r in zip(g1, g2):
        torch.testing.assert_close(a, r, rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("impl", ["cpu", "torch"])
def test_neighbor_max_sum_one_output_used(impl):
    p = _x(1, 30, 4, seed=8).requires_grad_()
    idx = knn(_x(1, 30, 3, seed=9), 4)
    pmax, _ = neighbor_max_sum(p, idx, impl=impl)
    (gp,) = torch.autograd.grad(pmax.sum(), p)
    (rp,) = torch.autograd.grad(gather_neighbors(p, idx).max(dim=2).values.sum(), p)
    torch.testing.assert_close(gp, rp)
    _, psum = neighbor_max_sum(p, idx, impl=impl)
    (gp,) = torch.autograd.grad(psum.sum(), p)
    (rp,) = torch.autograd.grad(gather_neighbors(p, idx).sum(dim=2).sum(), p)
    torch.testing.assert_close(gp, rp)


def test_neighbor_max_sum_impls_agree_and_bad_impl():
    p = _x(3, 70, 9, seed=11, dtype=torch.float32).requires_grad_()
    idx = knn(_x(3, 70, 3, seed=12), 6)
    outs = []
    for impl in ("cpu", "torch"):
        pmax, psum = neighbor_max_sum(p, idx, impl=impl)
        (gp,) = torch.autograd.grad(pmax.square().sum() + psum.sum(), p)
        outs.append((pmax, psum, gp))
    for a, r in zip(*outs):
        torch.testing.assert_close(a, r, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError):
        neighbor_max_sum(p, idx, impl="gpu")
    with pytest.raises(ValueError):
        neighbor_max_sum(p.detach().to(torch.float16), idx, impl="cpu")


@pytest.mark.parametrize("n,k", [(1, 1), (5, 5), (33, 1), (200, 7), (256, 10), (513, 40), (1024, 20)])
def test_select_k_smallest_matches_sort(n, k):
    import numpy as np

    from autosynth.nn.compiled.search import select_k_smallest

    rng = np.random.default_rng(n * 100 + k)
    for dtype in (np.float32, np.float64):
        d = rng.standard_normal((17, n)).astype(dtype)
        d[3] = 0.5  # a row of ties: the lowest columns win
        d[5] = np.round(d[5], 1)  # many ties at and around the bound of the block minima
        out = np.empty((17, k), dtype=np.int64)
        select_k_smallest(d, k, out)
        ref = np.argsort(d, axis=1, kind="stable")[:, :k]
        assert np.array_equal(out, ref)


def test_select_k_smallest_nan_rows_stay_in_range():
    import numpy as np

    from autosynth.nn.compiled.search import select_k_smallest

    d = np.random.default_rng(0).standard_normal((4, 64)).astype(np.float32)
    d[1, :] = np.nan
    d[2, ::2] = np.nan
    out = np.full((4, 5), -7, dtype=np.int64)
    select_k_smallest(d, 5, out)
    assert ((out >= 0) & (out < 64)).all()
    assert np.array_equal(out[2], np.argsort(np.where(np.isnan(d[2]), np.inf, d[2]), kind="stable")[:5])


def test_neighbor_max_sum_cpu_ties_go_to_the_first_neighbour():
    """Rows of p repeated, so that maxima tie: the CPU form sends the max's gradient to the
    first neighbour slot attaining it (as ``max(dim)`` picks one index), worked in loops."""
    rng = np.random.default_rng(5)
    base = rng.standard_normal((6, 4))
    p_np = base[rng.integers(0, 6, size=20)]  # 20 rows drawn from 6: many exact ties
    idx_np = np.stack([rng.choice(20, 5, replace=False) for _ in range(20)])
    p = torch.from_numpy(p_np)[None].requires_grad_()
    idx = torch.from_numpy(idx_np)[None]
    g_max = rng.standard_normal((20, 4))
    g_sum = rng.standard_normal((20, 4))
    pmax, psum = neighbor_max_sum(p, idx, impl="cpu")
    (gp,) = torch.autograd.grad((pmax[0] * torch.from_numpy(g_max)).sum() + (psum[0] * torch.from_numpy(g_sum)).sum(), p)
    want_max = np.empty((20, 4))
    want_grad = np.zeros((20, 4))
    ties = 0
    for i in range(20):
        for c in range(4):
            vals = p_np[idx_np[i], c]
            first = int(np.argmax(vals))  # numpy: the first slot attaining the max
            ties += int((vals == vals.max()).sum() > 1)
            want_max[i, c] = vals[first]
            want_grad[idx_np[i, first], c] += g_max[i, c]
            for t in range(5):
                want_grad[idx_np[i, t], c] += g_sum[i, c]
    assert ties > 10  # the case this test is about
    np.testing.assert_array_equal(pmax[0].detach().numpy(), want_max)
    np.testing.assert_allclose(psum[0].detach().numpy(), p_np[idx_np].sum(axis=1), rtol=1e-12)
    np.testing.assert_allclose(gp[0].numpy(), want_grad, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_max_mean_pool_cpu_backward_is_torchs_to_the_last_bit(dtype):
    """The compiled backward of the global max + mean pooling gives autograd's gradient
    of ``cat([f.amax(1), f.mean(1)], 1)`` bitwise, ties (split evenly, as ``amax`` does)
    included; the forward is torch's own."""
    from autosynth.nn.compiled.ops import max_mean_pool

    g = torch.Generator().manual_seed(3)
    for trial in range(10):
        f0 = torch.randn(3, 37, 9, generator=g, dtype=dtype)
        f0[1, 5] = f0[1, 7]  # a repeated point: its features tie everywhere
        f0[2, :, 3] = 0.5  # a constant channel: all 37 points tie
        f0 = torch.nn.functional.leaky_relu(f0, 0.2) * (1.0 + trial)
        w = torch.randn(3, 18, generator=g, dtype=dtype)
        outs = []
        for impl in ("torch", "cpu"):
            f = f0.clone().requires_grad_(True)
            y = max_mean_pool(f, impl)
            (gf,) = torch.autograd.grad((y * w).sum(), f)
            outs.append((y.detach(), gf))
        assert torch.equal(outs[0][0], outs[1][0])
        assert torch.equal(outs[0][1], outs[1][1])
    # the constant channel: every point gets 1/37 of the max's gradient plus the mean's share
    torch.testing.assert_close(outs[1][1][2, :, 3], (w[2, 3] / 37 + w[2, 12] / 37).expand(37))
    with pytest.raises(ValueError):
        max_mean_pool(f0, impl="gpu")
    with pytest.raises(ValueError):
        max_mean_pool(f0.to(torch.float16), impl="cpu")


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-11), (torch.float32, 3e-5)])
@pytest.mark.parametrize("b,n,cin,cout,k,offset", [(2, 16, 3, 8, 4, 0.0), (3, 100, 3, 32, 10, 40.0),
                                                    (2, 64, 24, 16, 20, -3.0), (1, 9, 5, 3, 9, 0.0)])
def test_edgeconv_fused_equals_its_torch_composition(b, n, cin, cout, k, offset, dtype, tol):
    """The compiled training-mode EdgeConv (`edgeconv_bn`: max, statistics, output and their
    backward in a few passes) against the torch composition it replaces (``fused = False``:
    `neighbor_max_sum`, `_edge_stats`, batch-norm arithmetic, autograd): outputs, the
    gradients of the input and of every parameter, and the running statistics; inputs far
    from zero (``offset``: the variance must not cancel), BN scales of both signs and one
    of zero (abs has gradient 0 there in both), repeated points (maxima tie)."""
    fused, _ = _pair_edgeconv(cin, cout, k, seed=b + n + cout)
    ref = EdgeConv(cin, cout, k).double()
    ref.load_state_dict(fused.state_dict())
    ref.fused = False
    fused, ref = fused.to(dtype), ref.to(dtype)
    with torch.no_grad():
        fused.bn.weight[0] = 0.0
        ref.bn.weight[0] = 0.0
    x0 = _x(b, n, cin, seed=2, dtype=dtype) + offset
    x0[:, 1] = x0[:, 0]  # a repeated point in every item
    idx = knn(x0, k)
    w = _x(b, n, cout, seed=7, dtype=dtype)
    fused.train()
    ref.train()
    for _ in range(2):  # the running statistics of two batches
        x1, x2 = x0.clone().requires_grad_(), x0.clone().requires_grad_()
        y1, y2 = fused(x1, idx), ref(x2, idx)
        scale = float(y2.detach().abs().max())
        torch.testing.assert_close(y1, y2, rtol=0, atol=tol * scale)
        g1 = torch.autograd.grad((y1 * w).sum(), [x1, fused.weight, fused.bn.weight, fused.bn.bias])
        g2 = torch.autograd.grad((y2 * w).sum(), [x2, ref.weight, ref.bn.weight, ref.bn.bias])
        for a, r in zip(g1, g2):
            torch.testing.assert_close(a, r, rtol=0, atol=10 * tol * max(1.0, float(r.abs().max())))
    assert float(g1[2][0]) == 0.0
    torch.testing.assert_close(fused.bn.running_mean, ref.bn.running_mean, rtol=tol, atol=tol)
    torch.testing.assert_close(fused.bn.running_var, ref.bn.running_var, rtol=tol, atol=tol)
    assert int(fused.bn.num_batches_tracked) == int(ref.bn.num_batches_tracked) == 2


def test_edgeconv_fused_kernel_worked_by_hand():
    """`edgeconv_bn_forward` on a case small enough to write out: 3 points, 2 neighbours
    each, one channel; mean and variance over the 6 edges, then the activation."""
    from autosynth.nn.compiled import layers

    p = np.array([[1.0], [2.0], [4.0]])
    q = np.array([[0.5], [-1.0], [0.0]])
    nbr = np.array([[0, 1], [1, 2], [2, 0]])
    edges = np.array([[1.5, 2.5], [1.0, 3.0], [4.0, 1.0]])  # p[j] + q[i]
    mean, var = edges.mean(), edges.var()
    gamma, beta, eps, slope = -2.0, 0.25, 1e-5, 0.2
    u = (edges.max(axis=1) - mean) * abs(gamma) / np.sqrt(var + eps) + beta
    want = np.where(u > 0, u, slope * u)
    y, pmax, psum = np.empty((3, 1)), np.empty((3, 1)), np.empty((3, 1))
    arg, deg, m, v = np.empty((3, 1), np.int32), np.empty(3), np.empty(1), np.empty(1)
    layers.edgeconv_bn_forward(p, q, nbr, np.array([abs(gamma)]), np.array([beta]), eps, slope, y, pmax, arg,
                                 psum, deg, m, v)
    np.testing.assert_allclose(m, [mean], rtol=1e-15)
    np.testing.assert_allclose(v, [var], rtol=1e-14)
    np.testing.assert_allclose(y[:, 0], want, rtol=1e-14)
    assert arg[:, 0].tolist() == [1, 1, 0] and deg.tolist() == [2.0, 2.0, 2.0]
    assert psum[:, 0].tolist() == [3.0, 6.0, 5.0]


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-11), (torch.float32, 3e-5)])
@pytest.mark.parametrize("offset", [0.0, 25.0])
def test_point_linear_fused_equals_batch_norm_and_leaky_relu(dtype, tol, offset):
    """The compiled training-mode batch norm + LeakyReLU of `PointLinear` (`bn_leaky`)
    against ``nn.BatchNorm1d`` + ``F.leaky_relu`` (``fused = False``): outputs, gradients of
    the input and every parameter, running statistics over two batches; eval mode is torch's
    in both (the same to the running statistics' rounding)."""
    from autosynth.nn.dgcnn import PointLinear

    fused = init_parameters(PointLinear(12, 20), torch.Generator().manual_seed(3)).to(dtype)
    with torch.no_grad():
        g = torch.Generator().manual_seed(4)
        fused.bn.weight.copy_(torch.randn(20, generator=g, dtype=torch.float64))
        fused.bn.bias.copy_(torch.randn(20, generator=g, dtype=torch.float64))
    ref = PointLinear(12, 20).to(dtype)
    ref.load_state_dict(fused.state_dict())
    ref.fused = False
    w = _x(3, 50, 20, seed=8, dtype=dtype)
    for step in range(2):
        x0 = _x(3, 50, 12, seed=10 + step, dtype=dtype) + offset
        x1, x2 = x0.clone().requires_grad_(), x0.clone().requires_grad_()
        y1, y2 = fused(x1), ref(x2)
        torch.testing.assert_close(y1, y2, rtol=0, atol=tol * float(y2.detach().abs().max()))
        g1 = torch.autograd.grad((y1 * w).sum(), [x1, fused.weight, fused.bn.weight, fused.bn.bias])
        g2 = torch.autograd.grad((y2 * w).sum(), [x2, ref.weight, ref.bn.weight, ref.bn.bias])
        for a, r in zip(g1, g2):
            torch.testing.assert_close(a, r, rtol=0, atol=10 * tol * max(1.0, float(r.abs().max())))
    torch.testing.assert_close(fused.bn.running_mean, ref.bn.running_mean, rtol=tol, atol=tol * (1 + offset))
    torch.testing.assert_close(fused.bn.running_var, ref.bn.running_var, rtol=tol, atol=tol)
    assert int(fused.bn.num_batches_tracked) == int(ref.bn.num_batches_tracked) == 2
    fused.eval()
    ref.eval()
    torch.testing.assert_close(fused(x0), ref(x0), rtol=tol, atol=tol * (1 + offset))
