"""BPNet with Match Normalization (Dang, Wang, Guo, Salzmann, ECCV 2022), and the learned paths
that share its Sinkhorn head.

What ``train bpnet`` trains is ``registration.bpnet.learned`` (reports name it from the
checkpoint: `autosynth.labels.network_name`):

* ``dgcnn`` ("BPNet"): BPNet's own network, described below; the ``paper`` and ``smoke``
  presets (coordinates in, SVD pose). With ``features: fpfh_dense`` its score is a residual
  (gain starting at 0) on the dense-FPFH cosine.
* ``fpfh_metric`` ("FPFH-metric"): **what ``quick`` and ``cpu`` train**. No DGCNN, no Match
  Normalization, no attention: a residual MLP (`FPFHMetric`, about 6k parameters at their
  sizes) on each point's dense FPFH (two scales), whose centred cosine times a learned scale
  goes into BPNet's Sinkhorn head; the pose is RANSAC on the matches, then ICP.
* ``metric_dgcnn`` ("FPFH-metric+BPNet"): BPNet's network refining the metric: the DGCNN (+
  attention) reads the metric's 33 output bins and adds its score to the metric's with a gain
  starting at 0, so the untrained network is exactly the metric; ``train --init`` of an
  ``fpfh_metric`` run gives it that run's metric (`metric_start`, `metric_state`).

Architecture of BPNet's network (reference sizes in brackets; all come from the config):

* DGCNN embedding on a *static* kNN graph of the coordinates (k [20]): edge features
  ``(x_j, x_i)``, four shared edge MLPs of widths [64, 64, 128, 256], each followed by
  Match Normalization, BatchNorm and ReLU and max-pooled over the neighbours; the four
  pooled features are concatenated and mapped to [512] channels (MN, BN, ReLU).
* Match Normalization: every layer's source features are divided by the source's
  largest absolute feature value and the target's features by the *same* number; then
  each cloud is centred per channel on its own mean.
* A one-layer transformer (encoder + decoder, [4] heads, feed-forward [1024], pre-norm,
  no dropout, `torch.nn.Transformer`) run both ways with shared weights, added to the
  embeddings, then ReLU.
* Scores ``<f_i, g_j> / sqrt(d)``, divided by the temperature ``lam`` [0.5], augmented
  with a dustbin row and column of constant score ``dustbin`` [0.01], and a log-domain
  Sinkhorn [50 iterations].
* Loss: negative log-likelihood of mutual-nearest-neighbour labels (pairs closer than
  ``match_radius`` [0.05] in the normalised frame after applying the ground truth;
  unmatched points go to the dustbins).
* Pose: each target point takes its most likely source point; matches to the dustbin
  or with probability <= ``min_confidence`` [0.02] are dropped; rigid SVD on the rest;
  optional ICP refinement (Open3D) in the Registrar.

Choices where the reference code has quirks (documented on purpose):

* BatchNorm: the reference uses batch statistics also at test time
  (``track_running_stats=False``), so a pair's result depends on the other pairs in the
  batch. Here BatchNorm keeps running statistics and uses them in eval mode, so one
  pair always gives the same pose. Because sources (whole objects) and targets
  (partial views) have different feature statistics and each is normalised with its
  own batch statistics in training, every layer has *two* BatchNorms, one for the
  source role and one for the target role; a single shared one would, in eval mode,
  apply the average of both and break the trained network (measured on a 4-pair
  overfit set: median rotation error 59 deg with one shared BatchNorm, 5 deg with batch
  statistics).
* Centring 4-D edge features: the reference reshapes (B, C, N, k) into (B, C*k, N)
  with a raw ``view`` before centring, which mixes channels and neighbours. Here each
  channel is centred over all its N*k edge entries.
* Sinkhorn: the reference multiplies the log-marginals by the temperature and gives the
  dustbins unequal total mass. Here it is the standard entropic OT with marginals
  ``[1]*N + [M]`` for rows and ``[1]*M + [N]`` for columns (equal totals N+M), and
  the returned log-assignment is scaled so real rows sum to 1.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from ... import seeding
from ...array_checks import check_shape
from ...errors import InputError
from ...nn import _kernels
from .. import ransac
from ..base import register_method
from ..svd import DegenerateAlignmentWarning, weighted_procrustes
from . import models

DEFAULTS: dict[str, Any] = {
    "k": 20,
    "widths": [64, 64, 128, 256],
    "embedding": 512,
    "heads": 4,
    "ff": 1024,
    "lam": 0.5,
    "dustbin": 0.01,
    "sinkhorn_iters": 50,
    "match_radius": 0.05,
    "min_confidence": 0.02,
    "icp_refine": False,
    "icp_distance": 0.1,
    "features": "xyz",
    "fpfh_radius": [0.25, 0.5],
    "pose": "svd",
    "ransac_distance": 0.1,
    "ransac_iterations": 20000,
    "context": True,
    "learned": "dgcnn",
    "metric_hidden": 64,
    "fpfh_scales": [1.0],
}
FEATURES = ("xyz", "fpfh", "fpfh_dense")
LEARNED = ("dgcnn", "fpfh_metric", "metric_dgcnn")
#: the learned paths that hold an `FPFHMetric` (``metric.*``, ``log_beta``): ``metric_dgcnn`` can start from a
#: trained ``fpfh_metric`` (`metric_state`)
METRIC_PATHS = ("fpfh_metric", "metric_dgcnn")
POSES = ("svd", "ransac")


def knn_indices(x, k: int):
    """(B, N, k) indices of the k nearest points (self included) of each point of x (B, N, 3).

    The shared kernel of the surrogate (`autosynth.nn.dgcnn.knn`, kd-tree on CPU);
    ``k`` is capped at N.
    """
    check_shape(x, "B N 3", "x")
    from ...nn.dgcnn import knn  # lazy: loads torch

    return knn(x, min(int(k), x.shape[1]))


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


def sinkhorn_log(scores, dustbin, iters: int):
    """Log-domain Sinkhorn with dustbins.

    Args:
        scores: (B, N, M) similarity logits.
        dustbin: scalar tensor, score of every dustbin entry.
        iters: Sinkhorn iterations.
    Returns:
        (B, N+1, M+1) log-assignment; ``exp`` of a real row sums to ~1.
    """
    check_shape(scores, "B N M", "scores")
    B, N, M = scores.shape
    bins_c = dustbin.expand(B, N, 1).to(scores)
    bins_r = dustbin.expand(B, 1, M + 1).to(scores)
    Z = torch.cat([torch.cat([scores, bins_c], dim=2), bins_r], dim=1)
    norm = -math.log(N + M)
    log_mu = torch.cat([scores.new_full((N,), norm), scores.new_full((1,), math.log(M) + norm)])
    log_nu = torch.cat([scores.new_full((M,), norm), scores.new_full((1,), math.log(N) + norm)])
    u = torch.zeros(B, N + 1, dtype=scores.dtype, device=scores.device)
    v = torch.zeros(B, M + 1, dtype=scores.dtype, device=scores.device)
    for _ in range(int(iters)):
        u = log_mu - torch.logsumexp(Z + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(Z + u[:, :, None], dim=1)
    return Z + u[:, :, None] + v[:, None, :] - norm


def sinkhorn_naive(scores: np.ndarray, dustbin: float, iters: int) -> np.ndarray:
    """Reference: the same OT in the probability domain with explicit loops (NumPy float64)."""
    check_shape(scores, "B N M", "scores")
    B, N, M = scores.shape
    out = np.zeros((B, N + 1, M + 1))
    mu = np.r_[np.ones(N), M] / (N + M)
    nu = np.r_[np.ones(M), N] / (N + M)
    for b in range(B):
        K = np.full((N + 1, M + 1), float(dustbin))
        K[:N, :M] = scores[b]
        K = np.exp(K)
        a, c = np.ones(N + 1), np.ones(M + 1)
        for _ in range(iters):
            a = mu / (K @ c)
            c = nu / (K.T @ a)
        out[b] = np.log(a[:, None] * K * c[None, :] * (N + M))
    return out


def match_labels(src_gt, tgt, radius: float):
    """Mutual-nearest-neighbour labels with dustbins, (B, N+1, M+1) float.

    ``src_gt`` (B,N,3) is the source moved by the ground truth, ``tgt`` (B,M,3). Entry
    (i, j) is 1 when j is i's nearest target point, i is j's nearest source point and
    they are closer than ``radius``; a row (column) with no match gets 1 in the dustbin
    column (row); the corner stays 0.
    """
    dims = check_shape(src_gt, "B N 3", "src_gt")
    check_shape(tgt, "B M 3", "tgt", dims)
    B, N, _ = src_gt.shape
    M = tgt.shape[1]
    d = torch.cdist(src_gt, tgt)  # (B, N, M)
    nn_row = d.argmin(dim=2)  # (B, N)
    nn_col = d.argmin(dim=1)  # (B, M)
    mutual = torch.gather(nn_col, 1, nn_row) == torch.arange(N, device=d.device)[None]
    close = torch.gather(d, 2, nn_row[..., None]).squeeze(-1) < radius
    ok = mutual & close
    lab = torch.zeros(B, N + 1, M + 1, dtype=src_gt.dtype, device=d.device)
    bi, ii = torch.nonzero(ok, as_tuple=True)
    lab[bi, ii, nn_row[bi, ii]] = 1.0
    lab[:, :N, M] = (lab[:, :N, :M].sum(2) == 0).to(lab.dtype)
    lab[:, N, :M] = (lab[:, :N, :M].sum(1) == 0).to(lab.dtype)
    return lab


def match_labels_naive(src_gt: np.ndarray, tgt: np.ndarray, radius: float) -> np.ndarray:
    """Reference loop implementation of `match_labels` (NumPy)."""
    dims = check_shape(src_gt, "B N 3", "src_gt")
    check_shape(tgt, "B M 3", "tgt", dims)
    B, N, _ = src_gt.shape
    M = tgt.shape[1]
    lab = np.zeros((B, N + 1, M + 1))
    for b in range(B):
        d = np.linalg.norm(src_gt[b][:, None] - tgt[b][None], axis=-1)
        for i in range(N):
            j = int(np.argmin(d[i]))
            if int(np.argmin(d[:, j])) == i and d[i, j] < radius:
                lab[b, i, j] = 1
        for i in range(N):
            if lab[b, i, :M].sum() == 0:
                lab[b, i, M] = 1
        for j in range(M):
            if lab[b, :N, j].sum() == 0:
                lab[b, N, j] = 1
    return lab


def nll_loss(log_p, labels):
    """Mean over the batch of ``-sum(labels * log P) / sum(labels)``."""
    check_shape(labels, "B N1 M1", "labels", check_shape(log_p, "B N1 M1", "log_p"))
    return (-(log_p * labels).sum(dim=(1, 2)) / labels.sum(dim=(1, 2)).clamp_min(1.0)).mean()


def _marginals(N: int, M: int, like):
    """Row and column marginals of the dustbin OT, (N+1,) and (M+1,), summing to 1 each."""
    mu = torch.cat([like.new_full((N,), 1.0 / (N + M)), like.new_full((1,), M / (N + M))])
    nu = torch.cat([like.new_full((M,), 1.0 / (N + M)), like.new_full((1,), N / (N + M))])
    return mu, nu


def _mv(K, v):
    """K (B, N, M) @ v (B, M, 1) -> (B, N, 1) as a product and a row sum: for a single
    column ``torch.bmm`` takes a general matrix-product path, about 4x slower on the CPU
    at Sinkhorn sizes (B=8, 257 x 193: 0.55 ms against 0.13 ms)."""
    return (K * v.transpose(1, 2)).sum(dim=2, keepdim=True)


def _mtv(K, u):
    """K^T (B, M, N) @ u (B, N, 1) -> (B, M, 1), as `_mv` (column sums of ``K * u``)."""
    return (K * u).sum(dim=1)[..., None]


class _ScaledSinkhorn(torch.autograd.Function):
    """Autograd function of `sinkhorn_scaled`: forward iterations and their hand-written backward."""

    @staticmethod
    def forward(ctx, Z, iters):
        N1, M1 = Z.shape[1:]
        N, M = N1 - 1, M1 - 1
        r = Z.amax(dim=2, keepdim=True)
        K = torch.exp(Z - r)
        mu, nu = (m[:, None] for m in _marginals(N, M, Z))
        v = Z.new_ones(Z.shape[0], M1, 1)
        us, vs = [], [v]
        for _ in range(iters):
            u = mu / _mv(K, v)
            v = nu / _mtv(K, u)
            us.append(u)
            vs.append(v)
        out = Z - r + torch.log(u) + torch.log(v).transpose(1, 2) + math.log(N + M)
        ctx.save_for_backward(K, mu, nu, *us, *vs)
        ctx.iters = iters
        return out

    @staticmethod
    def backward(ctx, G):
        K, mu, nu, *rest = ctx.saved_tensors
        T = ctx.iters
        us, vs = rest[:T], rest[T:]
        ga, gb = [None] * T, [None] * T  # gradients of a_k = K v_{k-1}, b_k = K^T u_k
        g_u = G.sum(dim=2, keepdim=True) / us[-1]  # through log u_T
        g_v = G.sum(dim=1)[..., None] / vs[-1]  # through log v_T
        for k in range(T - 1, -1, -1):
            g_b = -g_v * vs[k + 1] * vs[k + 1] / nu  # v_k = nu / b_k
            g_u = g_u + _mv(K, g_b)
            g_a = -g_u * us[k] * us[k] / mu  # u_k = mu / a_k
            g_v = _mtv(K, g_a)
            ga[k], gb[k] = g_a, g_b
            g_u = 0.0
        dK = (torch.bmm(torch.cat(ga, dim=2), torch.cat(vs[:-1], dim=2).transpose(1, 2))
              + torch.bmm(torch.cat(us, dim=2), torch.cat(gb, dim=2).transpose(1, 2)))
        return G + dK * K, None


def sinkhorn_scaled(scores, dustbin, iters: int):
    """`sinkhorn_log` computed with matrix-vector products on a row-stabilised kernel.

    The same entropic OT (same marginals, same number of iterations, the same output in
    exact arithmetic): with ``r_i = max_j Z_ij`` and ``K = exp(Z - r)``, the scalings
    ``u = mu / (K v)``, ``v = nu / (K^T u)`` replace the two log-sum-exps per iteration,
    and the backward pass is written out (a custom autograd function): it runs the
    iterations in reverse with two mat-vecs each and forms the gradient of ``K`` with
    two products of inner size ``iters``, instead of one full-size outer product per
    mat-vec. Every row of ``K`` holds a 1, so ``K v`` cannot underflow while ``v`` is
    positive; should a scaling still leave the finite range, the log-domain
    `sinkhorn_log` is used for that call.

    Args and returns as `sinkhorn_log`.
    """
    check_shape(scores, "B N M", "scores")
    B, N, M = scores.shape
    bins_c = dustbin.expand(B, N, 1).to(scores)
    bins_r = dustbin.expand(B, 1, M + 1).to(scores)
    Z = torch.cat([torch.cat([scores, bins_c], dim=2), bins_r], dim=1)
    out = _ScaledSinkhorn.apply(Z, int(iters))
    if not bool(torch.isfinite(out.detach()).all()):
        return sinkhorn_log(scores, dustbin, iters)
    return out


def _abs_max(z):
    """(B,) max |z| over each item's entries, differentiable like ``abs().amax()``
    (one-hot gradient at the arg-max) without ``amax``'s full-size tie mask."""
    flat = z.reshape(z.shape[0], -1)
    with torch.no_grad():
        idx = flat.abs().argmax(dim=1, keepdim=True)
    return flat.gather(1, idx).squeeze(1).abs()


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


def _kernels_ok(z) -> bool:
    """Whether the compiled CPU kernels (`edge_moments`, `affine_relu_max`) take z."""
    return z.device.type == "cpu" and z.dtype in (torch.float32, torch.float64)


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
    fast = moments is None and _kernels_ok(zs) and _kernels_ok(zt)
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


class _EdgeMomentsCPU(torch.autograd.Function):
    """Per-item mean, biased variance and largest magnitude of z (B, L, C), forward in one
    compiled pass (`autosynth.nn._kernels.moments_absmax`), backward one torch pass."""

    @staticmethod
    def forward(ctx, z, with_max: bool):
        zn = z.detach().contiguous().numpy()
        B, L, C = zn.shape
        s1 = np.zeros((B, C))
        s2 = np.zeros((B, C))
        amax = np.zeros(B)
        aidx = np.zeros(B, dtype=np.int64)
        _kernels.moments_absmax(zn, s1, s2, amax, aidx, bool(with_max))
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
    if impl not in ("auto", "cpu", "torch"):
        raise ValueError(f"unknown edge_moments impl {impl!r}; valid: auto, cpu, torch")
    ok = z.device.type == "cpu" and z.dtype in (torch.float32, torch.float64)
    if impl == "cpu" and not ok:
        raise ValueError("impl='cpu' needs a float32/float64 CPU tensor")
    if impl == "cpu" or (impl == "auto" and ok):
        return _EdgeMomentsCPU.apply(z.reshape(B, -1, C), bool(with_max))
    var, mean = torch.var_mean(z.reshape(B, -1, C), dim=1, unbiased=False)
    return mean, var, _abs_max(z) if with_max else z.new_zeros(B)


class _AffineReluMaxCPU(torch.autograd.Function):
    """``(ReLU(a z + d), its max over axis 2)`` through the compiled one-pass kernels of
    `autosynth.nn._kernels` (forward and backward)."""

    @staticmethod
    def forward(ctx, z, a, d):
        zn = z.detach().contiguous().numpy()
        an, dn = a.detach().contiguous().numpy(), d.detach().contiguous().numpy()
        B, L, k, C = zn.shape
        y = np.empty_like(zn)
        p = np.empty((B, L, C), dtype=zn.dtype)
        arg = np.empty((B, L, C), dtype=np.int32)
        _kernels.affine_relu_max_forward(zn, an, dn, y, p, arg)
        yt = torch.from_numpy(y)
        ctx.save_for_backward(yt)
        ctx.zn, ctx.an, ctx.arg = zn, an, arg
        return yt, torch.from_numpy(p)

    @staticmethod
    def backward(ctx, g_y, g_p):
        (y,) = ctx.saved_tensors
        zn, an = ctx.zn, ctx.an
        dummy = np.zeros((1,) * 4, dtype=zn.dtype)
        gy = g_y.detach().contiguous().numpy() if g_y is not None else dummy
        gp = g_p.detach().contiguous().numpy() if g_p is not None else dummy[0]
        g_z = np.empty_like(zn)
        g_a = np.zeros(an.shape, dtype=np.float64)
        g_d = np.zeros(an.shape, dtype=np.float64)
        _kernels.affine_relu_max_backward(gy, g_y is not None, gp, g_p is not None, ctx.arg, y.numpy(), zn, an,
                                          g_z, g_a, g_d)
        dt = y.dtype
        return torch.from_numpy(g_z), torch.from_numpy(g_a).to(dt), torch.from_numpy(g_d).to(dt)


def affine_relu_max(z, a, d, impl: str = "auto"):
    """``y = ReLU(z * a[:, None, None] + d[:, None, None])`` and ``y.max(dim=2).values``.

    z (B, L, k, C), a and d (B, C) -> y (B, L, k, C), pooled (B, L, C). The fast form
    (``impl`` ``auto`` on float32/float64 CPU tensors, or ``cpu``) runs one compiled pass
    forward and one backward (`autosynth.nn._kernels.affine_relu_max_forward`), instead
    of addcmul, ReLU and max forward and about seven full passes backward; ``torch`` is
    the composition, the reference. The max's gradient goes to the first neighbour
    attaining it, as ``max(dim)``'s; the gradients of a and d are summed in float64.
    """
    check_shape(a, "B C", "a", check_shape(z, "B L k C", "z"))
    check_shape(d, "B C", "d", check_shape(a, "B C", "a"))
    if impl not in ("auto", "cpu", "torch"):
        raise ValueError(f"unknown affine_relu_max impl {impl!r}; valid: auto, cpu, torch")
    ok = z.device.type == "cpu" and z.dtype in (torch.float32, torch.float64) and a.dtype == z.dtype == d.dtype
    if impl == "cpu" and not ok:
        raise ValueError("impl='cpu' needs float32/float64 CPU tensors of one dtype")
    if impl == "cpu" or (impl == "auto" and ok):
        return _AffineReluMaxCPU.apply(z, a, d)
    B, C = a.shape
    y = torch.relu(torch.addcmul(d.view(B, 1, 1, C), z, a.view(B, 1, 1, C)))
    return y, y.max(dim=2).values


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
        if Ci <= C and not (_kernels_ok(zs) and _kernels_ok(zt)):  # CPU: edge_moments in mn_bn_relu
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
                             "(models.dense_fpfh); none were given")
        return x if self.features == "xyz" else models.fpfh_features(x, self.fpfh_radius).to(x.dtype)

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


class FPFHMetric(nn.Module):
    """A learned metric on the input FPFH: ``m(a) = a_0 + W2 relu(W1 a + b1)``, W2 starting at
    0 (so the untrained metric returns the base histogram ``a_0`` and the network matches as
    dense FPFH does).

    ``a`` is one point's histograms at ``scales`` radii (``fpfh_scales``: 33 bins each, the
    base one first); the output has the base histogram's 33 bins. It sees those and nothing
    else: no coordinates, no other point of either cloud, so what it learns (which bins to
    trust, which to merge, how much the wider neighbourhood's shape should count) cannot
    encode which object it is looking at.
    """

    def __init__(self, dim: int, hidden: int, scales: int = 1):
        super().__init__()
        self.dim = int(dim)
        self.inner = nn.Linear(self.dim * int(scales), int(hidden))
        self.outer = nn.Parameter(torch.zeros(self.dim, int(hidden)))
        self.constant_init = ("outer",)  # init_parameters keeps the zero residual

    def forward(self, a):
        return a[..., :self.dim] + torch.relu(self.inner(a)) @ self.outer.T


class BPNet(nn.Module):
    """BPNet on Match-Normalised clouds (`models.normalise`); built from a full config
    (`DEFAULTS`, through `build`).

    ``naive = True`` (`set_naive`) runs the reference form of every layer on the same
    weights: concatenated edge features, separate Match Normalization and BatchNorm, the
    default attention kernel and the log-domain Sinkhorn.
    """

    def __init__(self, cfg: dict):
        super().__init__()
        emb = int(cfg["embedding"])
        if emb % int(cfg["heads"]):
            raise InputError(f"registration.bpnet.embedding ({emb}) must be divisible by heads ({cfg['heads']})")
        if cfg["features"] not in FEATURES:
            raise InputError(f"registration.bpnet.features must be one of {', '.join(FEATURES)}, got {cfg['features']!r}")
        if cfg["pose"] not in POSES:
            raise InputError(f"registration.bpnet.pose must be one of {', '.join(POSES)}, got {cfg['pose']!r}")
        learned = cfg.get("learned", "dgcnn")
        if learned not in LEARNED:
            raise InputError(f"registration.bpnet.learned must be one of {', '.join(LEARNED)}, got {learned!r}")
        if learned in METRIC_PATHS and cfg["features"] != "fpfh_dense":
            raise InputError(f"registration.bpnet.learned: {learned} learns a metric on the dense FPFH and needs "
                             f"features: fpfh_dense, got features: {cfg['features']}")
        scales = models.check_scales(cfg.get("fpfh_scales", [1.0]))
        if len(scales) > 1 and learned not in METRIC_PATHS:
            raise InputError("registration.bpnet.fpfh_scales: more than one scale needs learned: fpfh_metric or "
                             f"metric_dgcnn (the dgcnn path reads the base histogram only), got learned: {learned}")
        self.cfg = dict(cfg)
        self.register_buffer("dustbin", torch.tensor(float(cfg["dustbin"])))
        self.naive = False
        if learned == "fpfh_metric":
            # the whole learned path is a per-point metric on the FPFH (`FPFHMetric`): no DGCNN,
            # no attention, no residual gain; scores = exp(log_beta) * centred cosine of m(FPFH)
            self.emb = self.pointer = None
            self.metric = FPFHMetric(33, int(cfg.get("metric_hidden", 64)), len(scales))
            self.log_beta = nn.Parameter(torch.tensor(math.log(10.0)))
            self.constant_init = ("log_beta",)
            return
        # metric_dgcnn: the metric first (so its initial weights are those of fpfh_metric with the same
        # seed), then BPNet's network on the metric's 33 output bins, as a residual on the metric's score
        self.metric = FPFHMetric(33, int(cfg.get("metric_hidden", 64)), len(scales)) if learned == "metric_dgcnn" else None
        self.emb = MatchNormDGCNN(cfg["k"], cfg["widths"], emb, cfg["features"], cfg["fpfh_radius"])
        heads, ff = int(cfg["heads"]), int(cfg["ff"])
        if not isinstance(cfg.get("context", True), bool):
            raise InputError(f"registration.bpnet.context must be true or false, got {cfg['context']!r}")
        # context: false: no attention between or within the clouds, so each point's embedding
        # sees only its kNN patches (what can transfer between objects)
        self.pointer = self._transformer(emb, heads, ff) if cfg.get("context", True) else None
        if cfg["features"] == "fpfh_dense":
            # residual matching: scores = gain * learned + exp(log_beta) * centred cosine of the
            # input FPFH. gain starts at 0, so the untrained network matches as dense FPFH does
            # and training moves away from that only where it lowers the loss
            self.gain = nn.Parameter(torch.zeros(()))
            self.log_beta = nn.Parameter(torch.tensor(math.log(10.0)))
            self.constant_init = ("gain", "log_beta")  # init_parameters keeps these values

    @staticmethod
    def _transformer(emb: int, heads: int, ff: int):
        """BPNet's cross-attention between the clouds (one encoder and one decoder layer)."""
        enc = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(emb, heads, ff, dropout=0.0, batch_first=True, norm_first=True),
            num_layers=1, norm=nn.LayerNorm(emb), enable_nested_tensor=False)
        return nn.Transformer(d_model=emb, nhead=heads, num_encoder_layers=1, num_decoder_layers=1,
                              dim_feedforward=ff, dropout=0.0, batch_first=True, norm_first=True,
                              custom_encoder=enc)

    def set_naive(self, naive: bool) -> None:
        self.naive = bool(naive)
        if self.emb is not None:
            self.emb.naive = bool(naive)

    def forward(self, src, tgt, features=None):
        """Log-assignment of src (B, N, 3) to tgt (B, M, 3): (B, N+1, M+1), last row and
        column the dustbins; ``exp`` of a real row sums to ~1.

        ``features`` = (source (B, N, 33), target (B, M, 33)) FPFH of the dense clouds
        (`models.DenseFeatures`), required with ``features: fpfh_dense``, ignored otherwise.
        """
        dense = self.cfg["features"] == "fpfh_dense"
        sink = sinkhorn_log if self.naive else sinkhorn_scaled
        if self.emb is None:  # fpfh_metric
            fa, fb = (self.metric(f.to(src.dtype)) for f in features)
            scores = self.log_beta.exp() * centred_cosine(fa, fb)
            return sink(scores / float(self.cfg["lam"]), self.dustbin, int(self.cfg["sinkhorn_iters"]))
        if self.metric is not None:  # metric_dgcnn: BPNet's network reads, and refines, the metric's output
            features = tuple(self.metric(f.to(src.dtype)) for f in features)
        fs, ft = self.emb(src, tgt, features if dense else None)
        if self.pointer is not None:
            ft_p = self.pointer(fs, ft)  # target queries attend to the source
            fs_p = self.pointer(ft, fs)
            fs = torch.relu(fs + fs_p)
            ft = torch.relu(ft + ft_p)
        scores = fs @ ft.transpose(1, 2) / math.sqrt(fs.shape[-1])
        if dense:
            cos = centred_cosine(features[0].to(scores.dtype), features[1].to(scores.dtype))
            scores = self.gain * scores + self.log_beta.exp() * cos
        return sink(scores / float(self.cfg["lam"]), self.dustbin, int(self.cfg["sinkhorn_iters"]))


def centred_cosine(fa, fb):
    """(B, N, M) cosine similarity of per-point features fa (B, N, F) and fb (B, M, F), minus
    its mean over each pair of clouds: the FPFH score of both learned paths."""
    a = nn.functional.normalize(fa, dim=-1)
    b = nn.functional.normalize(fb, dim=-1)
    cos = a @ b.transpose(1, 2)
    return cos - cos.mean(dim=(1, 2), keepdim=True)


#: config keys only BPNet's network (DGCNN, attention) reads: an ``fpfh_metric`` checkpoint may differ in them
#: (and in ``learned``) from the ``metric_dgcnn`` run it starts
DGCNN_KEYS = ("k", "widths", "embedding", "heads", "ff", "context")


def metric_start(have: dict, want: dict) -> bool:
    """Whether a checkpoint of config ``have`` can start a run of config ``want`` as its metric part:
    ``have`` is ``learned: fpfh_metric``, ``want`` is ``learned: metric_dgcnn``, and every other key
    but `DGCNN_KEYS` agrees (the metric's sizes and inputs, the Sinkhorn head, the pose head), so
    the untrained residual (gain 0) gives exactly the checkpoint's matches."""
    if have.get("learned") != "fpfh_metric" or want.get("learned") != "metric_dgcnn":
        return False
    skip = {"learned", *DGCNN_KEYS}
    return all(have.get(k) == want.get(k) for k in set(have) | set(want) if k not in skip)


def metric_state(state: dict) -> dict:
    """The entries of a BPNet state dict that belong to its `FPFHMetric` and the metric's score
    scale (``metric.*``, ``log_beta``, and the constant ``dustbin``)."""
    return {k: v for k, v in state.items() if k.startswith("metric.") or k in ("log_beta", "dustbin")}


def build(cfg: dict):
    """A fresh BPNet from a full config dict (see `DEFAULTS`)."""
    return BPNet(models.net_config("bpnet", cfg))


def loss(model, src, tgt, R, t, generator=None, features=None):
    """NLL of mutual-NN labels; normalised clouds (B,N,3)/(B,M,3), ground truth R (B,3,3), t (B,3)
    (``features``: see `BPNet.forward`)."""
    log_p = model(src, tgt, features)
    with torch.no_grad():
        src_gt = src @ R.transpose(1, 2).to(src) + t[:, None].to(src)
        lab = match_labels(src_gt, tgt, float(model.cfg["match_radius"]))
    value = nll_loss(log_p, lab)
    inliers = float(lab[:, :-1, :-1].sum(dim=(1, 2)).mean())
    return value, {"loss": float(value.detach()), "labels": inliers}


def _check_assignment(log_p, src, tgt) -> None:
    """log_p (B, N+1, M+1) against src (B, N, 3) and tgt (B, M, 3)."""
    dims = check_shape(src, "B N 3", "src")
    check_shape(tgt, "B M 3", "tgt", dims)
    check_shape(log_p, f"B {dims['N'] + 1} {tgt.shape[1] + 1}", "log_p", dims)


def pose_from_assignment(log_p, src, tgt, min_confidence: float, min_matches: int = 3, fallback_fraction: float = 0.1):
    """Rigid pose from a log-assignment (B,N+1,M+1).

    As in the reference: each target point takes its most likely row (the dustbin row
    included); matches to the dustbin or with probability <= ``min_confidence`` are
    dropped, and an unweighted SVD fits the rest. When fewer than ``min_matches``
    survive (an undertrained network sends everything to the dustbin), the
    ``fallback_fraction`` of target points with the most likely *real* source point are
    used instead, so the pose still reflects the network's preferences; ``confidence``
    is then 0.

    Returns R (B,3,3), t (B,3), confidence (B,) = fraction of target points kept.
    """
    _check_assignment(log_p, src, tgt)
    import warnings

    B, N1, M1 = log_p.shape
    N, M = N1 - 1, M1 - 1
    p = log_p[:, :, :M].exp()  # (B, N+1, M)
    val, row = p.max(dim=1)  # best row (incl. dustbin) per target point
    keep = (row < N) & (val > float(min_confidence))
    enough = keep.sum(dim=1) >= int(min_matches)
    real_val, real_row = p[:, :N].max(dim=1)  # best real source point per target point
    k = min(M, max(int(min_matches), int(round(fallback_fraction * M))))
    top = real_val.topk(k, dim=1).indices
    fallback = torch.zeros_like(keep).scatter(1, top, True)
    w = torch.where(enough[:, None], keep, fallback).to(src.dtype)
    rows = torch.where(enough[:, None], row.clamp(max=N - 1), real_row)
    src_m = torch.gather(src, 1, rows[..., None].expand(B, M, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DegenerateAlignmentWarning)
        R, t = weighted_procrustes(src_m, tgt, w)
    return R, t, keep.to(src.dtype).mean(dim=1) * enough.to(src.dtype)


def ransac_from_correspondences(src: np.ndarray, tgt: np.ndarray, weight: np.ndarray, distance: float,
                                iterations: int, seed: int = 0, min_keep: int = 3) -> tuple[np.ndarray, int]:
    """Robust rigid fit to putative correspondences ``src[i] <-> tgt[i]`` (P, 3) each.

    `autosynth.registration.ransac.ransac_rigid`: 3-point samples among the
    correspondences with positive ``weight``, each hypothesis validated by the overlap of
    all of ``src`` (transformed) with all of ``tgt`` within ``distance`` (as Open3D's
    correspondence RANSAC does), at most ``iterations`` hypotheses, confidence 0.999, the
    samples drawn from ``seed`` alone: the same inputs and seed give the same pose with
    any number of threads. Returns the 4x4 pose (``tgt ~= R src + t``) and the overlap
    count (0 when fewer than ``min_keep`` correspondences are usable: identity pose).
    """
    dims = check_shape(src, "P 3", "src")
    check_shape(tgt, "P 3", "tgt", dims)
    check_shape(weight, "P", "weight", dims)
    keep = np.flatnonzero(np.asarray(weight) > 0)
    if len(keep) < max(3, int(min_keep)):
        return np.eye(4), 0
    res = ransac.ransac_rigid(np.asarray(src, dtype=np.float64), np.asarray(tgt, dtype=np.float64),
                              float(distance), int(iterations), seeding.rng(int(seed), "pose-ransac"), keep=keep)
    return res.pose, res.inliers


def pose_ransac(log_p, src, tgt, min_confidence: float, distance: float, iterations: int, fraction: float = 0.5):
    """Rigid pose from a log-assignment (B,N+1,M+1) through a robust estimator.

    Each target point takes its most likely *real* source point; the correspondences
    whose probability exceeds ``min_confidence`` (at least the ``fraction`` most likely
    ones, so an unsure network still proposes some) go to
    `ransac_from_correspondences` with inlier distance ``distance`` (normalised frame).
    Learned correspondences + a robust estimator is how the strongest learned
    registration methods turn matches into poses: one wrong match no longer moves the
    pose. Returns R (B,3,3), t (B,3), confidence (B,) = inlier fraction of the target.
    """
    _check_assignment(log_p, src, tgt)
    B, N1, M1 = log_p.shape
    N, M = N1 - 1, M1 - 1
    p = log_p[:, :N, :M].exp()
    val, row = p.max(dim=1)  # (B, M)
    k = min(M, max(3, int(round(fraction * M))))
    top = val.topk(k, dim=1).indices
    w = (val > float(min_confidence)) | torch.zeros_like(val, dtype=torch.bool).scatter(1, top, True)
    src_m = torch.gather(src, 1, row[..., None].expand(B, M, 3))
    S, T, W = (a.detach().double().cpu().numpy() for a in (src_m, tgt, w))
    Rs, ts, conf = [], [], []
    for b in range(B):
        pose, n_in = ransac_from_correspondences(S[b], T[b], W[b], distance, iterations, seed=b)
        Rs.append(pose[:3, :3])
        ts.append(pose[:3, 3])
        conf.append(n_in / M)
    as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=src.dtype, device=src.device)  # noqa: E731
    return as_t(Rs), as_t(ts), as_t(conf)


def predict(model, src, tgt, features=None):
    log_p = model(src, tgt, features)
    if model.cfg.get("pose", "svd") == "ransac":
        return pose_ransac(log_p, src, tgt, float(model.cfg["min_confidence"]), float(model.cfg["ransac_distance"]),
                           int(model.cfg["ransac_iterations"]))
    return pose_from_assignment(log_p, src, tgt, float(model.cfg["min_confidence"]))


SPEC = models.register_net(models.NetSpec("bpnet", build, dict(DEFAULTS), loss, predict))


@register_method("bpnet")
def bpnet_method(arg=None, **kw):
    """``get_method("bpnet:RUN_OR_CKPT")``: a trained BPNet as a `Registrar`."""
    return models.load_registrar(arg, expect="bpnet", **kw)
