"""DGCNN building blocks: kNN graphs and EdgeConv layers (Wang et al., 2019).

Layout convention: every function here takes point features **channels-last**,
``x: (B, N, C)`` (batch, points, channels). Code written for the public DGCNN/DCP layout
``(B, C, N)`` passes ``channels_first=True`` to `knn` or transposes once.

EdgeConv computes, for each point i and its k neighbours j (the point itself included,
as in DGCNN),

    out_i = max_j LeakyReLU( BN( W [x_j - x_i ; x_i] ) )

with ``W`` of shape (F, 2C) and batch norm over all (B, N, k) edges. The fast form uses
two facts: the linear map distributes over the gather (``W [x_j - x_i; x_i] =
Wa x_j + (Wb - Wa) x_i``, so one per-point matmul replaces a matmul per edge), and
batch norm is a per-channel affine map whose sign is the sign of its scale, so
``max_j LeakyReLU(BN(e_j)) = LeakyReLU(BN'(max_j s e_j))`` with ``s = sign(gamma)``: the
normalised, activated (B, N, k, F) tensor is never formed. On the CPU the neighbour
max/sum and the kNN selection run as compiled loops (`autosynth.nn._kernels`, Numba), so
no (B, N, k, F) tensor is formed at all, and in training mode the max, the batch
statistics and the output of a layer are one compiled function with its own backward
(`edgeconv_bn`; ``EdgeConv.fused = False`` gives the torch composition it replaces, the
same function to rounding); elsewhere they are torch ops. ``naive=True`` runs the public
code's form (concatenated edge features through a 1x1 Conv2d, BatchNorm2d, LeakyReLU, max)
on the same parameters; the tests check both forms agree.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..array_checks import check_shape

#: bound on the elements of one (B, rows, N) distance block in `knn`
CHUNK_ELEMS = 1 << 24
#: ``auto`` searches 3-D CPU clouds of at most this many points squared exhaustively
#: (`autosynth.nn._kernels.knn_brute`, the kd-tree's float64 distances): faster than a
#: kd-tree per item at a few hundred points
BRUTE_PAIRS = 1 << 17


def knn(
    x: torch.Tensor,
    k: int,
    *,
    channels_first: bool = False,
    method: str = "auto",
    chunk_elems: int = CHUNK_ELEMS,
) -> torch.Tensor:
    """Indices of the k nearest neighbours of every point, in feature space.

    Args:
        x: (B, N, C) features (or (B, C, N) with ``channels_first=True``); any C.
        k: neighbours per point, 1 <= k <= N. The point itself is included (distance 0).
        method: ``auto`` (3-D CPU inputs: ``brute`` up to ``BRUTE_PAIRS`` = N^2, else
            kd-tree; otherwise matmul + top-k), ``kdtree`` (CPU, float64, exact),
            ``brute`` (CPU, compiled exhaustive search, the kd-tree's float64 distances,
            ascending, ties to the lower index) or ``matmul`` (|x_i|^2 - 2 x_i.x_j +
            |x_j|^2, top-k).
        chunk_elems: memory bound for one block of the distance matrix (matmul).

    Returns:
        (B, N, k) int64 indices into the N points, in no particular order; no gradient.
    """
    check_shape(x, "B C N" if channels_first else "B N C", "x")
    if channels_first:
        x = x.transpose(1, 2)
    b, n, c = x.shape
    if not 1 <= int(k) <= n:
        raise ValueError(f"knn needs 1 <= k <= N, got k={k} for N={n}")
    k = int(k)
    if method not in ("auto", "kdtree", "matmul", "brute"):
        raise ValueError(f"unknown knn method {method!r}; valid: auto, kdtree, matmul, brute")
    with torch.no_grad():
        if method == "auto":
            method = ("brute" if n * n <= BRUTE_PAIRS else "kdtree") if (x.device.type == "cpu" and c <= 3) else "matmul"
        if method in ("kdtree", "brute") and x.device.type == "cpu":
            xn = x.detach().numpy()
            if np.isfinite(xn).all():
                return _knn_brute(xn, k) if method == "brute" else _knn_kdtree(xn, k)
        return _knn_matmul(x.detach(), k, chunk_elems)


def _knn_kdtree(xn: np.ndarray, k: int) -> torch.Tensor:
    from scipy.spatial import cKDTree

    b, n, _ = xn.shape
    out = np.empty((b, n, k), dtype=np.int64)
    for i in range(b):
        pts = xn[i].astype(np.float64)
        _, idx = cKDTree(pts).query(pts, k=k)
        out[i] = idx.reshape(n, k)
    return torch.from_numpy(out)


def _knn_brute(xn: np.ndarray, k: int) -> torch.Tensor:
    from ._kernels import knn_brute  # numba: imported on first use

    out = np.empty(xn.shape[:2] + (k,), dtype=np.int64)
    knn_brute(np.ascontiguousarray(xn, dtype=np.float64), k, out)
    return torch.from_numpy(out)


def _knn_matmul(x: torch.Tensor, k: int, chunk_elems: int) -> torch.Tensor:
    b, n, _ = x.shape
    xx = (x * x).sum(-1)  # (B, N)
    xt = x.transpose(1, 2)
    if _compiled_ok(x):
        return _knn_matmul_cpu(x, xx, xt, k, chunk_elems)
    rows = max(1, min(n, int(chunk_elems) // max(1, b * n)))
    out = torch.empty(b, n, k, dtype=torch.long, device=x.device)
    for s in range(0, n, rows):
        e = min(n, s + rows)
        # |x_j|^2 - 2 x_i . x_j  (|x_i|^2 is constant along the row)
        d = torch.baddbmm(xx[:, None, :], x[:, s:e], xt, alpha=-2.0)
        out[:, s:e] = d.topk(k, dim=2, largest=False, sorted=False).indices
    return out


#: bound on one (rows, N) distance block on the CPU: small enough to stay in cache
CPU_BLOCK_ELEMS = 1 << 18
#: batches whose whole (B, N, N) distance tensor has at most this many entries get it from
#: one ``baddbmm`` and one selection call (the quick surrogate's 8 x 256 x 256): the same
#: work as item by item, without 2 B calls' overhead (-0.3 ms of a 2.5 ms graph)
CPU_BATCH_ELEMS = 1 << 21


def _knn_matmul_cpu(x, xx, xt, k: int, chunk_elems: int) -> torch.Tensor:
    """CPU kNN: per-item row blocks of the distance matrix (BLAS), then the compiled
    k-smallest selection of `autosynth.nn._kernels` (two compare-only passes per row;
    see the kNN rows of benchmarks/bench_surrogate.py for ``torch.topk`` next to it).
    Blocks of at most ``CPU_BLOCK_ELEMS`` keep each distance block in cache; a batch of
    at most ``CPU_BATCH_ELEMS`` distances is one block (one ``baddbmm``, one selection).
    """
    from ._kernels import select_k_smallest  # numba: imported on first use

    b, n, _ = x.shape
    out = np.empty((b, n, k), dtype=np.int64)
    if b * n * n <= min(int(chunk_elems), CPU_BATCH_ELEMS):
        d = torch.baddbmm(xx[:, None, :], x, xt, alpha=-2.0).numpy()
        select_k_smallest(d.reshape(b * n, n), k, out.reshape(b * n, k))
        return torch.from_numpy(out)
    rows = max(1, min(n, min(int(chunk_elems), CPU_BLOCK_ELEMS) // max(1, n)))
    for i in range(b):
        for s in range(0, n, rows):
            e = min(n, s + rows)
            d = torch.addmm(xx[i][None, :], x[i, s:e], xt[i], alpha=-2.0).numpy()
            select_k_smallest(d, k, out[i, s:e])
    return torch.from_numpy(out)


def knn_public(x: torch.Tensor, k: int) -> torch.Tensor:
    """kNN as the public DGCNN/DCP code computes it: the full (B, N, N) matrix of
    -|x_i - x_j|^2 from one matmul, then a sorted ``topk`` of every row. x (B, N, C).

    The baseline of benchmarks/bench_surrogate.py's "public code" step; `knn` is the
    fast form (same neighbour sets, see the tests).
    """
    with torch.no_grad():
        xt = x.transpose(1, 2)
        inner = -2 * torch.matmul(x, xt)
        xx = (xt ** 2).sum(dim=1, keepdim=True)
        return (-xx - inner - xx.transpose(2, 1)).topk(k=k, dim=-1)[1]


def knn_naive(x: torch.Tensor, k: int) -> torch.Tensor:
    """Reference kNN: explicit pairwise squared differences, stable argsort. x (B, N, C)."""
    d = (x[:, :, None, :] - x[:, None, :, :]).pow(2).sum(-1)
    return torch.argsort(d, dim=2, stable=True)[:, :, :k]


def flat_neighbors(idx: torch.Tensor, n: int) -> torch.Tensor:
    """idx (B, N', k) indices into each item's n points -> (B, N', k) rows of the
    flattened (B * n, ...) tensor."""
    return idx + (torch.arange(idx.shape[0], device=idx.device) * n).view(-1, 1, 1)


def _compiled_ok(t: torch.Tensor) -> bool:
    """Whether the compiled CPU loops of `autosynth.nn._kernels` take this tensor."""
    return t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)


def _use_compiled(t: torch.Tensor, impl: str, what: str) -> bool:
    """Whether ``what`` (an op with ``impl`` auto / cpu / torch) runs its compiled CPU form
    on ``t``: ``cpu`` always (refused for a tensor the loops do not take), ``auto`` when they
    take it, ``torch`` never."""
    if impl not in ("auto", "cpu", "torch"):
        raise ValueError(f"unknown {what} impl {impl!r}; valid: auto, cpu, torch")
    ok = _compiled_ok(t)
    if impl == "cpu" and not ok:
        raise ValueError(f"impl='cpu' needs a float32/float64 CPU tensor, got {t.dtype} on {t.device}")
    return impl == "cpu" or (impl == "auto" and ok)


def gather_neighbors(p: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """p (B, N, F), idx (B, N, k) -> (B, N, k, F) with out[b, i, j] = p[b, idx[b, i, j]]."""
    b, n, f = p.shape
    k = idx.shape[2]
    return p.reshape(b * n, f).index_select(0, flat_neighbors(idx, n).reshape(-1)).view(b, idx.shape[1], k, f)


class EdgeConv(nn.Module):
    """One EdgeConv layer: (B, N, C) -> (B, N, F), see the module docstring.

    Parameters: ``weight`` (F, 2C) acting on ``[x_j - x_i ; x_i]`` and a batch norm over
    F channels (``bn``). No bias (batch norm follows), LeakyReLU slope 0.2 as in DGCNN.
    """

    def __init__(self, in_channels: int, out_channels: int, k: int, negative_slope: float = 0.2,
                 naive: bool = False):
        super().__init__()
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.k = int(k)
        self.negative_slope = float(negative_slope)
        self.naive = bool(naive)
        #: training-mode output by the compiled `edgeconv_bn` on CPU float tensors (False:
        #: the torch composition of `neighbor_max_sum` and `_edge_stats`, its reference)
        self.fused = True
        self.weight = nn.Parameter(torch.empty(self.out_channels, 2 * self.in_channels))
        self.bn = nn.BatchNorm1d(self.out_channels)
        # same initialisation as a 1x1 Conv2d / Linear layer
        nn.init.kaiming_uniform_(self.weight, a=5 ** 0.5)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, k={self.k}, naive={self.naive}"

    def forward(self, x: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, N, C); idx: (B, N, k) neighbour indices (computed by `knn` when None)."""
        check_shape(x, f"B N {self.in_channels}", "EdgeConv input x")
        if idx is None:
            idx = knn(x, self.k)
        if self.naive:
            return self._forward_naive(x, idx)
        return self._forward_fast(x, idx)

    def _forward_fast(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        c, k = self.in_channels, idx.shape[2]
        bn = self.bn
        gamma, beta = bn.weight, bn.bias
        sgn = torch.where(gamma.detach() >= 0, 1.0, -1.0).to(x.dtype)
        w_a = self.weight[:, :c]
        w_b = self.weight[:, c:]
        # per-point maps with the sign of the BN scale folded in; the edge feature
        # (times sgn) is e_ij = p_j + q_i, and max_j e_ij = max_j p_j + q_i
        p = F.linear(x, w_a * sgn[:, None])  # (B, N, F)
        q = F.linear(x, (w_b - w_a) * sgn[:, None])  # (B, N, F)
        use_batch = self.training or bn.running_mean is None
        if use_batch and self.fused and _compiled_ok(p):
            # the compiled form of everything below (`edgeconv_bn`): four passes over the
            # per-point maps forward (the neighbour max and sums among them), three backward
            y, mean, var = edgeconv_bn(p, q, idx, gamma, beta, bn.eps, self.negative_slope)
            self._track(mean, var, sgn, b * n * k)
            return y
        pmax, psum = neighbor_max_sum(p, idx)  # (B, N, F) each, one (B, N, k, F) gather
        ext = pmax + q
        if use_batch:
            mean, var = _edge_stats(p, q, psum, idx)
            self._track(mean, var, sgn, b * n * k)
        else:
            mean = sgn * bn.running_mean
            var = bn.running_var
        scale = gamma.abs() * torch.rsqrt(var + bn.eps)
        return F.leaky_relu((ext - mean) * scale + beta, self.negative_slope)

    def _track(self, mean: torch.Tensor, var: torch.Tensor, sgn: torch.Tensor, count: int) -> None:
        """Update the running statistics from the batch's mean and biased variance of the
        sign-folded edges (the mean of the unfolded ones is ``sgn * mean``)."""
        if self.training:
            _update_running(self.bn, sgn * mean, var, count)

    def _forward_naive(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        # public DGCNN/DCP form: edge features (B, 2C, N, k) -> Conv2d 1x1 -> BN2d -> act -> max
        xj = gather_neighbors(x, idx)  # (B, N, k, C)
        xi = x.unsqueeze(2).expand_as(xj)
        feat = torch.cat([xj - xi, xi], dim=3).permute(0, 3, 1, 2).contiguous()
        y = F.conv2d(feat, self.weight[:, :, None, None])
        bn = self.bn
        y = F.batch_norm(y, bn.running_mean, bn.running_var, bn.weight, bn.bias,
                         self.training or bn.running_mean is None,
                         bn.momentum if bn.momentum is not None else 0.0, bn.eps)
        if self.training and bn.running_mean is not None:
            bn.num_batches_tracked.add_(1)
        y = F.leaky_relu(y, self.negative_slope)
        return y.max(dim=-1)[0].permute(0, 2, 1)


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
    """The same on the CPU with the compiled loops of `autosynth.nn._kernels`.

    The max's gradient goes to the first neighbour attaining it (as ``max(dim)`` in
    the public code); the torch form splits it over ties, which are measure-zero.
    """

    @staticmethod
    def forward(ctx, p, idx):
        from . import _kernels  # lazy: loads numba

        b, n, f = p.shape
        k = idx.shape[2]
        nbr = flat_neighbors(idx, n).reshape(b * n, k).numpy()
        pn = p.detach().reshape(b * n, f).numpy()
        pmax = np.empty((b * n, f), dtype=pn.dtype)
        psum = np.empty((b * n, f), dtype=pn.dtype)
        arg = np.empty((b * n, f), dtype=np.int32)
        _kernels.neighbor_max_sum_forward(pn, nbr, pmax, psum, arg)
        ctx.nbr, ctx.arg, ctx.shape, ctx.np_dtype = nbr, arg, (b, n, f), pn.dtype
        return torch.from_numpy(pmax).view(b, n, f), torch.from_numpy(psum).view(b, n, f)

    @staticmethod
    def backward(ctx, g_max, g_sum):
        from . import _kernels  # lazy: loads numba

        b, n, f = ctx.shape
        ref = g_max if g_max is not None else g_sum
        g_max = torch.zeros_like(ref) if g_max is None else g_max
        g_sum = torch.zeros_like(ref) if g_sum is None else g_sum
        grad_p = np.zeros((b * n, f), dtype=ctx.np_dtype)
        _kernels.neighbor_max_sum_backward(g_max.detach().reshape(b * n, f).contiguous().numpy(),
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
    if _use_compiled(p, impl, "neighbor_max_sum"):
        return _NeighborMaxSumCPU.apply(p, idx)
    return _NeighborMaxSumTorch.apply(p, idx)


class _MaxMeanPoolCPU(torch.autograd.Function):
    """``cat([f.amax(1), f.mean(1)], 1)`` with torch's forward and a one-pass compiled
    backward (`autosynth.nn._kernels.max_mean_pool_backward`) giving torch's gradient to
    the last bit, ties split as ``amax`` splits them; torch's own backward makes five
    (B, N, C) passes (mask, two products, a quotient, a sum)."""

    @staticmethod
    def forward(ctx, f):
        fmax = f.amax(dim=1)
        ctx.save_for_backward(f, fmax)
        return torch.cat([fmax, f.mean(dim=1)], dim=1)

    @staticmethod
    def backward(ctx, g):
        from . import _kernels  # lazy: loads numba

        f, fmax = ctx.saved_tensors
        c = f.shape[2]
        out = torch.empty_like(f, memory_format=torch.contiguous_format)
        _kernels.max_mean_pool_backward(f.detach().contiguous().numpy(), fmax.detach().contiguous().numpy(),
                                        np.array(g[:, :c].detach().numpy()), np.array(g[:, c:].detach().numpy()),
                                        out.numpy())
        return out


def max_mean_pool(f: torch.Tensor, impl: str = "auto") -> torch.Tensor:
    """Global max and mean pooling of per-point features f (B, N, C) -> (B, 2C):
    ``cat([f.amax(1), f.mean(1)], 1)``. ``impl``: ``auto`` (the compiled backward for
    float32/float64 CPU tensors, else torch), ``cpu`` or ``torch``; the same values and
    gradients either way (tests/test_dgcnn.py compares them bitwise)."""
    if _use_compiled(f, impl, "max_mean_pool"):
        return _MaxMeanPoolCPU.apply(f)
    return torch.cat([f.amax(dim=1), f.mean(dim=1)], dim=1)


def _update_running(bn: nn.modules.batchnorm._BatchNorm, mean: torch.Tensor, var: torch.Tensor,
                    count: int) -> None:
    """``BatchNorm``'s running-statistics update from a batch's mean and biased variance
    over ``count`` values (the variance made unbiased), when ``bn`` tracks them."""
    if bn.running_mean is None or not bn.track_running_stats:
        return
    with torch.no_grad():
        bn.num_batches_tracked.add_(1)
        mom = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked)
        bn.running_mean.mul_(1 - mom).add_(mom * mean.detach())
        bn.running_var.mul_(1 - mom).add_(mom * var.detach() * (count / max(1, count - 1)))


class _EdgeConvBNCPU(torch.autograd.Function):
    """`edgeconv_bn` with the compiled loops of `autosynth.nn._kernels`
    (`edgeconv_bn_forward` / `edgeconv_bn_backward`)."""

    @staticmethod
    def forward(ctx, p, q, idx, gamma, beta, eps: float, slope: float):
        from . import _kernels  # lazy: loads numba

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
        _kernels.edgeconv_bn_forward(pn, qn, nbr, gabs, bt, float(eps), float(slope), y, pmax, arg, psum, deg,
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
        from . import _kernels  # lazy: loads numba

        pn, qn, nbr, pmax, arg, psum, deg, mean, var, gabs, bt = ctx.saved
        b, n, f = ctx.shape
        if g_y is None:
            return None, None, None, None, None, None, None
        gy = g_y.detach().reshape(b * n, f).contiguous().numpy()
        grad_p = np.empty_like(pn)
        grad_q = np.empty_like(qn)
        g_scale = np.empty(f)
        g_beta = np.empty(f)
        _kernels.edgeconv_bn_backward(gy, pn, qn, nbr, pmax, arg, psum, deg, mean, var, gabs, bt, ctx.eps,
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
    agree to rounding, not bitwise (tests/test_dgcnn.py)."""
    return _EdgeConvBNCPU.apply(p, q, idx, gamma, beta, float(eps), float(slope))


class _BNLeakyCPU(torch.autograd.Function):
    """`bn_leaky` with the compiled loops `bn_leaky_forward` / `bn_leaky_backward`."""

    @staticmethod
    def forward(ctx, z, gamma, beta, eps: float, slope: float):
        from . import _kernels  # lazy: loads numba

        zn = z.detach().contiguous().numpy()
        g = gamma.detach().double().numpy()
        bt = beta.detach().double().numpy()
        f = zn.shape[1]
        y = np.empty_like(zn)
        mean = np.empty(f)
        var = np.empty(f)
        _kernels.bn_leaky_forward(zn, g, bt, float(eps), float(slope), y, mean, var)
        ctx.saved = (zn, g, bt, mean, var)
        ctx.eps, ctx.slope = float(eps), float(slope)
        mean_t = torch.from_numpy(mean).to(z.dtype)
        var_t = torch.from_numpy(var).to(z.dtype)
        ctx.mark_non_differentiable(mean_t, var_t)
        return torch.from_numpy(y), mean_t, var_t

    @staticmethod
    def backward(ctx, g_y, _g_mean, _g_var):
        from . import _kernels  # lazy: loads numba

        if g_y is None:
            return None, None, None, None, None
        zn, g, bt, mean, var = ctx.saved
        grad_z = np.empty_like(zn)
        g_gamma = np.empty(zn.shape[1])
        g_beta = np.empty(zn.shape[1])
        _kernels.bn_leaky_backward(g_y.detach().contiguous().numpy(), zn, g, bt, mean, var, ctx.eps, ctx.slope,
                                   grad_z, g_gamma, g_beta)
        dtype = g_y.dtype
        return torch.from_numpy(grad_z), torch.from_numpy(g_gamma).to(dtype), torch.from_numpy(g_beta).to(dtype), None, None


def bn_leaky(z: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor, eps: float,
             slope: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Training-mode batch norm of the rows of z (R, F) then LeakyReLU, and the batch's mean
    and biased variance (F,) (no gradient) for the running statistics; CPU float32/float64,
    two compiled passes forward and two backward instead of torch's batch norm and
    activation (their reference: ``PointLinear.fused = False``; the same function to
    rounding, tests/test_dgcnn.py)."""
    return _BNLeakyCPU.apply(z, gamma, beta, float(eps), float(slope))


def _edge_stats(p: torch.Tensor, q: torch.Tensor, psum: torch.Tensor, idx: torch.Tensor):
    """Per-channel mean and (biased) variance over all edges of e_ij = p_j + q_i.

    Closed form from per-point tensors: with deg_j the in-degree of point j and
    s_i = sum_{j in N(i)} p_j (``psum``),  sum e = sum deg p + k sum q,
    sum e^2 = sum deg p^2 + k sum q^2 + 2 sum q.s, after centring p and q per channel
    (so the variance does not cancel catastrophically). No per-edge tensor is formed.
    """
    b, n, f = p.shape
    k = idx.shape[2]
    count = b * n * k
    deg = torch.zeros(b * n, dtype=p.dtype, device=p.device)
    deg.index_add_(0, flat_neighbors(idx, n).reshape(-1), torch.ones(count, dtype=p.dtype, device=p.device))
    deg = deg.view(b, n, 1)
    # centre with detached per-channel shifts for numerical stability
    cp = p.detach().mean(dim=(0, 1))
    cq = q.detach().mean(dim=(0, 1))
    pc = p - cp
    qc = q - cq
    sc = psum - k * cp
    s1 = (deg * pc).sum(dim=(0, 1)) + k * qc.sum(dim=(0, 1))
    s2 = (deg * pc * pc).sum(dim=(0, 1)) + k * (qc * qc).sum(dim=(0, 1)) + 2 * (qc * sc).sum(dim=(0, 1))
    m = s1 / count
    var = (s2 / count - m * m).clamp_min(0)
    return m + cp + cq, var


class PointLinear(nn.Module):
    """Shared per-point linear map + batch norm + LeakyReLU: (B, N, C) -> (B, N, F).

    ``naive=True`` runs it as the public code does (Conv1d on (B, C, N), BatchNorm1d).
    """

    def __init__(self, in_channels: int, out_channels: int, negative_slope: float = 0.2,
                 naive: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(int(out_channels), int(in_channels)))
        nn.init.kaiming_uniform_(self.weight, a=5 ** 0.5)
        self.bn = nn.BatchNorm1d(int(out_channels))
        self.negative_slope = float(negative_slope)
        self.naive = bool(naive)
        #: training-mode batch norm + LeakyReLU by the compiled `bn_leaky` on CPU float
        #: tensors (False: ``nn.BatchNorm1d`` and ``F.leaky_relu``, its reference)
        self.fused = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.naive:
            y = F.conv1d(x.transpose(1, 2).contiguous(), self.weight[:, :, None])
            return F.leaky_relu(self.bn(y), self.negative_slope).transpose(1, 2)
        b, n, _ = x.shape
        z = F.linear(x, self.weight).reshape(b * n, -1)
        bn = self.bn
        if self.fused and bn.affine and (self.training or bn.running_mean is None) and _compiled_ok(z):
            y, mean, var = bn_leaky(z, bn.weight, bn.bias, bn.eps, self.negative_slope)
            if self.training:
                _update_running(bn, mean, var, z.shape[0])
            return y.view(b, n, -1)
        return F.leaky_relu(bn(z).view(b, n, -1), self.negative_slope)


class DGCNN(nn.Module):
    """DGCNN feature extractor: EdgeConv stack + per-point embedding.

    Args:
        widths: output channels of each EdgeConv layer, e.g. (64, 64, 128, 256).
        k: neighbours per point.
        embedding: channels of the per-point embedding after concatenating all layers.
        dynamic: recompute the kNN graph in each layer's input feature space (DGCNN); if
            False the graph of the input coordinates is reused by every layer.
        in_channels: input channels (3 for xyz).

    forward: x (B, N, in_channels) -> (B, N, embedding) per-point features.
    """

    def __init__(self, widths: Sequence[int] = (64, 64, 128, 256), k: int = 20, embedding: int = 512,
                 dynamic: bool = True, in_channels: int = 3, naive: bool = False):
        super().__init__()
        widths = [int(w) for w in widths]
        if not widths:
            raise ValueError("DGCNN needs at least one EdgeConv width")
        self.k = int(k)
        self.dynamic = bool(dynamic)
        chans = [int(in_channels)] + widths
        self.convs = nn.ModuleList(EdgeConv(chans[i], chans[i + 1], self.k) for i in range(len(widths)))
        self.embed = PointLinear(sum(widths), int(embedding))
        self.set_naive(naive)

    def set_naive(self, naive: bool, public_knn: bool = False) -> None:
        """Switch every layer between the fast form and the public code's form.

        ``public_knn`` also computes every kNN graph as the public code does
        (`knn_public`) instead of with `knn`.
        """
        for m in self.modules():
            if isinstance(m, (EdgeConv, PointLinear)):
                m.naive = bool(naive)
        self.public_knn = bool(public_knn)

    def _knn(self, h: torch.Tensor) -> torch.Tensor:
        return knn_public(h, self.k) if getattr(self, "public_knn", False) else knn(h, self.k)

    def input_graph(self, x: torch.Tensor) -> torch.Tensor:
        """The kNN graph of the input points x (B, N, C): (B, N, k), what `forward`
        computes first. Each item's graph depends on that item alone, so a fixed set of
        clouds can have its graphs computed once and passed to `forward` (``graph``)."""
        return self._knn(x)

    def forward(self, x: torch.Tensor, graph: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, N, C) -> (B, N, embedding); ``graph``: `input_graph` (x) when known."""
        if graph is None:
            idx = self._knn(x)
        else:
            check_shape(graph, f"{x.shape[0]} {x.shape[1]} {self.k}", "DGCNN input graph")
            idx = graph
        feats = []
        h = x
        for i, conv in enumerate(self.convs):
            if i > 0 and self.dynamic:
                idx = self._knn(h)
            h = conv(h, idx)
            feats.append(h)
        return self.embed(torch.cat(feats, dim=2))
