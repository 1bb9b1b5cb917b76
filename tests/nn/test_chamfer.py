"""Chamfer distance: the fast form against the naive broadcast reference."""

from __future__ import annotations

import pytest
import torch

from autosynth.nn.chamfer import chamfer, chamfer_cdist, chamfer_naive, nearest

SIZES = [(1, 1, 1), (2, 5, 17), (3, 64, 33), (2, 200, 257), (1, 513, 128)]
TOL = {torch.float64: dict(rtol=1e-10, atol=1e-12), torch.float32: dict(rtol=1e-4, atol=1e-6)}


def _clouds(b, n, m, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, n, 3, generator=g, dtype=torch.float64) * 2 - 1
    y = torch.rand(b, m, 3, generator=g, dtype=torch.float64) * 2 - 1
    return x.to(dtype).requires_grad_(), y.to(dtype).requires_grad_()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("method", ["kdtree", "matmul", "brute", "auto"])
@pytest.mark.parametrize("b,n,m", SIZES)
def test_value_and_gradient_match_naive(b, n, m, method, dtype):
    x, y = _clouds(b, n, m, dtype, seed=b * 1000 + n + m)
    w = torch.linspace(0.5, 1.5, b, dtype=dtype)  # different weight per item
    fast = chamfer(x, y, method=method)
    assert fast.shape == (b,)
    gx, gy = torch.autograd.grad((fast * w).sum(), (x, y))
    ref = chamfer_naive(x, y)
    rx, ry = torch.autograd.grad((ref * w).sum(), (x, y))
    torch.testing.assert_close(fast, ref, **TOL[dtype])
    torch.testing.assert_close(gx, rx, **TOL[dtype])
    torch.testing.assert_close(gy, ry, **TOL[dtype])


def test_chunked_search_equals_one_block():
    x, y = _clouds(2, 300, 211, torch.float64, seed=3)
    whole = nearest(x, y, method="matmul")
    tiny = nearest(x, y, method="matmul", chunk_elems=2 * 211 * 7)  # 7 rows per block
    assert torch.equal(whole.x_to_y, tiny.x_to_y)
    assert torch.equal(whole.y_to_x, tiny.y_to_x)
    kd = nearest(x, y, method="kdtree")
    assert torch.equal(whole.x_to_y, kd.x_to_y) and torch.equal(whole.y_to_x, kd.y_to_x)


def test_paper_normalisation_by_hand():
    x = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]], dtype=torch.float64)
    y = torch.tensor([[[0.0, 0, 0], [3.0, 0, 0]]], dtype=torch.float64)
    # x->y: 0, 1 ; y->x: 0, 4 ; 1/(2m) * (1 + 4) with m = 2
    assert chamfer(x, y).item() == pytest.approx(5 / 4)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("b,n,m", SIZES + [(8, 256, 256), (2, 362, 362)])
def test_brute_search_equals_kdtree(b, n, m, dtype):
    """The exhaustive search (auto's choice for small CPU clouds) picks the kd-tree's
    neighbours, so the Chamfer value and gradient are the same to the last bit."""
    x, y = _clouds(b, n, m, dtype, seed=7 * n + m)
    kd, br = nearest(x, y, method="kdtree"), nearest(x, y, method="brute")
    assert torch.equal(kd.x_to_y, br.x_to_y) and torch.equal(kd.y_to_x, br.y_to_x)
    a, c = chamfer(x, y, method="kdtree"), chamfer(x, y, method="brute")
    assert torch.equal(a, c)
    assert torch.equal(torch.autograd.grad(a.sum(), x)[0], torch.autograd.grad(c.sum(), x)[0])


@pytest.mark.parametrize("method", ["kdtree", "matmul", "brute"])
def test_identity_symmetry_and_order_invariance(method):
    x, y = _clouds(3, 128, 96, torch.float32, seed=7)
    x, y = x.detach(), y.detach()
    assert torch.all(chamfer(x, x, method=method) == 0)
    torch.testing.assert_close(chamfer(x, y, method=method), chamfer(y, x, method=method), rtol=1e-6, atol=0)
    g = torch.Generator().manual_seed(1)
    px = x[:, torch.randperm(128, generator=g)]
    py = y[:, torch.randperm(96, generator=g)]
    torch.testing.assert_close(chamfer(px, py, method=method), chamfer(x, y, method=method), rtol=1e-6, atol=0)
    assert torch.all(chamfer(x, y, method=method) > 0)


def test_cdist_baseline_agrees():
    x, y = _clouds(2, 100, 80, torch.float64, seed=11)
    torch.testing.assert_close(chamfer_cdist(x, y), chamfer_naive(x, y), rtol=1e-9, atol=1e-12)


def test_non_finite_falls_back_and_propagates():
    x, y = _clouds(1, 10, 10, torch.float32)
    x = x.detach().clone()
    x[0, 3, 1] = float("nan")
    assert torch.isnan(chamfer(x, y.detach())).all()


@pytest.mark.parametrize(
    "shape_x,shape_y",
    [((2, 5, 3), (3, 5, 3)), ((2, 5, 3), (2, 5, 2)), ((5, 3), (5, 3)), ((2, 0, 3), (2, 4, 3))],
)
def test_bad_shapes_raise(shape_x, shape_y):
    with pytest.raises(ValueError):
        chamfer(torch.zeros(shape_x), torch.zeros(shape_y))


def test_unknown_method_raises():
    x, y = _clouds(1, 4, 4, torch.float32)
    with pytest.raises(ValueError, match="valid"):
        chamfer(x, y, method="octree")
