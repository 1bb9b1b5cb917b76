"""Torch ops with a compiled CPU form: autograd functions over the Numba loops of
`autosynth.nn.compiled.layers`, each beside the plain-torch composition it must equal.

Every op takes ``impl``: ``auto`` (the compiled form for float32/float64 CPU tensors, else
torch), ``cpu`` or ``torch`` (the reference), decided by `autosynth.nn.compiled.check`.

* `neighbor_max_sum` (DGCNN's EdgeConv): max and sum of per-point features over each
  point's neighbours, without a (B, N, k, F) tensor;
* `edgeconv_bn`, `bn_leaky`, `max_mean_pool`: the surrogate's EdgeConv layer, per-point
  embedding and global pooling in training mode (references in `autosynth.nn.dgcnn`:
  ``EdgeConv.fused = False``, ``PointLinear.fused = False``; autograd through ``amax`` and
  ``mean``);
* `edge_moments`, `affine_relu_max` (BPNet's edge layers,
  `autosynth.registration.learned.matchnorm`): Match Normalization's statistics in one
  reading pass, and ``ReLU(a z + d)`` with its max over the neighbours in one pass.
"""

from __future__ import annotations

import numpy as np
import torch

from ...array_checks import check_shape
from ..knn import flat_neighbors, gather_neighbors
from .check import use_compiled


class _NeighborMaxSumTorch(torch.autograd.Function):
    """(max_j p[idx], sum_j p[idx]) over the k neighbours in PyTorch ops (any device)."""

    @staticmethod
    def forward(ctx, p, idx):
        g = gather_neighbors(p, idx)
        pmax = g.amax(dim=2)
        psum = g.sum(dim=2)
        if ctx.needs_input_grad[0]:
            # where the max is attained: 1 byte per edge instead of keeping g alive
            ctx.save_for_backward(idx, g == pmax.unsqueeze(2))
        ctx.shape = p.shape
        return pmax, psum

    @staticmethod
    def backward(ctx, g_max, g_sum):
        idx, hit = ctx.saved_tensors
        b, n, f = ctx.shape
        if g_max is None:  # only one of the two outputs was used
            g_max = torch.zeros_like(g_sum)
        if g_sum is None:
            g_sum = torch.zeros_like(g_max)
        grad_edge = torch.where(hit, (g_max + g_sum).unsqueeze(2), g_sum.unsqueeze(2))
        grad_p = torch.zeros(b * n, f, dtype=grad_edge.dtype, device=grad_edge.device)
        grad_p.index_add_(0, flat_neighbors(idx, n).reshape(-1), grad_edge.reshape(-1, f))
        return grad_p.view(b, n, f), None


class _NeighborMaxSumCPU(torch.autograd.Function):
    """The same on the CPU with the compiled loops of `autosynth.nn.compiled.layers`.

    The max's gradient goes to the first neighbour attaining it (as ``max(dim)`` in
    the public code); the torch form splits it over ties, which are measure-zero.
    """

    @staticmethod
    def forward(ctx, p, idx):
        from . import layers  # lazy: loads numba

        b, n, f = p.shape
        k = idx.shape[2]
        nbr = flat_neighbors(idx, n).reshape(b * n, k).numpy()
        pn = p.detach().reshape(b * n, f).numpy()
        pmax = np.empty((b * n, f), dtype=pn.dtype)
        psum = np.empty((b * n, f), dtype=pn.dtype)
        arg = np.empty((b * n, f), dtype=np.int32)
        layers.neighbor_max_sum_forward(pn, nbr, pmax, psum, arg)
        ctx.nbr, ctx.arg, ctx.shape, ctx.np_dtype = nbr, arg, (b, n, f), pn.dtype
        return torch.from_numpy(pmax).view(b, n, f), torch.from_numpy(psum).view(b, n, f)

    @staticmethod
    def backward(ctx, g_max, g_sum):
        from . import layers  # lazy: loads numba

        b, n, f = ctx.shape
        ref = g_max if g_max is not None else g_sum
        g_max = torch.zeros_like(ref) if g_max is None else g_max
        g_sum = torch.zeros_like(ref) if g_sum is None else g_sum
        grad_p = np.zeros((b * n, f), dtype=ctx.np_dtype)
        layers.neighbor_max_sum_backward(g_max.detach().reshape(b * n, f).contiguous().numpy(),
                                           g_sum.detach().reshape(b * n, f).contiguous().numpy(),
                                           ctx.nbr, ctx.arg, grad_p)
        return torch.from_numpy(grad_p).view(b, n, f), None


def neighbor_max_sum(p: torch.Tensor, idx: torch.Tensor, impl: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """Max and sum of p (B, N, F) over each point's neighbours idx (B, N, k): (B, N, F) each.

    ``impl``: ``auto`` (compiled CPU loops for float32/float64 CPU tensors, else torch),
    ``cpu`` or ``torch``. The backward sends the max's gradient to the neighbour
    attaining the max (ties are measure-zero for real data) and the sum's gradient to
    all neighbours.
    """
    if use_compiled("neighbor_max_sum", impl, p):
        return _NeighborMaxSumCPU.apply(p, idx)
    return _NeighborMaxSumTorch.apply(p, idx)


class _MaxMeanPoolCPU(torch.autograd.Function):
    """``cat([f.amax(1), f.mean(1)], 1)`` with torch's forward and a one-pass compiled
    backward (`autosynth.nn.compiled.layers.max_mean_pool_backward`) giving torch's gradient to
    the last bit, ties split as ``amax`` splits them; torch's own backward makes five
    (B, N, C) passes (mask, two products, a quotient, a sum)."""

    @staticmethod
    def forward(ctx, f):
        fmax = f.amax(dim=1)
        ctx.save_for_backward(f, fmax)
        return torch.cat([fmax, f.mean(dim=1)], dim=1)

    @staticmethod
    def backward(ctx, g):
        from . import layers  # lazy: loads numba

        f, fmax = ctx.saved_tensors
        c = f.shape[2]
        out = torch.empty_like(f, memory_format=torch.contiguous_format)
        layers.max_mean_pool_backward(f.detach().contiguous().numpy(), fmax.detach().contiguous().numpy(),
                                        np.array(g[:, :c].detach().numpy()), np.array(g[:, c:].detach().numpy()),
                                        out.numpy())
        return out


def max_mean_pool(f: torch.Tensor, impl: str = "auto") -> torch.Tensor:
    """Global max and mean pooling of per-point features f (B, N, C) -> (B, 2C):
    ``cat([f.amax(1), f.mean(1)], 1)``. ``impl``: ``auto`` (the compiled backward for
    float32/float64 CPU tensors, else torch), ``cpu`` or ``torch``; the same values and
    gradients either way (tests/nn/test_dgcnn.py compares them bitwise)."""
    if use_compiled("max_mean_pool", impl, f):
        return _MaxMeanPoolCPU.apply(f)
    return torch.cat([f.amax(dim=1), f.mean(dim=1)], dim=1)


class _EdgeConvBNCPU(torch.autograd.Function):
    """`edgeconv_bn` with the compiled loops of `autosynth.nn.compiled.layers`
    (`edgeconv_bn_forward` / `edgeconv_bn_backward`)."""

    @staticmethod
    def forward(ctx, p, q, idx, gamma, beta, eps: float, slope: float):
        from . import layers  # lazy: loads numba

        b, n, f = p.shape
        k = idx.shape[2]
        nbr = flat_neighbors(idx, n).reshape(b * n, k).numpy()
        pn = p.detach().reshape(b * n, f).contiguous().numpy()
        qn = q.detach().reshape(b * n, f).contiguous().numpy()
        gabs = gamma.detach().abs().double().numpy()
        bt = beta.detach().double().numpy()
        y = np.empty_like(pn)
        pmax = np.empty_like(pn)
        arg = np.empty((b * n, f), dtype=np.int32)
        psum = np.empty_like(pn)
        deg = np.empty(b * n)
        mean = np.empty(f)
        var = np.empty(f)
        layers.edgeconv_bn_forward(pn, qn, nbr, gabs, bt, float(eps), float(slope), y, pmax, arg, psum, deg,
                                     mean, var)
        ctx.saved = (pn, qn, nbr, pmax, arg, psum, deg, mean, var, gabs, bt)
        ctx.eps, ctx.slope, ctx.shape = float(eps), float(slope), (b, n, f)
        ctx.gamma_sign = torch.sign(gamma.detach()).double()
        mean_t = torch.from_numpy(mean).to(p.dtype)
        var_t = torch.from_numpy(var).to(p.dtype)
        ctx.mark_non_differentiable(mean_t, var_t)
        return torch.from_numpy(y).view(b, n, f), mean_t, var_t

    @staticmethod
    def backward(ctx, g_y, _g_mean, _g_var):
        from . import layers  # lazy: loads numba

        pn, qn, nbr, pmax, arg, psum, deg, mean, var, gabs, bt = ctx.saved
        b, n, f = ctx.shape
        if g_y is None:
            return None, None, None, None, None, None, None
        gy = g_y.detach().reshape(b * n, f).contiguous().numpy()
        grad_p = np.empty_like(pn)
        grad_q = np.empty_like(qn)
        g_scale = np.empty(f)
        g_beta = np.empty(f)
        layers.edgeconv_bn_backward(gy, pn, qn, nbr, pmax, arg, psum, deg, mean, var, gabs, bt, ctx.eps,
                                      ctx.slope, grad_p, grad_q, g_scale, g_beta)
        dtype = g_y.dtype
        grad_gamma = (torch.from_numpy(g_scale) * ctx.gamma_sign).to(dtype)
        return (torch.from_numpy(grad_p).view(b, n, f), torch.from_numpy(grad_q).view(b, n, f), None,
                grad_gamma, torch.from_numpy(g_beta).to(dtype), None, None)


def edgeconv_bn(p: torch.Tensor, q: torch.Tensor, idx: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor,
                eps: float, slope: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """An EdgeConv layer's training-mode output from its per-point maps p, q (B, N, F)
    (sign-folded, see `EdgeConv`): ``LeakyReLU((max_j e_ij - mean) |gamma| / sqrt(var +
    eps) + beta)`` over the edges e_ij = p_j + q_i of idx (B, N, k), with the batch's
    edge mean and biased variance (F,), which it also returns (no gradient), for the
    running statistics. CPU float32/float64 tensors, compiled loops; the reference is the
    torch composition of `neighbor_max_sum` and `_edge_stats` (``EdgeConv.fused =
    False``): the same function, its sums in float64 and in another order, so the values
    agree to rounding, not bitwise (tests/nn/test_dgcnn.py)."""
    return _EdgeConvBNCPU.apply(p, q, idx, gamma, beta, float(eps), float(slope))


class _BNLeakyCPU(torch.autograd.Function):
    """`bn_leaky` with the compiled loops `bn_leaky_forward` / `bn_leaky_backward`."""

    @staticmethod
    def forward(ctx, z, gamma, beta, eps: float, slope: float):
        from . import layers  # lazy: loads numba

        zn = z.detach().contiguous().numpy()
        g = gamma.detach().double().numpy()
        bt = beta.detach().double().numpy()
        f = zn.shape[1]
        y = np.empty_like(zn)
        mean = np.empty(f)
        var = np.empty(f)
        layers.bn_leaky_forward(zn, g, bt, float(eps), float(slope), y, mean, var)
        ctx.saved = (zn, g, bt, mean, var)
        ctx.eps, ctx.slope = float(eps), float(slope)
        mean_t = torch.from_numpy(mean).to(z.dtype)
        var_t = torch.from_numpy(var).to(z.dtype)
        ctx.mark_non_differentiable(mean_t, var_t)
        return torch.from_numpy(y), mean_t, var_t

    @staticmethod
    def backward(ctx, g_y, _g_mean, _g_var):
        from . import layers  # lazy: loads numba

        if g_y is None:
            return None, None, None, None, None
        zn, g, bt, mean, var = ctx.saved
        grad_z = np.empty_like(zn)
        g_gamma = np.empty(zn.shape[1])
        g_beta = np.empty(zn.shape[1])
        layers.bn_leaky_backward(g_y.detach().contiguous().numpy(), zn, g, bt, mean, var, ctx.eps, ctx.slope,
                                   grad_z, g_gamma, g_beta)
        dtype = g_y.dtype
        return torch.from_numpy(grad_z), torch.from_numpy(g_gamma).to(dtype), torch.from_numpy(g_beta).to(dtype), None, None


def bn_leaky(z: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor, eps: float,
             slope: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Training-mode batch norm of the rows of z (R, F) then LeakyReLU, and the batch's mean
    and biased variance (F,) (no gradient) for the running statistics; CPU float32/float64,
    two compiled passes forward and two backward instead of torch's batch norm and
    activation (their reference: ``PointLinear.fused = False``; the same function to
    rounding, tests/nn/test_dgcnn.py)."""
    return _BNLeakyCPU.apply(z, gamma, beta, float(eps), float(slope))


def _abs_max(z):
    """(B,) max |z| over each item's entries, differentiable like ``abs().amax()``
    (one-hot gradient at the arg-max) without ``amax``'s full-size tie mask."""
    flat = z.reshape(z.shape[0], -1)
    with torch.no_grad():
        idx = flat.abs().argmax(dim=1, keepdim=True)
    return flat.gather(1, idx).squeeze(1).abs()


class _EdgeMomentsCPU(torch.autograd.Function):
    """Per-item mean, biased variance and largest magnitude of z (B, L, C), forward in one
    compiled pass (`autosynth.nn.compiled.layers.moments_absmax`), backward one torch pass."""

    @staticmethod
    def forward(ctx, z, with_max: bool):
        from . import layers  # lazy: loads numba

        zn = z.detach().contiguous().numpy()
        B, L, C = zn.shape
        s1 = np.zeros((B, C))
        s2 = np.zeros((B, C))
        amax = np.zeros(B)
        aidx = np.zeros(B, dtype=np.int64)
        layers.moments_absmax(zn, s1, s2, amax, aidx, bool(with_max))
        mean = s1 / L
        var = np.maximum(s2 / L - mean * mean, 0.0)
        dt = z.dtype
        mean_t = torch.from_numpy(mean).to(dt)
        ctx.save_for_backward(z, mean_t)
        ctx.aidx = torch.from_numpy(aidx)
        return mean_t, torch.from_numpy(var).to(dt), torch.from_numpy(amax).to(dt)

    @staticmethod
    def backward(ctx, g_mean, g_var, g_s):
        z, mean = ctx.saved_tensors
        B, L, C = z.shape
        g_mean = torch.zeros_like(mean) if g_mean is None else g_mean
        g_var = torch.zeros_like(mean) if g_var is None else g_var
        beta = g_var * (2.0 / L)  # d var / dz = 2 (z - mean) / L
        alpha = g_mean / L - beta * mean
        g_z = torch.addcmul(alpha[:, None, :], z, beta[:, None, :])
        if g_s is not None:  # the magnitude's gradient: sign(z) at its first arg-max
            flat = g_z.view(B, L * C)
            zi = z.reshape(B, L * C).gather(1, ctx.aidx[:, None])
            flat.scatter_add_(1, ctx.aidx[:, None], g_s[:, None] * torch.sign(zi))
        return g_z, None


def edge_moments(z, with_max: bool = True, impl: str = "auto"):
    """(mean, var, amax) of z (B, ..., C): per item and channel mean and biased variance
    over all non-channel entries ((B, C) each) and each item's largest |z| ((B,)).

    ``impl``: ``auto`` (one compiled reading pass on float32/float64 CPU tensors, sums in
    float64), ``cpu`` or ``torch`` (``var_mean`` and `_abs_max`, the reference). Gradients
    as the reference's: the magnitude's goes to its first arg-max (``with_max=False``
    skips the magnitude: amax is then 0).
    """
    B, C = z.shape[0], z.shape[-1]
    if use_compiled("edge_moments", impl, z):
        return _EdgeMomentsCPU.apply(z.reshape(B, -1, C), bool(with_max))
    var, mean = torch.var_mean(z.reshape(B, -1, C), dim=1, unbiased=False)
    return mean, var, _abs_max(z) if with_max else z.new_zeros(B)


class _AffineReluMaxCPU(torch.autograd.Function):
    """``(ReLU(a z + d), its max over axis 2)`` through the compiled one-pass kernels of
    `autosynth.nn.compiled.layers` (forward and backward)."""

    @staticmethod
    def forward(ctx, z, a, d):
        from . import layers  # lazy: loads numba

        zn = z.detach().contiguous().numpy()
        an, dn = a.detach().contiguous().numpy(), d.detach().contiguous().numpy()
        B, L, k, C = zn.shape
        y = np.empty_like(zn)
        p = np.empty((B, L, C), dtype=zn.dtype)
        arg = np.empty((B, L, C), dtype=np.int32)
        layers.affine_relu_max_forward(zn, an, dn, y, p, arg)
        yt = torch.from_numpy(y)
        ctx.save_for_backward(yt)
        ctx.zn, ctx.an, ctx.arg = zn, an, arg
        return yt, torch.from_numpy(p)

    @staticmethod
    def backward(ctx, g_y, g_p):
        from . import layers  # lazy: loads numba

        (y,) = ctx.saved_tensors
        zn, an = ctx.zn, ctx.an
        dummy = np.zeros((1,) * 4, dtype=zn.dtype)
        gy = g_y.detach().contiguous().numpy() if g_y is not None else dummy
        gp = g_p.detach().contiguous().numpy() if g_p is not None else dummy[0]
        g_z = np.empty_like(zn)
        g_a = np.zeros(an.shape, dtype=np.float64)
        g_d = np.zeros(an.shape, dtype=np.float64)
        layers.affine_relu_max_backward(gy, g_y is not None, gp, g_p is not None, ctx.arg, y.numpy(), zn, an,
                                          g_z, g_a, g_d)
        dt = y.dtype
        return torch.from_numpy(g_z), torch.from_numpy(g_a).to(dt), torch.from_numpy(g_d).to(dt)


def affine_relu_max(z, a, d, impl: str = "auto"):
    """``y = ReLU(z * a[:, None, None] + d[:, None, None])`` and ``y.max(dim=2).values``.

    z (B, L, k, C), a and d (B, C) -> y (B, L, k, C), pooled (B, L, C). The fast form
    (``impl`` ``auto`` on float32/float64 CPU tensors, or ``cpu``) runs one compiled pass
    forward and one backward (`autosynth.nn.compiled.layers.affine_relu_max_forward`), instead
    of addcmul, ReLU and max forward and about seven full passes backward; ``torch`` is
    the composition, the reference. The max's gradient goes to the first neighbour
    attaining it, as ``max(dim)``'s; the gradients of a and d are summed in float64.
    """
    check_shape(a, "B C", "a", check_shape(z, "B L k C", "z"))
    check_shape(d, "B C", "d", check_shape(a, "B C", "a"))
    if use_compiled("affine_relu_max", impl, z, a, d):
        return _AffineReluMaxCPU.apply(z, a, d)
    B, C = a.shape
    y = torch.relu(torch.addcmul(d.view(B, 1, 1, C), z, a.view(B, 1, 1, C)))
    return y, y.max(dim=2).values
