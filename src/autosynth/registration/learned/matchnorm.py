"""Match Normalization (Dang, Wang, Guo, Salzmann, ECCV 2022) and BPNet's feature extractor
built on it, the static-graph DGCNN whose every layer is Match-Normalised.

* `match_norm`: source and target features divided by the source's largest absolute
  value, each cloud then centred per channel on its own mean (the reference form);
* `mn_bn_relu`: Match Normalization, one BatchNorm per role (source / target) and ReLU as
  the per-(item, channel) affine map they are, with the statistics from one compiled pass
  (`autosynth.nn.compiled.ops.edge_moments`) or from the inputs' moments
  (`linear_moments`), and with ``pool=True`` the max over the neighbours in the same pass
  (`autosynth.nn.compiled.ops.affine_relu_max`);
* `EdgeLayer`: one shared edge MLP layer (Linear, Match Normalization, BatchNorms, ReLU);
* `MatchNormDGCNN`: the embedding (edge layers on a kNN graph of the coordinates, their
  pooled outputs concatenated and mapped to the embedding width).

Choices where the reference code has quirks are documented in `autosynth.registration.learned.bpnet`.
"""

from __future__ import annotations

import torch
from torch import nn

from ...array_checks import check_shape
from ...errors import InputError
from ...nn.compiled.check import compiled_ok
from ...nn.compiled.ops import _abs_max, affine_relu_max, edge_moments
from ...nn.knn import knn_indices
from .descriptors import fpfh_features


def match_norm(fs, ft, eps: float = 1e-6):
    """Match Normalization of source / target features of shape (B, N, ..., C).

    Both are divided by the source's largest absolute value (per batch item); each is
    then centred per channel over all its other axes (points, neighbours).
    """
    check_shape(ft, "... C", "ft", check_shape(fs, "... C", "fs"))
    B = fs.shape[0]
    s = fs.reshape(B, -1).abs().amax(dim=1).clamp_min(eps)
    shape = (B,) + (1,) * (fs.dim() - 1)
    fs = fs / s.view(shape)
    ft = ft / s.view(shape)
    dims = tuple(range(1, fs.dim() - 1))
    return fs - fs.mean(dim=dims, keepdim=True), ft - ft.mean(dim=dims, keepdim=True)


def linear_moments(x, weight):
    """Per-item mean and (biased) variance of ``z = x @ weight.T`` over all rows of x.

    ``x`` (B, L, Ci), ``weight`` (C, Ci) -> two (B, C) tensors, from the first and
    second moments of the *input* (a (Ci, Ci) Gram matrix per item): one small matmul
    instead of passes over the (B, L, C) output.
    """
    dims = check_shape(x, "B L Ci", "x")
    check_shape(weight, "C Ci", "weight", dims)
    L = x.shape[1]
    mx = x.mean(dim=1)  # (B, Ci)
    gram = torch.bmm(x.transpose(1, 2), x) / L  # (B, Ci, Ci)
    wt = weight.t()
    mean = mx @ wt
    second = (torch.matmul(gram, wt) * wt).sum(dim=1)  # diag(W G W^T), (B, C)
    return mean, (second - mean * mean).clamp_min(0.0)


def mn_bn_relu(zs, zt, bn_s, bn_t, training: bool, moments=None, pool: bool = False):
    """ReLU(BN(MatchNorm(z))) of source / target pre-activations (B, ..., C), fused.

    Exactly `match_norm` followed by one BatchNorm per role (``bn_s``, ``bn_t``,
    `torch.nn.BatchNorm1d` over every non-channel entry) and ReLU, written as the
    per-(item, channel) affine map it is: Match Normalization divides item b by the
    source's max |z| ``s_b`` and centres each channel per item, so the BatchNorm batch
    mean is 0 and its variance is ``mean_b var_bc(z) / s_b^2``; the output is
    ``ReLU(a_bc z + d_bc)``. ``moments`` = ((mean_s, var_s), (mean_t, var_t)) per item
    and channel when the caller has them (`linear_moments`); otherwise they are
    computed from z (one compiled pass per cloud on the CPU, `edge_moments`). Running statistics are updated as BatchNorm1d does (momentum,
    unbiased variance); in eval mode they are used instead of the batch's.

    ``pool=True`` (4-D edge inputs (B, N, k, C)): each role's result is the pair
    ``(y, y.max(dim=2).values)``, both from `affine_relu_max` (one compiled pass on the CPU).
    """
    B, C = zs.shape[0], zs.shape[-1]
    dims = tuple(range(1, zs.dim() - 1))
    fast = moments is None and compiled_ok(zs, zt)
    if fast:  # statistics and the source's magnitude in one compiled pass per cloud
        mean_s, var_s, amax = edge_moments(zs, True)
        mean_t, var_t, _ = edge_moments(zt, False)
        moments = ((mean_s, var_s), (mean_t, var_t))
    else:
        amax = _abs_max(zs)
    inv_s = (1.0 / amax.clamp_min(1e-6))[:, None]  # (B, 1)
    out = []
    for r, (z, bn) in enumerate(((zs, bn_s), (zt, bn_t))):
        if moments is not None:
            mean_bc, var_bc = moments[r]
        else:
            var_bc, mean_bc = torch.var_mean(z, dim=dims, unbiased=False)  # (B, C) in z units
        if training:
            var_c = (var_bc * inv_s * inv_s).mean(dim=0)  # BatchNorm's biased batch variance, (C,)
            shift = 0.0
            with torch.no_grad():
                n = z.numel() // C
                m = 0.1 if bn.momentum is None else float(bn.momentum)
                bn.running_mean.mul_(1 - m)  # the batch mean of match-normalised features is 0
                bn.running_var.mul_(1 - m).add_(var_c.detach() * (m * n / max(n - 1, 1)))
                bn.num_batches_tracked.add_(1)
        else:
            var_c = bn.running_var
            shift = bn.running_mean
        scale = bn.weight / torch.sqrt(var_c + bn.eps)  # (C,)
        a = scale * inv_s  # (B, C)
        d = bn.bias - scale * (mean_bc * inv_s + shift)
        if pool:
            out.append(affine_relu_max(z, a, d))
        else:
            shape = (B,) + (1,) * len(dims) + (C,)
            out.append(torch.relu(torch.addcmul(d.view(shape), z, a.view(shape))))
    return out[0], out[1]


class EdgeLayer(nn.Module):
    """One shared edge (or point) MLP layer: ``Linear`` (no bias), Match Normalization,
    one BatchNorm per role (source / target: see the module docstring) and ReLU.

    ``forward(xs (B, N, ..., Ci), xt (B, M, ..., Ci)) -> (ys (B, N, ..., C), yt (B, M, ..., C))``:
    the same weights on both clouds, Match-Normalised together (`mn_bn_relu`); with
    ``naive=True`` the reference composition (`match_norm`, then ``BatchNorm1d``, ReLU).
    """

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.lin = nn.Linear(cin, cout, bias=False)
        self.bn_src = nn.BatchNorm1d(cout)  # one BatchNorm per role: see the module docstring
        self.bn_tgt = nn.BatchNorm1d(cout)

    def forward(self, xs, xt, naive: bool = False, pool: bool = False):
        """``pool=True`` (fast form, edge inputs): ``((ys, ps), (yt, pt))`` with the
        max over the neighbours beside each output (`mn_bn_relu`)."""
        if naive:
            return self.normalise(self.lin(xs), self.lin(xt), True)
        # statistics from the inputs' moments (a Ci x Ci Gram matrix) when that is
        # cheaper than a pass over the (B, ..., C) output
        B, C, Ci = xs.shape[0], self.lin.out_features, self.lin.in_features
        zs, zt = self.lin(xs), self.lin(xt)
        mom = None
        if Ci <= C and not compiled_ok(zs, zt):  # CPU: edge_moments in mn_bn_relu
            W = self.lin.weight
            mom = (linear_moments(xs.reshape(B, -1, Ci), W), linear_moments(xt.reshape(B, -1, Ci), W))
        return mn_bn_relu(zs, zt, self.bn_src, self.bn_tgt, self.training, moments=mom, pool=pool)

    def normalise(self, zs, zt, naive: bool, pool: bool = False):
        """Match Normalization, BatchNorm and ReLU of pre-activations zs (B, N, ..., C), zt (B, M, ..., C)."""
        if not naive:
            return mn_bn_relu(zs, zt, self.bn_src, self.bn_tgt, self.training, pool=pool)
        ys, yt = match_norm(zs, zt)
        return self._bn_relu(self.bn_src, ys), self._bn_relu(self.bn_tgt, yt)

    @staticmethod
    def _bn_relu(bn, y):
        shape = y.shape
        return torch.relu(bn(y.reshape(-1, shape[-1])).reshape(shape))


class MatchNormDGCNN(nn.Module):
    """Static-graph DGCNN embedding with Match Normalization (BPNet's feature extractor).

    Edge features of point i and neighbour j are ``(p_j, p_i)`` with ``p`` the
    coordinates (``features: xyz``, the paper's) or the points' FPFH plus the edge
    length ``|x_j - x_i|`` (``features: fpfh``: every input is invariant to rotation,
    so the whole network is). The kNN graph is always built on the coordinates.
    (Not the surrogate's `autosynth.nn.dgcnn.DGCNN`, which rebuilds its graph per layer.)
    """

    def __init__(self, k: int, widths: list[int], emb: int, features: str = "xyz", fpfh_radius=(0.25, 0.5)):
        super().__init__()
        self.k = int(k)
        self.features = features
        self.fpfh_radius = tuple(float(r) for r in fpfh_radius)
        cin = 6 if features == "xyz" else 2 * 33 + 1
        chans = [cin] + [int(w) for w in widths]
        self.edges = nn.ModuleList(EdgeLayer(a, b) for a, b in zip(chans[:-1], chans[1:]))
        self.out = EdgeLayer(sum(chans[1:]), int(emb))
        self.naive = False

    def point_features(self, x):
        """Per-point input features of x (B, N, 3): x itself, or (B, N, 33) FPFH."""
        if self.features == "fpfh_dense":
            raise InputError("features: fpfh_dense needs the point features computed on the dense clouds "
                             "(descriptors.dense_fpfh); none were given")
        return x if self.features == "xyz" else fpfh_features(x, self.fpfh_radius).to(x.dtype)

    def graph(self, x, f):
        """(B, N, k, 2F[+1]) edge features, concatenated (the reference form)."""
        idx = knn_indices(x, self.k)  # (B, N, k)
        B, N, k = idx.shape
        bi = torch.arange(B, device=x.device)[:, None, None]
        F_ = f.shape[-1]
        parts = [f[bi, idx], f[:, :, None].expand(B, N, k, F_)]
        if self.features != "xyz":
            parts.append((x[bi, idx] - x[:, :, None]).norm(dim=-1, keepdim=True))
        return torch.cat(parts, dim=-1)

    def first_layer(self, x, f):
        """The first edge layer with the linear map distributed over the gather:
        ``W [f_j; f_i; l_ij] = (W_a f)_j + (W_b f)_i + w_l l_ij`` (no (B,N,k,2F) tensor)."""
        idx = knn_indices(x, self.k)
        B, N, k = idx.shape
        bi = torch.arange(B, device=x.device)[:, None, None]
        F_ = f.shape[-1]
        W = self.edges[0].lin.weight  # (C, 2F[+1])
        z = (f @ W[:, :F_].T)[bi, idx] + (f @ W[:, F_:2 * F_].T)[:, :, None]
        if self.features != "xyz":
            z = z + (x[bi, idx] - x[:, :, None]).norm(dim=-1, keepdim=True) * W[:, 2 * F_]
        return z

    def forward(self, src, tgt, features=None):
        """Embeddings of both clouds: src (B, N, 3), tgt (B, M, 3) -> (B, N, E), (B, M, E).

        ``features`` = given per-point inputs ((B, N, F), (B, M, F)) instead of
        `point_features` (``features: fpfh_dense``).
        """
        if features is None:
            fs0, ft0 = self.point_features(src), self.point_features(tgt)
        else:
            fs0, ft0 = (f.to(src.dtype) for f in features)
        ps, pt = [], []
        if self.naive:
            es, et = self.graph(src, fs0), self.graph(tgt, ft0)
            for layer in self.edges:
                es, et = layer(es, et, naive=True)
                ps.append(es.amax(dim=2))
                pt.append(et.amax(dim=2))
            return self.out(torch.cat(ps, dim=-1), torch.cat(pt, dim=-1), naive=True)
        # each edge layer returns its output and the output's max over the neighbours
        # (one compiled pass on the CPU; max's index backward instead of amax's tie mask)
        (es, p_s), (et, p_t) = self.edges[0].normalise(self.first_layer(src, fs0), self.first_layer(tgt, ft0), False,
                                                       pool=True)
        ps.append(p_s)
        pt.append(p_t)
        for layer in self.edges[1:]:
            (es, p_s), (et, p_t) = layer(es, et, pool=True)
            ps.append(p_s)
            pt.append(p_t)
        return self.out(torch.cat(ps, dim=-1), torch.cat(pt, dim=-1))
