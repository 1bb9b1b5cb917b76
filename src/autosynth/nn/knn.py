"""kNN graphs of point clouds and gathers over them (shared by the surrogate's DGCNN,
BPNet's Match-Normalised DGCNN and IDAM's GNN).

`knn` picks a search by size and device: a compiled exhaustive search for small 3-D CPU
clouds (`autosynth.nn.compiled.search.knn_brute`, the kd-tree's float64 distances), a
kd-tree for larger ones, and a matmul + selection otherwise (the selection compiled on
the CPU, `select_k_smallest`; ``topk`` elsewhere). `knn_indices` is the form the
registration networks call (3-D clouds, ``k`` capped at N). `knn_naive` is the reference
the tests compare every form with, `knn_public` the public DGCNN code's form (benchmarks).
`flat_neighbors` / `gather_neighbors` read per-point features along a graph.

Layout: channels-last, ``x: (B, N, C)`` (``channels_first=True`` for the public
``(B, C, N)`` layout).
"""

from __future__ import annotations

import numpy as np
import torch

from ..array_checks import check_shape
from .compiled.check import compiled_ok

#: bound on the elements of one (B, rows, N) distance block in `knn`
CHUNK_ELEMS = 1 << 24


#: ``auto`` searches 3-D CPU clouds of at most this many points squared exhaustively
#: (`autosynth.nn.compiled.search.knn_brute`, the kd-tree's float64 distances): faster than a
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
    from .compiled.search import knn_brute  # numba: imported on first use

    out = np.empty(xn.shape[:2] + (k,), dtype=np.int64)
    knn_brute(np.ascontiguousarray(xn, dtype=np.float64), k, out)
    return torch.from_numpy(out)


def _knn_matmul(x: torch.Tensor, k: int, chunk_elems: int) -> torch.Tensor:
    b, n, _ = x.shape
    xx = (x * x).sum(-1)  # (B, N)
    xt = x.transpose(1, 2)
    if compiled_ok(x):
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
    k-smallest selection of `autosynth.nn.compiled.search` (two compare-only passes per row;
    see the kNN rows of benchmarks/bench_surrogate.py for ``torch.topk`` next to it).
    Blocks of at most ``CPU_BLOCK_ELEMS`` keep each distance block in cache; a batch of
    at most ``CPU_BATCH_ELEMS`` distances is one block (one ``baddbmm``, one selection).
    """
    from .compiled.search import select_k_smallest  # numba: imported on first use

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


def knn_indices(x, k: int):
    """(B, N, k) indices of the k nearest points (self included) of each point of x (B, N, 3).

    `knn` (the surrogate's search) with ``k`` capped at N: the graph BPNet's and IDAM's
    feature extractors build on the coordinates.
    """
    check_shape(x, "B N 3", "x")
    return knn(x, min(int(k), x.shape[1]))


def flat_neighbors(idx: torch.Tensor, n: int) -> torch.Tensor:
    """idx (B, N', k) indices into each item's n points -> (B, N', k) rows of the
    flattened (B * n, ...) tensor."""
    return idx + (torch.arange(idx.shape[0], device=idx.device) * n).view(-1, 1, 1)


def gather_neighbors(p: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """p (B, N, F), idx (B, N, k) -> (B, N, k, F) with out[b, i, j] = p[b, idx[b, i, j]]."""
    b, n, f = p.shape
    k = idx.shape[2]
    return p.reshape(b * n, f).index_select(0, flat_neighbors(idx, n).reshape(-1)).view(b, idx.shape[1], k, f)
