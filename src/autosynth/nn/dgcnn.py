"""The surrogate's DGCNN (Wang et al., 2019): EdgeConv layers, the per-point embedding and
the encoder stacking them.

Layout convention: every function here takes point features **channels-last**,
``x: (B, N, C)`` (batch, points, channels). The kNN graphs come from `autosynth.nn.knn`.

EdgeConv computes, for each point i and its k neighbours j (the point itself included,
as in DGCNN),

    out_i = max_j LeakyReLU( BN( W [x_j - x_i ; x_i] ) )

with ``W`` of shape (F, 2C) and batch norm over all (B, N, k) edges. The fast form uses
two facts: the linear map distributes over the gather (``W [x_j - x_i; x_i] =
Wa x_j + (Wb - Wa) x_i``, so one per-point matmul replaces a matmul per edge), and
batch norm is a per-channel affine map whose sign is the sign of its scale, so
``max_j LeakyReLU(BN(e_j)) = LeakyReLU(BN'(max_j s e_j))`` with ``s = sign(gamma)``: the
normalised, activated (B, N, k, F) tensor is never formed. On the CPU the neighbour
max/sum runs as compiled loops (`autosynth.nn.compiled.ops.neighbor_max_sum`), so
no (B, N, k, F) tensor is formed at all, and in training mode the max, the batch
statistics and the output of a layer are one compiled function with its own backward
(`autosynth.nn.compiled.ops.edgeconv_bn`; ``EdgeConv.fused = False`` gives the torch
composition it replaces, the same function to rounding); elsewhere they are torch ops.
``naive=True`` runs the public code's form (concatenated edge features through a 1x1
Conv2d, BatchNorm2d, LeakyReLU, max) on the same parameters; the tests check both forms
agree.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..array_checks import check_shape
from .compiled.check import compiled_ok
from .compiled.ops import bn_leaky, edgeconv_bn, neighbor_max_sum
from .knn import flat_neighbors, gather_neighbors, knn, knn_public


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
        if use_batch and self.fused and compiled_ok(p):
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
        if self.fused and bn.affine and (self.training or bn.running_mean is None) and compiled_ok(z):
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
