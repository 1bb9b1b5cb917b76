"""Numba loops for the point-network layers' compiled CPU forms (serial, deterministic).

Each loop is the forward or backward of one op of `autosynth.nn.compiled.ops`, which wraps
it in a torch autograd function and keeps the plain-torch composition it must equal:

* `neighbor_max_sum_forward` / `neighbor_max_sum_backward`: per point i and channel f,
  the max and the sum of p[j, f] over i's k neighbours j, the neighbour slot of the max,
  and the backward that sends the max's gradient to that neighbour and the sum's gradient
  to every neighbour. No (rows, k, F) tensor is formed (DGCNN's EdgeConv).
* `edgeconv_bn_forward` / `edgeconv_bn_backward`: a surrogate EdgeConv layer in training
  mode after its per-point linear maps: the neighbour max, the batch statistics of all
  edges (float64, closed form) and the normalised, activated output in four passes, and
  its backward (through the max and the statistics) in three; reference: the torch
  composition of `neighbor_max_sum` and `autosynth.nn.dgcnn._edge_stats`
  (``EdgeConv.fused = False``), equal to rounding.
* `bn_leaky_forward` / `bn_leaky_backward`: training-mode batch norm + LeakyReLU of the
  surrogate's per-point embedding in two passes each way; reference: ``nn.BatchNorm1d``
  and ``F.leaky_relu`` (``PointLinear.fused = False``).
* `max_mean_pool_backward`: the gradient of the surrogate's global max + mean pooling in
  one pass, with torch's arithmetic (reference: autograd through ``amax`` and ``mean``,
  compared bitwise).
* `affine_relu_max_forward` / `affine_relu_max_backward`: BPNet's edge-layer output
  ``ReLU(a z + d)`` (Match Normalization and BatchNorm folded into a per-item, per-channel
  affine map) and its max over the neighbours in one pass, and the backward of both in
  one pass; the torch composition (addcmul, relu, max) is the reference.
* `moments_absmax`: the per-item, per-channel mean and variance of an edge layer's
  pre-activations and the item's largest magnitude (Match Normalization's divisor) in one
  reading pass (reference: torch's ``var_mean`` and ``abs().amax()``).

Ties: the max goes to the first neighbour in ``idx`` order, as the public code's
``max(dim)`` picks one index. Compiled functions are cached on disk (``cache=True``).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def _neighbor_row(p: np.ndarray, nb: np.ndarray, mx: np.ndarray, sm: np.ndarray, ar: np.ndarray) -> None:
    """Max (mx), its slot (ar; ties: the first) and sum (sm) of p over the rows nb of one
    point's neighbours, by selects so that the channel loop vectorises."""
    f = p.shape[1]
    p0 = p[nb[0]]
    for c in range(f):
        v = p0[c]
        mx[c] = v
        sm[c] = v
        ar[c] = 0
    for t in range(1, nb.shape[0]):
        pj = p[nb[t]]
        for c in range(f):
            v = pj[c]
            sm[c] += v
            up = v > mx[c]
            mx[c] = v if up else mx[c]
            ar[c] = t if up else ar[c]


@njit(cache=True, nogil=True)
def neighbor_max_sum_forward(p: np.ndarray, nbr: np.ndarray, pmax: np.ndarray, psum: np.ndarray,
                             arg: np.ndarray) -> None:
    """p (M, F); nbr (R, k) row indices into p -> pmax, psum (R, F) and arg (R, F) int32:
    the neighbour slot t of the max (its row is ``nbr[i, arg[i, c]]``; ties: the first).

    The max and the slot are updated by selects, not a branch, so the channel loop
    vectorises (2x a branch that also wrote the int64 row); the sums run in slot order."""
    for i in range(nbr.shape[0]):
        _neighbor_row(p, nbr[i], pmax[i], psum[i], arg[i])


@njit(cache=True, nogil=True)
def neighbor_max_sum_backward(g_max: np.ndarray, g_sum: np.ndarray, nbr: np.ndarray, arg: np.ndarray,
                              grad_p: np.ndarray) -> None:
    """grad_p (M, F) += the sum gradient at every neighbour row, then the max gradient at
    the max's row (``nbr[i, arg[i, c]]``), row i by row i."""
    rows, k = nbr.shape
    f = grad_p.shape[1]
    for i in range(rows):
        gs = g_sum[i]
        for t in range(k):
            gp = grad_p[nbr[i, t]]
            for c in range(f):
                gp[c] += gs[c]
        for c in range(f):
            grad_p[nbr[i, arg[i, c]], c] += g_max[i, c]


@njit(cache=True, nogil=True)
def edgeconv_bn_forward(p: np.ndarray, q: np.ndarray, nbr: np.ndarray, gabs: np.ndarray, beta: np.ndarray,
                        eps: float, slope: float, y: np.ndarray, pmax: np.ndarray, arg: np.ndarray,
                        psum: np.ndarray, deg: np.ndarray, mean: np.ndarray, var: np.ndarray) -> None:
    """An EdgeConv layer's training-mode output after its per-point linear maps, in four
    passes (the channel means; the neighbours with their max, slot and sum; the in-degree
    weighted sums; the output): ``y = LeakyReLU((max_j e_ij - mean) * |gamma| / sqrt(var + eps) + beta)`` with
    e_ij = p[nbr[i, t]] + q[i] over the neighbour slots t, mean and biased variance over
    all edges (batch norm).

    p, q (R, F); nbr (R, k) rows of p; gabs = |gamma|, beta (F,) float64. Writes y (R, F),
    pmax (R, F) (max_j p_j) with arg (R, F) int32 (its slot; ties: the first), psum (R, F)
    (sum_j p_j, in p's dtype), deg (R,) float64 (how many rows list each row as a neighbour),
    mean and var (F,) float64. The statistics are float64 sums of the closed form
    ``sum e = sum deg p + k sum q``, ``sum (e - c)^2 = sum deg pc^2 + k sum qc^2 + 2 sum qc
    (s - k c_p)`` around the channel means c_p, c_q (pc = p - c_p, qc = q - c_q, c = c_p + c_q),
    so no edge tensor is formed and the variance does not cancel.
    """
    rows, k = nbr.shape
    f = p.shape[1]
    cp = np.zeros(f)
    cq = np.zeros(f)
    for r in range(p.shape[0]):
        for c in range(f):
            cp[c] += p[r, c]
    for i in range(rows):
        for c in range(f):
            cq[c] += q[i, c]
    for c in range(f):
        cp[c] /= p.shape[0]
        cq[c] /= rows
    deg[:] = 0.0
    s1q = np.zeros(f)
    s2q = np.zeros(f)
    sqs = np.zeros(f)
    for i in range(rows):
        sm = psum[i]
        _neighbor_row(p, nbr[i], pmax[i], sm, arg[i])
        for t in range(k):
            deg[nbr[i, t]] += 1.0
        qi = q[i]
        for c in range(f):
            qc = qi[c] - cq[c]
            s1q[c] += qc
            s2q[c] += qc * qc
            sqs[c] += qc * (sm[c] - k * cp[c])
    s1p = np.zeros(f)
    s2p = np.zeros(f)
    for r in range(p.shape[0]):
        d = deg[r]
        pr = p[r]
        for c in range(f):
            pc = pr[c] - cp[c]
            s1p[c] += d * pc
            s2p[c] += d * pc * pc
    count = rows * k
    scale = np.empty(f)
    for c in range(f):
        m1 = (s1p[c] + k * s1q[c]) / count
        v = (s2p[c] + k * s2q[c] + 2.0 * sqs[c]) / count - m1 * m1
        var[c] = v if v > 0.0 else 0.0
        mean[c] = m1 + cp[c] + cq[c]
        scale[c] = gabs[c] / np.sqrt(var[c] + eps)
    for i in range(rows):
        mx = pmax[i]
        qi = q[i]
        yi = y[i]
        for c in range(f):
            u = (mx[c] + qi[c] - mean[c]) * scale[c] + beta[c]
            yi[c] = u if u > 0.0 else slope * u


@njit(cache=True, nogil=True)
def edgeconv_bn_backward(g_y: np.ndarray, p: np.ndarray, q: np.ndarray, nbr: np.ndarray, pmax: np.ndarray,
                         arg: np.ndarray, psum: np.ndarray, deg: np.ndarray, mean: np.ndarray, var: np.ndarray,
                         gabs: np.ndarray, beta: np.ndarray, eps: float, slope: float, grad_p: np.ndarray,
                         grad_q: np.ndarray, g_scale: np.ndarray, g_beta: np.ndarray) -> None:
    """Backward of `edgeconv_bn_forward` (its saved pmax, arg, psum, deg, mean, var): the
    gradients of p and q (R, F) through the max (to the arg-max slot's row) and through the
    batch statistics, and, float64 (F,), ``g_scale`` = dL/d|gamma| and ``g_beta`` = dL/dbeta.

    With u the normalised input of the activation and g_u its gradient,
    ``dL/dmean = -scale sum g_u``, ``dL/dvar = -scale / (2 (var + eps)) sum g_u (ext - mean)``;
    each edge e_ij then gets ``a + b e_ij`` (a = dL/dmean / M - 2 mean b, b = 2 dL/dvar / M,
    M = R k), which sums to ``k a + b (k q_i + s_i)`` at q_i and to ``deg_j (a + b p_j) +
    b sum_{i: j in N(i)} q_i`` at p_j: one scatter over the edges. The per-channel sums are
    float64; a, b and the scatters are in the gradients' dtype (as the torch composition's).
    """
    rows, k = nbr.shape
    f = p.shape[1]
    scale = np.empty(f)
    for c in range(f):
        scale[c] = gabs[c] / np.sqrt(var[c] + eps)
    gs = np.zeros(f)
    gb = np.zeros(f)
    grad_p[:] = 0.0
    for i in range(rows):  # the activation's gradient, its sums, the max's share (grad_q holds it for now)
        mx = pmax[i]
        qi = q[i]
        gyi = g_y[i]
        ar = arg[i]
        gqi = grad_q[i]
        for c in range(f):
            xm = mx[c] + qi[c] - mean[c]
            u = xm * scale[c] + beta[c]
            gu = gyi[c] if u > 0.0 else slope * gyi[c]
            gb[c] += gu
            gs[c] += gu * xm
            gqi[c] = gu * scale[c]
        for c in range(f):
            grad_p[nbr[i, ar[c]], c] += gqi[c]
    count = rows * k
    # per-channel constants of the statistics' share, in the gradients' dtype
    a = np.empty(f, dtype=grad_p.dtype)
    b = np.empty(f, dtype=grad_p.dtype)
    for c in range(f):
        g_mean = -scale[c] * gb[c]
        g_var = -0.5 * scale[c] / (var[c] + eps) * gs[c]
        bc = 2.0 * g_var / count
        b[c] = bc
        a[c] = g_mean / count - bc * mean[c]
        g_scale[c] = gs[c] / np.sqrt(var[c] + eps)
        g_beta[c] = gb[c]
    e = np.empty(f, dtype=grad_p.dtype)
    for i in range(rows):
        qi = q[i]
        si = psum[i]
        gqi = grad_q[i]
        for c in range(f):
            e[c] = a[c] + b[c] * qi[c]
            gqi[c] += k * e[c] + b[c] * si[c]
        for t in range(k):
            gj = grad_p[nbr[i, t]]
            for c in range(f):
                gj[c] += e[c]
    for r in range(p.shape[0]):
        d = deg[r]
        pr = p[r]
        gr = grad_p[r]
        for c in range(f):
            gr[c] += d * b[c] * pr[c]


@njit(cache=True, nogil=True)
def bn_leaky_forward(z: np.ndarray, gamma: np.ndarray, beta: np.ndarray, eps: float, slope: float,
                     y: np.ndarray, mean: np.ndarray, var: np.ndarray) -> None:
    """Training-mode batch norm over the rows of z (R, F) followed by LeakyReLU:
    ``y = LeakyReLU((z - mean) gamma / sqrt(var + eps) + beta)`` with the rows' mean and
    biased variance (float64, two passes: the sum, then the centred squares)."""
    rows, f = z.shape
    s = np.zeros(f)
    for r in range(rows):
        zr = z[r]
        for c in range(f):
            s[c] += zr[c]
    for c in range(f):
        mean[c] = s[c] / rows
    s[:] = 0.0
    for r in range(rows):
        zr = z[r]
        for c in range(f):
            d = zr[c] - mean[c]
            s[c] += d * d
    scale = np.empty(f)
    for c in range(f):
        var[c] = s[c] / rows
        scale[c] = gamma[c] / np.sqrt(var[c] + eps)
    for r in range(rows):
        zr = z[r]
        yr = y[r]
        for c in range(f):
            u = (zr[c] - mean[c]) * scale[c] + beta[c]
            yr[c] = u if u > 0.0 else slope * u


@njit(cache=True, nogil=True)
def bn_leaky_backward(g_y: np.ndarray, z: np.ndarray, gamma: np.ndarray, beta: np.ndarray, mean: np.ndarray,
                      var: np.ndarray, eps: float, slope: float, grad_z: np.ndarray, g_gamma: np.ndarray,
                      g_beta: np.ndarray) -> None:
    """Backward of `bn_leaky_forward`: with xhat = (z - mean) / sqrt(var + eps) and g_u the
    gradient at the activation's input, ``g_beta = sum g_u``, ``g_gamma = sum g_u xhat``
    (float64) and ``grad_z = gamma / sqrt(var + eps) (g_u - (g_beta + xhat g_gamma) / R)``."""
    rows, f = z.shape
    rstd = np.empty(f)
    scale = np.empty(f)
    for c in range(f):
        rstd[c] = 1.0 / np.sqrt(var[c] + eps)
        scale[c] = gamma[c] * rstd[c]
    gb = np.zeros(f)
    gg = np.zeros(f)
    for r in range(rows):
        zr = z[r]
        gyr = g_y[r]
        for c in range(f):
            d = zr[c] - mean[c]
            u = d * scale[c] + beta[c]  # as the forward computed it: the same side of 0
            gu = gyr[c] if u > 0.0 else slope * gyr[c]
            gb[c] += gu
            gg[c] += gu * d * rstd[c]
    for c in range(f):
        g_beta[c] = gb[c]
        g_gamma[c] = gg[c]
        gb[c] /= rows
        gg[c] /= rows
    for r in range(rows):
        zr = z[r]
        gyr = g_y[r]
        gzr = grad_z[r]
        for c in range(f):
            d = zr[c] - mean[c]
            u = d * scale[c] + beta[c]
            gu = gyr[c] if u > 0.0 else slope * gyr[c]
            gzr[c] = scale[c] * (gu - gb[c] - d * rstd[c] * gg[c])


@njit(cache=True, nogil=True)
def max_mean_pool_backward(f: np.ndarray, fmax: np.ndarray, g_max: np.ndarray, g_mean: np.ndarray,
                           out: np.ndarray) -> None:
    """Gradient of ``cat([f.amax(1), f.mean(1)], 1)`` for f (B, N, C), in one pass, with
    torch's arithmetic: the mean's share ``g_mean / N`` everywhere, plus the max's share
    ``g_max / count`` where f equals its max (``count``: how many points do, torch's
    even split of ties). fmax, g_max, g_mean (B, C), the last two overwritten by the
    shares; out (B, N, C). A NaN in f gets the mean's share only (torch: the same)."""
    b, n, c = f.shape
    # N and the counts in f's dtype, so that every division rounds as torch's does
    count = np.zeros(c, dtype=f.dtype)
    size = np.zeros(1, dtype=f.dtype)
    size[0] = n
    for bi in range(b):
        mx = fmax[bi]
        gm = g_mean[bi]
        gx = g_max[bi]
        count[:] = 0
        for i in range(n):
            fr = f[bi, i]
            for ch in range(c):
                count[ch] += 1 if fr[ch] == mx[ch] else 0
        for ch in range(c):  # the rows hold the two shares now
            gm[ch] = gm[ch] / size[0]
            gx[ch] = gx[ch] / count[ch] if count[ch] > 0 else gx[ch]
        for i in range(n):
            fr = f[bi, i]
            o = out[bi, i]
            for ch in range(c):
                o[ch] = gm[ch] + gx[ch] if fr[ch] == mx[ch] else gm[ch]


@njit(cache=True, nogil=True)
def affine_relu_max_forward(z: np.ndarray, a: np.ndarray, d: np.ndarray, y: np.ndarray, pmax: np.ndarray,
                            arg: np.ndarray) -> None:
    """y = ReLU(z * a + d) and its max over the neighbour axis, in one pass.

    z, y (B, L, k, C); a, d (B, C) per item and channel; pmax (B, L, C) <- max_t y[:, :, t],
    arg (B, L, C) <- the first t attaining it (as ``max(dim)``).
    """
    b, n, k, c = z.shape
    for bi in range(b):
        for i in range(n):
            for t in range(k):
                for ch in range(c):
                    v = z[bi, i, t, ch] * a[bi, ch] + d[bi, ch]
                    if v < 0:
                        v = 0.0
                    y[bi, i, t, ch] = v
                    if t == 0 or v > pmax[bi, i, ch]:
                        pmax[bi, i, ch] = v
                        arg[bi, i, ch] = t


@njit(cache=True, nogil=True)
def affine_relu_max_backward(g_y: np.ndarray, has_gy: bool, g_p: np.ndarray, has_gp: bool, arg: np.ndarray,
                             y: np.ndarray, z: np.ndarray, a: np.ndarray, g_z: np.ndarray, g_a: np.ndarray,
                             g_d: np.ndarray) -> None:
    """Backward of `affine_relu_max_forward`: the gradient of y plus the max's gradient at
    its arg-max, through the ReLU (where y > 0), to z (``g_z``, B, L, k, C) and to a and d
    (``g_a``, ``g_d`` (B, C), accumulated in float64)."""
    b, n, k, c = z.shape
    for bi in range(b):
        for i in range(n):
            for t in range(k):
                for ch in range(c):
                    g = g_y[bi, i, t, ch] if has_gy else 0.0
                    if has_gp and arg[bi, i, ch] == t:
                        g += g_p[bi, i, ch]
                    if not y[bi, i, t, ch] > 0:
                        g = 0.0
                    g_z[bi, i, t, ch] = g * a[bi, ch]
                    g_a[bi, ch] += g * z[bi, i, t, ch]
                    g_d[bi, ch] += g


@njit(cache=True, nogil=True)
def moments_absmax(z: np.ndarray, s1: np.ndarray, s2: np.ndarray, amax: np.ndarray, aidx: np.ndarray,
                   with_max: bool) -> None:
    """Per item and channel sums of z and z^2 (``s1``, ``s2`` (B, C), float64, zeroed by
    the caller) of z (B, L, C), and with ``with_max`` each item's largest |z| (``amax``
    (B,)) and the flat index of its first occurrence (``aidx`` (B,)), in one pass."""
    b, n, c = z.shape
    for bi in range(b):
        best = -1.0
        at = 0
        for i in range(n):
            for ch in range(c):
                v = z[bi, i, ch]
                s1[bi, ch] += v
                s2[bi, ch] += v * v
            if with_max:
                for ch in range(c):
                    a = abs(z[bi, i, ch])
                    if a > best:
                        best = a
                        at = i * c + ch
        amax[bi] = best
        aidx[bi] = at
