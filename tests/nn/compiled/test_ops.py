"""BPNet's compiled CPU kernels against their torch compositions, forward and backward,
over a grid of sizes, in float64 and float32: `affine_relu_max` (edge-layer output and its
max over the neighbours), `edge_moments` (statistics and Match Normalization's divisor)
and the Sinkhorn's product-and-sum mat-vecs."""

from __future__ import annotations

import pytest
import torch

from autosynth.nn import assignment
from autosynth.nn.compiled import ops

TOL = {torch.float64: dict(rtol=1e-10, atol=1e-12), torch.float32: dict(rtol=2e-5, atol=2e-5)}
EDGE_SHAPES = [(1, 1, 1, 1), (2, 5, 3, 4), (3, 40, 20, 17), (8, 64, 10, 32), (2, 33, 7, 128)]


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("shape", EDGE_SHAPES)
def test_affine_relu_max_matches_torch(shape, dtype):
    B, L, k, C = shape
    g = _gen(sum(shape))
    z = torch.randn(*shape, generator=g, dtype=torch.float64).to(dtype).requires_grad_()
    a = torch.randn(B, C, generator=g, dtype=torch.float64).to(dtype).requires_grad_()
    d = torch.randn(B, C, generator=g, dtype=torch.float64).to(dtype).requires_grad_()
    wy = torch.randn(*shape, generator=g, dtype=torch.float64).to(dtype)
    wp = torch.randn(B, L, C, generator=g, dtype=torch.float64).to(dtype)
    res = []
    for impl in ("cpu", "torch"):
        y, p = ops.affine_relu_max(z, a, d, impl)
        grads = torch.autograd.grad((y * wy).sum() + (p * wp).sum(), (z, a, d))
        res.append((y, p, *grads))
    for fast, ref in zip(*res):
        torch.testing.assert_close(fast, ref, **TOL[dtype])


@pytest.mark.parametrize("used", ["y", "pooled"])
def test_affine_relu_max_one_output_used(used):
    g = _gen(1)
    z = torch.randn(2, 9, 5, 6, generator=g, dtype=torch.float64, requires_grad=True)
    a = torch.randn(2, 6, generator=g, dtype=torch.float64, requires_grad=True)
    d = torch.randn(2, 6, generator=g, dtype=torch.float64, requires_grad=True)
    res = []
    for impl in ("cpu", "torch"):
        y, p = ops.affine_relu_max(z, a, d, impl)
        res.append(torch.autograd.grad((y if used == "y" else p).sum(), (z, a, d)))
    for fast, ref in zip(*res):
        torch.testing.assert_close(fast, ref, **TOL[torch.float64])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("shape", EDGE_SHAPES + [(4, 50, 7), (1, 3, 1)])
@pytest.mark.parametrize("with_max", [True, False])
def test_edge_moments_match_torch(shape, dtype, with_max):
    g = _gen(7 + sum(shape))
    z = (torch.randn(*shape, generator=g, dtype=torch.float64) + 0.3).to(dtype).requires_grad_()
    B, C = shape[0], shape[-1]
    w = [torch.randn(B, C, generator=g, dtype=torch.float64).to(dtype),
         torch.randn(B, C, generator=g, dtype=torch.float64).to(dtype),
         torch.randn(B, generator=g, dtype=torch.float64).to(dtype)]
    res = []
    for impl in ("cpu", "torch"):
        out = ops.edge_moments(z, with_max, impl)
        terms = [(o * x).sum() for o, x in zip(out, w)][: 3 if with_max else 2]
        res.append((*out[: 3 if with_max else 2], torch.autograd.grad(sum(terms), z)[0]))
    for fast, ref in zip(*res):
        torch.testing.assert_close(fast, ref, **TOL[dtype])


def test_edge_moments_magnitude_tie_goes_to_the_first_index():
    z = torch.tensor([[[1.0, -3.0], [3.0, 0.5]]], dtype=torch.float64, requires_grad=True)  # |-3| first
    fast = torch.autograd.grad(ops.edge_moments(z, True, "cpu")[2].sum(), z)[0]
    ref = torch.autograd.grad(ops.edge_moments(z, True, "torch")[2].sum(), z)[0]
    assert torch.equal(fast, ref) and fast[0, 0, 1] == -1.0


@pytest.mark.parametrize("shape", [(1, 2, 2), (3, 17, 9), (8, 257, 193)])
def test_sinkhorn_matvecs_equal_bmm(shape):
    g = _gen(sum(shape))
    K = torch.rand(*shape, generator=g, dtype=torch.float64)
    v = torch.rand(shape[0], shape[2], 1, generator=g, dtype=torch.float64)
    u = torch.rand(shape[0], shape[1], 1, generator=g, dtype=torch.float64)
    torch.testing.assert_close(assignment._mv(K, v), torch.bmm(K, v), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(assignment._mtv(K, u), torch.bmm(K.transpose(1, 2), u), rtol=1e-12, atol=1e-12)


def test_bad_impl_raises():
    z = torch.zeros(1, 2, 3, 4)
    with pytest.raises(ValueError):
        ops.affine_relu_max(z, torch.zeros(1, 4), torch.zeros(1, 4), "gpu")
    with pytest.raises(ValueError):
        ops.edge_moments(z, True, "gpu")
    with pytest.raises(ValueError):
        ops.affine_relu_max(z.half(), torch.zeros(1, 4).half(), torch.zeros(1, 4).half(), "cpu")


def test_one_compiled_check():
    """`nn.compiled.check`: CPU float32/float64 tensors of one dtype take the compiled loops."""
    from autosynth.nn.compiled.check import compiled_ok, use_compiled

    f32, f64 = torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.float64)
    assert compiled_ok(f32) and compiled_ok(f64) and compiled_ok(f32, f32)
    assert not compiled_ok(f32, f64) and not compiled_ok(f32.half()) and not compiled_ok(torch.zeros(2, dtype=torch.long))
    assert use_compiled("op", "auto", f32) and use_compiled("op", "cpu", f64)
    assert not use_compiled("op", "torch", f32) and not use_compiled("op", "auto", f32.half())
    with pytest.raises(ValueError, match="op impl"):
        use_compiled("op", "gpu", f32)
    with pytest.raises(ValueError, match="impl='cpu'"):
        use_compiled("op", "cpu", f32.half())
