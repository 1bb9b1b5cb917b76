"""Soft assignment between two point sets' features: the score and the dustbin Sinkhorn.

Shared by the registration networks that match points (BPNet, the FPFH metric):

* `centred_cosine`: cosine similarity of per-point features, minus its mean per pair of
  clouds (the FPFH score of BPNet's ``fpfh_dense`` path and of the FPFH metric);
* `sinkhorn`: entropic optimal transport with a dustbin row and column, marginals
  ``[1]*N + [M]`` for rows and ``[1]*M + [N]`` for columns (equal totals N+M), returning
  the log-assignment scaled so real rows sum to 1. Two forms of the same iterations:
  `sinkhorn_scaled` (matrix-vector products on a row-stabilised kernel with a written-out
  backward, the fast form) and `sinkhorn_log` (log-sum-exps, the reference, also the
  fallback when a scaling leaves the finite range); `sinkhorn_naive` is the NumPy loop
  both are tested against.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ..array_checks import check_shape


def centred_cosine(fa, fb):
    """(B, N, M) cosine similarity of per-point features fa (B, N, F) and fb (B, M, F), minus
    its mean over each pair of clouds: the FPFH score of both learned paths that read FPFH."""
    a = nn.functional.normalize(fa, dim=-1)
    b = nn.functional.normalize(fb, dim=-1)
    cos = a @ b.transpose(1, 2)
    return cos - cos.mean(dim=(1, 2), keepdim=True)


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


def sinkhorn(scores, dustbin, iters: int, naive: bool = False):
    """The dustbin Sinkhorn of ``scores`` (B, N, M): `sinkhorn_scaled`, or with ``naive`` its
    reference `sinkhorn_log` (the same OT; a network's ``set_naive`` picks it)."""
    return (sinkhorn_log if naive else sinkhorn_scaled)(scores, dustbin, iters)
