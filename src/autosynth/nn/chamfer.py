"""Symmetric squared Chamfer distance, batched, exact and memory-bounded.

Convention (the paper's Eq. for L_CD): for clouds X (n points) and Y (m points)

    CD(X, Y) = 1/2 * ( mean_{x in X} min_{y in Y} |x - y|^2 + mean_{y in Y} min_{x in X} |y - x|^2 )

which is the paper's ``1/(2m) (sum + sum)`` when n == m. Distances are squared and in the
units of the input (unit-sphere normalised clouds in this package); reports multiply by 1e3.

Fast form (`chamfer`): nearest neighbours are found without gradient, then the value is
recomputed exactly from the chosen pairs, so forward and backward cost O(n + m) beyond the
search. The search (`nearest`) has two back-ends:

* ``"kdtree"`` (CPU default): SciPy's cKDTree in float64, exact, O((n + m) log) per item;
* ``"matmul"`` (CUDA default, any device): one batched product per chunk of rows
  (|x|^2 - 2 x.y + |y|^2), memory bounded by ``chunk_elems`` entries whatever the sizes.
`chamfer_naive` is the obviously-correct broadcast reference; `chamfer_cdist` is the usual
``torch.cdist`` + min form, kept as the benchmark baseline.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from ..array_checks import ShapeError, check_shape

#: default bound on the elements of one distance block (B * rows * m), 2**24 floats = 64 MB
CHUNK_ELEMS = 1 << 24


class NearestResult(NamedTuple):
    """Indices of nearest neighbours: ``x_to_y`` (B, n) into Y, ``y_to_x`` (B, m) into X."""

    x_to_y: torch.Tensor
    y_to_x: torch.Tensor


def _check_pair(x: torch.Tensor, y: torch.Tensor) -> None:
    if not (isinstance(x, torch.Tensor) and isinstance(y, torch.Tensor)):
        raise TypeError("chamfer expects two torch tensors")
    dims = check_shape(x, "B n D", "x")
    check_shape(y, "B m D", "y", dims)  # same batch size and point dimension
    if dims["n"] == 0 or dims["m"] == 0:
        raise ShapeError(f"chamfer of an empty cloud is undefined, got {tuple(x.shape)} and {tuple(y.shape)}")
    if x.dtype != y.dtype or x.device != y.device:
        raise ValueError(f"x and y must share dtype and device, got {x.dtype}/{x.device} and {y.dtype}/{y.device}")


METHODS = ("auto", "kdtree", "matmul", "brute")

#: ``auto`` searches CPU clouds of at most this many (x, y) pairs per item exhaustively
#: (`autosynth.nn.compiled.search.nearest_brute`, the kd-tree's float64 distances): at the quick
#: preset's 256 points that is 3-5x faster than two kd-trees per item (bench_surrogate.py)
BRUTE_PAIRS = 1 << 17


@torch.no_grad()
def nearest(
    x: torch.Tensor, y: torch.Tensor, method: str = "auto", chunk_elems: int = CHUNK_ELEMS
) -> NearestResult:
    """Nearest neighbours in both directions between x (B, n, D) and y (B, m, D).

    ``method``: ``auto`` (CPU tensors: exhaustive search for clouds of at most
    ``BRUTE_PAIRS`` pairs, else kd-tree; matmul otherwise), ``kdtree``, ``brute``
    (compiled exhaustive search in float64: the kd-tree's distances, ties to the lowest
    index) or ``matmul`` (expansion over row chunks of x holding at most ``chunk_elems``
    entries; ties go to the lowest index). Non-finite inputs always use ``matmul``.
    """
    _check_pair(x, y)
    if method not in METHODS:
        raise ValueError(f"unknown nearest-neighbour method {method!r}; valid: {', '.join(METHODS)}")
    if method == "auto":
        small = x.shape[1] * y.shape[1] <= BRUTE_PAIRS
        method = ("brute" if small else "kdtree") if x.device.type == "cpu" else "matmul"
    if method in ("kdtree", "brute") and x.device.type == "cpu":
        xn = x.detach().numpy()
        yn = y.detach().numpy()
        if np.isfinite(xn).all() and np.isfinite(yn).all():
            return _nearest_brute(xn, yn) if method == "brute" else _nearest_kdtree(xn, yn)
    return _nearest_matmul(x, y, chunk_elems)


def _nearest_brute(xn: np.ndarray, yn: np.ndarray) -> NearestResult:
    from .compiled.search import nearest_brute  # numba: imported on first use

    b, n, _ = xn.shape
    x_to_y = np.empty((b, n), dtype=np.int64)
    y_to_x = np.empty((b, yn.shape[1]), dtype=np.int64)
    nearest_brute(np.ascontiguousarray(xn, dtype=np.float64), np.ascontiguousarray(yn, dtype=np.float64), x_to_y, y_to_x)
    return NearestResult(torch.from_numpy(x_to_y), torch.from_numpy(y_to_x))


def _nearest_kdtree(xn: np.ndarray, yn: np.ndarray) -> NearestResult:
    from scipy.spatial import cKDTree

    b, n, _ = xn.shape
    m = yn.shape[1]
    x_to_y = np.empty((b, n), dtype=np.int64)
    y_to_x = np.empty((b, m), dtype=np.int64)
    for i in range(b):
        xi = xn[i].astype(np.float64)
        yi = yn[i].astype(np.float64)
        x_to_y[i] = cKDTree(yi).query(xi, k=1)[1]
        y_to_x[i] = cKDTree(xi).query(yi, k=1)[1]
    return NearestResult(torch.from_numpy(x_to_y), torch.from_numpy(y_to_x))


def _nearest_matmul(x: torch.Tensor, y: torch.Tensor, chunk_elems: int) -> NearestResult:
    b, n, _ = x.shape
    m = y.shape[1]
    xx = (x * x).sum(-1)  # (B, n)
    yy = (y * y).sum(-1)  # (B, m)
    yt = y.transpose(1, 2)
    rows = max(1, min(n, int(chunk_elems) // max(1, b * m)))
    x_to_y = torch.empty(b, n, dtype=torch.long, device=x.device)
    best_y = None
    arg_y = None
    for s in range(0, n, rows):
        e = min(n, s + rows)
        # g[b, i, j] = |y_j|^2 - 2 x_i . y_j (row-constant |x_i|^2 dropped for the row argmin)
        g = torch.baddbmm(yy[:, None, :], x[:, s:e], yt, alpha=-2.0)
        x_to_y[:, s:e] = g.argmin(dim=2)
        # column direction needs |x_i|^2 - 2 x_i . y_j = g + |x_i|^2 - |y_j|^2
        g.add_(xx[:, s:e, None]).sub_(yy[:, None, :])
        cmin, carg = g.min(dim=1)
        carg += s
        if best_y is None:
            best_y, arg_y = cmin, carg
        else:
            better = cmin < best_y
            best_y = torch.where(better, cmin, best_y)
            arg_y = torch.where(better, carg, arg_y)
    return NearestResult(x_to_y, arg_y)


def _gather_points(p: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """p (B, m, D), idx (B, n) -> (B, n, D) with out[b, i] = p[b, idx[b, i]]."""
    return torch.gather(p, 1, idx.unsqueeze(-1).expand(-1, -1, p.shape[2]))


def chamfer(
    x: torch.Tensor, y: torch.Tensor, method: str = "auto", chunk_elems: int = CHUNK_ELEMS
) -> torch.Tensor:
    """Symmetric squared Chamfer distance per batch item.

    Args:
        x: (B, n, D) float tensor (D = 3 for point clouds).
        y: (B, m, D) float tensor, same dtype and device; n and m may differ.
        method: nearest-neighbour back-end, see `nearest`.
        chunk_elems: bound on the elements of one distance block (matmul back-end).

    Returns:
        (B,) tensor ``0.5 * (mean_i min_j |x_i - y_j|^2 + mean_j min_i |y_j - x_i|^2)``,
        differentiable in x and y (the gradient of min flows to the chosen neighbour).
    """
    nn_idx = nearest(x, y, method, chunk_elems)
    dx = (x - _gather_points(y, nn_idx.x_to_y)).pow(2).sum(-1).mean(-1)
    dy = (y - _gather_points(x, nn_idx.y_to_x)).pow(2).sum(-1).mean(-1)
    return 0.5 * (dx + dy)


def chamfer_naive(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Reference: full (B, n, m) broadcast of squared differences, then min both ways."""
    _check_pair(x, y)
    d = (x[:, :, None, :] - y[:, None, :, :]).pow(2).sum(-1)
    return 0.5 * (d.min(dim=2).values.mean(-1) + d.min(dim=1).values.mean(-1))


def chamfer_cdist(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Baseline of public code: ``torch.cdist`` (Euclidean), squared, then min both ways."""
    _check_pair(x, y)
    d = torch.cdist(x, y).pow(2)
    return 0.5 * (d.min(dim=2).values.mean(-1) + d.min(dim=1).values.mean(-1))
