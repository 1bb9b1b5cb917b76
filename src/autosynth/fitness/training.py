"""The surrogate's training on D_syn(P) and its Chamfer on a set of clouds.

`train_surrogate` trains the autoencoder with Adam and the Chamfer loss on batches drawn from
a seeded stream (a run can be continued to the last bit, see there); `evaluate_chamfer`
scores a model's reconstructions of clouds (D_tgt, held-out shapes, D_syn).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from .. import seeding
from ..errors import InputError
from ..nn.averaging import WeightAverage
from ..nn.chamfer import chamfer
from ..nn.flat_adam import FlatAdam
from .settings import lr_rate

#: progress callback: (phase, done, total, info) with phase in generate/train/evaluate
Progress = Callable[[str, int, int, dict], None]

SCALE = 1e3  # Chamfer is reported x 10^3

class _Batches:
    """The batch stream of `train_surrogate`: ``bs`` indices at a time, epoch by epoch from
    permutations of ``range(n)`` drawn from ``seeding.rng(seed, "batches")`` (without
    replacement within an epoch)."""

    def __init__(self, n: int, bs: int, seed: int):
        self.n, self.bs = n, bs
        self.rng = seeding.rng(seed, "batches")
        self.order = np.empty(0, dtype=np.int64)

    def _fill(self) -> None:
        while len(self.order) < self.bs:
            self.order = np.concatenate([self.order, self.rng.permutation(self.n)])

    def skip(self, count: int) -> None:
        """Replay the batches of ``count`` iterations already done (index draws only)."""
        for _ in range(count):
            self._fill()
            self.order = self.order[self.bs:]

    def take(self) -> np.ndarray:
        """The next batch's indices."""
        self._fill()
        take, self.order = self.order[:self.bs], self.order[self.bs:]
        return take


def _training_data(data: np.ndarray) -> np.ndarray:
    """``data`` as an array, checked: (N, P, 3) with N > 0, finite."""
    data = np.asarray(data)
    if data.ndim != 3 or data.shape[2] != 3 or len(data) == 0:
        raise InputError(f"training data must be (N, P, 3) with N > 0, got shape {data.shape}")
    if not np.isfinite(data).all():
        raise InputError("training data holds NaN or infinite coordinates")
    return data


def train_surrogate(model, data: np.ndarray, *, iterations: int, batch_size: int, lr: float, seed: int,
                    device: str = "cpu", log_every: int = 25, progress: Progress | None = None,
                    score_at: Sequence[int] = (), on_score: Callable[[int, Any], None] | None = None,
                    start_iteration: int = 0, optimizer_state: Mapping[str, Any] | None = None,
                    keep_optimizer: bool = False, averaged=None, ema: float = 0.0,
                    lr_schedule: str = "constant", lr_final: float = 0.0) -> dict[str, Any]:
    """Train ``model`` in place on ``data`` (N, P, 3) float32 with Adam and Chamfer loss.

    Batches are drawn epoch by epoch from a permutation stream ``seeding.rng(seed,
    "batches")`` (without replacement within an epoch). Returns ``curve`` (list of
    ``{"iteration", "train_chamfer"}``, the mean batch loss x1e3 over each window of
    ``log_every`` iterations), ``seconds``, ``iters_per_s`` and ``final_loss`` (x1e3).

    The batch of iteration t depends only on ``seed`` and t. With ``lr_schedule``
    "constant" the learning rate is ``lr`` throughout, so iteration t of a long run is the
    same computation as the last iteration of a t-iteration run. With "cosine" step t
    (1-based) uses ``lr * (f + (1 - f) * (1 + cos(pi * (t - 1) / iterations)) / 2)``,
    f = ``lr_final``: a function of t and ``iterations``, so a run can still be continued
    (``start_iteration``), but only towards the same ``iterations``.
    ``on_score(t, model)`` is called after iteration t for every t in ``score_at`` (the model is put back into training mode afterwards; scoring in eval
    mode under ``no_grad`` changes neither the weights nor the BatchNorm statistics).

    Continuation: ``start_iteration`` > 0 with the ``optimizer_state`` saved after that
    many iterations (``keep_optimizer=True`` returns it as ``optimizer_state``) and the
    model holding the weights of then continues the run to ``iterations``: the batch
    stream is replayed up to ``start_iteration`` without computing anything, so the
    continued run is the same computation as one uninterrupted run.

    Weight averaging: ``averaged`` (a module of the same architecture) with ``ema`` in
    (0, 1) is updated after every step t to the exponential moving average of the
    weights and BatchNorm statistics, with decay ``min(ema, 1 - 1/t)`` (a plain running
    mean until the horizon 1/(1-ema) is reached, so the initial weights do not linger).
    It must hold the average of iteration ``start_iteration`` (the model's weights when
    starting from 0). The average of iteration t is a function of the seed and t only.
    """
    import torch

    data = _training_data(data)
    x_all = torch.from_numpy(np.array(data, dtype=np.float32)).to(device)
    # torch's Adam (foreach) on one flat tensor holding every parameter: bitwise its update,
    # ten ops per step instead of ten per parameter tensor (`autosynth.nn.flat_adam`)
    opt = FlatAdam(model.parameters(), lr=float(lr))
    start = int(start_iteration)
    if start < 0 or start > int(iterations):
        raise InputError(f"start_iteration must be in [0, iterations={iterations}], got {start}")
    if start and optimizer_state is None:
        raise InputError("continuing a run (start_iteration > 0) needs its optimizer_state")
    if optimizer_state is not None:
        opt.load_state_dict(optimizer_state)
    batches = _Batches(len(data), int(batch_size), seed)
    batches.skip(start)
    rate = lr_rate(lr_schedule, float(lr), float(lr_final), int(iterations))
    decay = float(ema)
    if averaged is not None and not 0.0 < decay < 1.0:
        raise InputError(f"fitness.ema must be in (0, 1) when averaging weights, got {ema}")
    average = WeightAverage(model, averaged, decay) if averaged is not None else None
    model.train()
    t0 = time.perf_counter()
    curve = _train_steps(model, opt, x_all, batches, range(start + 1, int(iterations) + 1), iterations,
                         device=device, average=average, log_every=log_every, progress=progress,
                         scores={int(t) for t in score_at}, on_score=on_score, rate=rate)
    seconds = time.perf_counter() - t0
    done = int(iterations) - start
    out = {
        "curve": curve,
        "seconds": seconds,
        "iters_per_s": done / seconds if seconds > 0 else float("inf"),
        "final_loss": curve[-1]["train_chamfer"] if curve else float("nan"),
    }
    if keep_optimizer:
        out["optimizer_state"] = opt.state_dict()
    return out


def _train_steps(model, opt, x_all, batches: _Batches, steps: range, iterations: int, *, device: str,
                 average: WeightAverage | None, log_every: int, progress: Progress | None, scores: set[int],
                 on_score: Callable[[int, Any], None] | None,
                 rate: Callable[[int], float] | None = None) -> list[dict[str, float]]:
    """The iterations ``steps`` of `train_surrogate`; returns the loss curve (x1e3 per window)."""
    import torch

    curve: list[dict[str, float]] = []
    window: list[float] = []
    graphs = _input_graphs(model, x_all)
    for it in steps:
        if rate is not None:
            for group in opt.param_groups:
                group["lr"] = rate(it)
        sel = torch.from_numpy(batches.take()).to(device)
        batch = x_all[sel]
        loss = chamfer(model(batch) if graphs is None else model(batch, graphs[sel]), batch).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if average is not None:
            average.update(it)
        window.append(float(loss.detach()))
        if it % log_every == 0 or it == iterations:
            value = float(np.mean(window)) * SCALE
            curve.append({"iteration": it, "train_chamfer": value})
            window = []
            if not math.isfinite(value):
                raise FloatingPointError(f"training diverged at iteration {it} (loss {value})")
            if progress:
                progress("train", it, int(iterations), {"train_chamfer": value})
        if on_score is not None and it in scores:
            on_score(it, model)
            model.train()
    return curve


#: most neighbour indices `_input_graphs` keeps (256 MB of int64); the paper preset's D_syn
#: (1024 clouds x 1024 points x k 20) is 21M
GRAPH_CACHE_ELEMS = 1 << 25


def _input_graphs(model, x_all):
    """The first kNN graph of every training cloud, computed once for a run of steps
    (`SurrogateAE.input_graphs`), or None: a model without it, or where the model declines
    (see there), or more than ``GRAPH_CACHE_ELEMS`` indices. Each batch then reads its rows
    instead of searching again: the same indices, so the same training to the last bit."""
    make = getattr(model, "input_graphs", None)
    spec = getattr(model, "spec", None)
    if make is None or spec is None or x_all.shape[0] * x_all.shape[1] * int(spec.k) > GRAPH_CACHE_ELEMS:
        return None
    return make(x_all)


def evaluate_chamfer(model, data: np.ndarray, batch_size: int = 25, device: str = "cpu") -> np.ndarray:
    """Per-cloud Chamfer (not scaled) of the model's reconstructions of ``data`` (R, P, 3) -> (R,)."""
    import torch

    model.eval()
    out = []
    with torch.no_grad():
        for s in range(0, len(data), int(batch_size)):
            x = torch.from_numpy(np.array(data[s:s + int(batch_size)], dtype=np.float32)).to(device)
            out.append(chamfer(model(x), x).double().cpu().numpy())
    return np.concatenate(out)
